"""
``guider risk-search {search,prove}``: the low-noise search for risk functions and its paired proof on test scenarios
(:mod:`sb3_guider.experiments.risk_search`).

``search`` runs the pilot, the GA with constants tuned per candidate and the held-out re-score of the finalists in
``--out`` (resumable); ``prove`` plays the winner against Ada's rule, the best constant and ART-IQN's forecaster on
the test protocol's conditions with paired bootstrap intervals.
"""

from __future__ import annotations

import argparse
import json


def add_risk_search_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``guider risk-search``."""
    parser = subparsers.add_parser(
        "risk-search", help="the low-noise risk-function search and its proof on test scenarios", description=__doc__
    )
    commands = parser.add_subparsers(dest="risk_command", required=True)
    shown = argparse.ArgumentDefaultsHelpFormatter  # every option's default after its help
    search = commands.add_parser(
        "search", formatter_class=shown, help="the low-noise search (pilot, GA with tuned constants, held-out finalists)"
    )
    search.add_argument("--env", choices=["maritime", "terrestrial"], default="maritime", help="the world")
    search.add_argument("--checkpoints", nargs="+", required=True, help="Phase-1 checkpoints (>= 2 training seeds)")
    search.add_argument("--out", required=True, help="output folder; a rerun resumes there")
    search.add_argument("--population", type=int, default=8, help="GA population")
    search.add_argument("--generations", type=int, default=3, help="GA generations, the seeds included")
    search.add_argument("--seed", type=int, default=0, help="seed of the GA and the samplers")
    search.add_argument("--tuning-trials", type=int, default=5, help="Optuna trials per candidate")
    search.add_argument("--sampler", choices=["tpe", "cmaes"], default="tpe", help="Optuna sampler of the constants")
    search.add_argument("--target-se", type=float, default=0.03, help="wanted SE of a paired difference")
    search.add_argument("--min-trials", type=int, default=1, help="fewest seeds per checkpoint and robot count")
    search.add_argument("--max-trials", type=int, default=3, help="most seeds per checkpoint and robot count")
    search.add_argument("--heldout-trials", type=int, default=4, help="seeds of the held-out re-score")
    search.add_argument("--finalists", type=int, default=3, help="evolved programs re-scored held-out")
    search.add_argument("--max-steps", type=int, default=360, help="step cap of an episode (the test's 360)")
    veto_help = "a pgm.pt with a safety head: every episode is played under its collision veto (GUIDER's deployed form)"
    search.add_argument("--veto", default=None, help=veto_help)
    search.add_argument("--veto-threshold", type=float, default=0.5, help="collision probability the veto acts above")
    penalty_help = "weight of the collision probability under the threshold, in units of each state's value range"
    search.add_argument("--veto-penalty", type=float, default=0.0, help=penalty_help)
    proof = commands.add_parser(
        "prove", formatter_class=shown, help="the evolved program against Ada, the best constant and ART on test scenarios"
    )
    proof.add_argument("--env", choices=["maritime", "terrestrial"], default="maritime", help="the world")
    proof.add_argument("--program", default=None, help="the evolved program (default: the search's winner)")
    proof.add_argument("--constant", type=float, default=None, help="default: the search's tuned constant")
    proof.add_argument("--search", default=None, help="a finished search folder (gives --program and --constant)")
    proof.add_argument("--checkpoints", nargs="+", required=True, help="Phase-1 checkpoints (the training seeds)")
    proof.add_argument("--trials", type=int, default=4, help="test seeds per checkpoint and robot count")
    proof.add_argument("--out", default=None, help="folder of the result (none: print only)")
    proof.add_argument("--offset", type=int, default=0, help="first test seed per condition (a replication)")
    proof.add_argument("--no-art", action="store_true", help="leave ART-IQN out")
    proof.add_argument("--name", default="proof.json", help="file name of the result in --out")
    proof.add_argument("--veto", default=None, help=veto_help + " (default: the search's, with --search)")
    proof.add_argument("--veto-threshold", type=float, default=None, help="default: the search's, else 0.5")
    proof.add_argument("--veto-penalty", type=float, default=None, help=penalty_help + " (default: the search's, else 0)")
    parser.set_defaults(func=risk_search_main)
    return parser


def risk_search_main(args: argparse.Namespace) -> int:
    """Run ``guider risk-search search`` or ``guider risk-search prove``."""
    from sb3_guider.experiments.risk_search import constant_value, dumps, prove, run_search

    if args.risk_command == "search":
        run_search(
            args.env, args.checkpoints, args.out, args.population, args.generations, args.seed, args.tuning_trials,
            args.sampler, args.target_se, args.min_trials, args.max_trials, args.heldout_trials, args.finalists,
            max_steps=args.max_steps, veto=args.veto, veto_threshold=args.veto_threshold, veto_penalty=args.veto_penalty,
        )  # fmt: skip
    else:
        from pathlib import Path

        program = Path(args.program).read_text() if args.program else None
        constant, veto, threshold, penalty = args.constant, args.veto, args.veto_threshold, args.veto_penalty
        if args.search is not None:
            search = json.loads((Path(args.search) / "search.json").read_text())
            finals = search["finalists"]
            searched_veto = search.get("veto") or {}
            veto = veto or searched_veto.get("pgm")
            threshold = threshold if threshold is not None else searched_veto.get("threshold")
            penalty = penalty if penalty is not None else searched_veto.get("penalty")
            by_name = {f["name"]: f for f in finals["finalists"]}
            program = program or by_name[finals["winner"]]["source"]
            if constant is None and "best-constant" in by_name:
                constant = constant_value(by_name["best-constant"]["source"])
        if program is None or constant is None:
            raise ValueError("give --program and --constant, or --search with a finished search")
        result = prove(
            args.env, program, float(constant), args.checkpoints, args.trials, args.out, args.offset, not args.no_art,
            args.name, veto, 0.5 if threshold is None else float(threshold), float(penalty or 0.0),
        )  # fmt: skip
        print(dumps({"table": result["table"], "evolved_minus": result["evolved_minus"]}))
    return 0
