"""Distillation from the privileged simulator teacher, in DAgger-style rounds, resumable.

Round ``r`` drives the behaviour policy (an IQN checkpoint acting on CVaR) through the scenario mix, with half of the
worlds acting under a collision veto: the teacher's own flags in round 0, the safety head of round ``r - 1``'s PGM
after that (the states of the policy that will be deployed). Every robot state is labelled by the
:class:`~sb3_guider.guidance.SimulatorTeacher` (best action, confidences, per-action ``risk`` and ``doomed``), and the
PGM of round ``r`` (fine, coarse and safety heads) is trained on the union of the labels of rounds ``0..r``; the safety
head's target is ``safety_target``: the ``doomed`` flags (every continuation collides) or the ``risk`` share (the share
of continuations that collide, a soft target). A held-out set
is collected in every round with another seed; the final PGM is validated on the last round's (fine/coarse coverage
and accuracy, and the safety head's Brier score, AUC and reliability).

Files in ``out``: ``labels_<r>.npz``, ``heldout_<r>.npz``, ``pgm_<r>.pt``, ``pgm.pt`` (the last round's),
``validation.json``, ``reliability.png`` and ``stages.json``: a rerun skips every finished stage whose configuration
hash is unchanged, and a killed run resumes at the first unfinished one.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from guider_envs import ScenarioConfig

#: The scenario mix of the evaluation protocols (3-12 robots, 6 obstacles, 6 vortices on Maritime, 40 m), drawn from
#: the training seed range through the master seed: training matches the test's conditions, not its scenarios.
TEST_MIX_ROBOTS = (3, 5, 7, 9, 11, 12)


def test_mix(world: str) -> list[ScenarioConfig]:
    """The scenario requests of the protocols' conditions (robot counts :data:`TEST_MIX_ROBOTS`)."""
    vortices = 6 if world == "maritime" else 0
    return [ScenarioConfig(n_robots=r, n_obstacles=6, n_vortices=vortices, min_start_goal=40.0) for r in TEST_MIX_ROBOTS]


#: Label arrays the safety head can learn (:attr:`PrivilegedDistillConfig.safety_target`).
SAFETY_TARGETS = ("doomed", "risk")


@dataclass(frozen=True)
class PrivilegedDistillConfig:
    """
    Settings of :func:`distill_privileged` (everything that changes its outputs).

    :param world: ``"maritime"`` or ``"terrestrial"``.
    :param rounds: DAgger rounds (1 = one collection with the teacher's veto).
    :param states_per_round: Labelled robot states collected per round.
    :param heldout_share: Size of each round's held-out collection, as a share of ``states_per_round``.
    :param alpha: CVaR level the behaviour acts on.
    :param veto_share: Share of the worlds acting under the veto while collecting.
    :param veto_threshold: Safety-head probability above which the collection's veto (rounds >= 1) acts.
    :param epsilon: Share of random actions while collecting.
    :param epochs: PGM training epochs per round.
    :param seed: Master seed (collection, training).
    :param safety_target: What the safety head learns: ``"doomed"`` (1 where every continuation collides) or
        ``"risk"`` (the share of continuations that collide). On Maritime the soft ``risk`` target made the better
        veto (+12.5 pp GUIDER TSR on 400 probe episodes, ``reports/guider/``), hence the default: it ranks the doomed
        actions better and it also flags the actions most continuations of which collide. Either way the head is
        validated against the ``doomed`` flags, the collisions the veto is there to prevent.
    :param pgm: :class:`~sb3_guider.guidance.PGMConfig` fields (the safety head is always on).
    :param teacher: :class:`~sb3_guider.guidance.SimulatorTeacherConfig` fields.
    """

    world: str = "maritime"
    rounds: int = 2
    states_per_round: int = 30_000
    heldout_share: float = 0.25
    alpha: float = 0.25
    veto_share: float = 0.5
    veto_threshold: float = 0.5
    epsilon: float = 0.05
    epochs: int = 20
    seed: int = 0
    safety_target: str = "risk"
    # PGMConfig's size (d_model 32, 1 layer): as good a veto as d_model 64 / 2 layers on Maritime and inside the
    # 0.2 ms decision-time target (reports/guider/, "A safety PGM of the default size").
    pgm: dict[str, Any] = field(default_factory=lambda: {"safety_pos_weight": 20.0})
    teacher: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.world not in ("maritime", "terrestrial"):
            raise ValueError(f"world must be 'maritime' or 'terrestrial', got {self.world!r}")
        if not isinstance(self.rounds, int) or self.rounds < 1:
            raise ValueError(f"rounds must be an integer >= 1, got {self.rounds!r}")
        if self.states_per_round < 100:
            raise ValueError(f"states_per_round must be >= 100, got {self.states_per_round}")
        if not 0.0 < self.heldout_share <= 1.0:
            raise ValueError(f"heldout_share must be in (0, 1], got {self.heldout_share}")
        if self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if self.safety_target not in SAFETY_TARGETS:
            raise ValueError(f"safety_target must be one of {SAFETY_TARGETS}, got {self.safety_target!r}")


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
    os.replace(tmp, path)  # atomic: a kill leaves no half-written label file


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {name: data[name] for name in data.files}


