"""Shared CartPole learning check for the IQN-family tests: train from a fixed seed, stop at a return threshold."""

import time

import gymnasium as gym
import torch as th
from stable_baselines3.common.callbacks import EvalCallback, StopTrainingOnRewardThreshold
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

BUDGET = 40_000


def linear_lr(progress_remaining: float) -> float:
    return 2.3e-3 * progress_remaining


def assert_learns_cartpole(
    algo, threshold: float, algo_kwargs: dict | None = None, final_threshold: float | None = None, **policy_kwargs
) -> None:
    """
    ``algo`` reaches ``threshold`` within :data:`BUDGET` steps (stopping early), and the final model holds
    ``final_threshold`` (default: ``threshold``) on fresh episodes.
    """
    threads = th.get_num_threads()
    th.set_num_threads(1)
    try:
        start = time.perf_counter()
        kwargs = dict(
            learning_rate=linear_lr,
            buffer_size=100_000,
            learning_starts=1000,
            batch_size=64,
            train_freq=64,
            gradient_steps=32,
            target_update_interval=10,
            exploration_fraction=0.16,
            exploration_initial_eps=1.0,
            exploration_final_eps=0.04,
            policy_kwargs=dict(torso_arch=[64], net_arch=[64], **policy_kwargs),
            seed=0,
        )
        model = algo("MlpPolicy", "CartPole-v1", **{**kwargs, **(algo_kwargs or {})})
        eval_env = Monitor(gym.make("CartPole-v1"))
        eval_env.reset(seed=123)
        stop = StopTrainingOnRewardThreshold(reward_threshold=threshold)
        eval_callback = EvalCallback(eval_env, callback_on_new_best=stop, eval_freq=2500, n_eval_episodes=5, verbose=0)
        model.learn(BUDGET, callback=eval_callback)
        elapsed = time.perf_counter() - start
        final_env = Monitor(gym.make("CartPole-v1"))
        final_env.reset(seed=7)
        final_mean, _ = evaluate_policy(model, final_env, n_eval_episodes=10, deterministic=True)
        print(
            f"CartPole {algo.__name__}: best eval {eval_callback.best_mean_reward} at {model.num_timesteps} steps, "
            f"{elapsed:.1f} s; final {final_mean}"
        )
        assert eval_callback.best_mean_reward >= threshold
        assert model.num_timesteps < BUDGET  # stopped early, on reaching the threshold
        assert final_mean >= (threshold if final_threshold is None else final_threshold)  # and holds on fresh episodes
    finally:
        th.set_num_threads(threads)
