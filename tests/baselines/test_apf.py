"""IAPF: the hand-computed cases of ``shared/docs/algorithms.md`` §5 and behaviour checks."""

import numpy as np
import pytest

from sb3_guider.baselines import IAPFController
from tests.baselines.helpers import make_obs, random_scenes

# §5 hand numbers: obstacle (5, 0, r=1), goal (20, 0) -> clearance d = 3.2
AWAY_TERM = 4801.43
GOAL_TERM = 604.34
ATTRACTION = 1000.0


@pytest.fixture
def apf():
    return IAPFController()


def test_section5_free_space_turns_left(apf):
    """§5 Tests: g = (0, 10), v = (1, 0) -> Delta = pi/2 -> i_w = 2; a_des = 0 -> i_a = 1; action 5."""
    action, state = apf.predict(make_obs(goal=(0, 10), velocity=(1, 0)))
    assert action == 5 and action.shape == () and state is None


def test_section5_slow_robot_must_accelerate(apf):
    """§5 Tests: same with v = (0.5, 0) -> acceleration forced (min_vel rule) -> action 8."""
    assert apf.predict(make_obs(goal=(0, 10), velocity=(0.5, 0)))[0] == 8


def test_section5_hand_numbers_obstacle_ahead(apf):
    """§5 Tests: obstacle (5, 0, 1), g = (20, 0): F_x = 1000 - 4801.43 - 604.34 = -4405.77 (reference sign), F_y = 0."""
    force = apf.forces(make_obs(goal=(20, 0), velocity=(1, 0), obstacles=[(5, 0, 1)])[None])[0]
    assert force[0] == pytest.approx(ATTRACTION - AWAY_TERM - GOAL_TERM, abs=0.01)
    assert force[0] == pytest.approx(-4405.77, abs=0.01)
    assert force[1] == 0.0


def test_section5_sign_flag_flips_goal_term():
    """§5 step 2: ``fix_goal_term_sign`` turns the goal-distance term from -g/D_g (reference) to +g/D_g (textbook)."""
    reference, textbook = IAPFController(), IAPFController(fix_goal_term_sign=True)
    ahead = make_obs(goal=(20, 0), velocity=(1, 0), obstacles=[(5, 0, 1)])[None]
    assert textbook.forces(ahead)[0, 0] == pytest.approx(ATTRACTION - AWAY_TERM + GOAL_TERM, abs=0.01)
    # Goal to the left, obstacle ahead (same distances): only the y component (along g) changes, by 2 * GOAL_TERM.
    side = make_obs(goal=(0, 20), velocity=(1, 0), obstacles=[(5, 0, 1)])[None]
    difference = textbook.forces(side)[0] - reference.forces(side)[0]
    np.testing.assert_allclose(difference, [0.0, 2 * GOAL_TERM], atol=0.01)
    assert reference.forces(side)[0, 1] == pytest.approx(ATTRACTION - GOAL_TERM, abs=0.01)


def test_section5_receding_robot_exerts_nothing(apf):
    """§5 Tests: a receding robot (closing speed < 0) changes nothing."""
    free = apf.forces(make_obs(goal=(20, 0), velocity=(1, 0))[None])
    receding = apf.forces(make_obs(goal=(20, 0), velocity=(1, 0), robots=[(6, 0, 2, 0)])[None])
    np.testing.assert_array_equal(receding, free)
    np.testing.assert_array_equal(free, [[ATTRACTION, 0.0]])


def test_section5_approaching_robot_repels_with_velocity_term():
    """
    §5 Tests: an approaching robot adds repulsion including the k_v term. Robot at (6, 0) at rest, v = (1, 0),
    g = (20, 0): d = 6 - 1.6 = 4.4, c = 1/4.4 - 1/15; away 1659.154, goal term 257.943, velocity term 1/4.4 = 0.2273.
    """
    obs = make_obs(goal=(20, 0), velocity=(1, 0), robots=[(6, 0, 0, 0)])[None]
    force = IAPFController().forces(obs)[0]
    assert force[0] == pytest.approx(1000 - 1659.1535 - 257.9431 - 0.22727, abs=1e-3)
    assert force[1] == 0.0
    without_velocity_term = IAPFController(k_v=0.0).forces(obs)[0]
    assert force[0] - without_velocity_term[0] == pytest.approx(-1 / 4.4)


def test_section5_padding_ignored_and_slot_order_irrelevant(apf):
    """§5 Tests: padding slots are ignored and the result does not depend on slot order."""
    obstacles, robots = [(5, 1, 1), (-3, 7, 1)], [(4, -4, -1, 0.5), (-6, -2, 1, 1)]
    first = make_obs((15, 5), (1.2, 0.3), obstacles, robots)
    shuffled = make_obs((15, 5), (1.2, 0.3), obstacles[::-1], robots[::-1], obstacle_slots=[4, 2], robot_slots=[3, 1])
    np.testing.assert_allclose(apf.forces(shuffled[None]), apf.forces(first[None]), rtol=1e-12)
    # A slot within 1 mm of the origin is padding, whatever its radius or velocity says.
    noisy = first.copy()
    noisy[4 + 3 * 3 : 4 + 3 * 4] = (5e-4, -5e-4, 1.0)
    noisy[19 + 4 * 4 : 19 + 4 * 5] = (-9e-4, 9e-4, 2.0, 2.0)
    np.testing.assert_array_equal(apf.forces(noisy[None]), apf.forces(first[None]))


def test_influence_distance_cuts_off_far_objects(apf):
    """§5 step 2: objects with a clearance >= d0 exert nothing (added for generality)."""
    far = make_obs(goal=(20, 0), velocity=(1, 0), obstacles=[(16.8, 0, 1)])  # clearance exactly 15
    np.testing.assert_array_equal(apf.forces(far[None]), [[ATTRACTION, 0.0]])


def test_min_speed_rule_for_braking_force(apf):
    """Goal behind: the force asks to brake; below 1 m/s the robot must still accelerate (actions 6 vs 0)."""
    assert apf.predict(make_obs(goal=(-10, 0), velocity=(0.5, 0)))[0] == 6
    assert apf.predict(make_obs(goal=(-10, 0), velocity=(1.5, 0)))[0] == 0


@pytest.mark.parametrize(("offset", "turn"), [(0.5, 0), (-0.5, 2), (0.0, 0)])
def test_obstacle_ahead_turns_away(apf, offset, turn):
    """An obstacle slightly left (right) of the path makes the robot turn right (left); dead ahead it turns too."""
    action = int(apf.predict(make_obs(goal=(20, 0), velocity=(1.5, 0), obstacles=[(5, offset, 1)]))[0])
    assert action % 3 == turn


def test_batched_equals_per_sample_and_finite(apf):
    scenes = random_scenes(200, seed=3)
    with np.errstate(all="raise"):
        batched = apf.predict(scenes)[0]
        assert np.isfinite(apf.forces(scenes)).all()
    assert batched.dtype == np.int64 and batched.shape == (200,)
    np.testing.assert_array_equal(batched, [apf.predict(obs)[0] for obs in scenes])
