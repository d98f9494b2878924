import dataclasses

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo.test import parallel_api_test

from guider_envs import MARITIME_PHYSICS, REWARD_PRESETS, TERRESTRIAL_PHYSICS, ScenarioConfig, generate_scenario
from guider_envs.parallel_env import MultiRobotParallelEnv

from .helpers import make_scenario

AGENTS = ["robot_0", "robot_1", "robot_2"]


@pytest.mark.parametrize("world", ["maritime", "terrestrial"])
def test_parallel_api(world):
    env = MultiRobotParallelEnv(world)
    parallel_api_test(env, num_cycles=1000)
    assert env.physics.currents == (world == "maritime")
    assert (env.scenario_config.n_vortices > 0) == (world == "maritime")


def test_spaces_and_metadata():
    env = MultiRobotParallelEnv()
    assert env.possible_agents == AGENTS
    assert env.metadata["name"] == "guider_multi_robot_v0"
    assert env.metadata["is_parallelizable"]
    for agent in AGENTS:
        space = env.observation_space(agent)
        assert space is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert isinstance(space, spaces.Box)
        assert space.shape == (39,)
        assert space.dtype == np.float32
        assert env.action_space(agent) == spaces.Discrete(9)
    assert env.action_space("robot_0") is not env.action_space("robot_1")  # seeding one agent leaves the others alone
    with pytest.raises(ValueError, match="Unknown agent"):
        env.action_space("robot_3")
    obs, infos = env.reset(seed=0)
    assert list(obs) == AGENTS
    assert list(infos) == AGENTS
    assert all(env.observation_space(a).contains(o) for a, o in obs.items())
    assert infos["robot_0"] == {"is_success": False, "collided": False, "reached": False}
    state = env.state()
    assert env.state_space.contains(state)
    assert state.shape == (8 * 3 + 3 * 2 + 3 * 2,)


def scenario_with_robot_0_at_its_goal():
    # robot 0 starts on its goal at rest: it arrives in the first step whatever it does
    return make_scenario(
        starts=[[10, 10], [40, 10], [10, 40]],
        goals=[[10, 10], [10, 25], [40, 40]],
        headings=[0, np.pi, 0],
        speeds=[0, 1, 1],
        obstacles=[[25, 40], [40, 25]],
    )


def test_explicit_scenario_from_options_is_used():
    scenario = generate_scenario(ScenarioConfig(n_vortices=0), TERRESTRIAL_PHYSICS, 123)
    env = MultiRobotParallelEnv("terrestrial")
    obs, _ = env.reset(seed=5, options={"scenario": scenario})
    np.testing.assert_allclose(env.world.positions_xy(0), scenario.starts)
    np.testing.assert_allclose(env.world.obstacle_radii[0], scenario.obstacle_radii)
    distances = np.hypot(*(scenario.goals - scenario.starts).T)
    np.testing.assert_allclose([np.hypot(*obs[a][:2]) for a in AGENTS], distances, rtol=1e-5)
    with pytest.raises(ValueError, match="Scenario"):
        env.reset(options={"scenario": "not a scenario"})


def test_agent_is_removed_after_termination():
    env = MultiRobotParallelEnv("terrestrial")
    env.reset(options={"scenario": scenario_with_robot_0_at_its_goal()})
    obs, rewards, terminations, truncations, infos = env.step(dict.fromkeys(AGENTS, 4))
    assert set(obs) == set(rewards) == set(terminations) == set(truncations) == set(infos) == set(AGENTS)
    assert terminations == {"robot_0": True, "robot_1": False, "robot_2": False}
    assert not any(truncations.values())
    assert infos["robot_0"] == {"is_success": True, "collided": False, "reached": True}
    assert rewards["robot_0"] == pytest.approx(env.rewards.goal + env.rewards.time_penalty)
    assert env.agents == ["robot_1", "robot_2"]
    # an action for the finished agent is ignored; it never comes back
    obs, rewards, terminations, truncations, infos = env.step(dict.fromkeys(AGENTS, 7))
    for result in (obs, rewards, terminations, truncations, infos):
        assert set(result) == {"robot_1", "robot_2"}
    assert env.agents == ["robot_1", "robot_2"]


