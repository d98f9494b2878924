"""Reports of a run: CSV/JSON files, Markdown tables in the format of the paper's Table 3, Figure-5, -7 and -8
style plots. Plots use matplotlib's Agg canvas on a ``Figure`` (no pyplot state).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from sb3_guider.evaluation.methods import MethodSpec
from sb3_guider.evaluation.metrics import HIGHER_IS_BETTER, METRICS, PERCENT_METRICS, Summary
from sb3_guider.evaluation.paired import DEFAULT_REFERENCE, markdown_paired
from sb3_guider.evaluation.paper import FIG8_METHODS
from sb3_guider.evaluation.protocol import Protocol
from sb3_guider.evaluation.results import EvaluationResults
from sb3_guider.evaluation.runner import make_world, run_episode

#: Column headers of the tables, with the better direction.
HEADERS: dict[str, str] = {
    "tsr": "TSR ↑",
    "isr": "ISR ↑",
    "cr": "CR ↓",
    "act": "ACT(s) ↓",
    "ec": "EC ↓",
    "time_ms": "Time(ms) ↓",
    "timeout": "Timeout ↓",
    "path": "Path(m) ↓",
}
_DECIMALS = {"tsr": 2, "isr": 2, "cr": 2, "timeout": 2, "act": 2, "ec": 2, "path": 2, "time_ms": 3}


def _scaled(metric: str, value: float) -> float:
    return 100.0 * value if metric in PERCENT_METRICS else value


def format_summary(metric: str, summary: Summary) -> str:
    """
    A table cell: ``72.20%`` (percentages like the paper), ``28.53``, or ``72.20 ± 1.30%`` across several seeds.

    :param metric: Metric name.
    :param summary: Its value across instances.
    """
    if summary.n == 0 or not math.isfinite(summary.mean):
        return "–"
    digits = _DECIMALS[metric]
    unit = "%" if metric in PERCENT_METRICS else ""
    mean = f"{_scaled(metric, summary.mean):.{digits}f}"
    if summary.n > 1:
        return f"{mean} ± {_scaled(metric, summary.sd):.{digits}f}{unit}"
    return f"{mean}{unit}"


def _ranks(metric: str, summaries: Sequence[Summary]) -> list[int]:
    """
    0 best, 1 second, 2 unmarked. Ranked on the displayed (rounded) means, so methods that look tied share a mark.
    A mark must single something out: no best when every method ties, and no second when the methods after the
    best all tie (``80 %, 0 %, 0 %``: the two 0 % are the worst, not "second best").
    """
    digits = _DECIMALS[metric]
    shown = [round(_scaled(metric, s.mean), digits) if s.n and math.isfinite(s.mean) else None for s in summaries]
    distinct = sorted({v for v in shown if v is not None}, reverse=HIGHER_IS_BETTER[metric])
    ranks = [2 if v is None else min(distinct.index(v), 2) for v in shown]
    if len(distinct) == 1 and shown.count(distinct[0]) > 1:
        return [2] * len(shown)  # all tied: nothing stands out
    if len(distinct) == 2 and shown.count(distinct[1]) > 1:
        ranks = [2 if r == 1 else r for r in ranks]  # the rest all tie: they are the worst, not second
    return ranks


def markdown_table(results: EvaluationResults, condition: str | None = None, metrics: Sequence[str] = METRICS) -> str:
    """
    A Markdown table in the format of the paper's Table 3: one row per method, **bold** best and <u>underlined</u>
    second per column (direction-aware; only with two methods or more).

    :param results: The run.
    :param condition: A condition name, or ``None`` for the whole protocol (pooled over every episode).
    :param metrics: Columns, in order.
    """
    labels = results.labels
    summaries = {label: results.summary(label, condition) for label in labels}
    ranks = {m: _ranks(m, [summaries[label][m] for label in labels]) for m in metrics}
    lines = ["| Method | " + " | ".join(HEADERS[m] for m in metrics) + " |", "|---" * (len(metrics) + 1) + "|"]
    for i, label in enumerate(labels):
        cells = []
        for metric in metrics:
            cell = format_summary(metric, summaries[label][metric])
            if len(labels) > 1 and ranks[metric][i] == 0:
                cell = f"**{cell}**"
            elif len(labels) > 2 and ranks[metric][i] == 1:
                cell = f"<u>{cell}</u>"
            cells.append(cell)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def markdown_report(results: EvaluationResults, paired_reference: str | None = DEFAULT_REFERENCE) -> str:
    """
    The overall table, the paired differences of ``paired_reference`` against every other row (when it is a row of
    the run, :func:`~sb3_guider.evaluation.paired.markdown_paired`) and one table per condition.

    :param results: The run.
    :param paired_reference: The row the paired differences are taken from, or ``None`` for none.
    """
    protocol = results.protocol
    trials = sorted({c.trials for c in protocol.conditions})
    parts = [
        f"# Evaluation: {protocol.name} ({protocol.world})\n",
        f"{len(protocol.conditions)} conditions, {'/'.join(map(str, trials))} trials each; "
        "mean ± SD across training seeds where a method has several. ACT, EC and path over robots that reached "
        "their goal; Time per robot decision, single thread.\n",
    ]
    if not results.complete:
        parts.append("**Incomplete run**: some units have not finished; rerun with the same arguments to resume.\n")
    parts += ["## All conditions\n", markdown_table(results)]
    if paired_reference in results.labels and len(results.labels) > 1:
        parts += [f"## Paired differences: {paired_reference} minus each row\n", markdown_paired(results, paired_reference)]
    for condition in protocol.conditions:
        parts += [f"## {condition.name}\n", markdown_table(results, condition.name)]
    return "\n".join(parts)


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def write_tables(
    results: EvaluationResults, out: str | os.PathLike[str], paired_reference: str | None = DEFAULT_REFERENCE
) -> dict[str, Path]:
    """
    Write ``episodes.csv``, ``conditions.csv``, ``results.json`` and ``table.md`` under ``out``.

    :param results: The run.
    :param out: Directory.
    :param paired_reference: The row whose paired differences with the others ``table.md`` shows (if in the run).
    :return: The written paths by kind.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / n for k, n in [("episodes", "episodes.csv"), ("conditions", "conditions.csv"),
                                      ("json", "results.json"), ("markdown", "table.md")]}  # fmt: skip
    episode_fields = ["label", "method_seed", "condition", "trial", "scenario_seed", "steps", "robots", "team_success",
                      "reached", "collided", "timeout", "mean_time", "mean_energy", "mean_return", "time_ms"]  # fmt: skip
    with paths["episodes"].open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=episode_fields)
        writer.writeheader()
        for e in results.episodes:
            success = np.asarray(e.success, dtype=bool)
            writer.writerow(
                {
                    "label": e.label,
                    "method_seed": "" if e.method_seed is None else e.method_seed,
                    "condition": e.condition,
                    "trial": e.trial,
                    "scenario_seed": e.scenario_seed,
                    "steps": e.steps,
                    "robots": e.robots,
                    "team_success": int(success.all()),
                    "reached": int(success.sum()),
                    "collided": int(sum(e.collided)),
                    "timeout": int(sum(e.timeout)),
                    "mean_time": float(np.asarray(e.times)[success].mean()) if success.any() else "",
                    "mean_energy": float(np.asarray(e.energies)[success].mean()) if success.any() else "",
                    "mean_return": e.mean_return,
                    "time_ms": 1000.0 * e.predict_seconds / e.decisions if e.decisions else "",
                }
            )
    rows = results.condition_rows()
    with paths["conditions"].open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    payload: dict[str, Any] = {
        "protocol": results.protocol.name,
        "world": results.protocol.world,
        "complete": results.complete,
        "methods": [s.to_dict() for s in results.specs],
        "conditions": [{k: _finite(v) if isinstance(v, float) else v for k, v in row.items()} for row in rows],
        "episodes": [e.to_dict() for e in results.episodes],
    }
    paths["json"].write_text(json.dumps(payload, indent=1))
    paths["markdown"].write_text(markdown_report(results, paired_reference))
    return paths


