import math

import numpy as np
import pytest

from guider_envs import TERRESTRIAL_PHYSICS, BatchedWorld, RewardConfig, ScenarioConfig, reward_preset

from .helpers import make_scenario, world_with

KEEP = 4
PAPER = reward_preset("paper")


def test_progress_and_time_penalty():
    world = world_with(make_scenario([[5, 25]], [[45, 25]], [0.0], [1.0]), physics=TERRESTRIAL_PHYSICS)
    result = world.step(np.array([[KEEP]]))
    assert result.rewards[0, 0] == pytest.approx(-0.1 + 0.5, rel=1e-6)
    assert not result.terminated.any() and world.active.all()


def test_goal_reward_deactivation_and_invisibility():
    # Robot 0 is 2.4 m from its goal at 1 m/s: arrives this step. Robot 1 watches from 5 m away.
    scenario = make_scenario([[20, 20], [25, 20]], [[22.4, 20], [45, 45]], [0.0, math.pi / 2], [1.0, 0.0])
    world = world_with(scenario, physics=TERRESTRIAL_PHYSICS)
    result = world.step(np.array([[KEEP, KEEP]]))
    assert result.rewards[0, 0] == pytest.approx(-0.1 + 0.5 + 50.0, rel=1e-6)
    assert result.terminated[0].tolist() == [True, False] and result.reached[0, 0]
    # Its terminal observation is real, and robot 1 still sees it in this step.
    assert np.any(result.observations[0, 0] != 0)
    assert DEFAULT_SEEN(result.observations[0, 1])
    position = world.positions_xy(0)[0].copy()
    result = world.step(np.array([[7, KEEP]]))
    assert result.rewards[0, 0] == 0.0 and not result.acted[0, 0]
    assert not result.terminated[0, 0]  # done is reported once
    np.testing.assert_array_equal(world.positions_xy(0)[0], position)  # it stays where it stopped
    assert np.all(result.observations[0, 0] == 0)
    assert not DEFAULT_SEEN(result.observations[0, 1])  # and vanished from robot 1's perception


def DEFAULT_SEEN(obs) -> bool:
    return bool(np.any(np.abs(obs[19:21]) >= 1e-3))


def test_collision_penalty_wins_and_deactivates_both_robots():
    # Two robots 2 m apart, head-on at 1 m/s each: 1 m apart after one step (< 1.6 m).
    scenario = make_scenario([[20, 20], [22, 20]], [[45, 20], [5, 20]], [0.0, math.pi], [1.0, 1.0])
    world = world_with(scenario, physics=TERRESTRIAL_PHYSICS)
    result = world.step(np.array([[KEEP, KEEP]]))
    assert result.collided[0].tolist() == [True, True]
    np.testing.assert_allclose(result.rewards[0], [-0.1 + 0.5 - 100.0] * 2, rtol=1e-6)
    assert not world.active.any() and world.world_done()[0]


def test_obstacle_collision_and_reference_reward_preset():
    scenario = make_scenario([[20, 20]], [[45, 20]], [0.0], [2.0], obstacles=[[22.5, 20]])
    world = world_with(scenario, physics=TERRESTRIAL_PHYSICS, rewards=reward_preset("reference"))
    result = world.step(np.array([[KEEP]]))
    assert result.collided[0, 0]
    assert result.rewards[0, 0] == pytest.approx(-1.0 + 1.0 - 50.0, rel=1e-6)


def test_step_cap_truncates_remaining_robots():
    world = world_with(make_scenario([[20, 20]], [[45, 45]], [0.0], [0.0]), physics=TERRESTRIAL_PHYSICS, max_steps=3)
    for _ in range(2):
        assert not world.step(np.array([[KEEP]])).truncated.any()
    result = world.step(np.array([[KEEP]]))
    assert result.truncated[0, 0] and not result.terminated[0, 0] and not world.active.any()


def test_episode_statistics():
    world = world_with(make_scenario([[5, 25]], [[45, 25]], [0.0], [1.0]), physics=TERRESTRIAL_PHYSICS)
    world.step(np.array([[5]]))  # turn left, no throttle: energy 1
    world.step(np.array([[8]]))  # accelerate and turn: energy 2
    assert world.episode_lengths[0, 0] == 2 and world.energies[0, 0] == pytest.approx(3.0)
    # Path length sums each step's displacement (the chord), just under the arc 0.5 + 0.05 * (1.0 + 1.02 + ... + 1.18).
    arc = 0.5 + 0.05 * sum(1.0 + 0.02 * k for k in range(10))
    assert arc * 0.99 < world.path_lengths[0, 0] < arc


def test_bad_actions_raise():
    world = world_with(make_scenario([[5, 25]], [[45, 25]], [0.0], [1.0]))
    with pytest.raises(ValueError, match="shape"):
        world.step(np.array([KEEP, KEEP]))
    with pytest.raises(ValueError, match=r"\[0, 9\)"):
        world.step(np.array([[9]]))
    with pytest.raises(ValueError, match="integers"):
        world.step(np.array([[1.5]]))


def random_rollout(seed: int, n_worlds: int, steps: int = 200):
    world = BatchedWorld(n_worlds, ScenarioConfig(n_robots=5, n_obstacles=4, n_vortices=4, min_start_goal=35), seed=seed)
    world.reset()
    rng = np.random.default_rng(seed)
    trace = []
    for _ in range(steps):
        result = world.step(rng.integers(0, 9, size=(n_worlds, 5)))
        trace.append((result.observations.copy(), result.rewards.copy()))
        done = np.flatnonzero(world.world_done())
        if len(done):
            world.reset_worlds(done)
    return trace


def test_same_seed_same_trajectories_bit_for_bit():
    a, b, c = random_rollout(7, 4), random_rollout(7, 4), random_rollout(8, 4)
    assert all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) for x, y in zip(a, b, strict=False))
    assert not all(np.array_equal(x[0], y[0]) for x, y in zip(a, c, strict=False))


def test_batched_worlds_are_independent():
    config = ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2, min_start_goal=30)
    single, batch = BatchedWorld(1, config), BatchedWorld(6, config)
    single.reset_worlds([0], seeds=[42])
    batch.reset_worlds(range(6), seeds=[1, 2, 42, 3, 4, 5])
    rng = np.random.default_rng(0)
    for _ in range(50):
        actions = rng.integers(0, 9, size=(6, 3))
        s = single.step(actions[2:3])
        b = batch.step(actions)
        np.testing.assert_allclose(b.observations[2], s.observations[0], rtol=0, atol=1e-12)


def test_reward_config_defaults_are_the_papers():
    assert (PAPER.goal, PAPER.collision, PAPER.time_penalty) == (50.0, -100.0, -0.1)
    assert RewardConfig() == PAPER
    with pytest.raises(ValueError, match="Unknown reward preset"):
        reward_preset("nope")


def test_terminal_observation_keeps_the_final_velocity():
    # Arrives at full speed: its terminal observation still shows the speed it arrived with, then it stops.
    world = world_with(make_scenario([[20, 20]], [[22.4, 20]], [0.0], [1.0]), physics=TERRESTRIAL_PHYSICS)
    result = world.step(np.array([[KEEP]]))
    assert result.terminated[0, 0]
    np.testing.assert_allclose(result.observations[0, 0, 2:4], [1.0, 0.0], atol=1e-6)
    assert world.speeds[0, 0] == 0.0 and world.ground_velocities[0, 0] == 0
