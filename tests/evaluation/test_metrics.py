import math

import numpy as np
import pytest

from guider_envs import TERRESTRIAL_PHYSICS, BatchedWorld, Scenario, ScenarioConfig
from sb3_guider.evaluation import EpisodeRecord, MethodSpec, condition_metrics, episode_record, run_episode, summarise
from tests.evaluation.helpers import ConstantAction, StatefulRecorder


def scripted_world(max_steps=3):
    world = BatchedWorld(1, ScenarioConfig(n_robots=3, n_obstacles=1, n_vortices=0), TERRESTRIAL_PHYSICS, max_steps=max_steps)
    scenario = Scenario(
        # robot 0 starts 1.5 m from its goal (inside the 2 m goal radius): arrives in step 1;
        # robot 1 starts inside its goal radius *and* overlapping an obstacle: arrives and collides in step 1;
        # robot 2 is 35 m from its goal: still under way at the 3-step cap.
        starts=np.array([[10.0, 10.0], [30.0, 30.0], [10.0, 40.0]]),
        goals=np.array([[11.5, 10.0], [30.5, 30.0], [45.0, 40.0]]),
        headings=np.zeros(3),
        speeds=np.zeros(3),
        obstacles=np.array([[31.5, 30.0]]),
        obstacle_radii=np.array([1.0]),
        vortex_centers=np.zeros((0, 2)),
        vortex_edge_speeds=np.zeros(0),
        vortex_clockwise=np.zeros(0, dtype=bool),
    )
    return world, scenario


def test_scripted_episode_has_the_known_outcome():
    world, scenario = scripted_world()
    seconds, decisions = run_episode(world, ConstantAction(7), scenario=scenario)  # action 7: +0.4 m/s², no turn
    record = episode_record(world, MethodSpec("scripted"), "c", 0, 0, seconds, decisions)
    assert record.steps == 3
    assert record.success == (True, False, False)  # arriving and colliding in one step is a collision
    assert record.collided == (False, True, False)
    assert record.timeout == (False, False, True)
    assert record.times == (0.5, 0.5, 1.5)  # 0.5 s per active step
    assert record.energies == (1.0, 1.0, 3.0)  # |a|/0.4 = 1 per step
    assert decisions == 3 + 1 + 1  # only the active robots are asked
    metrics = condition_metrics([record])
    assert metrics["tsr"] == 0.0
    assert metrics["isr"] == pytest.approx(1 / 3)
    assert metrics["cr"] == pytest.approx(1 / 3)
    assert metrics["timeout"] == pytest.approx(1 / 3)
    assert metrics["act"] == 0.5  # only the robot that reached its goal
    assert metrics["ec"] == 1.0
    assert metrics["path"] == pytest.approx(record.path_lengths[0])
    assert metrics["time_ms"] == pytest.approx(1000 * seconds / 5)


def test_stateful_method_is_reset_and_sees_every_robot():
    world, scenario = scripted_world()
    method = StatefulRecorder(7)
    _, decisions = run_episode(world, method, scenario=scenario)
    assert len(method.resets) == 1
    np.testing.assert_array_equal(method.resets[0], [True, True, True])
    assert method.batch_sizes == [3, 3, 3]
    assert decisions == 9


def record(condition="c", trial=0, success=(True,), collided=None, times=None, seconds=0.0, decisions=1):
    n = len(success)
    collided = collided or (False,) * n
    return EpisodeRecord(
        method="m",
        label="m",
        method_seed=None,
        condition=condition,
        trial=trial,
        scenario_seed=trial,
        steps=1,
        success=success,
        collided=collided,
        timeout=tuple(not s and not c for s, c in zip(success, collided, strict=True)),
        times=times or (1.0,) * n,
        energies=tuple(2 * t for t in (times or (1.0,) * n)),
        path_lengths=(1.0,) * n,
        mean_return=0.0,
        predict_seconds=seconds,
        decisions=decisions,
    )


def test_act_and_ec_are_pooled_over_successful_robots_of_all_episodes():
    a = record(trial=0, success=(True, True), times=(10.0, 20.0), seconds=0.003, decisions=3)
    b = record(trial=1, success=(True, False), collided=(False, True), times=(30.0, 99.0), seconds=0.001, decisions=1)
    metrics = condition_metrics([b, a])
    assert metrics["tsr"] == 0.5
    assert metrics["isr"] == 0.75
    assert metrics["cr"] == 0.25
    assert metrics["act"] == 20.0  # (10 + 20 + 30) / 3, not the mean of episode means (22.5)
    assert metrics["ec"] == 40.0
    assert metrics["time_ms"] == pytest.approx(1.0)  # 4 ms over 4 decisions


def test_no_success_gives_nan_act_and_summary_ignores_it():
    metrics = condition_metrics([record(success=(False,), collided=(True,))])
    assert math.isnan(metrics["act"]) and metrics["cr"] == 1.0
    summary = summarise([1.0, 3.0, math.nan])
    assert (summary.mean, summary.n) == (2.0, 2)
    assert summary.sd == pytest.approx(math.sqrt(2))
    assert summarise([5.0]).sd == 0.0
    with pytest.raises(ValueError, match="no episodes"):
        condition_metrics([])
