"""What every baseline shares: the SB3 predict contract, the motion -> action mapping, and behaviour in the env."""

import math

import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_guider.baselines import BaselineController, IAPFController, RVOController
from tests.baselines.helpers import env_observations, first_episode_outcomes, terrestrial_env

CONTROLLERS = [IAPFController, RVOController]


@pytest.mark.parametrize("controller_class", CONTROLLERS)
def test_predict_contract(controller_class):
    controller = controller_class()
    assert isinstance(controller, BaselineController)
    single, state = controller.predict(np.zeros(39, dtype=np.float32), state=None, episode_start=np.ones(1))
    assert single.shape == () and single.dtype == np.int64 and state is None
    marker = (np.zeros(3),)
    batch, state = controller.predict(np.zeros((4, 39), dtype=np.float32), state=marker, deterministic=True)
    assert batch.shape == (4,) and batch.dtype == np.int64 and state is marker
    with pytest.raises(ValueError, match="39"):
        controller.predict(np.zeros((4, 38)))
    with pytest.raises(TypeError):
        controller.predict({"obs": np.zeros(39)})


@pytest.mark.parametrize("controller_class", CONTROLLERS)
def test_zero_observation_gives_valid_action_without_nan(controller_class):
    """Inactive slots get all-zero observations: no goal, no speed, nothing seen -> straight on, accelerate (7)."""
    with np.errstate(all="raise"):
        actions, _ = controller_class().predict(np.zeros((3, 39)))
    assert actions.tolist() == [7, 7, 7]


@pytest.mark.parametrize("controller_class", CONTROLLERS)
def test_batched_equals_per_sample_on_env_observations(controller_class):
    controller = controller_class()
    observations = env_observations(controller, n_steps=30)
    batched = controller.predict(observations)[0]
    np.testing.assert_array_equal(batched, [controller.predict(obs)[0] for obs in observations])
    assert len(set(batched.tolist())) > 1


def test_motion_to_action_mapping():
    """§5 "Force -> discrete action": nearest yaw rate to the wrapped heading error, nearest allowed acceleration."""
    controller = IAPFController()
    pi = math.pi
    velocity = np.array([[1.5, 0.0], [1.5, 0.0], [1.5, 0.0], [0.0, 1.5], [0.0, -1.5], [0.99, 0.0], [1.0, 0.0]])
    heading = np.array([0.2, 0.3, -pi, pi / 2, pi - 0.1, 0.0, 0.0])
    acceleration = np.array([0.1, 0.3, -2.0, -0.3, 0.0, -1.0, -1.0])
    actions = controller.motion_to_action(velocity, heading, acceleration)
    # 0.2 < pi/12 -> no turn; 0.3 > pi/12 -> left; -pi -> right (wrap to [-pi, pi)); own bearing pi/2: no turn;
    # own bearing -pi/2 and heading pi - 0.1: error wraps to -pi/2 - 0.1 -> right;
    # 0.99 m/s < min speed -> must accelerate; exactly 1.0 m/s may brake.
    assert actions.tolist() == [3 * 1 + 1, 3 * 2 + 2, 3 * 0 + 0, 3 * 0 + 1, 3 * 1 + 0, 3 * 2 + 1, 3 * 0 + 1]


@pytest.mark.parametrize("controller_class", CONTROLLERS)
def test_evaluate_policy(controller_class):
    """The controllers are SB3 ``PolicyPredictor``s: ``evaluate_policy`` runs them like a model."""
    env = terrestrial_env(n_worlds=2, max_steps=100, seed=0)
    rewards, lengths = evaluate_policy(controller_class(), env, n_eval_episodes=6, return_episode_rewards=True, warn=False)
    assert len(rewards) == 6 and all(np.isfinite(rewards)) and all(1 <= n <= 100 for n in lengths)


def test_iapf_reaches_goals_far_more_often_than_random():
    """10 terrestrial scenarios (3 robots, 2 obstacles, 360-step cap): IAPF's individual success rate >> random's."""
    apf = IAPFController()
    iapf_success, iapf_collided = first_episode_outcomes(lambda obs: apf.predict(obs)[0])
    rng = np.random.default_rng(0)
    random_success, _ = first_episode_outcomes(lambda obs: rng.integers(0, 9, len(obs)))
    assert iapf_success.mean() >= 0.8
    assert iapf_success.mean() >= random_success.mean() + 0.5
    assert iapf_collided.mean() <= 0.1
