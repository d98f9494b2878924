"""The ``guider`` command line.

``guider demo``: one scripted episode (a goal-seeking controller that ignores hazards) in a Maritime or Terrestrial
world, saved as a PNG of the last frame and a GIF of the episode. The full GUIDER pipeline will be
``guider reproduce``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from guider_envs import BatchedWorld, ScenarioConfig, ScenarioError, resolve_world
from guider_envs.rendering import rollout_frames, save_episode
from guider_envs.scripted import steer_to_goal


def _demo(args: argparse.Namespace) -> int:
    vortices = args.vortices if args.world == "maritime" else 0
    scenario, physics, rewards = resolve_world(
        args.world,
        ScenarioConfig(n_robots=args.robots, n_obstacles=args.obstacles, n_vortices=vortices, min_start_goal=40.0),
    )
    world = BatchedWorld(1, scenario, physics, rewards, max_steps=args.max_steps, seed=args.seed, record_trajectories=True)
    world.reset()
    frames = rollout_frames(world, steer_to_goal, max_steps=args.max_steps, every=args.every)
    png, gif = save_episode(frames, Path(args.out) / f"{args.world}_episode")
    summary = {
        "world": args.world,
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


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``guider`` command."""
    parser = argparse.ArgumentParser(prog="guider", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run and render one scripted episode")
    demo.add_argument("--world", choices=["maritime", "terrestrial"], default="maritime")
    demo.add_argument("--robots", type=int, default=5)
    demo.add_argument("--obstacles", type=int, default=6)
    demo.add_argument("--vortices", type=int, default=6, help="ignored for terrestrial")
    demo.add_argument("--max-steps", type=int, default=360)
    demo.add_argument("--every", type=int, default=4, help="render every n-th step")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--out", default="results/demo")
    demo.set_defaults(func=_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``guider`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, ScenarioError) as error:
        print(f"guider {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
