"""Checkpoint-and-resume with the replay buffer, and the multi-robot rollout keys in the logger."""

import csv

import numpy as np
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.logger import configure

from guider_envs import ScenarioConfig
from sb3_guider import IQN, MultiRobotReplayBuffer, MultiRobotVecEnv

SCENARIO = ScenarioConfig(n_robots=3, n_obstacles=4, n_vortices=2, min_start_goal=30)


def make_model(venv):
    return IQN(
        "MlpPolicy",
        venv,
        replay_buffer_class=MultiRobotReplayBuffer,
        learning_starts=100,
        buffer_size=10_000,
        policy_kwargs={"net_arch": [32], "torso_arch": [32]},
        seed=0,
        device="cpu",
    )


def test_killed_run_resumes_from_the_checkpoint_with_its_replay_buffer(tmp_path):
    venv = MultiRobotVecEnv(scenario=SCENARIO, n_worlds=2, max_steps=50, seed=0)
    model = make_model(venv)
    checkpoint = CheckpointCallback(save_freq=100, save_path=str(tmp_path), name_prefix="iqn", save_replay_buffer=True)
    model.learn(600, callback=checkpoint)  # then "killed": only the files on disk survive
    saved_steps = 600  # save_freq counts VecEnv steps: 100 steps of 6 slots = 600 timesteps, the last checkpoint
    model_file = tmp_path / f"iqn_{saved_steps}_steps.zip"
    buffer_file = tmp_path / f"iqn_replay_buffer_{saved_steps}_steps.pkl"
    assert model_file.exists() and buffer_file.exists()

    resumed = IQN.load(model_file, env=MultiRobotVecEnv(scenario=SCENARIO, n_worlds=2, max_steps=50, seed=1))
    resumed.load_replay_buffer(buffer_file)
    stored = resumed.replay_buffer.pos
    assert resumed.num_timesteps == saved_steps and stored > 0
    resumed.learn(300, reset_num_timesteps=False)
    assert resumed.num_timesteps == saved_steps + 300
    assert resumed.replay_buffer.pos > stored  # the old transitions were kept and new ones appended


def test_rollout_success_and_collision_rates_are_logged(tmp_path):
    venv = MultiRobotVecEnv(scenario=SCENARIO.replace(n_obstacles=10), n_worlds=2, max_steps=40, seed=0)
    model = make_model(venv)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(1200, log_interval=5)
    with open(tmp_path / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and {"rollout/success_rate", "rollout/collision_rate", "rollout/alpha_mean"} <= set(rows[-1])
    collision_rate = float(rows[-1]["rollout/collision_rate"])
    expected = np.mean(list(model.ep_collision_buffer))
    assert 0.0 <= collision_rate <= 1.0 and collision_rate == np.float64(expected)


def test_the_acting_cvar_level_is_saved_with_the_model(tmp_path):
    model = make_model(MultiRobotVecEnv(scenario=SCENARIO, n_worlds=1, seed=0))
    model.policy.set_alpha(0.3)
    model.save(tmp_path / "alpha.zip")
    loaded = IQN.load(tmp_path / "alpha.zip")
    assert loaded.policy.alpha == 0.3
    per_slot = np.array([0.2, 0.5, 1.0], dtype=np.float32)
    model.policy.set_alpha(per_slot)
    model.save(tmp_path / "alpha_slots.zip")
    np.testing.assert_array_equal(IQN.load(tmp_path / "alpha_slots.zip").policy.alpha, per_slot)
