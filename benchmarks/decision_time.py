"""Decision time of the deployed collision veto: ms per robot decision of IQN, IQN + AdaRisk, IQN + AdaRisk + veto.

The methods are called as the evaluation harness calls them (``RiskAdaptedModel.predict`` on every robot's row of
one world, deterministic, one torch thread), on real Maritime observations: a world of the paper's Maritime protocol
(6 obstacles, 6 vortices, start-goal >= 40 m) driven by IAPF, a few decisions in, for 3, 7 and 12 robots. Variants:

- ``iqn``: IQN predict alone (risk-neutral; an untrained ``MultiRobotPolicy``: the cost does not depend on weights);
- ``ada``: IQN + AdaRisk (Lin et al.'s distance rule);
- ``ada_veto_<size>``: IQN + AdaRisk + ``SafetyVeto(PGMSafetyRisk(pgm))`` as the policy's ``q_value_hook`` (what
  ``make_ada_iqn(..., veto=pgm.pt)`` builds), for an untrained PGM with a safety head of the default size
  (``d_model=32, n_layers=1``) and of ``d_model=64, n_layers=2`` (the guider preset's safety PGM);
- ``guider``: IQN + an evolved program through the deployment path (``load_validated``: the sandbox-checked
  ``FunctionRisk``), the constant ``0.4`` (what the guider preset's Maritime search returned);
- ``guider_veto_<size>``: the same + the veto: GUIDER as ``make_guider(..., veto=pgm.pt)`` deploys it;
- ``guider_uncertainty`` / ``guider_uncertainty_veto_default``: IQN + a program that reads ``U(s)`` (the seed of the
  guider preset's Terrestrial winner when the search plays under the veto), without and with the default-size veto:
  ``U(s)`` needs the risk-neutral quantiles, a second forward pass of the network per decision (the explicit pass,
  its fractions embedded once per batch; the adapter decodes one view per batch for a rule that reads only ``U(s)``);
- ``guider_goal_penalty_veto_default``: IQN + the clearance and goal-distance sigmoid (the seed of the guider preset's
  Terrestrial winner since the search plays under the penalised veto) + the default-size veto with a risk penalty
  (``SafetyVeto(..., penalty=2)``, the preset's Terrestrial value).

Every repeat times a block of calls of each variant in turn (the order rotates), so that machine noise hits all
alike; the medians over repeats are reported, with the ratio of each variant to ``iqn`` timed in the same run, by the
wall clock and by the thread's CPU time (on a machine shared with other jobs, the wall clock also counts the time the
thread waited for a core). The target of the veto is <= 0.2 ms per robot decision at 12 robots.

Usage: ``python benchmarks/decision_time.py [--repeats 30] [--calls 40] [--robots 3 7 12] [--out FILE]``
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch as th  # noqa: E402

from guider_envs import BatchedWorld, ScenarioConfig, resolve_world  # noqa: E402
from sb3_guider import IQN, AdaRisk, IAPFController, MultiRobotVecEnv  # noqa: E402
from sb3_guider.evaluation.methods import RiskAdaptedModel  # noqa: E402
from sb3_guider.evolution import load_validated  # noqa: E402
from sb3_guider.evolution.operators import PARAMETRIC_SEEDS  # noqa: E402
from sb3_guider.guidance.pgm import PGMConfig, PolicyGuidanceModel  # noqa: E402
from sb3_guider.guidance.veto import PGMSafetyRisk, SafetyVeto  # noqa: E402

TARGET_MS_PER_ROBOT = 0.2
#: The evolved program of the guider variants (a constant, as the guider preset's search returned).
EVOLVED_CONSTANT = "def risk_alpha(s):\n    return 0.4\n"
PGM_SIZES = {"default": {}, "d64_l2": {"d_model": 64, "n_layers": 2}}
#: A program that reads U(s): the library's seed that the guider preset's Terrestrial winner was tuned from (the
#: cost does not depend on the constants: U(s) needs the risk-neutral quantiles whatever they are).
UNCERTAINTY_PROGRAM = dict(PARAMETRIC_SEEDS)["art_uncertainty"]
#: A program that reads the observation only (clearance and goal distance): the seed of the Terrestrial winner since
#: the search plays under the penalised veto.
GOAL_PROGRAM = dict(PARAMETRIC_SEEDS)["sigmoid_goal_distance"]


def observation_batches(n_robots: int, n_batches: int = 8, seed: int = 0) -> list[np.ndarray]:
    """``n_batches`` observations ``(n_robots, 39)`` of one Maritime world driven by IAPF, every 3rd decision from
    the 6th on (robots that arrived or collided keep their zero rows, as in the harness)."""
    scenario, physics, rewards = resolve_world(
        "maritime", ScenarioConfig(n_robots=n_robots, n_obstacles=6, n_vortices=6, min_start_goal=40.0)
    )
    world = BatchedWorld(1, scenario, physics, rewards, max_steps=360, seed=seed)
    world.reset_worlds([0], seeds=[seed])
    controller = IAPFController()
    batches: list[np.ndarray] = []
    observations = world.observe()[0]
    step = 0
    while len(batches) < n_batches:
        if step >= 6 and step % 3 == 0:
            batches.append(observations.copy())
        actions, _ = controller.predict(observations)
        observations = world.step(np.asarray(actions, dtype=np.int64).reshape(1, n_robots)).observations[0]
        step += 1
    return batches


def make_variants(seed: int = 0) -> dict[str, RiskAdaptedModel]:
    """The methods, each on its own untrained IQN of Lin et al.'s network (so hooks do not leak between them)."""

    def iqn() -> IQN:
        venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=1), n_slots=3, seed=seed)
        return IQN("MultiRobotPolicy", venv, buffer_size=1000, device="cpu", seed=seed)

    variants = {"iqn": RiskAdaptedModel(iqn()), "ada": RiskAdaptedModel(iqn(), AdaRisk())}
    variants["guider"] = RiskAdaptedModel(iqn(), load_validated(EVOLVED_CONSTANT))
    for name, size in PGM_SIZES.items():
        th.manual_seed(seed)
        pgm = PolicyGuidanceModel(PGMConfig(safety_head=True, **size)).eval()
        variants[f"ada_veto_{name}"] = RiskAdaptedModel(iqn(), AdaRisk(), SafetyVeto(PGMSafetyRisk(pgm)))
        variants[f"guider_veto_{name}"] = RiskAdaptedModel(
            iqn(), load_validated(EVOLVED_CONSTANT), SafetyVeto(PGMSafetyRisk(pgm))
        )
        if name == "default":
            variants["guider_uncertainty"] = RiskAdaptedModel(iqn(), load_validated(UNCERTAINTY_PROGRAM))
            variants["guider_uncertainty_veto_default"] = RiskAdaptedModel(
                iqn(), load_validated(UNCERTAINTY_PROGRAM), SafetyVeto(PGMSafetyRisk(pgm))
            )
            variants["guider_goal_penalty_veto_default"] = RiskAdaptedModel(
                iqn(), load_validated(GOAL_PROGRAM), SafetyVeto(PGMSafetyRisk(pgm), penalty=2.0)
            )
    return variants


