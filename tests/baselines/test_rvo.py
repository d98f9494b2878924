"""RVO: the hand-computed cases of ``shared/docs/algorithms.md`` §6 and behaviour checks."""

import numpy as np
import pytest

from sb3_guider.baselines import RVOController
from tests.baselines.helpers import make_obs, random_scenes


@pytest.fixture
def rvo():
    return RVOController()


def test_section6_candidates(rvo):
    """§6 step 5: 63 bearings x speeds 0.02 ... 1.62 (5), plus v_pref (316 candidates)."""
    candidates = rvo.candidate_velocities(make_obs(goal=(10, 0))[None])[0]
    assert candidates.shape == (316, 2)
    speeds = np.hypot(candidates[:5, 0], candidates[:5, 1])
    np.testing.assert_allclose(speeds, 0.02 + np.arange(5) * 2.001 / 5)
    np.testing.assert_allclose(candidates[-1], [2.0, 0.0])
    np.testing.assert_allclose(np.arctan2(candidates[-6, 1], candidates[-6, 0]) + 2 * np.pi, 6.2)


def test_section6_free_space(rvo):
    """§6 Tests: g = (10, 0), v_A = (1.5, 0) -> v* = v_pref = (2, 0); i_w = 1, a_des = 1.0 -> i_a = 2; action 7."""
    obs = make_obs(goal=(10, 0), velocity=(1.5, 0))
    np.testing.assert_allclose(rvo.select_velocity(obs[None])[0], [2.0, 0.0])
    assert rvo.predict(obs)[0] == 7


def test_section6_head_on_robot_passes_on_the_right(rvo):
    """
    §6 Tests: robot at (8, 0) with v_B = (-1.5, 0), v_A = (1.5, 0), goal (30, 0): v_pref is in the RVO; the reference
    returns v* ~ (1.435, -0.753) and action 3 (i_a = 1, i_w = 0).
    """
    obs = make_obs(goal=(30, 0), velocity=(1.5, 0), robots=[(8, 0, -1.5, 0)])
    v_pref = rvo.preferred_velocity(obs[None])[:, None, :]
    assert rvo.in_velocity_obstacle(obs[None], v_pref)[0, 0]
    v_new = rvo.select_velocity(obs[None])
    np.testing.assert_allclose(v_new[0], [1.435, -0.753], atol=1e-3)
    assert not rvo.in_velocity_obstacle(obs[None], v_new[:, None, :])[0, 0]
    assert rvo.predict(obs)[0] == 3


def test_section6_time_to_collision_geometry(rvo):
    """§6 Tests: static obstacle (10, 0, r=1), v = (2, 0), apex 0 -> tc = (10.001 - 4.6)/2.001 + 0.001 ~ 2.700."""
    obs = make_obs(goal=(30, 0), velocity=(1.5, 0), obstacles=[(10, 0, 1)])
    tc = rvo.time_to_collision(obs[None], np.array([[[2.0, 0.0]]]))[0, 0]
    assert tc == pytest.approx((10.001 - 4.6) / 2.001 + 0.001)
    assert tc == pytest.approx(2.700, abs=1e-3)
    # Outside every cone the time to collision is infinite.
    assert rvo.time_to_collision(obs[None], np.array([[[0.0, 2.0]]]))[0, 0] == np.inf


def test_section6_cone_test_at_the_pi_wrap(rvo):
    """§6 Tests: obstacle straight behind (-10, 0): v = (-1, 0.01) is inside its cone, v = (1, 0) is not."""
    obs = make_obs(goal=(30, 0), velocity=(1.5, 0), obstacles=[(-10, 0, 1)])
    inside = rvo.in_velocity_obstacle(obs[None], np.array([[[-1.0, 0.01], [-1.0, -0.01], [1.0, 0.0]]]))[0]
    assert inside.tolist() == [True, True, False]


def test_section6_combined_radii(rvo):
    """§6 step 2: a robot cone has radius 3.2 m, an obstacle cone (r = 1) 4.6 m; half-angle asin(R / (|p| + 0.001))."""
    for obs, radius in (
        (make_obs(goal=(30, 0), robots=[(0, 10, 0, 0)]), 3.2),
        (make_obs(goal=(30, 0), obstacles=[(0, 10, 1)]), 4.6),
    ):
        edge = np.arcsin(radius / 10.001)
        just_in = [[np.cos(np.pi / 2 - edge + 1e-6), np.sin(np.pi / 2 - edge + 1e-6)]]
        just_out = [[np.cos(np.pi / 2 - edge - 1e-6), np.sin(np.pi / 2 - edge - 1e-6)]]
        assert rvo.in_velocity_obstacle(obs[None], np.array([just_in + just_out]))[0].tolist() == [True, False]


