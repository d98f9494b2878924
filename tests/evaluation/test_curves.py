"""Learning curves over seeds (GUIDER Fig. 4/6): statistics, evaluation curves, figure and summary."""

import csv

import numpy as np
import pytest

from sb3_guider.common.callbacks import CURVE_COLUMNS
from sb3_guider.evaluation import EVAL_COLUMNS
from sb3_guider.evaluation.curves import (
    _steps_label,
    curve_statistics,
    curves_summary,
    final_values,
    plot_learning_curves,
    stage_end_values,
    stage_starts,
)


def write_csv(path, columns, rows):
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(columns)
        writer.writerows([[row.get(c, 0) for c in columns] for row in rows])
    return path


def curve(path, rewards, successes):
    rows = [
        {"num_timesteps": 10 * i, "joint_steps": 100 * i, "mean_reward": "" if r is None else r, "successes": s}
        for i, (r, s) in enumerate(zip(rewards, successes, strict=True))
    ]
    return write_csv(path, CURVE_COLUMNS, rows)


def evaluations(path, returns):
    rows = [{"num_timesteps": 10 * i, "joint_steps": 100 * i, "mean_return": r, "act": ""} for i, r in enumerate(returns)]
    return write_csv(path, EVAL_COLUMNS, rows)


def test_mean_and_spread_over_seeds_on_a_common_grid(tmp_path):
    a = curve(tmp_path / "a.csv", [0.0, 2.0, 4.0], [0, 10, 20])
    b = curve(tmp_path / "b.csv", [2.0, 4.0, 6.0], [0, 30, 60])
    stats = curve_statistics([a, b], "successes", n_points=3)
    np.testing.assert_allclose(stats["joint_steps"], [0, 100, 200])
    np.testing.assert_allclose(stats["mean"], [0, 20, 40])
    np.testing.assert_allclose(stats["std"], [0, 10, 20])
    raw = curve_statistics([a, b], "mean_reward", n_points=3, smooth=1)
    np.testing.assert_allclose(raw["mean"], [1, 3, 5])
    smoothed = curve_statistics([a], "mean_reward", n_points=3, smooth=2)  # trailing mean of two rows
    np.testing.assert_allclose(smoothed["mean"], [0, 1, 3])


def test_windows_without_episodes_carry_the_last_value(tmp_path):
    a = curve(tmp_path / "a.csv", [None, 3.0, None, 5.0], [0, 1, 1, 2])
    stats = curve_statistics([a], "mean_reward", n_points=4, smooth=1)
    np.testing.assert_allclose(stats["mean"], [3, 3, 3, 5])
    assert final_values([a], "mean_reward", last_rows=2) == [5.0]  # the NaN row is skipped
    assert final_values([a], "successes") == [2.0]  # cumulative: the last row


def staged_curve(path, stages, rates, successes):
    rows = [
        {"num_timesteps": 10 * i, "joint_steps": 100 * i, "stage": st, "success_rate": "" if r is None else r, "successes": n}
        for i, (st, r, n) in enumerate(zip(stages, rates, successes, strict=True))
    ]
    return write_csv(path, CURVE_COLUMNS, rows)


def test_values_at_the_end_of_each_stage(tmp_path):
    a = staged_curve(tmp_path / "a.csv", [0, 0, 0, 1, 1, 2], [0.1, 0.3, 0.5, 0.6, None, 0.9], [1, 2, 4, 7, 9, 14])
    b = staged_curve(tmp_path / "b.csv", [0, 0, 1, 1], [0.2, 0.4, 0.8, 1.0], [0, 3, 5, 8])  # stopped in stage 2
    assert stage_starts(a) == [0, 300, 500]
    rates = stage_end_values([a, b], "success_rate", last_rows=2)
    assert list(rates) == [0, 1, 2]
    assert rates[0] == pytest.approx([0.4, 0.3]) and rates[1] == pytest.approx([0.6, 0.9])  # the NaN row is skipped
    assert rates[2][0] == pytest.approx(0.9) and np.isnan(rates[2][1])
    successes = stage_end_values([a, b], "successes")
    assert successes[0] == [4.0, 3.0] and successes[1] == [9.0, 8.0] and successes[2][0] == 14.0
    stages = curves_summary({"IQN": [a, b]})["IQN"]["stages"]
    assert stages[1]["successes"]["mean"] == pytest.approx(8.5) and stages[1]["successes"]["std"] == pytest.approx(0.5**0.5)
    assert stages[2]["successes"]["mean"] == 14.0  # over the runs that reached the stage
    with pytest.raises(ValueError, match="unknown curve metric 'eval_tsr'"):
        stage_end_values([a], "eval_tsr")


def test_evaluation_curves_plot_and_summary(tmp_path):
    curves = {"IQN": [curve(tmp_path / f"c{i}.csv", [1.0, 2.0, 3.0], [0, i, 2 * i]) for i in (1, 2)]}
    evals = {"IQN": [evaluations(tmp_path / f"e{i}.csv", [-10.0 * i, -5.0 * i, -1.0 * i]) for i in (1, 2)]}
    stats = curve_statistics(evals["IQN"], "eval_mean_return", n_points=3, smooth=1)
    np.testing.assert_allclose(stats["mean"], [-15, -7.5, -1.5])
    out = plot_learning_curves(curves, tmp_path / "fig.png", metrics=("eval_mean_return", "successes"), eval_groups=evals)
    assert out.is_file() and out.stat().st_size > 1000
    summary = curves_summary(curves, evals)["IQN"]
    assert summary["n_runs"] == 2 and summary["successes"]["runs"] == [2.0, 4.0]
    assert summary["eval_mean_return"]["mean"] == pytest.approx(np.mean([np.mean([-10, -5, -1]), np.mean([-20, -10, -2])]))
    assert summary["eval_tsr"] == {"mean": 0.0, "std": 0.0, "runs": [0.0, 0.0]}
    assert "eval_mean_return" not in curves_summary(curves)["IQN"]


def test_bad_requests_name_the_problem(tmp_path):
    a = curve(tmp_path / "a.csv", [1.0, 2.0], [0, 1])
    with pytest.raises(ValueError, match="unknown curve metric 'reward'"):
        curve_statistics([a], "reward")
    with pytest.raises(ValueError, match="no curve files"):
        curve_statistics([], "successes")
    with pytest.raises(ValueError, match="needs eval_groups"):
        plot_learning_curves({"IQN": [a]}, tmp_path / "f.png", metrics=("eval_tsr",))
    with pytest.raises(ValueError, match="not an evaluation file"):
        curve_statistics([a], "eval_tsr")
    short = curve(tmp_path / "s.csv", [1.0], [0])
    with pytest.raises(ValueError, match="fewer than two rows"):
        curve_statistics([short], "successes")


def test_step_axis_labels():
    assert [_steps_label(x) for x in (0, 500, 200_000, 1_000_000, 1_200_000)] == ["0", "500", "200k", "1M", "1.2M"]
