"""A fast, deterministic fitness for the GA's tests and examples (no RL, no simulator)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sb3_guider.evolution.ga import FitnessResult
from sb3_guider.evolution.restricted import compile_program, random_situations
from sb3_guider.evolution.risk import FunctionRisk


class ToyFitness:
    """
    A fast, deterministic fitness for tests: closeness of a program's outputs to a target schedule.

    ``F = -mean |f(s) - target(s)|`` over fixed situations, with ``target = clip(min_clearance / scale, 0, 1)``.
    Programs run through the restricted compiler in-process (they have passed validation).

    :param scale: Clearance (m) at which the target reaches 1.
    :param n_situations: Fixed situations scored on.
    :param seed: Seed of the situations.
    """

    def __init__(self, scale: float = 4.0, n_situations: int = 60, seed: int = 7) -> None:
        self.scale = scale
        self.situations = random_situations(n_situations, seed)
        self.calls: list[int] = []  # batch sizes, so tests can see what was (re-)evaluated

    def describe(self) -> dict[str, Any]:
        """Settings that a resumed run must share."""
        return {"fitness": {"kind": "toy", "scale": self.scale, "n": len(self.situations)}}

    def __call__(self, sources: Sequence[str]) -> list[FitnessResult]:
        """Scores of a batch of programs."""
        self.calls.append(len(sources))
        results = []
        for source in sources:
            function = FunctionRisk(compile_program(source), min_alpha=1e-9).fn
            errors = []
            for s in self.situations:
                target = min(1.0, max(0.0, s.min_clearance / self.scale))
                errors.append(abs(float(function(s)) - target))
            results.append(FitnessResult(-sum(errors) / len(errors), {"mae": sum(errors) / len(errors)}))
        return results
