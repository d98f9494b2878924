"""How the zoo glue builds guider envs from rl-zoo's env factories (in-process, without importing rl_zoo3)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from guider_envs import Curriculum, CurriculumStage, ScenarioConfig
from sb3_guider.zoo.vec_env import ZooConfigError, ZooMultiRobotVecEnv, ZooNavigationEnv, current_role, env_role


def factories(n, directory=None, **env_kwargs):
    """What rl-zoo's make_vec_env hands to vec_env_cls: n factories of a Monitor-wrapped env."""

    def make(rank):
        return lambda: Monitor(ZooNavigationEnv(**env_kwargs), None if directory is None else str(directory / str(rank)))

    return [make(rank) for rank in range(n)]


class RandomPolicy:
    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return np.random.default_rng(0).integers(9, size=len(obs)), state


def test_train_env_has_n_envs_slots_and_runs_the_curriculum():
    with env_role("train"):
        venv = ZooMultiRobotVecEnv(factories(7, curriculum="paper", stage_steps=4))
    assert venv.num_envs == 7 and venv.role == "train"
    assert (venv.n_worlds, venv.n_robots) == (2, 3)  # stage 1 packs 2 worlds of 3 robots, 1 padding slot
    assert [s.scenario.n_robots for s in venv.curriculum.stages] == [3, 5, 7]
    venv.reset()
    robots = set()
    for _ in range(8):  # 2 joint world steps per call in stage 1, 1 in stage 2
        venv.step(np.full(7, 4))
        robots.add(venv.n_robots)
    assert robots == {3, 5, 7} and venv.num_envs == 7


def test_eval_and_test_envs_are_whole_worlds_without_curriculum():
    with env_role("eval"):
        venv = ZooMultiRobotVecEnv(factories(1, curriculum="paper", max_steps=5))
    assert venv.curriculum is None and (venv.num_envs, venv.n_worlds, venv.n_robots) == (3, 1, 3)
    assert venv.render_mode is None
    # no padding slot, so evaluate_policy ends (it waits for an episode on every slot it counts)
    rewards, lengths = evaluate_policy(RandomPolicy(), venv, n_eval_episodes=4, return_episode_rewards=True)
    assert len(rewards) == 4 and max(lengths) <= 5
    assert current_role() == "test"
    venv = ZooMultiRobotVecEnv(factories(4, n_robots=5, n_obstacles=1, n_vortices=1))  # enjoy: --n-envs 4
    assert (venv.num_envs, venv.n_worlds, venv.n_robots, venv.role) == (5, 1, 5, "test")


def test_train_env_warns_about_too_few_slots_and_padding():
    with env_role("train"), pytest.warns(UserWarning, match="n_envs=1 is fewer than the 3 robots"):
        venv = ZooMultiRobotVecEnv(factories(1))
    assert venv.num_envs == 3
    with env_role("train"), pytest.warns(UserWarning, match="1 slot\\(s\\) are padding"):
        venv = ZooMultiRobotVecEnv(factories(4))
    assert venv.num_envs == 4 and venv.n_used_slots == 3
    with env_role("probe"), warnings.catch_warnings():
        warnings.simplefilter("error")  # the --optimize probe env (1 factory) is built quietly
        assert ZooMultiRobotVecEnv(factories(1)).num_envs == 3


def test_python_config_curriculum_and_seeding():
    curriculum = Curriculum([CurriculumStage(0, ScenarioConfig(n_robots=2, n_obstacles=1, n_vortices=1))])
    observations = []
    for _ in range(2):
        with env_role("train"):
            venv = ZooMultiRobotVecEnv(factories(4, curriculum=curriculum))
        venv.seed(3)  # what make_vec_env does after building the VecEnv
        observations.append(venv.reset())
    assert venv.curriculum is curriculum and (venv.n_worlds, venv.n_robots) == (2, 2)
    np.testing.assert_array_equal(*observations)


def test_configuration_env_leaves_no_empty_monitor_file(tmp_path):
    with env_role("train"):
        ZooMultiRobotVecEnv(factories(3, directory=tmp_path))
    assert not list(tmp_path.glob("*.monitor.csv"))


def test_refuses_gym_wrappers_and_other_envs():
    wrapped = [lambda: gym.wrappers.RecordEpisodeStatistics(ZooNavigationEnv())]
    with pytest.raises(ZooConfigError, match=r"env_wrapper \['RecordEpisodeStatistics'\].*vec_env_wrapper"):
        ZooMultiRobotVecEnv(wrapped)
    with pytest.raises(ZooConfigError, match="guider navigation envs only, got CartPoleEnv"):
        ZooMultiRobotVecEnv([lambda: gym.make("CartPole-v1")])
    with pytest.raises(ZooConfigError, match="no vec_env_kwargs"):
        ZooMultiRobotVecEnv(factories(3), start_method="fork")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"n_robot": 3}, r"unknown env_kwargs \['n_robot'\].*'n_robots'"),
        ({"curriculum": "papr"}, "curriculum must be one of \\('paper', 'dense', 'reference'\\)"),
        ({"stage_steps": 100}, "stage_steps only applies to a named curriculum"),
        ({"curriculum": "reference", "stage_steps": 100}, "stage_steps does not apply to it"),
        ({"curriculum": "paper", "stage_steps": 0}, "stage_steps must be a positive integer, got 0"),
        ({"world": "terrestrial", "curriculum": "reference"}, "needs a world with currents"),
    ],
)
def test_bad_env_kwargs_are_named(kwargs, message):
    with pytest.raises(ZooConfigError, match=message):
        ZooNavigationEnv(**kwargs)


def test_paper_curriculum_follows_the_world():
    assert ZooNavigationEnv(world="terrestrial", curriculum="paper").curriculum.stages[2].scenario.n_vortices == 0
    stages = ZooNavigationEnv(curriculum="paper").curriculum.stages
    assert [s.start_step for s in stages] == [0, 500_000, 1_000_000] and stages[2].scenario.n_vortices == 6
    dense = ZooNavigationEnv(world="terrestrial", curriculum="dense").curriculum.stages
    assert [s.start_step for s in dense] == [0, 375_000, 750_000, 1_125_000]
    assert (dense[3].scenario.n_robots, dense[3].scenario.n_obstacles, dense[3].scenario.n_vortices) == (10, 6, 0)


def test_a_test_env_keeps_enjoys_episode_statistics():
    """rl-zoo's enjoy prints statistics only for --n-envs 1: the test env records them for the wrapper to print"""
    import sb3_guider.zoo.vec_env as zoo_vec_env

    venv = ZooMultiRobotVecEnv(factories(3, n_robots=3, n_obstacles=1, n_vortices=1, max_steps=6))
    assert zoo_vec_env.LAST_TEST_ENV is venv and venv.episode_summary() is None
    venv.reset()
    for _ in range(8):
        venv.step(np.random.default_rng(0).integers(9, size=venv.num_envs))
    assert len(venv.finished_episodes) >= 3
    summary = venv.episode_summary()
    assert summary.startswith(f"{len(venv.finished_episodes)} robot episodes (1 world(s) x 3 robots): mean reward ")
    assert "success" in summary and "collision" in summary
