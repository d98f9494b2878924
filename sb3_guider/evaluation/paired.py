"""Paired differences between the rows of an evaluation, with bootstrap confidence intervals.

Every method of a run plays the identical scenarios (same condition, same trial, same seed), so two rows can be
compared episode by episode, which removes the scenario-to-scenario noise that the means ± SD of Table 3 carry. An
episode of a row with training seeds pairs with the episode of the other row with the same (seed, condition, trial);
a row without seeds (IAPF, RVO) pairs with every seed of the other. Per episode, TSR is 1 when every robot arrived
and CR is the share of its robots that collided; the interval is the 95 % percentile bootstrap over the pairs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from sb3_guider.evaluation.metrics import EpisodeRecord
from sb3_guider.evaluation.results import EvaluationResults

#: The row the other rows are compared with when it is in the run.
DEFAULT_REFERENCE = "GUIDER"


def paired_bootstrap(a: npt.ArrayLike, b: npt.ArrayLike, n_boot: int = 10_000, seed: int = 0) -> dict[str, float]:
    """
    Mean of ``a - b`` over paired episodes and its 95 % percentile-bootstrap interval.

    :param a: Per-episode values of one method.
    :param b: Of the other, on the same episodes.
    :param n_boot: Bootstrap resamples.
    :param seed: Seed of the resampling.
    :return: ``mean``, ``low``, ``high``, ``se`` (of the mean difference) and ``n``.
    :raises ValueError: the vectors differ in length or hold fewer than 2 pairs.
    """
    diff = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    if diff.ndim != 1 or len(diff) < 2:
        raise ValueError("give two equally long vectors of at least 2 paired episodes")
    rng = np.random.default_rng(seed)
    chunk = max(1, 2_000_000 // len(diff))  # resamples per draw: ~16 MB of indices at a time for any table size
    means = np.concatenate(
        [diff[rng.integers(0, len(diff), size=(min(chunk, n_boot - done), len(diff)))].mean(axis=1)
         for done in range(0, n_boot, chunk)]
    )  # (n_boot,)  # fmt: skip
    low, high = np.percentile(means, [2.5, 97.5])
    return {
        "mean": float(diff.mean()),
        "low": float(low),
        "high": float(high),
        "se": float(diff.std(ddof=1) / math.sqrt(len(diff))),
        "n": float(len(diff)),
    }


def _outcomes(episodes: Sequence[EpisodeRecord]) -> dict[tuple[Any, str, int], tuple[float, float]]:
    """(seed, condition, trial) -> (team success, share collided)."""
    return {(e.method_seed, e.condition, e.trial): (float(all(e.success)), float(np.mean(e.collided))) for e in episodes}


def _pairs(
    reference: dict[tuple[Any, str, int], tuple[float, float]], other: dict[tuple[Any, str, int], tuple[float, float]]
) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """The episodes of two rows on the same scenarios, in a fixed order."""
    seedless_reference = all(key[0] is None for key in reference)
    seedless_other = all(key[0] is None for key in other)
    if seedless_reference or seedless_other:  # one row for every seed of the other
        by_scenario = {key[1:]: value for key, value in (reference if seedless_reference else other).items()}
        seeded = other if seedless_reference else reference
        pairs = [
            (by_scenario[key[1:]], value) if seedless_reference else (value, by_scenario[key[1:]])
            for key, value in sorted(seeded.items(), key=str)
            if key[1:] in by_scenario
        ]
        return pairs
    return [(reference[key], other[key]) for key in sorted(set(reference) & set(other), key=str)]


def paired_differences(
    results: EvaluationResults,
    reference: str = DEFAULT_REFERENCE,
    labels: Sequence[str] | None = None,
    condition: str | None = None,
    n_boot: int = 10_000,
    seed: int = 0,
) -> dict[str, dict[str, Any]]:
    """
    ``reference`` minus every other row, paired on identical scenarios: TSR and CR per episode with bootstrap CIs.

    :param results: The run.
    :param reference: The row the others are compared with.
    :param labels: The rows to compare (default: every other row of the run).
    :param condition: A condition name, or ``None`` for every episode of the protocol.
    :param n_boot: Bootstrap resamples.
    :param seed: Seed of the resampling.
    :return: ``{label: {"tsr": ci, "cr": ci, "pairs": n}}`` with each ``ci`` from :func:`paired_bootstrap`, in the
        run's row order; rows with fewer than 2 shared scenarios are left out.
    :raises ValueError: ``reference`` or one of ``labels`` is not a row of the run.
    """
    known = results.labels
    unknown = [label for label in [reference, *(labels or [])] if label not in known]
    if unknown:
        raise ValueError(f"no row {unknown[0]!r} in this evaluation; its rows are {known}")

    def outcomes(label: str) -> dict[tuple[Any, str, int], tuple[float, float]]:
        episodes = [e for e in results.episodes if e.label == label and condition in (None, e.condition)]
        return _outcomes(episodes)

    base = outcomes(reference)
    compared: dict[str, dict[str, Any]] = {}
    for label in labels or [label for label in known if label != reference]:
        pairs = _pairs(base, outcomes(label))
        if len(pairs) < 2:
            continue
        ours = np.asarray([p[0] for p in pairs])  # (n, 2): team success, share collided
        theirs = np.asarray([p[1] for p in pairs])
        compared[label] = {
            "tsr": paired_bootstrap(ours[:, 0], theirs[:, 0], n_boot, seed),
            "cr": paired_bootstrap(ours[:, 1], theirs[:, 1], n_boot, seed),
            "pairs": len(pairs),
        }
    return compared


def markdown_paired(results: EvaluationResults, reference: str = DEFAULT_REFERENCE) -> str:
    """
    The paired differences of :func:`paired_differences` over the whole protocol as a Markdown table (pp).

    :param results: The run.
    :param reference: The row the others are compared with.
    """

    def cell(ci: dict[str, float]) -> str:
        return f"{100 * ci['mean']:+.2f} [{100 * ci['low']:+.2f}, {100 * ci['high']:+.2f}]"

    lines = [
        f"{reference} minus each row on the same scenarios (seed, condition, trial; a row without training seeds pairs "
        "with every seed), percentage points, mean [95 % bootstrap CI]:\n",
        f"| {reference} minus | pairs | TSR (pp) | CR (pp) |",
        "|---|---|---|---|",
    ]
    for label, row in paired_differences(results, reference).items():
        lines.append(f"| {label} | {row['pairs']} | {cell(row['tsr'])} | {cell(row['cr'])} |")
    return "\n".join(lines) + "\n"