def plot_metrics_vs_robots(
    results: EvaluationResults,
    path: str | os.PathLike[str],
    metrics: Sequence[str] = ("tsr", "cr", "act"),
    labels: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """
    Figure-5 style plot: each metric against the number of robots, one line per method (± SD across seeds).

    :param results: The run.
    :param path: PNG file to write.
    :param metrics: Panels, left to right.
    :param labels: Methods to draw, in this order (default: all of the run's).
    :param title: Figure title (default: the protocol's name and world).
    """
    labels = list(results.labels if labels is None else labels)
    unknown = sorted(set(labels) - set(results.labels))
    if unknown or not labels:
        raise ValueError(f"labels {unknown or labels} are not methods of this run ({results.labels})")
    conditions = sorted(results.protocol.conditions, key=lambda c: c.robots)
    fig = Figure(figsize=(4.2 * len(metrics), 3.6), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(metrics), squeeze=False)[0]
    robots = [c.robots for c in conditions]
    for ax, metric in zip(axes, metrics, strict=True):
        scale = 100.0 if metric in PERCENT_METRICS else 1.0
        missing = []
        for index, label in enumerate(labels):
            summaries = [results.summary(label, c.name)[metric] for c in conditions]
            finite = [(x, s) for x, s in zip(robots, summaries, strict=True) if s.n and math.isfinite(s.mean)]
            if not finite:  # e.g. ACT of a method none of whose robots arrived: no point to draw
                missing.append(label)
                continue
            ax.errorbar(
                [x for x, _ in finite],
                [scale * s.mean for _, s in finite],
                yerr=[scale * s.sd if s.n > 1 and math.isfinite(s.sd) else 0.0 for _, s in finite],
                marker="o",
                capsize=3,
                label=label,
                color=f"C{index % 10}",  # one colour per method in every panel, drawn or not
            )
        if missing:
            what = "no robot arrived" if metric in ("act", "ec", "path") else "no value"
            ax.text(0.02, 0.02, f"{what}: {', '.join(missing)}", transform=ax.transAxes, fontsize=7, va="bottom")
        if len(missing) == len(labels):
            ax.set_yticks([])
        ax.set_xticks(sorted(set(robots)))
        ax.set_xlim(min(robots) - 0.5, max(robots) + 0.5)
        ax.set_xlabel("number of robots")
        ax.set_ylabel(HEADERS[metric].split(" ")[0] + (" (%)" if metric in PERCENT_METRICS else ""))
        ax.grid(alpha=0.3)
    handles = [(ax, ax.get_legend_handles_labels()[0]) for ax in axes]
    ax, found = max(handles, key=lambda pair: len(pair[1]))
    if found:
        ax.legend(fontsize=8)
    fig.suptitle(title or f"{results.protocol.name} ({results.protocol.world})")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def plot_trajectories(
    methods: Sequence[MethodSpec],
    protocol: Protocol,
    condition: str,
    trial: int,
    path: str | os.PathLike[str],
    size_inches: float = 4.0,
) -> Path:
    """
    Figure-7 style panel: one scenario (a condition and a trial), one column per method, trajectories drawn with
    :func:`guider_envs.rendering.render_world` after the episode.

    :param methods: One instance per column (e.g. the first seed of each label).
    :param protocol: The protocol.
    :param condition: Condition name.
    :param trial: Trial index in the condition (seed ``seed_start + trial``).
    :param path: PNG file to write.
    :param size_inches: Size of one panel.
    """
    from guider_envs.rendering import render_world

    chosen = protocol.condition(condition)
    if not 0 <= trial < chosen.seed_stop - chosen.seed_start:
        raise ValueError(f"trial {trial} is outside the seed range of condition {condition!r}")
    seed = chosen.seed_start + trial
    fig = Figure(figsize=(size_inches * len(methods), size_inches + 0.4), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(methods), squeeze=False)[0]
    for ax, spec in zip(axes, methods, strict=True):
        world = make_world(protocol.world, protocol.rewards, chosen, record_trajectories=True)
        run_episode(world, spec.build(), seed=seed)
        success = world.reached[0] & ~world.collided[0]
        ax.imshow(render_world(world, 0, size_inches=size_inches, dpi=100))
        ax.set_axis_off()
        ax.set_title(
            f"{spec.display}: {int(success.sum())}/{world.n_robots} reached, {int(world.collided[0].sum())} collided",
            fontsize=9,
        )
    fig.suptitle(f"{protocol.name}, {condition}, trial {trial} (seed {seed})")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


#: The order of the methods in the figures (the paper's: baselines, RL methods, ablations, GUIDER), by label.
FIGURE_ORDER = ("IAPF", "RVO", "IQN", "IEQN", "ART-IQN", "Ada-IQN", "GUIDER (w/o RA)", "GUIDER-Ada", "GUIDER-ART", "GUIDER")


def _matching(wanted: Sequence[str], labels: Sequence[str]) -> list[str]:
    """The run's labels that match ``wanted`` case-insensitively (``iapf`` is IAPF), in ``wanted``'s order."""
    by_key = {label.casefold(): label for label in labels}
    return [by_key[w.casefold()] for w in wanted if w.casefold() in by_key]


def figure_order(labels: Sequence[str]) -> list[str]:
    """Every label of a run, the paper's methods first in :data:`FIGURE_ORDER` (any case), then the others."""
    known = _matching(FIGURE_ORDER, labels)
    return known + [label for label in labels if label not in known]


def write_report(
    results: EvaluationResults,
    out: str | os.PathLike[str],
    trajectories: tuple[str, int] | None = None,
    paired_reference: str | None = DEFAULT_REFERENCE,
) -> dict[str, Path]:
    """
    Everything under ``out``: tables (:func:`write_tables`), ``fig5_metrics.png`` (every method of the run, in
    :func:`figure_order`), ``fig8_ablation_tsr.png`` (TSR of the paper's Fig. 8 ablation, when the
    run has at least two of its methods) and, if asked, ``fig7_trajectories.png``.

    :param results: The run.
    :param out: Directory.
    :param trajectories: ``(condition, trial)`` of the Figure-7 scenario, or ``None`` to skip it.
    :param paired_reference: The row whose paired differences with the others ``table.md`` shows (if in the run).
    """
    paths = write_tables(results, out, paired_reference)
    if results.episodes:
        paths["fig5"] = plot_metrics_vs_robots(results, Path(out) / "fig5_metrics.png", labels=figure_order(results.labels))
        ablation = _matching(FIG8_METHODS, results.labels)
        if len(ablation) >= 2:
            title = f"{results.protocol.name}: component-wise ablation (Fig. 8 style)"
            path = Path(out) / "fig8_ablation_tsr.png"
            paths["fig8"] = plot_metrics_vs_robots(results, path, metrics=("tsr",), labels=ablation, title=title)
    if trajectories is not None:
        first = [next(s for s in results.specs if s.display == label) for label in results.labels]
        paths["fig7"] = plot_trajectories(first, results.protocol, *trajectories, Path(out) / "fig7_trajectories.png")
    return paths
