"""Training throughput of IQN vs sb3-contrib's QR-DQN, measured in the same run; prints JSON.

- ``grad_step_ms``: milliseconds per gradient step (replay sampling included) at several batch sizes, on a replay
  buffer of real MultiRobotVecEnv transitions. IQN uses ``MultiRobotPolicy`` (Lin et al.'s network, N = N' = 8);
  QR-DQN uses the same entity encoders and head (``MultiRobotExtractor`` + ``[156, 156]``) with as many quantiles (8).
- ``learn_steps_per_s``: env steps per second of ``learn()`` on CartPole-v1 (train_freq 4, [64, 64]-sized nets).

Usage: ``python benchmarks/train_throughput.py [--updates 200] [--threads 1]``
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from typing import Any

import torch as th
from sb3_contrib import QRDQN
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from guider_envs import ScenarioConfig
from sb3_guider import MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.iqn import IQN
from sb3_guider.iqn.policies import MultiRobotExtractor

N_QUANTILES = 8


def fill_buffer(model: OffPolicyAlgorithm, n_transitions: int) -> None:
    """Collect random-action transitions into the model's replay buffer (``learning_starts`` > n_transitions)."""
    model.learn(n_transitions)


def grad_step_ms(model: OffPolicyAlgorithm, batch_size: int, n_updates: int) -> float:
    model.train(gradient_steps=10, batch_size=batch_size)  # warm-up
    start = time.perf_counter()
    model.train(gradient_steps=n_updates, batch_size=batch_size)
    return 1000.0 * (time.perf_counter() - start) / n_updates


def multi_robot_models(seed: int) -> dict[str, OffPolicyAlgorithm]:
    common: dict[str, Any] = dict(
        replay_buffer_class=MultiRobotReplayBuffer, learning_starts=10**9, buffer_size=100_000, seed=seed, device="cpu"
    )
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=5, n_obstacles=5, n_vortices=2), n_slots=10, seed=seed)
    iqn = IQN("MultiRobotPolicy", venv, n_tau_train=N_QUANTILES, n_tau_target=N_QUANTILES, **common)
    qrdqn_kwargs = dict(features_extractor_class=MultiRobotExtractor, net_arch=[156, 156], n_quantiles=N_QUANTILES)
    qrdqn = QRDQN("MlpPolicy", venv, policy_kwargs=qrdqn_kwargs, max_grad_norm=0.5, **common)
    return {"IQN": iqn, "QRDQN": qrdqn}


def learn_steps_per_s(model: OffPolicyAlgorithm, total_timesteps: int) -> float:
    start = time.perf_counter()
    model.learn(total_timesteps)
    return total_timesteps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=200, help="gradient steps timed per batch size")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[32, 64, 256])
    parser.add_argument("--learn-steps", type=int, default=5000, help="CartPole learn() steps per algorithm")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    result: dict[str, Any] = {
        "torch": th.__version__,
        "threads": args.threads,
        "machine": platform.processor() or platform.machine(),
        "n_quantiles": N_QUANTILES,
        "grad_step_ms": {},
        "learn_steps_per_s": {},
    }
    models = multi_robot_models(args.seed)
    for model in models.values():
        fill_buffer(model, 3000)
    for batch_size in args.batch_sizes:
        # Interleave the algorithms so that machine noise hits both alike
        for name, model in models.items():
            result["grad_step_ms"].setdefault(name, {})[str(batch_size)] = round(
                grad_step_ms(model, batch_size, args.updates), 3
            )

    common: dict[str, Any] = dict(learning_starts=1000, train_freq=4, batch_size=32, seed=args.seed, device="cpu")
    cartpole = {
        "IQN": IQN("MlpPolicy", "CartPole-v1", policy_kwargs=dict(torso_arch=[64], net_arch=[64]), **common),
        "QRDQN": QRDQN("MlpPolicy", "CartPole-v1", policy_kwargs=dict(net_arch=[64, 64], n_quantiles=N_QUANTILES), **common),
    }
    for name, model in cartpole.items():
        result["learn_steps_per_s"][name] = round(learn_steps_per_s(model, args.learn_steps), 1)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
