"""Cost of PGM guidance during IQN's collection: ``learn()`` slot steps per second with and without ``PGMGuidance``.

Both runs use the Maritime curriculum's first stage on 21 slots, Lin et al.'s network and the reference replay ratio
(``train_freq=20`` transitions, batch 32), one torch thread; they alternate in short rounds so that machine noise hits
both alike. The PGM is an untrained default-config model (its cost does not depend on its weights; the trigger fires
on about 1 - P_thres of the active slots either way). Prints JSON with the ratio.

Usage: ``python benchmarks/guidance_overhead.py [--rounds 3] [--steps 10500]``
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import torch as th  # noqa: E402

from guider_envs import paper_curriculum  # noqa: E402
from sb3_guider import IQN, MultiRobotReplayBuffer, MultiRobotVecEnv  # noqa: E402
from sb3_guider.guidance import PGMConfig, PGMGuidance, PolicyGuidanceModel  # noqa: E402


def make_model(seed: int) -> IQN:
    """IQN on 21 slots of the first curriculum stage, past its warm-up."""
    venv = MultiRobotVecEnv("maritime", curriculum=paper_curriculum(), n_slots=21, seed=seed)
    model = IQN(
        "MultiRobotPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, train_freq=20, learning_starts=2000, seed=seed
    )
    model.learn(2100)  # warm-up: the timed rounds all collect with the network and train
    return model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=10_500, help="slot steps per round")
    args = parser.parse_args()
    th.set_num_threads(1)
    models = {"IQN": make_model(0), "PGM-IQN": make_model(0)}
    pgm = PolicyGuidanceModel(PGMConfig()).eval()
    seconds = {name: 0.0 for name in models}
    for _ in range(args.rounds):
        for name, model in models.items():
            callback = PGMGuidance(pgm, percentile=90.0) if name == "PGM-IQN" else None
            start = time.perf_counter()
            model.learn(args.steps, callback=callback, reset_num_timesteps=False)
            seconds[name] += time.perf_counter() - start
    rate = {name: round(args.rounds * args.steps / s, 1) for name, s in seconds.items()}
    result = {
        "slot_steps_per_s": rate,
        "guided_over_unguided": round(rate["PGM-IQN"] / rate["IQN"], 3),
        "rounds": args.rounds,
        "steps_per_round": args.steps,
        "torch": th.__version__,
        "machine": platform.processor() or platform.machine(),
        "load_average": os.getloadavg(),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
