"""Risk adapters of the paper's baselines: the CVaR level of every slot, chosen at acting time.

They implement :class:`sb3_guider.common.risk.RiskAdapter` and work unchanged in ``learn``, ``predict``,
``evaluate_policy`` and the evaluation harness, since they only see the slots' observations.

- :class:`AdaRisk`: Ada-IQN (Lin et al. 2024), ``alpha = min(1, d_min / 10)`` from the smallest perceived clearance
  (``shared/docs/algorithms.md`` §2).
- :class:`FunctionRisk`: any Python function of a :class:`guider_envs.Situation` (the evolved GUIDER policy arrives
  this way), called per active slot.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch as th

from guider_envs import MARITIME_PHYSICS, PhysicsConfig, Situation, decode_situation, min_clearance

#: Smallest CVaR level an adapter hands out: alpha -> 0 would collapse every fraction onto the worst quantile.
MIN_ALPHA = 1e-3


class AdaRisk:
    """
    Ada-IQN's distance-scheduled CVaR level: ``alpha = clip(d_min / threshold, min_alpha, 1)``.

    ``d_min`` is the smallest surface clearance to a perceived obstacle (``|p| - r - 0.8``) or robot (``|p| - 1.6``),
    +inf when nothing is perceived. Stateless. The reference code has no lower clamp; a clearance <= 0 only occurs
    at contact, where the robot is deactivated anyway.

    :param threshold: Clearance (m) at and beyond which the agent is risk-neutral.
    :param min_alpha: Lower clamp.
    :param physics: Gives the observation layout and robot radius.
    """

    needs_quantiles = False

    def __init__(
        self, threshold: float = 10.0, min_alpha: float = MIN_ALPHA, physics: PhysicsConfig = MARITIME_PHYSICS
    ) -> None:
        if not math.isfinite(threshold) or threshold <= 0:
            raise ValueError(f"threshold must be a positive number of metres, got {threshold!r}")
        if not 0 < min_alpha <= 1:
            raise ValueError(f"min_alpha must lie in (0, 1], got {min_alpha!r}")
        self.threshold = float(threshold)
        self.min_alpha = float(min_alpha)
        self.physics = physics

    def reset(self, slot_mask: np.ndarray) -> None:
        """Stateless: nothing to reset."""

    def alpha(self, observations: np.ndarray | dict[str, np.ndarray], quantiles: th.Tensor | None = None) -> np.ndarray:
        """One CVaR level per slot from observations ``(n_slots, obs_size)``."""
        if isinstance(observations, dict):
            raise TypeError("AdaRisk reads the flat ego observation, not a Dict observation")
        d_min = min_clearance(np.asarray(observations), self.physics)  # (n_slots,), +inf when nothing is seen
        return np.clip(d_min / self.threshold, self.min_alpha, 1.0).astype(np.float32)

    def __repr__(self) -> str:
        return f"AdaRisk(threshold={self.threshold}, min_alpha={self.min_alpha})"


class FunctionRisk:
    """
    Wraps ``fn(situation) -> alpha`` applied to every active slot's decoded :class:`~guider_envs.Situation`.

    Outputs are clipped to ``[min_alpha, 1]``; a non-finite output raises (an evolved function must never silently
    turn into a default). Inactive slots (all-zero observations) get ``alpha = 1`` without calling ``fn``.

    :param fn: The risk function.
    :param min_alpha: Lower clamp of the returned levels.
    :param physics: Gives the observation layout and robot radius.
    """

    needs_quantiles = False

    def __init__(
        self, fn: Callable[[Situation], float], min_alpha: float = MIN_ALPHA, physics: PhysicsConfig = MARITIME_PHYSICS
    ) -> None:
        if not callable(fn):
            raise TypeError(f"fn must be callable, got {type(fn).__name__}")
        if not 0 < min_alpha <= 1:
            raise ValueError(f"min_alpha must lie in (0, 1], got {min_alpha!r}")
        self.fn = fn
        self.min_alpha = float(min_alpha)
        self.physics = physics

    @classmethod
    def from_file(cls, path: str | Path, name: str = "risk_alpha", *, trusted: bool = False, **kwargs: object) -> FunctionRisk:
        """
        Load ``def <name>(s) -> float`` from a Python file, with ``math`` provided as a global.

        Generated programs are untrusted: until they have passed the evolution sandbox's validation, loading one
        executes arbitrary code, so this refuses unless ``trusted=True`` says the file was written or vetted by you.
        """
        if not trusted:
            raise PermissionError(
                f"refusing to execute {path}: pass trusted=True for a file you wrote or vetted "
                "(evolved programs must pass the evolution sandbox's validation first)"
            )
        source = Path(path).read_text()
        namespace: dict[str, object] = {"math": math}
        exec(compile(source, str(path), "exec"), namespace)
        fn = namespace.get(name)
        if not callable(fn):
            raise ValueError(f"{path} defines no function {name!r}")
        return cls(fn, **kwargs)  # type: ignore[arg-type]

    def reset(self, slot_mask: np.ndarray) -> None:
        """Stateless: nothing to reset."""

    def alpha(self, observations: np.ndarray | dict[str, np.ndarray], quantiles: th.Tensor | None = None) -> np.ndarray:
        """One CVaR level per slot; the function is called once per active slot."""
        if isinstance(observations, dict):
            raise TypeError("FunctionRisk reads the flat ego observation, not a Dict observation")
        obs = np.asarray(observations)
        alphas = np.ones(len(obs), dtype=np.float32)
        for slot in np.flatnonzero(np.any(obs != 0, axis=1)):
            value = float(self.fn(decode_situation(obs[slot], self.physics)))
            if not math.isfinite(value):
                raise ValueError(f"risk function {getattr(self.fn, '__name__', self.fn)!r} returned {value} for slot {slot}")
            alphas[slot] = min(max(value, self.min_alpha), 1.0)
        return alphas

    def __repr__(self) -> str:
        return f"FunctionRisk({getattr(self.fn, '__name__', repr(self.fn))})"
