"""The privileged simulator teacher: world copies, per-action collision risk, labels, and as a policy."""

from __future__ import annotations

import numpy as np
import pytest

from guider_envs import MARITIME_PHYSICS, TERRESTRIAL_PHYSICS, BatchedWorld, ScenarioConfig
from sb3_guider.evaluation.runner import run_episode
from sb3_guider.guidance.simulator_teacher import (
    SimulatorTeacher,
    SimulatorTeacherConfig,
    collect_privileged_labels,
)
from tests.envs.helpers import make_scenario, world_with


def _busy_world(seed: int = 3) -> BatchedWorld:
    config = ScenarioConfig(n_robots=5, n_obstacles=6, n_vortices=4, min_start_goal=30.0)
    world = BatchedWorld(2, config, MARITIME_PHYSICS, max_steps=200, seed=seed)
    world.reset()
    rng = np.random.default_rng(seed)
    for _ in range(25):  # move the robots into the scene
        world.step(rng.integers(0, 9, size=world.active.shape))
    return world


def test_clone_is_an_independent_exact_copy():
    world = _busy_world()
    copy = world.clone([1, 0, 1])
    np.testing.assert_array_equal(copy.positions, world.positions[[1, 0, 1]])
    before = world.positions.copy()
    actions = np.random.default_rng(0).integers(0, 9, size=world.active.shape)
    expected = world.clone([0, 1])
    result = expected.step(actions)
    step = copy.step(actions[[1, 0, 1]])
    np.testing.assert_array_equal(world.positions, before)  # the source did not move
    np.testing.assert_allclose(step.observations[1], result.observations[0])
    np.testing.assert_array_equal(copy.positions[[1, 0]], expected.positions)  # copies of worlds 0 and 1
    np.testing.assert_array_equal(copy.positions[2], copy.positions[0])
    with pytest.raises(ValueError, match="clone index"):
        world.clone([2])


def _collides(world: BatchedWorld, w: int, robot: int, first: int, then: int, cfg: SimulatorTeacherConfig) -> bool:
    """Reference rollout, one at a time: robot takes ``first`` then ``then``; the others keep course."""
    copy = world.clone([w])
    for t in range(cfg.horizon):
        if not copy.active[0, robot]:
            break
        actions = np.full((1, world.n_robots), 4)
        actions[0, robot] = first if t < cfg.hold else then
        if copy.step(actions).collided[0, robot]:
            return True
    return False


def test_risk_and_doomed_match_one_rollout_at_a_time():
    world = _busy_world()
    cfg = SimulatorTeacherConfig(horizon=4, continuations=(1, 4, 6), others="keep")
    labels = SimulatorTeacher(cfg).evaluate(world)
    assert labels.risk.shape == (2, 5, 9)
    checked = 0
    for w, robot in zip(*np.nonzero(world.active), strict=True):
        for first in range(9):
            hits = [_collides(world, w, robot, first, c, cfg) for c in cfg.continuations]
            assert labels.risk[w, robot, first] == pytest.approx(np.mean(hits))
            assert labels.doomed[w, robot, first] == float(all(hits))
            checked += 1
    assert checked >= 9
    assert not labels.risk[~world.active].any()


def test_head_on_obstacle_is_flagged_and_open_water_is_not():
    # robot 0 runs at full speed 1.2 m from an obstacle's surface; robot 1 is alone in open water
    scenario = make_scenario(
        starts=[(10, 10), (40, 40)],
        goals=[(30, 10), (40, 20)],
        headings=[0.0, -np.pi / 2],
        speeds=[2.0, 1.0],
        obstacles=[(13.0, 10.0)],
    )
    world = world_with(scenario, TERRESTRIAL_PHYSICS)
    labels = SimulatorTeacher(SimulatorTeacherConfig(horizon=6)).evaluate(world)
    assert labels.doomed[0, 0, 7] == 1.0  # full throttle straight into it
    assert labels.risk[0, 0].min() > 0.5  # hardly any way out
    assert not labels.risk[0, 1].any()
    assert labels.actions[0, 1] in (6, 7, 8)  # the free robot speeds up towards its goal


def test_bad_configs_are_refused():
    with pytest.raises(ValueError, match="horizon"):
        SimulatorTeacherConfig(horizon=0)
    with pytest.raises(ValueError, match="hold"):
        SimulatorTeacherConfig(horizon=3, hold=4)
    with pytest.raises(ValueError, match="continuations"):
        SimulatorTeacherConfig(continuations=(9,))
    with pytest.raises(ValueError, match="others"):
        SimulatorTeacherConfig(others="chase")  # type: ignore[arg-type]


def test_as_a_policy_it_brings_robots_home():
    config = ScenarioConfig(n_robots=3, n_obstacles=3, n_vortices=0, min_start_goal=20.0)
    world = BatchedWorld(1, config, TERRESTRIAL_PHYSICS, max_steps=200, seed=0)
    teacher = SimulatorTeacher()
    with pytest.raises(RuntimeError, match="bind_world"):
        teacher.predict(np.zeros((3, 39)))
    run_episode(world, teacher, seed=5)
    assert world.reached[0].all() and not world.collided[0].any()


def test_collected_labels_have_one_row_per_robot_state():
    config = ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2, min_start_goal=20.0)
    from sb3_guider.baselines import IAPFController

    data = collect_privileged_labels(IAPFController(), [config], n_states=60, n_worlds=2, seed=1)
    assert data["obs"].shape == (60, 39) and data["doomed"].shape == (60, 9)
    assert set(np.unique(data["doomed"])) <= {0.0, 1.0}
    assert np.all((data["risk"] >= data["doomed"]) | (data["doomed"] == 0))
    again = collect_privileged_labels(IAPFController(), [config], n_states=60, n_worlds=2, seed=1)
    np.testing.assert_array_equal(data["obs"], again["obs"])
