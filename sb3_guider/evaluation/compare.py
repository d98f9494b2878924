"""The evolved risk function against the hand-made rules, on the same fitness scenarios (GUIDER Table 2 style).

:func:`compare_risk_functions` scores the evolved program, Ada-IQN's distance rule and constant CVaR levels with the
same :class:`~sb3_guider.evaluation.fitness.DeploymentFitness` (one checkpoint, identical scenarios), and reports the
evolved function's α in hand-made "predicted collision", "high-risk" and "nominal" situations and its per-call time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

from guider_envs.observation import ObstacleView, RobotView, Situation
from sb3_guider.evaluation.fitness import DeploymentFitness
from sb3_guider.evolution.risk import FunctionRisk, load_validated

#: Ada-IQN's rule (Lin et al.): CVaR level proportional to the clearance below 10 m.
ADA_PROGRAM = "def risk_alpha(s):\n    d = s.min_clearance\n    return 1.0 if d >= 10.0 else max(0.001, d / 10.0)\n"
CONSTANT_ALPHAS = (0.25, 0.5, 1.0)


def constant_program(alpha: float) -> str:
    """A program that always returns ``alpha``."""
    return f"def risk_alpha(s):\n    return {float(alpha)}\n"


def table2_situations() -> dict[str, Situation]:
    """Hand-made situations in the robot frame (metres, m/s): the rows of a Table-2 style summary."""

    def robot(x: float, y: float, vx: float, vy: float) -> RobotView:
        d = (x * x + y * y) ** 0.5
        return RobotView(x, y, vx, vy, d, d - 1.6)  # clearance: centre distance minus both radii

    def obstacle(x: float, y: float) -> ObstacleView:
        d = (x * x + y * y) ** 0.5
        return ObstacleView(x, y, 1.0, d, d - 1.8)

    base = {"goal_x": 30.0, "goal_y": 0.0, "goal_distance": 30.0, "vx": 1.5, "vy": 0.0, "speed": 1.5}
    return {
        "predicted collision (robot head-on 3 m ahead)": Situation(**base, obstacles=(), robots=(robot(3.0, 0.0, -1.5, 0.0),)),
        "high risk (obstacle 2.5 m ahead)": Situation(**base, obstacles=(obstacle(2.5, 0.3),), robots=()),
        "high risk (robot crossing 6 m ahead)": Situation(**base, obstacles=(), robots=(robot(6.0, 2.0, 0.0, -1.2),)),
        "nominal (nothing within 12 m)": Situation(**base, obstacles=(obstacle(12.0, 8.0),), robots=()),
        "nominal (open water)": Situation(**base, obstacles=(), robots=()),
    }


def situation_alphas(program: FunctionRisk, uncertainty: float = 0.0) -> dict[str, float]:
    """
    The program's α in each of :func:`table2_situations`.

    A program that reads the rich fields gets the situations' :class:`~sb3_guider.evolution.restricted.RichSituation`
    views (time to contact and the current from the geometry; ``uncertainty`` and ``quantile_spread`` as given,
    since hand-made situations have no network).

    :param program: A validated ``risk_alpha`` program (:func:`~sb3_guider.evolution.load_validated`).
    :param uncertainty: ``U(s)`` (and spread) given to rich programs.
    """
    from sb3_guider.evolution.restricted import enrich_situation

    out = {}
    for name, s in table2_situations().items():
        view = enrich_situation(s, uncertainty=uncertainty, quantile_spread=uncertainty) if program.rich else s
        value = program.safe_call(view)
        out[name] = math.nan if value is None else round(float(value), 4)
    return out


def per_call_microseconds(program: FunctionRisk, calls: int = 2000) -> float:
    """Mean wall time of one call of a validated program over the Table-2 situations, in microseconds."""
    from sb3_guider.evolution.restricted import enrich_situation

    situations = [enrich_situation(s) if program.rich else s for s in table2_situations().values()]
    start = time.perf_counter()
    for i in range(calls):
        program.fn(situations[i % len(situations)])
    return (time.perf_counter() - start) / calls * 1e6


def compare_risk_functions(
    evolved: str,
    fitness: DeploymentFitness,
    constant_alphas: Sequence[float] = CONSTANT_ALPHAS,
) -> dict[str, Any]:
    """
    Score the evolved program against Ada-IQN's rule and constant α with one fitness (same checkpoint and scenarios).

    :param evolved: Source of the evolved ``risk_alpha``.
    :param fitness: The deployment fitness of the search (or one with more trials).
    :param constant_alphas: The constant CVaR levels to compare with.
    :return: ``{"fitness_same_scenarios": {name: {"fitness", "tsr", "cr", "act", ...}},
        "evolved_alpha_in_situations": {...}, "ada_alpha_in_situations": {...}, "evolved_per_call_us": float,
        "fitness": fitness.describe()}``.
    """
    candidates = {"evolved": evolved, "ada": ADA_PROGRAM}
    candidates.update({f"alpha={a}": constant_program(a) for a in constant_alphas})
    scores = fitness(list(candidates.values()))
    table = {
        name: {"fitness": round(r.fitness, 4), **{k: round(v, 4) for k, v in r.metrics.items()}}
        for name, r in zip(candidates, scores, strict=True)
    }
    program = load_validated(evolved)  # one sandbox validation serves both summaries
    return {
        "fitness_same_scenarios": table,
        "evolved_alpha_in_situations": situation_alphas(program),
        "ada_alpha_in_situations": situation_alphas(load_validated(ADA_PROGRAM)),
        "evolved_per_call_us": round(per_call_microseconds(program), 2),
        **fitness.describe(),
    }


def comparison_markdown(comparison: dict[str, Any]) -> str:
    """Two Markdown tables of a :func:`compare_risk_functions` result: fitness, and α per situation."""
    lines = ["| Risk function | F (Eq. 5) | TSR | CR | ACT (s) |", "|---|---|---|---|---|"]
    for name, row in comparison["fitness_same_scenarios"].items():
        tsr, cr = 100 * row["tsr"], 100 * row["cr"]
        lines.append(f"| {name} | {row['fitness']:.3f} | {tsr:.1f}% | {cr:.1f}% | {row['act']:.1f} |")
    lines += ["", "| Situation | α evolved | α Ada |", "|---|---|---|"]
    for name, alpha in comparison["evolved_alpha_in_situations"].items():
        lines.append(f"| {name} | {alpha:.3f} | {comparison['ada_alpha_in_situations'][name]:.3f} |")
    lines += ["", f"Evolved function: {comparison['evolved_per_call_us']:.1f} µs per call (one thread, in-process)."]
    return "\n".join(lines)
