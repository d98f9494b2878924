"""The ``guider`` command line.

``guider demo``: one episode driven by a classical baseline (IAPF by default) in a Maritime or Terrestrial
world, saved as a PNG of the last frame and a GIF of the episode. ``guider evaluate``: run methods on an evaluation
protocol (``zoo_configs/eval/*.yml``) and write tables and figures. ``guider evolve``: the risk-function search.
``guider distill``: snapshots -> teacher labels -> Policy Guidance Model -> validation (resumable stages).
``guider train``: IQN/IEQN on the curriculum, with checkpoints, optional PGM guidance and resume. ``guider
reproduce``: the full GUIDER pipeline (distill -> train -> evolve -> evaluate -> report) as resumable stages.
``guider import-reference``: the reference code's pretrained IQN (``network_params.pth``) as an IQN zip.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from guider_envs import BatchedWorld, ScenarioConfig, ScenarioError, resolve_world
from guider_envs.rendering import rollout_frames, save_episode
from guider_envs.scripted import steer_to_goal
from sb3_guider.baselines import IAPFController, RVOController
from sb3_guider.commands.collect import add_collect_parser
from sb3_guider.commands.distill import add_distill_parser
from sb3_guider.commands.import_reference import add_import_reference_parser
from sb3_guider.commands.reproduce import add_reproduce_parser
from sb3_guider.commands.restore import add_restore_parser
from sb3_guider.commands.train import add_train_parser
from sb3_guider.commands.tune import add_tune_parser
from sb3_guider.evolution.cli import add_evolve_parser


def _demo(args: argparse.Namespace) -> int:
    vortices = args.vortices if args.world == "maritime" else 0
    scenario, physics, rewards = resolve_world(
        args.world,
        ScenarioConfig(n_robots=args.robots, n_obstacles=args.obstacles, n_vortices=vortices, min_start_goal=40.0),
    )
    world = BatchedWorld(1, scenario, physics, rewards, max_steps=args.max_steps, seed=args.seed, record_trajectories=True)
    world.reset()
    if args.controller == "steer":
        policy = steer_to_goal
    else:
        controller = IAPFController() if args.controller == "iapf" else RVOController()

        def policy(obs: np.ndarray) -> np.ndarray:
            return controller.predict(obs.reshape(-1, obs.shape[-1]))[0].reshape(obs.shape[:-1])

    frames = rollout_frames(world, policy, max_steps=args.max_steps, every=args.every)
    png, gif = save_episode(frames, Path(args.out) / f"{args.world}_episode")
    summary = {
        "world": args.world,
        "controller": args.controller,
        "seed": args.seed,
        "steps": int(world.steps[0]),
        "reached": int(world.reached[0].sum()),
        "collided": int(world.collided[0].sum()),
        "robots": args.robots,
        "png": str(png),
        "gif": str(gif),
    }
    print(json.dumps(summary, indent=2))
    return 0


def _method_specs(args: argparse.Namespace) -> list[Any]:
    from sb3_guider.evaluation import MethodSpec

    specs = [MethodSpec(name=name) for name in args.methods or []]
    for text in args.method_json or []:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"--method-json {text!r} is not valid JSON: {error}") from error
        if not isinstance(data, dict) or not set(data) <= {"name", "kwargs", "label", "seed"} or "name" not in data:
            raise ValueError(f"--method-json needs an object with 'name' and optional 'kwargs', 'label', 'seed'; got {text!r}")
        specs.append(MethodSpec(**data))
    if not specs:
        raise ValueError("give at least one method (--methods or --method-json)")
    for spec in specs:
        _check_method_spec(spec)
    return specs


def _check_method_spec(spec: Any) -> None:
    """A spec's factory arguments and files, checked before any output is written (workers would fail late)."""
    import inspect

    from sb3_guider.commands import check_model_file
    from sb3_guider.evaluation.methods import method_factory

    factory = method_factory(spec.name)  # unknown name: ValueError listing the registered ones
    try:
        inspect.signature(factory).bind(**dict(spec.kwargs))
    except TypeError as error:
        missing = [
            name
            for name, p in inspect.signature(factory).parameters.items()
            if p.default is inspect.Parameter.empty and p.kind is not p.VAR_KEYWORD and name not in spec.kwargs
        ]
        if missing:
            example = json.dumps({"name": spec.name, "kwargs": {name: f"<{name}>" for name in missing}})
            raise ValueError(
                f"method {spec.name!r} needs {', '.join(missing)}: pass it as --method-json '{example}'"
            ) from error
        raise ValueError(f"method {spec.name!r}: {error}") from error
    for name in ("checkpoint", "program", "path"):
        value = spec.kwargs.get(name)
        if isinstance(value, str) and name == "checkpoint":
            check_model_file(value, f"method {spec.name!r}: checkpoint")
        elif isinstance(value, str) and not Path(value).is_file():
            raise ValueError(f"method {spec.name!r}: {name} {value}: no such file")


