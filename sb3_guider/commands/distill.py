"""``guider distill``: collect snapshots, label them with a teacher, train the Policy Guidance Model and validate it.

Four resumable stages, each writing into ``--out``:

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

import argparse
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, replace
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


def add_distill_parser(subparsers: Any) -> argparse.ArgumentParser:
    """
    Register the ``distill`` sub-command.

    :param subparsers: What ``ArgumentParser.add_subparsers()`` returned.
    """
    parser = subparsers.add_parser(
        "distill",
        help="collect -> label -> train the PGM -> validate (resumable stages)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--env", "--world", dest="env", choices=["maritime", "terrestrial"], default="maritime", help="the world"
    )
    parser.add_argument("--out", required=True, help="output folder; a rerun resumes there")
    parser.add_argument("--snapshots", type=int, default=10_000, help="distinct snapshots to collect")
    parser.add_argument(
        "--behaviour", default="iapf", help="policy driving the robots: iapf, random, rvo, planner or an IQN checkpoint .zip"
    )
    parser.add_argument(
        "--teacher",
        choices=["planner", "llm", "simulator"],
        default="planner",
        help="label source: the embedded planner, an LLM, or the privileged simulator teacher (best action and "
        "per-action collision labels for the PGM's safety head; needs an IQN checkpoint as --behaviour)",
    )
    parser.add_argument(
        "--rounds", type=int, default=2, help="DAgger rounds of the simulator teacher (round r >= 1 collects the states "
        "of the behaviour under round r-1's safety veto)"
    )  # fmt: skip
    parser.add_argument("--alpha", type=float, default=0.25, help="CVaR level of the behaviour (simulator teacher)")
    parser.add_argument(
        "--safety-pos-weight", type=float, default=20.0, help="weight of a colliding (state, action) pair in the "
        "safety head's cross-entropy (simulator teacher; collisions are rare, 0.3-1 %% of the pairs)"
    )  # fmt: skip
    parser.add_argument("--llm-model", default="gpt-4o-mini", help="model of the llm teacher")
    parser.add_argument("--llm-base-url", default=None, help="OpenAI-compatible endpoint (e.g. http://localhost:11434/v1)")
    parser.add_argument("--llm-api-key-env", default="OPENAI_API_KEY", help="environment variable holding the API key")
    parser.add_argument("--epochs", type=int, default=40, help="PGM training epochs")
    parser.add_argument("--seed", type=int, default=0, help="seed of collection, split and training")
    parser.add_argument("--tau-fine", type=float, default=None, help="fine-head threshold (default: PGMConfig's)")
    parser.add_argument("--tau-coarse", type=float, default=None, help="coarse-head threshold (default: PGMConfig's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=distill_main)
    return parser


def _check_args(args: argparse.Namespace) -> None:
    """Every argument check before any work starts (errors exit with status 2)."""
    if args.snapshots < 10:
        raise ValueError(f"--snapshots must be >= 10 (the split needs a held-out set), got {args.snapshots}")
    if args.epochs < 1:
        raise ValueError(f"--epochs must be >= 1, got {args.epochs}")
    for name in ("tau_fine", "tau_coarse"):
        value = getattr(args, name)
        if value is not None and not 0.0 <= value <= 1.0:
            raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1], got {value}")
    if args.behaviour not in BEHAVIOURS and not Path(args.behaviour).is_file():
        raise ValueError(
            f"--behaviour must be one of {', '.join(BEHAVIOURS)} or an existing IQN checkpoint, got {args.behaviour!r}"
        )


def _teacher(args: argparse.Namespace) -> Any:
    from guider_envs import WORLD_PHYSICS
    from sb3_guider.guidance import LLMConfig, LLMTeacher, PlannerTeacher

    physics = WORLD_PHYSICS[args.env]
    if args.teacher == "llm":
        config = LLMConfig(model=args.llm_model, base_url=args.llm_base_url, api_key_env=args.llm_api_key_env)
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


def run_distill(args: argparse.Namespace) -> dict[str, Any]:
    """
    Run (or resume) the four stages.

    :param args: Parsed ``guider distill`` arguments.
    :return: ``{"ran": [stages that ran], "skipped": [...], "report": validation report}``.
    """
    from guider_envs import paper_curriculum
    from sb3_guider.guidance import PGMConfig, TrainConfig

    _check_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = StageLog(out / "stages.json", STAGES)
    teacher = _teacher(args)
    progress = not args.no_progress
    snap_path, label_path, pgm_path = out / "snapshots.npz", out / "labels.sqlite", out / "pgm.pt"
    val_path, plot_path = out / "validation.json", out / "reliability.png"
    ran: list[str] = []

    behaviour_digest = file_digest(args.behaviour) if args.behaviour not in BEHAVIOURS else None
    collect_cfg = {
        "env": args.env,
        "behaviour": args.behaviour,
        "behaviour_digest": behaviour_digest,
        "snapshots": args.snapshots,
        "seed": args.seed,
        "curriculum": "paper",
    }

    def collect() -> dict[str, Any]:
        from sb3_guider.evaluation import build_behaviour
        from sb3_guider.guidance import collect_snapshots, save_snapshots

        print(f"[distill] collect: {args.snapshots:,} snapshots driven by {args.behaviour} over the curriculum", flush=True)
        snaps = collect_snapshots(
            build_behaviour(args.behaviour, seed=args.seed, world=args.env),
            args.snapshots,
            curriculum=paper_curriculum(currents=args.env == "maritime"),
            world=args.env,
            seed=args.seed,
            progress=progress,
            behaviour_name=args.behaviour,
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
    pgm_cfg = {k: v for k, v in asdict(PGMConfig()).items() if k not in ("tau_fine", "tau_coarse")}
    train_settings = TrainConfig(epochs=args.epochs, seed=args.seed)
    train_cfg = {
        "upstream": digest,
        "split_seed": args.seed,
        "holdout": VALIDATION_SHARE,
        "pgm": pgm_cfg,
        **asdict(train_settings),
    }

    def train() -> dict[str, Any]:
        from sb3_guider.guidance import train_pgm

        train_set, held_out = _labelled_split(out, teacher, args.seed)
        result = train_pgm(
            train_set.obs,
            train_set.actions,
            train_set.confidences,
            train_set.coarse_confidences,
            PGMConfig(),
            train_settings,
            progress=progress,
        )
        result.model.save(pgm_path)
        return {"n_train": len(train_set), "n_held_out": len(held_out), "losses": result.losses}

    digest, did = _run_stage(log, "train", train_cfg, [pgm_path], bool(ran), train)
    ran += ["train"] * did

    defaults = PGMConfig()
    tau_fine = defaults.tau_fine if args.tau_fine is None else args.tau_fine
    tau_coarse = defaults.tau_coarse if args.tau_coarse is None else args.tau_coarse
    validate_cfg = {"upstream": digest, "tau_fine": tau_fine, "tau_coarse": tau_coarse}

    def validate() -> dict[str, Any]:
        from sb3_guider.guidance import PolicyGuidanceModel, plot_reliability, validate_pgm

        model = PolicyGuidanceModel.load(pgm_path)
        if (model.config.tau_fine, model.config.tau_coarse) != (tau_fine, tau_coarse):
            # the thresholds are not part of the architecture: store them so that PGMGuidance uses them by default
            model.config = replace(model.config, tau_fine=tau_fine, tau_coarse=tau_coarse)
            model.save(pgm_path)
        _, held_out = _labelled_split(out, teacher, args.seed)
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


def run_privileged(args: argparse.Namespace) -> dict[str, Any]:
    """``guider distill --teacher simulator``: :func:`~sb3_guider.guidance.privileged.distill_privileged`."""
    from sb3_guider.guidance.privileged import PrivilegedDistillConfig, distill_privileged

    if not str(args.behaviour).endswith(".zip") or not Path(args.behaviour).is_file():
        raise ValueError(
            "--teacher simulator labels the states of an IQN policy: --behaviour must be an IQN checkpoint .zip, "
            f"got {args.behaviour!r}"
        )
    if not 0.0 < args.alpha <= 1.0:
        raise ValueError(f"--alpha must be in (0, 1], got {args.alpha}")
    if not args.safety_pos_weight > 0.0:
        raise ValueError(f"--safety-pos-weight must be > 0, got {args.safety_pos_weight}")
    pgm = {**PrivilegedDistillConfig().pgm, "safety_pos_weight": args.safety_pos_weight}
    config = PrivilegedDistillConfig(
        world=args.env,
        rounds=args.rounds,
        states_per_round=args.snapshots,
        alpha=args.alpha,
        epochs=args.epochs,
        seed=args.seed,
        pgm=pgm,
    )
    report = distill_privileged(args.out, args.behaviour, config, progress=not args.no_progress)
    safety = report["safety"]
    print(
        f"PGM safety head on {safety['n_states']} held-out states of the last round: AUC {safety['auc']:.3f}, "
        f"Brier {safety['brier']:.4f}, precision {safety['precision']:.3f} / recall {safety['recall']:.3f} at "
        f"{safety['threshold']}; fine coverage {report['fine_coverage']:.3f} / accuracy {report['fine_accuracy']:.3f}"
    )
    print(json.dumps({"out": args.out, "pgm": str(Path(args.out) / "pgm.pt")}))
    return report


def distill_main(args: argparse.Namespace) -> int:
    """
    ``guider distill``: run or resume the pipeline and print the validation summary.

    :param args: Parsed arguments.
    :return: Exit status.
    """
    if args.teacher == "simulator":
        run_privileged(args)
        return 0
    result = run_distill(args)
    print(format_summary(result["report"]))
    print(json.dumps({"out": args.out, "ran": result["ran"], "skipped": result["skipped"]}))
    return 0
