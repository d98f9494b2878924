import math

import numpy as np
import pytest

from guider_envs import MARITIME_PHYSICS, TERRESTRIAL_PHYSICS, PhysicsConfig

from .helpers import make_scenario, world_with

KEEP, TURN_LEFT, TURN_RIGHT, ACCELERATE = 4, 5, 3, 7


def one_vortex_world(clockwise: bool):
    scenario = make_scenario(
        [[40, 40]], [[45, 45]], [0.0], [0.0], vortices=[[25, 25]], edge_speeds=[6.0], clockwise=[clockwise]
    )
    return world_with(scenario)


@pytest.mark.parametrize(("distance", "speed"), [(0.25, 6.0 * 0.25 / 0.5), (0.5, 6.0), (5.0, 6.0 * 0.5 / 5.0), (10.0, 0.3)])
def test_rankine_speed_inside_and_outside_core(distance, speed):
    world = one_vortex_world(clockwise=False)
    current = world.current_at(0, np.array([[25 + distance, 25.0]]))[0]
    assert np.linalg.norm(current) == pytest.approx(speed, rel=1e-12)


def test_vortex_direction_and_superposition():
    ccw = one_vortex_world(clockwise=False).current_at(0, np.array([[30.0, 25.0]]))[0]
    cw = one_vortex_world(clockwise=True).current_at(0, np.array([[30.0, 25.0]]))[0]
    # East of the core, counter-clockwise flow points north, clockwise flow south.
    np.testing.assert_allclose(ccw, [0.0, 0.6], atol=1e-12)
    np.testing.assert_allclose(cw, [0.0, -0.6], atol=1e-12)
    two = make_scenario(
        [[40, 40]], [[45, 45]], [0.0], [0.0], vortices=[[25, 25], [25, 35]], edge_speeds=[6.0, 8.0], clockwise=[False, True]
    )
    point = np.array([[27.0, 30.0]])
    both = world_with(two).current_at(0, point)[0]
    first = world_with(
        make_scenario([[40, 40]], [[45, 45]], [0.0], [0.0], vortices=[[25, 25]], edge_speeds=[6.0], clockwise=[False])
    ).current_at(0, point)[0]
    second = world_with(
        make_scenario([[40, 40]], [[45, 45]], [0.0], [0.0], vortices=[[25, 35]], edge_speeds=[8.0], clockwise=[True])
    ).current_at(0, point)[0]
    np.testing.assert_allclose(both, first + second, atol=1e-12)


def test_drag_saturates_full_throttle_at_two_metres_per_second():
    world = world_with(make_scenario([[5, 25]], [[5000, 25]], [0.0], [0.0]))  # a goal it never reaches
    world.step(np.array([[ACCELERATE]]))
    # u_{k+1} = 0.99 u_k + 0.02 per sub-step: 2 (1 - 0.99^10) after one decision.
    assert world.speeds[0, 0] == pytest.approx(2.0 * (1 - 0.99**10), rel=1e-12)
    for _ in range(300):
        world.step(np.array([[ACCELERATE]]))
        assert world.speeds[0, 0] <= 2.0
    assert world.speeds[0, 0] == pytest.approx(2.0, abs=1e-6)


def test_drag_decays_speed_without_throttle_and_terrestrial_has_none():
    maritime = world_with(make_scenario([[5, 25]], [[45, 25]], [0.0], [1.0]))
    maritime.step(np.array([[KEEP]]))
    assert maritime.speeds[0, 0] == pytest.approx(0.99**10, rel=1e-12)
    terrestrial = world_with(make_scenario([[5, 25]], [[45, 25]], [0.0], [1.0]), physics=TERRESTRIAL_PHYSICS)
    terrestrial.step(np.array([[KEEP]]))
    assert terrestrial.speeds[0, 0] == 1.0
    np.testing.assert_allclose(terrestrial.positions_xy(0)[0], [5.5, 25.0], atol=1e-12)
    terrestrial.step(np.array([[ACCELERATE]]))
    assert terrestrial.speeds[0, 0] == pytest.approx(1.2, rel=1e-12)


def test_heading_changes_fifteen_degrees_per_decision():
    world = world_with(make_scenario([[25, 25]], [[45, 45]], [1.0], [0.0]))
    world.step(np.array([[TURN_LEFT]]))
    assert world.headings_rad(0)[0] == pytest.approx(1.0 + math.pi / 12, abs=1e-12)
    world.step(np.array([[TURN_RIGHT]]))
    world.step(np.array([[TURN_RIGHT]]))
    assert world.headings_rad(0)[0] == pytest.approx(1.0 - math.pi / 12, abs=1e-12)


def test_angular_acceleration_mode_integrates_a_yaw_rate():
    physics = PhysicsConfig(angular_mode="acceleration")
    world = world_with(make_scenario([[25, 25]], [[45, 45]], [0.0], [0.0]), physics=physics)
    world.step(np.array([[TURN_LEFT]]))
    # yaw rate grows by pi/6 * 0.05 per sub-step: heading = sum_k k * (pi/6) * 0.05^2 for k = 1..10
    expected = sum(k for k in range(1, 11)) * (math.pi / 6) * 0.05**2
    assert world.headings_rad(0)[0] == pytest.approx(expected, abs=1e-12)
    world.step(np.array([[KEEP]]))  # the yaw rate persists
    assert world.headings_rad(0)[0] == pytest.approx(expected + 10 * 0.05 * 10 * (math.pi / 6) * 0.05, abs=1e-12)


def test_current_drifts_a_robot_at_rest():
    scenario = make_scenario([[30, 25]], [[30, 45]], [0.0], [0.0], vortices=[[25, 25]], edge_speeds=[6.0], clockwise=[False])
    world = world_with(scenario, physics=PhysicsConfig(drag=0.0))
    world.step(np.array([[KEEP]]))
    p = world.positions_xy(0)[0]
    # 0.6 m/s northward at 5 m from the core: ~0.3 m north in 0.5 s, bending slightly around the core.
    assert p[1] - 25 == pytest.approx(0.3, rel=0.02)
    assert abs(np.hypot(p[0] - 25, p[1] - 25) - 5.0) < 0.05


def test_maritime_and_terrestrial_presets():
    assert MARITIME_PHYSICS.currents and MARITIME_PHYSICS.drag == 0.2
    assert not TERRESTRIAL_PHYSICS.currents and TERRESTRIAL_PHYSICS.drag == 0.0
    assert MARITIME_PHYSICS.decision_period == pytest.approx(0.5)
    assert MARITIME_PHYSICS.observation_size == 39
