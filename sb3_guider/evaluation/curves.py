"""
Learning curves of training runs: mean and spread over seeds, GUIDER Fig. 4/6.

Two sources per run: ``guider train``'s ``curve.csv`` (the training robot episodes, :data:`CURVE_METRICS`) and, with
``--eval-every``, its ``evaluations.csv`` (deterministic evaluations on fixed validation scenarios,
:data:`EVAL_METRICS`, written by :class:`~sb3_guider.evaluation.GuiderEvalCallback`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_guider.common.callbacks import read_curve

#: Curve columns that can be plotted, with their axis labels.
CURVE_METRICS = {
    "mean_reward": "mean episode reward (robot)",
    "success_rate": "success rate (robot episodes)",
    "collision_rate": "collision rate (robot episodes)",
    "successes": "cumulative successes",
}
#: Evaluation metrics (``evaluations.csv``): name -> (column, axis label).
EVAL_METRICS = {
    "eval_mean_return": ("mean_return", "mean evaluation reward (robot)"),
    "eval_tsr": ("tsr", "evaluation TSR"),
    "eval_isr": ("isr", "evaluation ISR"),
    "eval_cr": ("cr", "evaluation collision rate"),
}


def _read_series(path: str | os.PathLike[str], metric: str) -> tuple[np.ndarray, np.ndarray]:
    """Joint steps and values of one metric of one run (``curve.csv`` or, for eval metrics, ``evaluations.csv``)."""
    from sb3_guider.evaluation.callback import read_evaluations  # the callback imports the harness, heavier

    if metric in EVAL_METRICS:
        rows, column = read_evaluations(path), EVAL_METRICS[metric][0]
    elif metric in CURVE_METRICS:
        rows, column = read_curve(path), metric
    else:
        raise ValueError(f"unknown curve metric {metric!r}; choose from {sorted(CURVE_METRICS) + sorted(EVAL_METRICS)}")
    if len(rows) < 2:
        raise ValueError(f"{path}: fewer than two rows, nothing to plot")
    # (rows,) each; NaN where no episode finished in the window
    return np.array([r["joint_steps"] for r in rows]), np.array([r[column] for r in rows])


def curve_statistics(
    paths: Sequence[str | os.PathLike[str]], metric: str, n_points: int = 60, smooth: int = 5
) -> dict[str, np.ndarray]:
    """
    Mean and standard deviation over runs (seeds) of one curve metric on a common joint-step grid.

    Each run is first smoothed with a trailing moving average of ``smooth`` rows (windowed rates are noisy), then
    interpolated linearly onto ``n_points`` joint world steps up to the shortest run's last step.

    :param paths: ``curve.csv`` files (``evaluations.csv`` for a key of :data:`EVAL_METRICS`), one per seed.
    :param metric: A key of :data:`CURVE_METRICS` or :data:`EVAL_METRICS`.
    :param n_points: Grid size.
    :param smooth: Moving-average window in rows (1: none; not applied to the cumulative ``successes``).
    :return: ``{"joint_steps": (n_points,), "mean": (n_points,), "std": (n_points,), "n_runs": ()}``.
    """
    if not paths:
        raise ValueError("no curve files given")
    runs = []
    for path in paths:
        x, y = _read_series(path, metric)
        y = _nan_fill(y)
        if smooth > 1 and metric != "successes":
            kernel = np.ones(smooth)
            y = np.convolve(y, kernel, mode="full")[: len(y)] / np.convolve(np.ones_like(y), kernel, mode="full")[: len(y)]
        runs.append((x, y))
    stop = min(x[-1] for x, _ in runs)
    grid = np.linspace(min(x[0] for x, _ in runs), stop, n_points)  # (n_points,)
    values = np.stack([np.interp(grid, x, y) for x, y in runs])  # (runs, n_points)
    return {"joint_steps": grid, "mean": values.mean(axis=0), "std": values.std(axis=0), "n_runs": np.array(len(runs))}


def _nan_fill(y: np.ndarray) -> np.ndarray:
    """Carry the last finite value forward (and the first one backward) over windows without finished episodes."""
    finite = np.isfinite(y)
    if not finite.any():
        return np.zeros_like(y)
    idx = np.where(finite, np.arange(len(y)), 0)
    np.maximum.accumulate(idx, out=idx)
    filled = y[idx]
    filled[: np.argmax(finite)] = y[np.argmax(finite)]
    return filled


def final_values(paths: Sequence[str | os.PathLike[str]], metric: str, last_rows: int = 10) -> list[float]:
    """Per run: the mean of ``metric`` over its last ``last_rows`` rows (the last row for cumulative ``successes``)."""
    out = []
    for path in paths:
        _, y = _read_series(path, metric)
        tail = y[-1:] if metric == "successes" else y[-last_rows:]
        values = [value for value in tail if np.isfinite(value)]
        out.append(float(np.mean(values)) if values else float("nan"))
    return out


def stage_end_values(paths: Sequence[str | os.PathLike[str]], metric: str, last_rows: int = 10) -> dict[int, list[float]]:
    """
    Per curriculum stage, per run: :func:`final_values` of the stage's own rows (the rows whose ``stage`` column is
    that stage), so the state of training when each stage ends.

    :param paths: ``curve.csv`` files, one per seed.
    :param metric: A key of :data:`CURVE_METRICS`.
    :param last_rows: Rows averaged at the end of each stage (the last row for the cumulative ``successes``).
    :return: Stage -> one value per run (NaN for a run that has not reached the stage), stages in order.
    """
    if metric not in CURVE_METRICS:
        raise ValueError(f"unknown curve metric {metric!r}; choose from {sorted(CURVE_METRICS)}")
    per_run = []
    for path in paths:
        stages: dict[int, list[float]] = {}
        for row in read_curve(path):
            stages.setdefault(int(row["stage"]), []).append(row[metric])
        per_run.append(stages)
    out: dict[int, list[float]] = {}
    for stage in sorted({stage for stages in per_run for stage in stages}):
        values = []
        for stages in per_run:
            column = stages.get(stage, [])
            tail = [v for v in (column[-1:] if metric == "successes" else column[-last_rows:]) if np.isfinite(v)]
            values.append(float(np.mean(tail)) if tail else float("nan"))
        out[stage] = values
    return out


def stage_starts(path: str | os.PathLike[str]) -> list[int]:
    """Joint world steps of the first row of each curriculum stage of one ``curve.csv`` (for the dashed lines)."""
    starts, previous = [], None
    for row in read_curve(path):
        if row["stage"] != previous:
            starts.append(int(row["joint_steps"]))
            previous = row["stage"]
    return starts


def plot_learning_curves(
    groups: Mapping[str, Sequence[str | os.PathLike[str]]],
    path: str | os.PathLike[str],
    metrics: Sequence[str] = ("mean_reward", "successes", "collision_rate"),
    stage_starts: Sequence[int] = (),
    title: str | None = None,
    eval_groups: Mapping[str, Sequence[str | os.PathLike[str]]] | None = None,
) -> Path:
    """
    GUIDER Fig. 4 / Fig. 6 style figure: one panel per metric, one line per group (mean over its seeds) with a
    ±1 SD band, dashed lines where curriculum stages begin.

    :param groups: Label -> ``curve.csv`` files (one per seed), e.g. ``{"IQN": [...], "PGM-IQN": [...]}``.
    :param path: Output image.
    :param metrics: Keys of :data:`CURVE_METRICS` and :data:`EVAL_METRICS`.
    :param stage_starts: Joint world steps where a curriculum stage begins (the first, 0, is not drawn).
    :param title: Figure title.
    :param eval_groups: Label -> ``evaluations.csv`` files, for the :data:`EVAL_METRICS` panels.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    fig, axes = plt.subplots(1, len(metrics), figsize=(4.8 * len(metrics), 3.6), squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=True):
        sources = groups
        if metric in EVAL_METRICS:
            if not eval_groups:
                raise ValueError(f"metric {metric!r} needs eval_groups (evaluations.csv files)")
            sources = eval_groups
        for label, paths in sources.items():
            stats = curve_statistics(paths, metric)
            (line,) = ax.plot(stats["joint_steps"], stats["mean"], label=f"{label} (n={int(stats['n_runs'])})")
            low, high = stats["mean"] - stats["std"], stats["mean"] + stats["std"]
            ax.fill_between(stats["joint_steps"], low, high, color=line.get_color(), alpha=0.2)
        for start in stage_starts:
            if start > 0:
                ax.axvline(start, color="grey", linestyle="--", linewidth=0.8)
        ax.set_xlabel("joint world steps")
        ax.xaxis.set_major_formatter(FuncFormatter(_steps_label))
        ax.set_ylabel(EVAL_METRICS[metric][1] if metric in EVAL_METRICS else CURVE_METRICS[metric])
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def _steps_label(x: float, _: Any = None) -> str:
    """Axis label of a step count: 800k, 1.2M."""
    if abs(x) >= 1_000_000:
        return f"{x / 1_000_000:g}M"
    return f"{x / 1000:g}k" if abs(x) >= 1000 else f"{x:g}"


