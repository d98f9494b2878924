"""``guider demo``: one episode driven by a classical baseline (IAPF by default) in a Maritime or Terrestrial world,
saved as a PNG of the last frame and a GIF of the episode."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from guider_envs import BatchedWorld, ScenarioConfig, resolve_world
from guider_envs.rendering import rollout_frames, save_episode
from guider_envs.scripted import steer_to_goal
from sb3_guider.baselines import IAPFController, RVOController


def add_demo_parser(sub: Any) -> argparse.ArgumentParser:
    """
    Register ``guider demo``.

    :param sub: What ``ArgumentParser.add_subparsers()`` returned.
    """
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
    demo.set_defaults(func=demo_main)
    return demo


def demo_main(args: argparse.Namespace) -> int:
    """Run, render and summarise one scripted episode."""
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
