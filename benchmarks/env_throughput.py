"""Simulator throughput on one core: robot-decisions per second, single world vs 64 batched worlds, and reset cost.

Prints JSON. Random actions, training semantics (a world resets when all its robots are done or at 1000 steps),
8 vortices and 10 obstacles, min start-goal 40 m. "robot_decisions" counts decisions of active robots (the unit of
the reference code's measurement); "slot_steps" also counts finished robots waiting for their world to reset.
The baseline of each ratio is the single world measured in the same run.

    python benchmarks/env_throughput.py [--seconds 2.0] [--worlds 64]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from guider_envs import MARITIME_PHYSICS, BatchedWorld, ScenarioConfig, generate_scenario  # noqa: E402

# Reference code (Lin et al.) on a 2-vCPU machine like this one, from shared/docs/reference_lin_stack.md §8a:
# documented there, not measured by this script.
REFERENCE_DOCUMENTED = {"robot_decisions_per_s": {"3": 347, "7": 293, "12": 346}, "reset_ms": {"3": 2.8, "7": 6.5, "12": 13.8}}


def measure_world(n_worlds: int, n_robots: int, seconds: float, seed: int = 0) -> dict:
    config = ScenarioConfig(n_robots=n_robots, n_obstacles=10, n_vortices=8, min_start_goal=40.0)
    world = BatchedWorld(n_worlds, config, seed=seed)
    world.reset()
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 9, size=(4096, n_worlds, n_robots))
    steps = decisions = resets = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(20):
            result = world.step(actions[steps % 4096])
            decisions += int(result.acted.sum())
            steps += 1
            done = np.flatnonzero(world.world_done())
            if len(done):
                world.reset_worlds(done)
                resets += len(done)
    elapsed = time.perf_counter() - start
    return {
        "n_worlds": n_worlds,
        "n_robots": n_robots,
        "robot_decisions_per_s": round(decisions / elapsed),
        "slot_steps_per_s": round(steps * n_worlds * n_robots / elapsed),
        "batched_steps_per_s": round(steps / elapsed, 1),
        "active_fraction": round(decisions / (steps * n_worlds * n_robots), 3),
        "world_resets": resets,
    }


def measure_reset(n_robots: int, repeats: int = 200) -> float:
    config = ScenarioConfig(n_robots=n_robots, n_obstacles=10, n_vortices=8, min_start_goal=40.0)
    world = BatchedWorld(1, config, seed=0)
    rng = np.random.default_rng(1)
    start = time.perf_counter()
    for _ in range(repeats):
        world.load_scenario(0, generate_scenario(config, MARITIME_PHYSICS, rng))
    return (time.perf_counter() - start) / repeats * 1e3


def measure_vec_env(n_worlds: int, n_robots: int, seconds: float) -> dict:
    from sb3_guider import MultiRobotVecEnv

    venv = MultiRobotVecEnv(
        scenario=ScenarioConfig(n_robots=n_robots, n_obstacles=10, n_vortices=8, min_start_goal=40.0),
        n_worlds=n_worlds,
        seed=0,
    )
    venv.reset()
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 9, size=(1024, venv.num_envs))
    steps = real = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, _, infos = venv.step(actions[steps % 1024])
        real += sum(info["active"] for info in infos)
        steps += 1
    elapsed = time.perf_counter() - start
    return {
        "n_worlds": n_worlds,
        "n_robots": n_robots,
        "robot_decisions_per_s": round(real / elapsed),
        "slot_steps_per_s": round(steps * venv.num_envs / elapsed),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=2.0, help="measuring time per configuration")
    parser.add_argument("--worlds", type=int, default=64)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core

    rows = []
    for n_robots in (3, 7, 12):
        single = measure_world(1, n_robots, args.seconds)
        batched = measure_world(args.worlds, n_robots, args.seconds)
        batched["speedup_vs_single_world"] = round(batched["robot_decisions_per_s"] / single["robot_decisions_per_s"], 2)
        reset_ms = measure_reset(n_robots)
        rows.append(
            {"n_robots": n_robots, "single_world": single, "batched": batched, "reset_ms_per_world": round(reset_ms, 3)}
        )
    vec_env = measure_vec_env(args.worlds, 7, args.seconds)
    vec_env["fraction_of_raw_engine"] = round(
        vec_env["robot_decisions_per_s"] / next(r["batched"]["robot_decisions_per_s"] for r in rows if r["n_robots"] == 7), 3
    )
    print(
        json.dumps(
            {
                "benchmark": "env_throughput",
                "scenario": {
                    "vortices": 8,
                    "obstacles": 10,
                    "min_start_goal_m": 40,
                    "max_steps": 1000,
                    "actions": "uniform random",
                },
                "machine": {
                    "python": platform.python_version(),
                    "numpy": np.__version__,
                    "processor": platform.processor() or platform.machine(),
                    "cores_used": 1,
                },
                "results": rows,
                "multi_robot_vec_env": vec_env,
                "reference_documented_not_measured": REFERENCE_DOCUMENTED,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