def curves_summary(
    groups: Mapping[str, Sequence[str | os.PathLike[str]]],
    eval_groups: Mapping[str, Sequence[str | os.PathLike[str]]] | None = None,
) -> dict[str, Any]:
    """
    Per group: final mean reward, success and collision rate, cumulative successes (mean, SD and per seed), the same
    at the end of every curriculum stage (``"stages"``: stage -> metric -> statistics, see :func:`stage_end_values`)
    and, for the groups in ``eval_groups``, the final evaluation metrics (mean of the last 10 evaluations of each run).
    """
    curve_metrics = ("mean_reward", "success_rate", "collision_rate", "successes")
    summary: dict[str, Any] = {}
    for label, paths in groups.items():
        entry: dict[str, Any] = {}
        sources = [(metric, paths) for metric in curve_metrics]
        if eval_groups and eval_groups.get(label):
            sources += [(metric, eval_groups[label]) for metric in EVAL_METRICS]
        for metric, files in sources:
            entry[metric] = _statistics(final_values(files, metric))
        stages: dict[int, dict[str, Any]] = {}
        for metric in curve_metrics:
            for stage, values in stage_end_values(paths, metric).items():
                stages.setdefault(stage, {})[metric] = _statistics(values)
        summary[label] = {"n_runs": len(paths), **entry, "stages": stages}
    return summary


def _statistics(values: list[float]) -> dict[str, Any]:
    """
    Mean and sample SD (``ddof=1``, 0 for one run; as Table 3's :func:`~sb3_guider.evaluation.metrics.summarise`) over
    runs (runs without a value, NaN, left out), and the values.
    """
    finite = [v for v in values if np.isfinite(v)]
    if not finite:
        return {"mean": float("nan"), "std": float("nan"), "runs": values}
    std = float(np.std(finite, ddof=1)) if len(finite) > 1 else 0.0
    return {"mean": float(np.mean(finite)), "std": std, "runs": values}
