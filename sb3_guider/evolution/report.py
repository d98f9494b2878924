"""The report of a search: fitness per generation (JSON and a plot), the best's lineage, the discarded share and
the best program as a ``.py`` file that :func:`~sb3_guider.evolution.risk.load_validated` deploys."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from sb3_guider.evolution.ga import EvolutionResult

BEST_FILE = "best_risk_alpha.py"


def write_report(result: EvolutionResult, out: str | os.PathLike[str]) -> dict[str, Any]:
    """
    Write ``report.json``, ``fitness.png`` and ``best_risk_alpha.py`` into ``out``.

    :param result: A finished search.
    :param out: Directory.
    :return: The content of ``report.json``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    best = result.best
    report = {
        "best": {"id": best.id, "fitness": best.fitness, "metrics": best.metrics, "file": BEST_FILE},
        "fitness_per_generation": result.fitness_per_generation(),
        "discarded_share": result.discarded_share(),
        "discarded": sum(len(g.discarded) for g in result.generations),
        "operator_failures": sum(len(g.failures) for g in result.generations),
        "lineage": result.lineage(),
        "config": result.config.to_dict(),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    header = f"# Evolved by `guider evolve`: individual {best.id}, fitness {best.fitness!r}, metrics {best.metrics}.\n"
    # Comments only: the file stays a program the validation gate accepts.
    (out / BEST_FILE).write_text(header + best.source)
    _plot(result, out / "fitness.png")
    return report


def _plot(result: EvolutionResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result.fitness_per_generation()
    generations = list(range(len(rows)))
    figure, axis = plt.subplots(figsize=(5, 3.2))
    axis.plot(generations, [r["best"] for r in rows], marker="o", label="best")
    axis.plot(generations, [r["mean"] for r in rows], marker=".", label="mean")
    axis.set_xlabel("generation")
    axis.set_ylabel("fitness")
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