def _evaluate(args: argparse.Namespace) -> int:
    from sb3_guider.evaluation import evaluate, load_protocol, write_report

    protocol = load_protocol(args.protocol, trials=args.trials)  # every check before any episode runs
    specs = _method_specs(args)
    trajectories = None
    if not args.no_trajectories:
        if args.trajectories:
            condition, _, trial = args.trajectories.rpartition(":")
            if not condition or not trial.isdigit():
                raise ValueError(f"--trajectories must be CONDITION:TRIAL, got {args.trajectories!r}")
            if condition not in {c.name for c in protocol.conditions}:
                raise ValueError(f"--trajectories: no condition {condition!r} in {args.protocol}")
            trajectories = (condition, int(trial))
        else:
            trajectories = (max(protocol.conditions, key=lambda c: c.robots).name, 0)
    out = Path(args.out or Path("results") / "eval" / protocol.name)
    results = evaluate(
        specs, protocol, workers=args.workers, out=out, chunk_size=args.chunk_size, progress=not args.no_progress
    )
    paths = write_report(results, out, trajectories=trajectories)
    from sb3_guider.evaluation import markdown_table

    print(markdown_table(results))
    print(
        json.dumps(
            {
                "protocol": protocol.name,
                "n_episodes": len(results.episodes),
                "complete": results.complete,
                **{k: str(v) for k, v in paths.items()},
            },
            indent=2,
        )
    )
    return 0


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The commands' docstrings as written, and every option's default after its help."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``guider`` command."""
    from sb3_guider.version import __version__

    parser = argparse.ArgumentParser(prog="guider", description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"guider (sb3-guider) {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run and render one scripted episode")
    demo.add_argument(
        "--env", "--world", dest="world", choices=["maritime", "terrestrial"], default="maritime", help="the world"
    )
    demo.add_argument("--robots", type=int, default=5, help="robots in the world")
    demo.add_argument("--obstacles", type=int, default=6, help="static obstacles")
    demo.add_argument("--vortices", type=int, default=6, help="ignored for terrestrial")
    demo.add_argument("--max-steps", type=int, default=360, help="episode cap (decisions)")
    demo.add_argument("--every", type=int, default=4, help="render every n-th step")
    demo.add_argument("--seed", type=int, default=0, help="scenario seed")
    demo.add_argument(
        "--controller",
        choices=["iapf", "rvo", "steer"],
        default="iapf",
        help="IAPF or RVO baseline, or a goal-seeking controller that ignores hazards",
    )
    demo.add_argument("--out", default="results/demo", help="output folder (<world>_episode.png and .gif)")
    demo.set_defaults(func=_demo)

    ev = sub.add_parser("evaluate", help="evaluate methods on a protocol (tables, CSV/JSON, figures; resumable)")
    ev.add_argument("--methods", nargs="*", default=None, help="registered method names, e.g. iapf rvo")
    ev.add_argument(
        "--method-json",
        action="append",
        help='a method spec as JSON, e.g. \'{"name": "iqn", "kwargs": {"checkpoint": "m.zip"}, "label": "IQN", "seed": 0}\'; '
        "repeat it, one per training seed with a common label, for mean ± SD",
    )
    ev.add_argument(
        "--protocol", required=True, help="a shipped protocol name (maritime, terrestrial, quick, ...) or a protocol YAML file"
    )
    ev.add_argument("--workers", type=int, default=1, help="worker processes running episodes")
    ev.add_argument("--out", default=None, help="output directory (default results/eval/<protocol>); reruns resume there")
    ev.add_argument("--trials", type=int, default=None, help="override the trials of every condition (first seeds)")
    ev.add_argument("--chunk-size", type=int, default=25, help="trials per work unit (resume granularity)")
    ev.add_argument("--trajectories", default=None, help="CONDITION:TRIAL of the Figure-7 panel (default: most robots, 0)")
    ev.add_argument("--no-trajectories", action="store_true", help="skip the Figure-7 panel")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")
    ev.set_defaults(func=_evaluate)

    add_evolve_parser(sub)
    add_distill_parser(sub)
    add_train_parser(sub)
    add_tune_parser(sub)
    add_reproduce_parser(sub)
    add_import_reference_parser(sub)
    add_collect_parser(sub)
    add_restore_parser(sub)
    for command in sub.choices.values():  # one look for every sub-command's --help, wherever it is defined
        command.formatter_class = HelpFormatter
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``guider`` console script."""
    parser = build_parser()
    if not (sys.argv[1:] if argv is None else argv):
        parser.print_help(sys.stderr)  # the command list, rather than "the following arguments are required"
        return 2
    args = parser.parse_args(argv)
    args.argv = ["guider", *(sys.argv[1:] if argv is None else argv)]  # what ran, for reports
    try:
        return int(args.func(args))
    except (ValueError, ScenarioError) as error:
        print(f"guider {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