def test_every_agent_finishes_exactly_once_and_the_cap_truncates():
    env = MultiRobotParallelEnv("maritime", max_steps=30)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    finished: dict[str, str] = {}
    for _ in range(30):
        live = list(env.agents)
        obs, _, terminations, truncations, _ = env.step({a: int(rng.integers(9)) for a in live})
        assert set(obs) == set(live)
        for agent in live:
            assert not (terminations[agent] and truncations[agent])
            if terminations[agent] or truncations[agent]:
                assert agent not in finished
                finished[agent] = "terminated" if terminations[agent] else "truncated"
                assert agent not in env.agents
        if not env.agents:
            break
    assert env.agents == []
    assert set(finished) == set(AGENTS)
    assert env.world.steps[0] <= 30
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_truncation_at_the_step_cap():
    env = MultiRobotParallelEnv("terrestrial", max_steps=2)
    env.reset(options={"scenario": scenario_with_robot_0_at_its_goal()})
    _, _, terminations, truncations, _ = env.step({})
    assert terminations["robot_0"]
    assert not truncations["robot_0"]
    _, _, terminations, truncations, infos = env.step({})
    assert truncations == {"robot_1": True, "robot_2": True}
    assert terminations == {"robot_1": False, "robot_2": False}
    assert not infos["robot_1"]["is_success"]
    assert env.agents == []


def test_same_seed_gives_identical_episodes():
    envs = [MultiRobotParallelEnv("maritime"), MultiRobotParallelEnv("maritime")]
    rngs = [np.random.default_rng(11), np.random.default_rng(11)]
    first = [env.reset(seed=42)[0] for env in envs]
    for agent in AGENTS:
        np.testing.assert_array_equal(first[0][agent], first[1][agent])
    for _ in range(50):
        results = [env.step({a: int(rng.integers(9)) for a in env.agents}) for env, rng in zip(envs, rngs, strict=True)]
        (obs_a, rew_a, term_a, trunc_a, info_a), (obs_b, rew_b, term_b, trunc_b, info_b) = results
        assert obs_a.keys() == obs_b.keys()
        for agent in obs_a:
            np.testing.assert_array_equal(obs_a[agent], obs_b[agent])
        assert (rew_a, term_a, trunc_a, info_a) == (rew_b, term_b, trunc_b, info_b)
        if not envs[0].agents:
            break
    np.testing.assert_array_equal(envs[0].state(), envs[1].state())
    # without a seed, reset continues each world's own stream, identically for both
    second = [env.reset()[0] for env in envs]
    np.testing.assert_array_equal(second[0]["robot_0"], second[1]["robot_0"])
    assert not np.array_equal(second[0]["robot_0"], first[0]["robot_0"])
    other = MultiRobotParallelEnv("maritime").reset(seed=43)[0]
    assert not np.array_equal(other["robot_0"], first[0]["robot_0"])


def test_missing_actions_keep():
    envs = [MultiRobotParallelEnv("maritime"), MultiRobotParallelEnv("maritime")]
    for env in envs:
        env.reset(seed=3)
    partial = envs[0].step({"robot_1": 8})[0]
    full = envs[1].step({"robot_0": 4, "robot_1": 8, "robot_2": 4})[0]
    for agent in full:
        np.testing.assert_array_equal(partial[agent], full[agent])


def test_unknown_world_raises():
    with pytest.raises(ValueError, match=r"Unknown world 'mars'.*maritime.*terrestrial"):
        MultiRobotParallelEnv("mars")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rewards": "nope"}, "reward preset"),
        ({"rewards": 3}, "rewards"),
        ({"render_mode": "human"}, "render_mode"),
        ({"world": "terrestrial", "scenario": ScenarioConfig(n_vortices=2)}, "n_vortices"),
        ({"max_steps": 0}, "max_steps"),
    ],
)
def test_bad_constructor_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MultiRobotParallelEnv(**kwargs)


@pytest.mark.parametrize(
    ("actions", "match"),
    [
        ({"robot_9": 1}, "unknown agents"),
        ({"robot_0": 9}, "integers"),
        ({"robot_0": 2.5}, "integers"),
        ({"robot_0": None}, "integer"),
    ],
)
def test_bad_actions_raise(actions, match):
    env = MultiRobotParallelEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(actions)


def test_config_choices():
    env = MultiRobotParallelEnv("terrestrial", rewards="reference")
    assert env.rewards == REWARD_PRESETS["reference"]
    assert env.physics == TERRESTRIAL_PHYSICS
    assert env.scenario_config.n_vortices == 0
    custom = dataclasses.replace(MARITIME_PHYSICS, n_robot_slots=2)
    env = MultiRobotParallelEnv("maritime", physics=custom, scenario=ScenarioConfig(n_robots=2))
    assert env.possible_agents == ["robot_0", "robot_1"]
    assert env.observation_space("robot_0").shape == (4 + 15 + 8,)
    assert env.reset(seed=0)[0]["robot_0"].shape == (27,)


def test_render():
    env = MultiRobotParallelEnv("maritime", render_mode="rgb_array")
    assert env.world.trajectories is not None
    env.reset(seed=0)
    env.step({})
    frame = env.render()
    assert frame.shape == (600, 600, 3)
    assert frame.dtype == np.uint8
    env.close()
    silent = MultiRobotParallelEnv()
    assert silent.world.trajectories is None
    silent.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert silent.render() is None
