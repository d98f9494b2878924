"""Phase-1 distillation: collect snapshots, label them with a teacher, train the Policy Guidance Model, validate it
(what ``guider distill`` runs; :func:`run_distill` from Python).

Four resumable stages, each writing into ``settings.out``:

1. ``collect``: :func:`~sb3_guider.guidance.collect_snapshots` on the paper's curriculum -> ``snapshots.npz``;
2. ``label``: a :class:`~sb3_guider.guidance.PlannerTeacher` (default) or an
   :class:`~sb3_guider.guidance.LLMTeacher` -> ``labels.sqlite`` (resumes by itself, batch by batch). An LLM
   endpoint that cannot be reached stops it at the first request, and a run that got no label at all is not
   recorded as finished (a rerun asks those snapshots again);
3. ``train``: :func:`~sb3_guider.guidance.train_pgm` on a seeded 80/20 split of the labels -> ``pgm.pt``;
4. ``validate``: :func:`~sb3_guider.guidance.validate_pgm` on the held-out 20 %, inference times ->
   ``validation.json`` and ``reliability.png``.

``stages.json`` records every finished stage with the hash of its configuration (which includes the hash of the
stage before it). A rerun skips the finished stages whose hash is unchanged and whose files exist, and reruns
everything from the first changed stage on. The thresholds ``tau_f``/``tau_c`` only gate the PGM, so changing them
reruns validation only; ``validate`` writes them into ``pgm.pt``'s config, which is what
``guider train --guidance`` then uses by default.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from sb3_guider.common.stages import StageLog, config_hash, file_digest

STAGES = ("collect", "label", "train", "validate")
#: The paper's PGM validation (GUIDER, Sec. V): coverage / accuracy of each branch and the rejection rate, in %.
PAPER_VALIDATION = {
    "fine_coverage": 56.94,
    "fine_accuracy": 97.73,
    "coarse_coverage": 17.91,
    "coarse_accuracy": 96.98,
    "rejection_rate": 25.15,
}
BEHAVIOURS = ("iapf", "random", "rvo", "planner")
VALIDATION_SHARE = 0.2


#: The :class:`PGMConfig` fields that set the PGM's size (``guider distill --d-model`` etc., a preset's ``safety`` keys).
PGM_SIZE_KEYS = ("d_model", "n_layers", "d_ff")


def pgm_size(d_model: int | None = None, n_layers: int | None = None, d_ff: int | None = None) -> dict[str, Any]:
    """The PGM size fields that are set (``None`` keeps the default), as :class:`PGMConfig` keywords."""
    values = dict(zip(PGM_SIZE_KEYS, (d_model, n_layers, d_ff), strict=True))
    return {k: v for k, v in values.items() if v is not None}


def check_pgm_size(size: dict[str, Any]) -> None:
    """
    Refuse a PGM size that cannot be built, naming the field.

    :param size: ``d_model`` / ``n_layers`` / ``d_ff`` values.
    :raises ValueError: a value is not a positive integer, or ``d_model`` is not a multiple of the attention heads.
    """
    from sb3_guider.guidance import PGMConfig

    n_heads = PGMConfig.n_heads
    for name, value in size.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"the PGM's {name} must be a positive integer, got {value!r}")
    if "d_model" in size and size["d_model"] % n_heads:
        raise ValueError(f"the PGM's d_model must be a multiple of its {n_heads} attention heads, got {size['d_model']}")


@dataclass(frozen=True)
class DistillSettings:
    """
    Settings of :func:`run_distill` (the options of ``guider distill`` without ``--teacher simulator``).

    :param out: Output folder; a rerun resumes there.
    :param env: ``"maritime"`` or ``"terrestrial"``.
    :param snapshots: Distinct snapshots to collect.
    :param behaviour: Policy driving the robots: ``iapf``, ``random``, ``rvo``, ``planner`` or an IQN checkpoint path.
    :param teacher: ``"planner"`` (the embedded planner) or ``"llm"``.
    :param llm_model: Model of the LLM teacher.
    :param llm_base_url: OpenAI-compatible endpoint of the LLM teacher (``None``: api.openai.com).
    :param llm_api_key_env: Environment variable holding the API key.
    :param epochs: PGM training epochs.
    :param seed: Seed of collection, split and training.
    :param tau_fine: Fine-head threshold (``None``: PGMConfig's).
    :param tau_coarse: Coarse-head threshold (``None``: PGMConfig's).
    :param d_model: PGM token width (``None``: PGMConfig's).
    :param n_layers: PGM encoder layers (``None``: PGMConfig's).
    :param d_ff: PGM feed-forward width (``None``: PGMConfig's).
    :param progress: Progress bars.
    """

    out: str
    env: str = "maritime"
    snapshots: int = 10_000
    behaviour: str = "iapf"
    teacher: str = "planner"
    llm_model: str = "gpt-4o-mini"
    llm_base_url: str | None = None
    llm_api_key_env: str = "OPENAI_API_KEY"
    epochs: int = 40
    seed: int = 0
    tau_fine: float | None = None
    tau_coarse: float | None = None
    d_model: int | None = None
    n_layers: int | None = None
    d_ff: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.env not in ("maritime", "terrestrial"):
            raise ValueError(f"env must be 'maritime' or 'terrestrial', got {self.env!r}")
        if self.teacher not in ("planner", "llm"):
            raise ValueError(
                f"teacher must be 'planner' or 'llm' (the simulator teacher: distill_privileged), got {self.teacher!r}"
            )
        if self.snapshots < 10:
            raise ValueError(f"snapshots must be >= 10 (the split needs a held-out set), got {self.snapshots}")
        if self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        for name in ("tau_fine", "tau_coarse"):
            value = getattr(self, name)
            if value is not None and not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        check_pgm_size(pgm_size(self.d_model, self.n_layers, self.d_ff))
        if self.behaviour not in BEHAVIOURS and not Path(self.behaviour).is_file():
            raise ValueError(
                f"behaviour must be one of {', '.join(BEHAVIOURS)} or an existing IQN checkpoint, got {self.behaviour!r}"
            )


def _teacher(settings: DistillSettings) -> Any:
    from guider_envs import WORLD_PHYSICS
    from sb3_guider.guidance import LLMConfig, LLMTeacher, PlannerTeacher

    physics = WORLD_PHYSICS[settings.env]
    if settings.teacher == "llm":
        config = LLMConfig(model=settings.llm_model, base_url=settings.llm_base_url, api_key_env=settings.llm_api_key_env)
        return LLMTeacher(config, physics=physics)
    return PlannerTeacher(physics=physics)


def _labelled_split(out: Path, teacher: Any, seed: int) -> tuple[Any, Any]:
    """
    The labels of the current snapshots (the store may hold labels of earlier collections too), split 80/20.

    :return: ``(train, held_out)`` as :class:`~sb3_guider.guidance.LabelledSet`.
    """
    import numpy as np

    from sb3_guider.guidance import LabelledSet, LabelStore, load_snapshots

    keys = {s.key for s in load_snapshots(out / "snapshots.npz")}
    with LabelStore(out / "labels.sqlite") as store:
        full = store.load(teacher.identity)
    rows = np.array([i for i, k in enumerate(full.keys) if k in keys], dtype=np.int64)
    if len(rows) < 2:
        raise ValueError(f"only {len(rows)} labelled snapshots in {out / 'labels.sqlite'}; need at least 2 to split")
    # store.load orders by key, so the same seed gives the same split on every rerun
    perm = np.random.default_rng(seed).permutation(rows)
    n_val = max(1, round(VALIDATION_SHARE * len(perm)))

    def subset(idx: np.ndarray) -> LabelledSet:
        idx = np.sort(idx)
        return LabelledSet(
            full.obs[idx], full.actions[idx], full.confidences[idx], full.coarse_confidences[idx], [full.keys[i] for i in idx]
        )

    return subset(perm[n_val:]), subset(perm[:n_val])


def _timings(model: Any) -> dict[str, dict[int, float]]:
    """Median ms per gated guidance call at batch 1 and 12 (one robot, a 12-robot fleet), on one torch thread."""
    import torch as th

    from sb3_guider.guidance import NumpyPGM, time_inference

    threads = th.get_num_threads()
    th.set_num_threads(1)  # the paper reports single-thread deployment times
    try:
        return {"torch": time_inference(model, (1, 12)), "numpy": time_inference(NumpyPGM(model), (1, 12))}
    finally:
        th.set_num_threads(threads)


def _pct(value: float | None) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{100 * value:.2f} %"


def format_summary(report: dict[str, Any]) -> str:
    """
    A short text table of a ``validation.json`` report, with the paper's numbers beside it.

    :param report: What the ``validate`` stage wrote.
    """
    p = {k: v / 100 for k, v in PAPER_VALIDATION.items()}
    rows = [
        ("fine   coverage / accuracy", "fine_coverage", "fine_accuracy"),
        ("coarse coverage / accuracy", "coarse_coverage", "coarse_accuracy"),
    ]
    lines = [
        f"PGM validation: {report['n']} held-out labels ({report['teacher']}), "
        f"tau_f {report['tau_fine']:.2f}, tau_c {report['tau_coarse']:.2f}",
        f"{'':28}{'this run':>22}{'paper':>22}",
    ]
    for name, cov, acc in rows:
        mine, paper = f"{_pct(report[cov])} / {_pct(report[acc])}", f"{_pct(p[cov])} / {_pct(p[acc])}"
        lines.append(f"{name:28}{mine:>22}{paper:>22}")
    lines.append(f"{'rejection':28}{_pct(report['rejection_rate']):>22}{_pct(p['rejection_rate']):>22}")
    times = ", ".join(f"{k} {v['1']:.3f} / {v['12']:.3f}" for k, v in report["inference_ms"].items())
    lines.append(f"inference, ms per guidance call (batch 1 / 12, one thread): {times}")
    return "\n".join(lines)


def _run_stage(
    log: StageLog,
    stage: str,
    config: dict[str, Any],
    outputs: list[Path],
    force: bool,
    work: Callable[[], dict[str, Any]],
) -> tuple[str, bool]:
    """
    Run ``work`` unless ``stage`` finished with the same config and its outputs exist.

    :return: The stage's hash and whether it ran.
    """
    digest = config_hash(config)
    if not force and log.finished(stage, digest) and all(p.exists() for p in outputs):
        print(f"[distill] {stage}: up to date ({digest}), skipped")
        return digest, False
    print(f"[distill] {stage}: running ({digest})", flush=True)
    log.start(stage)
    t0 = time.perf_counter()
    info = work()
    log.mark(stage, digest, config, time.perf_counter() - t0, info)
    print(f"[distill] {stage}: finished in {time.perf_counter() - t0:.1f} s", flush=True)
    return digest, True


def run_distill(settings: DistillSettings) -> dict[str, Any]:
    """
    Run (or resume) the four stages.

    :param settings: What to run (``guider distill`` builds it from its arguments).
    :return: ``{"ran": [stages that ran], "skipped": [...], "report": validation report}``.
    """
    from guider_envs import paper_curriculum
    from sb3_guider.guidance import PGMConfig, TrainConfig

    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    log = StageLog(out / "stages.json", STAGES)
    teacher = _teacher(settings)
    progress = settings.progress
    snap_path, label_path, pgm_path = out / "snapshots.npz", out / "labels.sqlite", out / "pgm.pt"
    val_path, plot_path = out / "validation.json", out / "reliability.png"
    ran: list[str] = []

    behaviour_digest = file_digest(settings.behaviour) if settings.behaviour not in BEHAVIOURS else None
    collect_cfg = {
        "env": settings.env,
        "behaviour": settings.behaviour,
        "behaviour_digest": behaviour_digest,
        "snapshots": settings.snapshots,
        "seed": settings.seed,
        "curriculum": "paper",
    }

    def collect() -> dict[str, Any]:
        from sb3_guider.evaluation import build_behaviour
        from sb3_guider.guidance import collect_snapshots, save_snapshots

        print(
            f"[distill] collect: {settings.snapshots:,} snapshots driven by {settings.behaviour} over the curriculum",
            flush=True,
        )
        snaps = collect_snapshots(
            build_behaviour(settings.behaviour, seed=settings.seed, world=settings.env),
            settings.snapshots,
            curriculum=paper_curriculum(currents=settings.env == "maritime"),
            world=settings.env,
            seed=settings.seed,
            progress=progress,
            behaviour_name=settings.behaviour,
        )
        save_snapshots(snaps, snap_path)
        return {"n_snapshots": len(snaps)}

    digest, did = _run_stage(log, "collect", collect_cfg, [snap_path], False, collect)
    ran += ["collect"] * did

    label_cfg = {"upstream": digest, "teacher": teacher.identity}

    def label() -> dict[str, Any]:
        from sb3_guider.common.llm import LLMEndpointError
        from sb3_guider.guidance import LabelStore, label_snapshots, load_snapshots

        snapshots = load_snapshots(snap_path)
        keys = {s.key for s in snapshots}
        with LabelStore(label_path) as store:
            # A run whose every snapshot failed (a dead endpoint, a model that never answers the format) was not
            # recorded as finished: this run asks for those snapshots again instead of skipping their failures.
            retry = not keys & store.done_keys(teacher.identity, include_failures=False)
            try:
                stats = label_snapshots(teacher, snapshots, store, retry_failures=retry, progress=progress)
            except LLMEndpointError as error:  # fatal at the first request: on the console, the stage not finished
                raise ValueError(f"the label stage stopped: {error}; it is not recorded as finished") from error
            if keys and not keys & store.done_keys(teacher.identity, include_failures=False):
                failures = {key: error for key, error, _ in store.failures(teacher.identity) if key in keys}
                first = next(iter(failures.values()), "none recorded")
                raise ValueError(
                    f"the label stage got no label for any of the {len(keys)} snapshots ({len(failures)} failures, "
                    f"e.g. {first!r}; all of them in {label_path}); it is not recorded as finished, so a rerun asks "
                    "again. Check the teacher (the LLM's endpoint, model name and prompt)"
                )
            return {"stats": stats, "counts": store.counts(teacher.identity)}

    digest, did = _run_stage(log, "label", label_cfg, [label_path], bool(ran), label)
    ran += ["label"] * did

    # the thresholds only gate the trained model: they belong to the validate stage, not to training
    pgm_config = PGMConfig(**pgm_size(settings.d_model, settings.n_layers, settings.d_ff))
    pgm_cfg = {k: v for k, v in asdict(pgm_config).items() if k not in ("tau_fine", "tau_coarse")}
    train_settings = TrainConfig(epochs=settings.epochs, seed=settings.seed)
    train_cfg = {
        "upstream": digest,
        "split_seed": settings.seed,
        "holdout": VALIDATION_SHARE,
        "pgm": pgm_cfg,
        **asdict(train_settings),
    }

    def train() -> dict[str, Any]:
        from sb3_guider.guidance import train_pgm

        train_set, held_out = _labelled_split(out, teacher, settings.seed)
        result = train_pgm(
            train_set.obs,
            train_set.actions,
            train_set.confidences,
            train_set.coarse_confidences,
            pgm_config,
            train_settings,
            progress=progress,
        )
        result.model.save(pgm_path)
        return {"n_train": len(train_set), "n_held_out": len(held_out), "losses": result.losses}

    digest, did = _run_stage(log, "train", train_cfg, [pgm_path], bool(ran), train)
    ran += ["train"] * did

    defaults = PGMConfig()
    tau_fine = defaults.tau_fine if settings.tau_fine is None else settings.tau_fine
    tau_coarse = defaults.tau_coarse if settings.tau_coarse is None else settings.tau_coarse
    validate_cfg = {"upstream": digest, "tau_fine": tau_fine, "tau_coarse": tau_coarse}

    def validate() -> dict[str, Any]:
        from sb3_guider.guidance import PolicyGuidanceModel, plot_reliability, validate_pgm

        model = PolicyGuidanceModel.load(pgm_path)
        if (model.config.tau_fine, model.config.tau_coarse) != (tau_fine, tau_coarse):
            # the thresholds are not part of the architecture: store them so that PGMGuidance uses them by default
            model.config = replace(model.config, tau_fine=tau_fine, tau_coarse=tau_coarse)
            model.save(pgm_path)
        _, held_out = _labelled_split(out, teacher, settings.seed)
        report = validate_pgm(model, held_out.obs, held_out.actions, tau_fine, tau_coarse)
        report.update(teacher=teacher.identity, inference_ms=_timings(model), paper_percent=PAPER_VALIDATION)
        tmp = val_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(report, indent=2))
        os.replace(tmp, val_path)
        plot_reliability(report, plot_path)
        return {"n_held_out": report["n"]}

    _, did = _run_stage(log, "validate", validate_cfg, [val_path, plot_path], bool(ran), validate)
    ran += ["validate"] * did

    report = json.loads(val_path.read_text())
    return {"ran": ran, "skipped": [s for s in STAGES if s not in ran], "report": report}