def test_section6_property_admissible_choice_and_padding(rvo):
    """
    §6 Tests: on random scenes, whenever some candidate is admissible v* lies in no cone; padding slots never change v*
    (moving the real objects to other slots or adding near-origin padding leaves v* unchanged).
    """
    scenes = np.concatenate([random_scenes(60, seed=1), random_scenes(60, seed=2, near=True)])
    v_new = rvo.select_velocity(scenes)
    admissible_exists = ~rvo.in_velocity_obstacle(scenes, rvo.candidate_velocities(scenes)).all(axis=1)
    assert 0 < admissible_exists.sum() < len(scenes)  # both branches are exercised
    assert not rvo.in_velocity_obstacle(scenes, v_new[:, None, :])[admissible_exists].any()

    reordered = scenes.copy()
    obstacles = reordered[:, 4:19].reshape(-1, 5, 3)
    robots = reordered[:, 19:39].reshape(-1, 5, 4)
    reordered[:, 4:19] = obstacles[:, ::-1].reshape(-1, 15)
    reordered[:, 19:39] = robots[:, [2, 4, 0, 3, 1]].reshape(-1, 20)
    np.testing.assert_array_equal(rvo.select_velocity(reordered), v_new)
    no_objects = scenes.copy()
    no_objects[:, 4:] = 0.0
    tiny = no_objects.copy()
    tiny[:, 4:7] = (5e-4, 5e-4, 1.0)  # within 1 mm of the origin: padding
    np.testing.assert_array_equal(rvo.select_velocity(tiny), rvo.select_velocity(no_objects))


def test_penalty_branch_prefers_late_collisions(rvo):
    """With every candidate inside a cone, v* minimises 0.2/tc + |v - v_pref| (§6 step 7)."""
    scenes = random_scenes(40, seed=5, near=True)
    candidates = rvo.candidate_velocities(scenes)
    trapped = rvo.in_velocity_obstacle(scenes, candidates).all(axis=1)
    assert trapped.any()
    penalty = 0.2 / rvo.time_to_collision(scenes, candidates) + np.hypot(*np.moveaxis(candidates - candidates[:, -1:], -1, 0))
    best = candidates[np.arange(len(scenes)), np.argmin(penalty, axis=1)]
    np.testing.assert_allclose(rvo.select_velocity(scenes)[trapped], best[trapped])


@pytest.mark.parametrize(("entity", "offset", "turn"), [("obstacle", 0.5, 0), ("obstacle", -0.5, 2), ("robot", 0.0, 0)])
def test_object_ahead_turns_away(rvo, entity, offset, turn):
    """An obstacle slightly left (right) of the path makes the robot turn right (left); a head-on robot: right."""
    if entity == "obstacle":
        obs = make_obs(goal=(30, 0), velocity=(1.5, 0), obstacles=[(6, offset, 1)])
    else:
        obs = make_obs(goal=(30, 0), velocity=(1.5, 0), robots=[(8, offset, -1.5, 0)])
    assert int(rvo.predict(obs)[0]) % 3 == turn


def test_min_speed_rule(rvo):
    """§6 step 8: the robot wants to slow down (v* short), but below 1 m/s it must accelerate."""
    # A wall of obstacles ahead leaves slow sideways velocities; the own motion along x is fast or slow.
    obstacles = [(4, 0, 1), (4, 3, 1), (4, -3, 1)]
    fast = make_obs(goal=(30, 0), velocity=(1.8, 0), obstacles=obstacles)
    slow = make_obs(goal=(30, 0), velocity=(0.5, 0), obstacles=obstacles)
    v_fast = rvo.select_velocity(fast[None])[0]
    assert v_fast @ [1.0, 0.0] < 1.8  # the desired acceleration is negative ...
    assert int(rvo.predict(fast)[0]) // 3 < 2
    assert int(rvo.predict(slow)[0]) // 3 == 2  # ... yet the slow robot is made to accelerate
    assert int(RVOController(min_speed=0.0).predict(slow)[0]) // 3 == 0  # without the rule it would brake


def test_batched_equals_per_sample_and_finite(rvo):
    scenes = np.concatenate([random_scenes(30, seed=7), random_scenes(30, seed=8, near=True), np.zeros((2, 39))])
    with np.errstate(all="raise"):
        batched = rvo.predict(scenes)[0]
    assert batched.dtype == np.int64 and batched.shape == (62,)
    np.testing.assert_array_equal(batched, [rvo.predict(obs)[0] for obs in scenes])
