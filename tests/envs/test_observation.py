import math

import numpy as np
import pytest

from guider_envs import (
    DEFAULT_LAYOUT,
    MARITIME_PHYSICS,
    TERRESTRIAL_PHYSICS,
    decode_situation,
    decode_situations,
    min_clearance,
)

from .helpers import make_scenario, world_with

NORTH = math.pi / 2


def test_layout_slices():
    assert (DEFAULT_LAYOUT.goal, DEFAULT_LAYOUT.velocity) == (slice(0, 2), slice(2, 4))
    assert (DEFAULT_LAYOUT.obstacles, DEFAULT_LAYOUT.robots) == (slice(4, 19), slice(19, 39))
    assert DEFAULT_LAYOUT.size == 39
    with pytest.raises(ValueError, match="39"):
        DEFAULT_LAYOUT.split(np.zeros(12))


def test_ego_frame_goal_and_velocity():
    # Heading north at 1 m/s, goal 10 m east: the goal lies on the robot's right (negative y), velocity straight ahead.
    world = world_with(make_scenario([[20, 20]], [[30, 20]], [NORTH], [1.0]), physics=TERRESTRIAL_PHYSICS)
    obs = world.observe()[0, 0]
    np.testing.assert_allclose(obs[0:2], [0.0, -10.0], atol=1e-5)
    np.testing.assert_allclose(obs[2:4], [1.0, 0.0], atol=1e-6)


def test_obstacles_sorted_by_clearance_padded_and_range_limited():
    obstacles = [[20, 30], [20, 23], [14, 20], [20, 36.5], [20, 4.1]]  # 10, 3, 6, 16.5 (unseen), 15.9 m away
    world = world_with(make_scenario([[20, 20]], [[45, 45]], [NORTH], [0.0], obstacles=obstacles), physics=TERRESTRIAL_PHYSICS)
    parts = DEFAULT_LAYOUT.split(world.observe()[0, 0])
    np.testing.assert_allclose(parts["obstacles"][:4], [[3, 0, 1], [0, 6, 1], [10, 0, 1], [-15.9, 0, 1]], atol=1e-5)
    np.testing.assert_array_equal(parts["obstacles"][4], [0, 0, 0])
    assert parts["obstacle_mask"].tolist() == [True, True, True, True, False]


def test_robot_slots_carry_ground_velocity_in_ego_frame_and_exclude_self():
    starts = [[20, 20], [20, 25], [26, 20], [20, 40]]  # 5 m ahead, 6 m right, 20 m (unseen)
    headings = [NORTH, 0.0, math.pi, 0.0]
    world = world_with(
        make_scenario(starts, [[45, 45], [45, 5], [5, 45], [5, 5]], headings, [1.0, 2.0, 0.5, 1.0]),
        physics=TERRESTRIAL_PHYSICS,
    )
    parts = DEFAULT_LAYOUT.split(world.observe()[0, 0])
    # robot 1 moves east at 2 m/s (= right of a north-facing robot), robot 2 west at 0.5 m/s
    np.testing.assert_allclose(parts["robots"][0], [5, 0, 0, -2], atol=1e-5)
    np.testing.assert_allclose(parts["robots"][1], [0, -6, 0, 0.5], atol=1e-5)
    assert parts["robot_mask"].tolist() == [True, True, False, False, False]


def test_situation_view_and_vectorised_clearance():
    world = world_with(
        make_scenario([[20, 20], [20, 25]], [[45, 45], [5, 5]], [NORTH, 0.0], [1.0, 0.0], obstacles=[[23, 20]]),
        physics=TERRESTRIAL_PHYSICS,
    )
    obs = world.observe()[0]
    s = decode_situation(obs[0])
    assert s.goal_distance == pytest.approx(math.hypot(25, 25), rel=1e-6)
    assert s.speed == pytest.approx(1.0, rel=1e-6)
    assert len(s.obstacles) == 1 and s.obstacles[0].clearance == pytest.approx(3 - 1 - 0.8, abs=1e-5)
    assert len(s.robots) == 1 and s.robots[0].clearance == pytest.approx(5 - 1.6, abs=1e-5)
    assert s.min_clearance == pytest.approx(1.2, abs=1e-5)
    np.testing.assert_allclose(min_clearance(obs), [s.min_clearance, decode_situation(obs[1]).min_clearance], atol=1e-5)
    assert min_clearance(np.zeros(39)) == np.inf
    batch = np.concatenate([obs, np.zeros((1, 39), dtype=np.float32)])  # and a finished robot's zero row
    situations = decode_situations(batch)
    assert situations == [decode_situation(row) for row in batch] and situations[0] == s
    assert situations[2].obstacles == () and situations[2].min_clearance == np.inf
    with pytest.raises(ValueError, match=r"a batch of observations \(2-D\), got shape \(39,\)"):
        decode_situations(obs[0])


def test_observation_dtype_and_shape():
    world = world_with(make_scenario([[20, 20]], [[45, 45]], [0.0], [0.0]), physics=MARITIME_PHYSICS)
    obs = world.observe()
    assert obs.shape == (1, 1, 39) and obs.dtype == np.float32
