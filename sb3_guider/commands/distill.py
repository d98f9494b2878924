"""``guider distill``: the Phase-1 distillation from the command line.

Without ``--teacher simulator``: the four resumable stages of :func:`sb3_guider.experiments.distillation.run_distill`
(collect snapshots, label them with the planner or an LLM, train the PGM, validate it). With ``--teacher simulator``:
the DAgger rounds of :func:`sb3_guider.guidance.privileged.distill_privileged` (a PGM with a safety head).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import fields
from pathlib import Path
from typing import Any

from sb3_guider.experiments.distillation import DistillSettings, check_pgm_size, format_summary, pgm_size, run_distill
from sb3_guider.guidance.privileged import SAFETY_TARGETS, PrivilegedDistillConfig

__all__ = ["add_distill_parser", "distill_main", "format_summary"]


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
    parser.add_argument(
        "--safety-target", choices=SAFETY_TARGETS, default=PrivilegedDistillConfig.safety_target,
        help="what the safety head learns (simulator teacher): risk, the share of continuations that collide; doomed, "
        "1 where every continuation collides",
    )  # fmt: skip
    parser.add_argument("--llm-model", default="gpt-4o-mini", help="model of the llm teacher")
    parser.add_argument("--llm-base-url", default=None, help="OpenAI-compatible endpoint (e.g. http://localhost:11434/v1)")
    parser.add_argument("--llm-api-key-env", default="OPENAI_API_KEY", help="environment variable holding the API key")
    parser.add_argument("--epochs", type=int, default=40, help="PGM training epochs")
    parser.add_argument("--seed", type=int, default=0, help="seed of collection, split and training")
    parser.add_argument("--tau-fine", type=float, default=None, help="fine-head threshold (default: PGMConfig's)")
    parser.add_argument("--tau-coarse", type=float, default=None, help="coarse-head threshold (default: PGMConfig's)")
    parser.add_argument("--d-model", type=int, default=None, help="PGM token width (default: PGMConfig's 32)")
    parser.add_argument("--n-layers", type=int, default=None, help="PGM encoder layers (default: PGMConfig's 1)")
    parser.add_argument("--d-ff", type=int, default=None, help="PGM feed-forward width (default: PGMConfig's 64)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=distill_main)
    return parser


def run_privileged(args: argparse.Namespace) -> dict[str, Any]:
    """``guider distill --teacher simulator``: :func:`~sb3_guider.guidance.privileged.distill_privileged`."""
    from sb3_guider.guidance.privileged import PrivilegedDistillConfig, distill_privileged

    size = pgm_size(args.d_model, args.n_layers, args.d_ff)
    check_pgm_size(size)
    if not str(args.behaviour).endswith(".zip") or not Path(args.behaviour).is_file():
        raise ValueError(
            "--teacher simulator labels the states of an IQN policy: --behaviour must be an IQN checkpoint .zip, "
            f"got {args.behaviour!r}"
        )
    if not 0.0 < args.alpha <= 1.0:
        raise ValueError(f"--alpha must be in (0, 1], got {args.alpha}")
    if not args.safety_pos_weight > 0.0:
        raise ValueError(f"--safety-pos-weight must be > 0, got {args.safety_pos_weight}")
    pgm = {**PrivilegedDistillConfig().pgm, **size, "safety_pos_weight": args.safety_pos_weight}
    config = PrivilegedDistillConfig(
        world=args.env,
        rounds=args.rounds,
        states_per_round=args.snapshots,
        alpha=args.alpha,
        epochs=args.epochs,
        seed=args.seed,
        safety_target=args.safety_target,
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
    names = {f.name for f in fields(DistillSettings)} - {"progress"}
    settings = DistillSettings(**{name: getattr(args, name) for name in names}, progress=not args.no_progress)
    result = run_distill(settings)
    print(format_summary(result["report"]))
    print(json.dumps({"out": args.out, "ran": result["ran"], "skipped": result["skipped"]}))
    return 0
