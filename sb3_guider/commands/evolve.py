"""``guider evolve``: the paper's risk-function evolution (GUIDER Phase 2) with the deployment fitness of Eq. 5."""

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
    parser.add_argument(
        "--env",
        "--world",
        dest="env",
        choices=["maritime", "terrestrial"],
        default="maritime",
        help="world of the fitness episodes",
    )
    parser.add_argument("--checkpoint", required=True, help="the fixed Phase-1 IQN checkpoint (.zip)")
    parser.add_argument(
        "--operator",
        choices=["program", "llm"],
        default="program",
        help="variation operator: program (offline, from the seed library) or llm (an LLM writes the offspring)",
    )
    parser.add_argument("--out", default=None, help="checkpoint/report folder (default results/evolve/<env>)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the search")
    parser.add_argument("--population", type=int, default=10, help="programs per generation")
    parser.add_argument("--generations", type=int, default=10, help="generations (a rerun with more extends the run)")
    parser.add_argument("--elites", type=int, default=1, help="best programs carried over unchanged")
    parser.add_argument("--crossover-p", type=float, default=0.7, help="crossover probability")
    parser.add_argument("--mutation-p", type=float, default=0.2, help="mutation probability")
    parser.add_argument("--tournament", type=int, default=2, help="tournament size of the parent selection")
    parser.add_argument("--trials", type=int, default=10, help="fitness episodes per program")
    parser.add_argument("--max-steps", type=int, default=360, help="episode cap of the fitness episodes")
    parser.add_argument("--workers", type=int, default=1, help="worker processes of the fitness episodes")
    parser.add_argument("--seed-dir", default=None, help="seed library of the program operator")
    parser.add_argument("--llm-model", default="gpt-4o-mini", help="model of the llm operator")
    parser.add_argument("--llm-base-url", default=None, help="OpenAI-compatible endpoint (None: api.openai.com)")
    parser.add_argument("--llm-api-key-env", default="OPENAI_API_KEY", help="environment variable holding the key")
    parser.add_argument("--prompt-dir", default=None, help="prompt folder of the llm operator (None: the shipped v1)")
    parser.set_defaults(func=evolve_main)
    return parser


def evolve_main(args: argparse.Namespace) -> int:
    """
    Run (or resume) a search and write its report.

    :param args: Parsed ``guider evolve`` arguments.
    :return: Exit status.
    """
    from sb3_guider.common.llm import LLMEndpointError
    from sb3_guider.common.stages import check_model_file
    from sb3_guider.evaluation.fitness import DeploymentFitness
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
    check_model_file(args.checkpoint, "--checkpoint")
    for name in ("trials", "max_steps", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    for name in ("seed_dir", "prompt_dir"):
        folder = getattr(args, name)
        if folder is not None and not os.path.isdir(folder):
            raise ValueError(f"--{name.replace('_', '-')} {folder}: no such folder")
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
    header = {"config": config.to_dict(), "operator": getattr(operator, "name", type(operator).__name__), **fitness.describe()}
    _check_resume(out, json.loads(json.dumps(header)))  # as config.json holds it (lists, not tuples)

    def progress(generation: Any) -> None:
        best = generation.best
        print(f"generation {generation.index}: best {best.fitness:.4f} ({best.id}), discarded {len(generation.discarded)}")

    try:
        result = run_evolution(config, operator, fitness, out=out, description=fitness.describe(), progress=progress)
    except LLMEndpointError as error:  # nothing listens at --llm-base-url: the finished generations stay in --out
        raise ValueError(f"the evolution stopped: {error}; rerunning the command resumes it") from error
    report = write_report(result, out)
    print(json.dumps({"out": out, "best": report["best"], "discarded_share": report["discarded_share"]}, indent=2))
    return 0


def _flat(data: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(data, dict):
        return {prefix: data}
    flat: dict[str, Any] = {}
    for key, value in data.items():
        flat.update(_flat(value, f"{prefix}.{key}" if prefix else str(key)))
    return flat


def _check_resume(out: str, header: dict[str, Any]) -> None:
    """
    Before the search writes ``config.json``: a folder whose run produced nothing (an earlier attempt that failed
    before its first score) is started afresh; one with results and other settings is refused in one sentence that
    names the settings that differ (``generations`` may change: a resume can extend a run).
    """
    from sb3_guider.evolution.ga import CONFIG_FILE, GENERATIONS_FILE, SCORES_FILE

    config_path = os.path.join(out, CONFIG_FILE)
    if not os.path.isfile(config_path):
        return
    produced = any(
        os.path.getsize(p) > 0 for p in (os.path.join(out, f) for f in (SCORES_FILE, GENERATIONS_FILE)) if os.path.isfile(p)
    )
    if not produced:
        os.remove(config_path)  # nothing to resume: the settings of the failed attempt bind nothing
        return
    try:
        with open(config_path) as handle:
            previous = json.load(handle)
    except (OSError, ValueError) as error:
        raise ValueError(f"{config_path}: unreadable ({error}); use another --out") from error
    before, now = _flat(previous), _flat(header)
    differ = sorted(k for k in before.keys() | now.keys() if k != "config.generations" and before.get(k) != now.get(k))
    if differ:
        changes = "; ".join(f"{k}: {before.get(k)!r} there, {now.get(k)!r} now" for k in differ[:6])
        more = f" (and {len(differ) - 6} more)" if len(differ) > 6 else ""
        raise ValueError(f"{out} holds a run with other settings ({changes}{more}); use another --out or the same settings")
