import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import guider_envs  # noqa: F401  (registers the ids)
from guider_envs.navigation_env import NavigationEnv


@pytest.mark.parametrize("env_id", ["guider/Maritime-v0", "guider/Terrestrial-v0"])
def test_registered_ids_pass_the_gymnasium_checker(env_id):
    env = gym.make(env_id, n_robots=4)
    assert env.observation_space.shape == (4, 39)
    assert env.action_space.nvec.tolist() == [9] * 4
    check_env(env.unwrapped, skip_render_check=True)


def test_terrestrial_has_no_currents_and_maritime_has():
    maritime = gym.make("guider/Maritime-v0").unwrapped
    terrestrial = gym.make("guider/Terrestrial-v0").unwrapped
    assert maritime.physics.currents and maritime.scenario_config.n_vortices > 0
    assert not terrestrial.physics.currents and terrestrial.scenario_config.n_vortices == 0


def test_episode_until_termination_with_team_reward():
    env = NavigationEnv("terrestrial", n_robots=3, n_obstacles=0, max_steps=40)
    env.reset(seed=3)
    total, rng = 0.0, np.random.default_rng(0)
    for _ in range(40):
        _obs, reward, terminated, truncated, info = env.step(rng.integers(0, 9, size=3))
        assert reward == pytest.approx(float(info["rewards"].sum()))
        total += reward
        if terminated or truncated:
            break
    assert truncated or terminated
    assert not info["active"].any()


def test_reset_with_same_seed_replays_the_scenario():
    env = NavigationEnv("maritime", n_robots=3)
    a, _ = env.reset(seed=11)
    env.reset(seed=12)
    b, _ = env.reset(seed=11)
    np.testing.assert_array_equal(a, b)


def test_bad_arguments():
    with pytest.raises(ValueError, match="Unknown world"):
        NavigationEnv("lunar")
    with pytest.raises(ValueError, match="render_mode"):
        NavigationEnv(render_mode="human")
    with pytest.raises(ValueError, match="n_robots"):
        NavigationEnv(n_robots=-1)
    env = NavigationEnv()
    with pytest.raises(ValueError, match="Scenario"):
        env.reset(options={"scenario": "not a scenario"})
