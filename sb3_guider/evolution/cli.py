"""``guider evolve``: the risk-function search from the command line.

Add to ``sb3_guider/cli.py``: ``from sb3_guider.evolution.cli import add_evolve_parser`` and, where the sub-parsers
are made, ``add_evolve_parser(subparsers)``; the sub-command sets ``func=evolve_main``.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any


def add_evolve_parser(subparsers: Any) -> argparse.ArgumentParser:
    """
    Register the ``evolve`` sub-command.

    :param subparsers: What ``ArgumentParser.add_subparsers()`` returned.
    """
    parser = subparsers.add_parser("evolve", help="evolve the risk-level function (GUIDER's semantic GA)")
    parser.add_argument("--env", choices=["maritime", "terrestrial"], default="maritime")
    parser.add_argument("--checkpoint", required=True, help="the fixed Phase-1 IQN checkpoint (.zip)")
    parser.add_argument("--operator", choices=["program", "llm"], default="program")
    parser.add_argument("--out", default=None, help="checkpoint/report folder (default results/evolve/<env>)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--population", type=int, default=10)
    parser.add_argument("--generations", type=int, default=10)
    parser.add_argument("--elites", type=int, default=1)
    parser.add_argument("--crossover-p", type=float, default=0.7)
    parser.add_argument("--mutation-p", type=float, default=0.2)
    parser.add_argument("--tournament", type=int, default=2)
    parser.add_argument("--trials", type=int, default=10, help="fitness episodes per program")
    parser.add_argument("--max-steps", type=int, default=360)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seed-dir", default=None, help="seed library of the program operator")
    parser.add_argument("--llm-model", default="gpt-4o-mini")
    parser.add_argument("--llm-base-url", default=None)
    parser.add_argument("--llm-api-key-env", default="OPENAI_API_KEY", help="environment variable holding the key")
    parser.add_argument("--prompt-dir", default=None)
    parser.set_defaults(func=evolve_main)
    return parser


def evolve_main(args: argparse.Namespace) -> int:
    """
    Run (or resume) a search and write its report.

    :param args: Parsed ``guider evolve`` arguments.
    :return: Exit status.
    """
    from sb3_guider.evolution.fitness import DeploymentFitness
    from sb3_guider.evolution.ga import EvolutionConfig, run_evolution
    from sb3_guider.evolution.llm import PROMPT_ROOT, LLMOperator
    from sb3_guider.evolution.operators import DEFAULT_SEED_DIR, Operator, ProgramOperator
    from sb3_guider.evolution.report import write_report

    config = EvolutionConfig(
        population=args.population,
        generations=args.generations,
        elites=args.elites,
        crossover_p=args.crossover_p,
        mutation_p=args.mutation_p,
        tournament=args.tournament,
        seed=args.seed,
    )
    fitness = DeploymentFitness(args.checkpoint, args.env, args.trials, args.workers, args.max_steps)
    operator: Operator
    if args.operator == "llm":
        operator = LLMOperator(
            model=args.llm_model,
            base_url=args.llm_base_url,
            api_key=os.environ.get(args.llm_api_key_env),
            world=args.env,
            prompt_dir=args.prompt_dir or PROMPT_ROOT / "v1",
        )
    else:
        operator = ProgramOperator(args.seed_dir or DEFAULT_SEED_DIR)
    out = args.out or os.path.join("results", "evolve", args.env)

    def progress(generation: Any) -> None:
        best = generation.best
        print(f"generation {generation.index}: best {best.fitness:.4f} ({best.id}), discarded {len(generation.discarded)}")

    result = run_evolution(config, operator, fitness, out=out, description=fitness.describe(), progress=progress)
    report = write_report(result, out)
    print(json.dumps({"out": out, "best": report["best"], "discarded_share": report["discarded_share"]}, indent=2))
    return 0