def _block_ms(call: Callable[[np.ndarray], Any], batches: list[np.ndarray], n_calls: int) -> tuple[float, float]:
    """Mean (wall, thread CPU) ms per call over ``n_calls`` calls, cycling through the batches."""
    wall, cpu = time.perf_counter(), time.thread_time()
    for i in range(n_calls):
        call(batches[i % len(batches)])
    return 1000.0 * (time.perf_counter() - wall) / n_calls, 1000.0 * (time.thread_time() - cpu) / n_calls


def time_variants(
    variants: dict[str, RiskAdaptedModel], batches: list[np.ndarray], repeats: int, n_calls: int
) -> tuple[dict[str, float], dict[str, float]]:
    """Medians over ``repeats`` interleaved blocks of the wall and the thread CPU ms per call of every variant."""
    episode_start = np.zeros(len(batches[0]), dtype=bool)
    calls = {name: (lambda obs, m=model: m.predict(obs, None, episode_start, True)) for name, model in variants.items()}
    for call in calls.values():  # warm-up
        _block_ms(call, batches, max(n_calls // 4, 5))
    names = list(calls)
    wall: dict[str, list[float]] = {name: [] for name in names}
    cpu: dict[str, list[float]] = {name: [] for name in names}
    for repeat in range(repeats):
        shift = repeat % len(names)
        for name in names[shift:] + names[:shift]:
            block_wall, block_cpu = _block_ms(calls[name], batches, n_calls)
            wall[name].append(block_wall)
            cpu[name].append(block_cpu)
    return (
        {name: float(np.median(values)) for name, values in wall.items()},
        {name: float(np.median(values)) for name, values in cpu.items()},
    )


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True, cwd=Path(__file__).parent
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30, help="interleaved timed blocks per variant (median)")
    parser.add_argument("--calls", type=int, default=40, help="predict calls per block")
    parser.add_argument("--robots", type=int, nargs="+", default=[3, 7, 12])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="also write the JSON to this file")
    args = parser.parse_args()
    th.set_num_threads(1)
    variants = make_variants(args.seed)
    result: dict[str, Any] = {
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "commit": _commit(),
        "command": "python benchmarks/decision_time.py "
        + f"--repeats {args.repeats} --calls {args.calls} --robots {' '.join(map(str, args.robots))}",
        "threads": th.get_num_threads(),
        "torch": th.__version__,
        "numpy": np.__version__,
        "machine": platform.processor() or platform.machine(),
        "load_average_start": [round(x, 2) for x in os.getloadavg()],
        "pgm_parameters": {
            name: sum(p.numel() for p in PolicyGuidanceModel(PGMConfig(safety_head=True, **size)).parameters())
            for name, size in PGM_SIZES.items()
        },
        "ms_per_robot_decision": {},  # wall clock
        "ms_per_call": {},
        "ratio_to_iqn": {},
        "cpu_ms_per_robot_decision": {},  # this thread's CPU time: less sensitive to other jobs on a shared machine
        "cpu_ratio_to_iqn": {},
    }
    for n_robots in args.robots:
        batches = observation_batches(n_robots, seed=args.seed)
        wall, cpu = time_variants(variants, batches, args.repeats, args.calls)
        key = str(n_robots)
        result["ms_per_call"][key] = {name: round(ms, 4) for name, ms in wall.items()}
        result["ms_per_robot_decision"][key] = {name: round(ms / n_robots, 4) for name, ms in wall.items()}
        result["ratio_to_iqn"][key] = {name: round(ms / wall["iqn"], 3) for name, ms in wall.items()}
        result["cpu_ms_per_robot_decision"][key] = {name: round(ms / n_robots, 4) for name, ms in cpu.items()}
        result["cpu_ratio_to_iqn"][key] = {name: round(ms / cpu["iqn"], 3) for name, ms in cpu.items()}
    largest = str(max(args.robots))
    result["target"] = {"ms_per_robot_at": int(largest), "target_ms": TARGET_MS_PER_ROBOT, "met_wall": {}, "met_cpu": {}}
    for name in variants:
        if "_veto_" in name:
            result["target"]["met_wall"][name] = result["ms_per_robot_decision"][largest][name] <= TARGET_MS_PER_ROBOT
            result["target"]["met_cpu"][name] = result["cpu_ms_per_robot_decision"][largest][name] <= TARGET_MS_PER_ROBOT
    result["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
