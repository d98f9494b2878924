"""IQN given the joint gym env (one MultiDiscrete action per robot) points to the multi-robot VecEnv."""

import gymnasium as gym
import pytest

import guider_envs.registration  # noqa: F401  (the gym ids)
from sb3_guider import IEQN, IQN


@pytest.mark.parametrize("cls", [IQN, IEQN])
def test_a_guider_env_id_points_to_the_multi_robot_vec_env(cls):
    with pytest.raises(ValueError, match=r"make_multi_robot_vec_env\('guider/Terrestrial-v0'\) or a MultiRobotVecEnv"):
        cls("MultiRobotPolicy", "guider/Terrestrial-v0")


def test_a_joint_env_instance_points_to_the_multi_robot_vec_env():
    env = gym.make("guider/Maritime-v0")
    with pytest.raises(ValueError, match=r"one joint env with a MultiDiscrete action .*MultiRobotVecEnv"):
        IQN("MultiRobotPolicy", env)