def distill_privileged(
    out: str | Path,
    behaviour: str,
    config: PrivilegedDistillConfig | None = None,
    scenarios: Sequence[ScenarioConfig] | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """
    Run (or resume) the rounds and the validation; see the module docstring.

    :param out: Output folder.
    :param behaviour: IQN checkpoint (``.zip``) whose states are labelled (the policy the PGM will guide).
    :param config: Settings.
    :param scenarios: Scenario requests (default :func:`test_mix` of the world).
    :param progress: Progress bars.
    :param log: Where the stage lines go.
    :return: The validation report.
    """
    from sb3_guider.common.stages import StageLog, config_hash, file_digest
    from sb3_guider.guidance.pgm import (
        PGMConfig,
        PolicyGuidanceModel,
        TrainConfig,
        plot_reliability,
        train_pgm,
        validate_pgm,
        validate_safety,
    )
    from sb3_guider.guidance.simulator_teacher import SimulatorTeacher, SimulatorTeacherConfig, collect_privileged_labels
    from sb3_guider.guidance.veto import PGMSafetyRisk
    from sb3_guider.iqn import IQN

    config = config if config is not None else PrivilegedDistillConfig()
    if not Path(behaviour).is_file():
        raise ValueError(f"behaviour must be an IQN checkpoint file, {behaviour!r} does not exist")
    teacher = SimulatorTeacher(SimulatorTeacherConfig(**config.teacher))
    pgm_config = PGMConfig(**{**config.pgm, "safety_head": True})
    scenarios = list(scenarios) if scenarios is not None else test_mix(config.world)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = [f"{kind}-{r}" for r in range(config.rounds) for kind in ("collect", "train")] + ["validate"]
    stages = StageLog(out / "stages.json", names)
    model = IQN.load(behaviour, device="cpu")
    upstream = config_hash(
        {
            "behaviour": file_digest(behaviour),
            "teacher": teacher.identity,
            "scenarios": [asdict(s) for s in scenarios],
            # what only trains (not what collects) stays out, so that a changed one reuses round 0's states
            **{k: v for k, v in asdict(config).items() if k not in ("rounds", "epochs", "pgm", "safety_target")},
        }
    )

    def run(stage: str, settings: dict[str, Any], outputs: list[Path], work: Callable[[], dict[str, Any]]) -> str:
        digest = config_hash(settings)
        if stages.finished(stage, digest) and all(p.exists() for p in outputs):
            log(f"[distill] {stage}: up to date ({digest}), skipped")
            return digest
        log(f"[distill] {stage}: running ({digest})")
        stages.start(stage)
        tic = time.perf_counter()
        info = work()
        stages.mark(stage, digest, settings, time.perf_counter() - tic, info)
        log(f"[distill] {stage}: finished in {time.perf_counter() - tic:.1f} s")
        return digest

    for r in range(config.rounds):
        labels_path, heldout_path, pgm_path = out / f"labels_{r}.npz", out / f"heldout_{r}.npz", out / f"pgm_{r}.pt"

        def collect(r: int = r, labels_path: Path = labels_path, heldout_path: Path = heldout_path) -> dict[str, Any]:
            veto = None if r == 0 else PGMSafetyRisk(str(out / f"pgm_{r - 1}.pt"))
            sizes = {}
            for path, n, seed in (
                (labels_path, config.states_per_round, config.seed * 1000 + 2 * r),
                (
                    heldout_path,
                    max(100, round(config.heldout_share * config.states_per_round)),
                    config.seed * 1000 + 2 * r + 1,
                ),
            ):
                data = collect_privileged_labels(
                    model,
                    scenarios,
                    world=config.world,
                    teacher=teacher,
                    n_states=n,
                    alpha=config.alpha,
                    veto_share=config.veto_share,
                    epsilon=config.epsilon,
                    seed=seed,
                    progress=progress,
                    veto_risk=veto,
                    veto_threshold=config.veto_threshold,
                )
                _save_npz(path, data)
                sizes[path.name] = {"states": len(data["obs"]), "doomed_share": float(data["doomed"].mean())}
            return sizes

        upstream = run(f"collect-{r}", {"upstream": upstream, "round": r}, [labels_path, heldout_path], collect)

        def train(r: int = r, pgm_path: Path = pgm_path) -> dict[str, Any]:
            parts = [_load_npz(out / f"labels_{k}.npz") for k in range(r + 1)]
            data = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
            result = train_pgm(
                data["obs"],
                data["actions"],
                data["confidences"],
                data["coarse_confidences"],
                config=pgm_config,
                train=TrainConfig(epochs=config.epochs, seed=config.seed),
                progress=progress,
                doomed=data[config.safety_target],
            )
            result.model.save(pgm_path)
            return {"n_train": len(data["obs"]), "losses": result.losses}

        settings = {"upstream": upstream, "round": r, "pgm": asdict(pgm_config), "epochs": config.epochs}
        if config.safety_target != "doomed":  # the doomed flags (the first target) keep earlier runs' hashes
            settings["safety_target"] = config.safety_target
        upstream = run(f"train-{r}", settings, [pgm_path], train)

    last = config.rounds - 1
    report_path, plot_path = out / "validation.json", out / "reliability.png"

    def validate() -> dict[str, Any]:
        model_final = PolicyGuidanceModel.load(out / f"pgm_{last}.pt")
        shutil.copyfile(out / f"pgm_{last}.pt", out / "pgm.pt")
        held = _load_npz(out / f"heldout_{last}.npz")
        report = validate_pgm(model_final, held["obs"], held["actions"])
        report["safety"] = validate_safety(model_final, held["obs"], held["doomed"], threshold=config.veto_threshold)
        report["safety_by_round"] = {
            str(r): {
                k: v
                for k, v in validate_safety(
                    PolicyGuidanceModel.load(out / f"pgm_{r}.pt"), held["obs"], held["doomed"], config.veto_threshold
                ).items()
                if k != "reliability_safety"
            }
            for r in range(config.rounds)
        }
        report["teacher"] = teacher.identity
        tmp = report_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(report, indent=2))
        os.replace(tmp, report_path)
        plot_reliability(report, plot_path)
        return {"auc": report["safety"]["auc"], "brier": report["safety"]["brier"]}

    run("validate", {"upstream": upstream}, [report_path, plot_path, out / "pgm.pt"], validate)
    return json.loads(report_path.read_text())
