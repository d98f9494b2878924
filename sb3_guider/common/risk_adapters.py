"""Risk adapters of the paper's baselines: the CVaR level of every slot, chosen at acting time.

They implement :class:`sb3_guider.common.risk.RiskAdapter` and work unchanged in ``learn``, ``predict``,
``evaluate_policy`` and the evaluation harness, since they only see the slots' observations.

- :class:`AdaRisk`: Ada-IQN (Lin et al. 2024), ``alpha = min(1, d_min / 10)`` from the smallest perceived clearance
  (``shared/docs/algorithms.md`` §2).
- :class:`ARTRisk`: ART-IQN (Shen et al.), the level tracks the variance of the return distribution's tail.

An evolved risk function (GUIDER Phase 2) is adapted by :class:`sb3_guider.evolution.FunctionRisk`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch as th

from guider_envs import MARITIME_PHYSICS, PhysicsConfig, min_clearance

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


class ARTRisk:
    """
    ART-IQN (Liu, van Kampen, de Croon 2023): CVaR level from an exponentially weighted average forecaster over a
    risk-averse and a risk-neutral arm, fed by the change of the lower-tail conditional variance (TCV) of the chosen
    action. The faithful reading of the authors' code (``shared/docs/algorithms.md`` §3), per slot:

    1. after acting, ``TCV = (1/32) sum_{i=1..8} (theta_i - theta_8)^2`` with ``theta_i = Z(s, i/16)[a]``;
    2. ``S`` = sum of the last ``window`` TCVs, feedback ``f = S_prev - S`` (``S_prev = 0`` at the start);
    3. ``g`` = mean of the last ``window`` feedbacks (``normalize_feedback``: the z-scored latest feedback instead);
    4. ``w_1 += lr g``, ``w_0 -= lr g`` from ``(-3, 3)``; ``alpha = low + (high - low) * sigmoid(w_1 - w_0)``.

    The update is skipped at an episode's first step (and during ``warmup_steps`` further steps). The raw feedback is
    in squared return units, so with large rewards alpha collapses to ``low`` within a few steps; that is the faithful
    default, ``normalize_feedback=True`` is the tuned variant.

    :param arms: The risk-averse and risk-neutral CVaR levels ``(low, high)``.
    :param lr: Forecaster learning rate.
    :param window: Length of the TCV and feedback windows.
    :param initial_weights: Initial forecaster weights ``(w_0, w_1)``.
    :param normalize_feedback: Use the z-scored feedback.
    :param warmup_steps: Extra steps per episode without updates.
    """

    needs_quantiles = False
    #: Fractions at which the TCV is taken: i/16 for i = 1..8 (the lower half of a 16-quantile grid).
    TCV_FRACTIONS = np.arange(1, 9) / 16.0

    def __init__(
        self,
        arms: tuple[float, float] = (0.1, 1.0),
        lr: float = 2.0,
        window: int = 5,
        initial_weights: tuple[float, float] = (-3.0, 3.0),
        normalize_feedback: bool = False,
        warmup_steps: int = 0,
    ) -> None:
        low, high = arms
        if not 0 < low <= high <= 1:
            raise ValueError(f"arms must satisfy 0 < low <= high <= 1, got {arms!r}")
        if not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be a positive integer, got {window!r}")
        if not isinstance(warmup_steps, int) or warmup_steps < 0:
            raise ValueError(f"warmup_steps must be a non-negative integer, got {warmup_steps!r}")
        if not math.isfinite(lr) or lr <= 0:
            raise ValueError(f"lr must be a positive number, got {lr!r}")
        self.arms = (float(low), float(high))
        self.lr = float(lr)
        self.window = window
        self.initial_weights = (float(initial_weights[0]), float(initial_weights[1]))
        self.normalize_feedback = normalize_feedback
        self.warmup_steps = warmup_steps
        self._n_slots = 0

    def _allocate(self, n_slots: int) -> None:
        self._n_slots = n_slots
        self._weights = np.tile(np.asarray(self.initial_weights), (n_slots, 1))  # (n_slots, 2)
        self._tcv = np.zeros((n_slots, self.window))  # ring buffers, newest at column (count - 1) % window
        self._feedback = np.zeros((n_slots, self.window))
        self._steps = np.zeros(n_slots, dtype=np.int64)  # actions observed this episode
        self._updates = np.zeros(n_slots, dtype=np.int64)
        self._previous_sum = np.zeros(n_slots)

    def reset(self, slot_mask: np.ndarray) -> None:
        """Start a fresh forecaster in the slots of ``slot_mask``."""
        mask = np.asarray(slot_mask, dtype=bool)
        if self._n_slots != len(mask):
            self._allocate(len(mask))
            return
        self._weights[mask] = self.initial_weights
        self._tcv[mask] = 0.0
        self._feedback[mask] = 0.0
        self._steps[mask] = 0
        self._updates[mask] = 0
        self._previous_sum[mask] = 0.0

    def current_alpha(self) -> np.ndarray:
        """The forecaster's CVaR level of every slot, ``(n_slots,)``."""
        low, high = self.arms
        # softmax weight of the neutral arm, 1 / (1 + exp(w_0 - w_1)), without overflow when the weights run apart
        q = np.exp(-np.logaddexp(0.0, self._weights[:, 0] - self._weights[:, 1]))
        return (low + (high - low) * q).astype(np.float32)

    def alpha(self, observations: np.ndarray | dict[str, np.ndarray], quantiles: th.Tensor | None = None) -> np.ndarray:
        """The present CVaR level of every slot (set by the last :meth:`observe_actions`)."""
        first = next(iter(observations.values())) if isinstance(observations, dict) else observations
        if self._n_slots != len(first):
            self._allocate(len(first))
        return self.current_alpha()

    @staticmethod
    def tail_variance(quantiles: np.ndarray) -> np.ndarray:
        """TCV from ``(..., 8)`` quantiles at i/16: mean squared deviation from the median, divided by 4."""
        return ((quantiles - quantiles[..., -1:]) ** 2).mean(axis=-1) / 4.0

    def update(self, tcv: np.ndarray) -> None:
        """Feed one TCV value per slot ``(n_slots,)`` (what :meth:`observe_actions` does after every action)."""
        tcv = np.asarray(tcv, dtype=float)
        if self._n_slots != len(tcv):
            self._allocate(len(tcv))
        w = self.window
        rows = np.arange(self._n_slots)
        self._tcv[rows, self._steps % w] = tcv
        window_sum = self._tcv.sum(axis=1)  # unfilled entries are 0, as with a growing deque
        learn = self._steps >= 1 + self.warmup_steps
        feedback = self._previous_sum - window_sum
        self._feedback[rows[learn], self._updates[learn] % w] = feedback[learn]
        self._updates += learn
        filled = np.minimum(self._updates, w)
        mean = self._feedback.sum(axis=1) / np.maximum(filled, 1)
        if self.normalize_feedback:
            centred = np.where(np.arange(w)[None, :] < filled[:, None], self._feedback - mean[:, None], 0.0)
            std = np.sqrt((centred**2).sum(axis=1) / np.maximum(filled, 1))
            signal = (feedback - mean) / (std + 1e-4)
        else:
            signal = mean
        step = np.where(learn, self.lr * signal, 0.0)
        self._weights[:, 1] += step
        self._weights[:, 0] -= step
        self._previous_sum = np.where(learn, window_sum, self._previous_sum)
        self._steps += 1

    def observe_actions(
        self,
        observations: np.ndarray | dict[str, np.ndarray],
        actions: np.ndarray,
        quantile_fn: Callable[[np.ndarray], np.ndarray],
    ) -> None:
        """Compute the TCV of the chosen actions and update every slot's forecaster."""
        quantiles = quantile_fn(self.TCV_FRACTIONS)  # (n_slots, 8, n_actions)
        chosen = np.take_along_axis(quantiles, np.asarray(actions).reshape(-1, 1, 1), axis=2)[..., 0]  # (n_slots, 8)
        self.update(self.tail_variance(chosen))

    def __repr__(self) -> str:
        return (
            f"ARTRisk(arms={self.arms}, lr={self.lr}, window={self.window}, "
            f"normalize_feedback={self.normalize_feedback}, warmup_steps={self.warmup_steps})"
        )
