"""Online guidance primitives: the uncertainty trigger, the λ schedule and the Eq. 4 mixing.

Pure functions and small classes, so that the caller (IQN's action selection, a callback) decides when they run:

- :class:`UncertaintyTrigger`: per-slot rolling window of ``W`` values of ``U(s)`` (Eq. 2); guidance fires when the
  new value *exceeds* the ``P_thres`` percentile of the window of *previous* values (the value being tested is pushed
  afterwards, so it never raises its own bar).
- :func:`linear_lambda`: λ annealed linearly from 1.0 to 0.1 over training (SB3's ``progress_remaining`` convention).
- :func:`mix_q`: Eq. 4 ``Q^ = Q [(1 - λ) + λ p~]``. Multiplying a negative Q by a larger factor makes it *worse*, so
  the literal form pushes the agent *away* from the recommended action when Q < 0 (our rewards make that common:
  −100 per collision). The default ``"sign_safe"`` form applies Eq. 4 to ``Q - min_a Q`` (all ≥ 0) and adds
  ``min_a Q`` back: the ordering of a positive prior is kept whatever the sign of Q, and the result is
  shift-equivariant. Both multiplicative forms give a recommended action with the lowest Q no weight at all
  (``(Q - min Q) = 0``), so ``"additive"`` adds ``2 λ p~(a) (max_a Q - min_a Q)``: a certain recommendation always
  wins from λ > 0.5 on, and at λ = 0.1 where it is within a fifth of the value range of the agent's choice. Rows with no
  accepted guidance (``p~ = 0``, gate rejected) are returned unchanged ("revert to standard RL").
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
import torch as th

MixMode = Literal["sign_safe", "literal", "additive"]
MIX_MODES: tuple[str, ...] = ("sign_safe", "literal", "additive")


class UncertaintyTrigger:
    """
    Per-slot rolling-percentile trigger of GUIDER's "Uncertainty Trigger".

    :param n_slots: Number of agents (VecEnv slots), one window each.
    :param window: ``W``, the number of most recent values kept per slot.
    :param percentile: ``P_thres`` in [0, 100] (numpy's linear interpolation).
    :param min_history: No trigger until a slot's window holds this many values (a percentile of 1-2 values is noise).
    """

    def __init__(self, n_slots: int, window: int = 100, percentile: float = 90.0, min_history: int = 10) -> None:
        if n_slots < 1 or window < 1 or not 1 <= min_history <= window:
            raise ValueError("need n_slots >= 1, window >= 1 and 1 <= min_history <= window")
        if not 0.0 <= percentile <= 100.0:
            raise ValueError(f"percentile must be in [0, 100], got {percentile}")
        self.n_slots, self.window, self.percentile, self.min_history = n_slots, window, percentile, min_history
        self.values = np.full((n_slots, window), np.nan)  # ring buffers, NaN = empty
        self.counts = np.zeros(n_slots, dtype=np.int64)  # values ever pushed (position = count % window)
        self.last_thresholds = np.full(n_slots, np.inf)

    def thresholds(self) -> np.ndarray:
        """Current ``tau_thres`` per slot ``(n_slots,)``; ``+inf`` where the window holds fewer than ``min_history``."""
        filled = np.minimum(self.counts, self.window)  # (n_slots,)
        ready = filled >= self.min_history
        # numpy's "linear" percentile of each row's filled values, for all rows at once (np.nanpercentile loops
        # over rows in Python, ~40x slower at 21 x 100, and this runs at every collection step)
        ordered = np.sort(self.values, axis=1)  # (n_slots, window), NaN (empty) last
        position = self.percentile / 100.0 * (np.maximum(filled, 1) - 1)  # (n_slots,)
        low = np.floor(position).astype(np.int64)
        high = np.minimum(low + 1, np.maximum(filled - 1, 0))
        rows = np.arange(self.n_slots)
        lower, upper = ordered[rows, low], ordered[rows, high]
        value = lower + (upper - lower) * (position - low)
        return np.where(ready, value, np.inf)

    def update(self, uncertainty: np.ndarray | th.Tensor, slots: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """
        Test new values against the windows, then push them.

        :param uncertainty: ``U(s)`` of the given slots, ``(len(slots),)`` (all slots by default).
        :param slots: Slots the values belong to (e.g. only active robots).
        :return: ``(len(slots),)`` bool, True where ``U(s) > tau_thres``.
        """
        u = np.asarray(uncertainty.detach().cpu() if isinstance(uncertainty, th.Tensor) else uncertainty, dtype=float)
        idx = np.arange(self.n_slots) if slots is None else np.asarray(slots, dtype=np.int64)
        if u.shape != idx.shape:
            raise ValueError(f"got {u.shape} values for {idx.shape} slots")
        self.last_thresholds = self.thresholds()  # (n_slots,), what the values were tested against (for logging)
        fire = u > self.last_thresholds[idx]
        self.values[idx, self.counts[idx] % self.window] = u
        self.counts[idx] += 1
        return fire

    def reset(self, slots: Sequence[int] | np.ndarray | None = None) -> None:
        """Empty the windows of some slots (all by default)."""
        idx = slice(None) if slots is None else np.asarray(slots, dtype=np.int64)
        self.values[idx] = np.nan
        self.counts[idx] = 0


def linear_lambda(start: float = 1.0, end: float = 0.1, end_fraction: float = 1.0) -> Callable[[float], float]:
    """
    λ schedule in SB3's convention: a function of ``progress_remaining`` (1 at the start of training, 0 at the end).

    :param start: λ at the start.
    :param end: λ once ``end_fraction`` of training has passed (and after).
    :param end_fraction: Share of training over which λ moves linearly from ``start`` to ``end``.
    """
    if not 0.0 < end_fraction <= 1.0:
        raise ValueError(f"end_fraction must be in (0, 1], got {end_fraction}")

    def schedule(progress_remaining: float) -> float:
        done = min(max((1.0 - progress_remaining) / end_fraction, 0.0), 1.0)
        return start + (end - start) * done

    return schedule


def mix_q(
    q_values: th.Tensor | np.ndarray,
    prior: th.Tensor | np.ndarray,
    lam: float | th.Tensor | np.ndarray,
    mode: MixMode = "sign_safe",
) -> th.Tensor:
    """
    Eq. 4 guidance mixing.

    :param q_values: ``(B, A)`` action values.
    :param prior: ``(B, A)`` gated PGM prior ``p~`` (rows of zeros: no guidance).
    :param lam: λ, a scalar or ``(B,)`` (e.g. 0 for slots where the trigger did not fire).
    :param mode: ``"sign_safe"`` (default), ``"literal"`` or ``"additive"``.
    :return: ``(B, A)`` mixed values; unguided rows are exactly ``q_values``.
    """
    if mode not in MIX_MODES:
        raise ValueError(f"mode must be one of {', '.join(MIX_MODES)}, got {mode!r}")
    q = th.as_tensor(q_values, dtype=th.float32)
    p = th.as_tensor(prior, dtype=q.dtype, device=q.device)
    lam_t = th.as_tensor(lam, dtype=q.dtype, device=q.device).reshape(-1, 1)  # (B or 1, 1)
    factor = (1.0 - lam_t) + lam_t * p  # (B, A)
    if mode == "literal":
        mixed = q * factor
    elif mode == "additive":
        spread = q.max(dim=-1, keepdim=True).values - q.min(dim=-1, keepdim=True).values  # (B, 1)
        mixed = q + 2.0 * lam_t * p * spread
    else:
        floor = q.min(dim=-1, keepdim=True).values  # (B, 1)
        mixed = (q - floor) * factor + floor
    guided = (p.sum(dim=-1, keepdim=True) > 0) & (lam_t != 0)  # (B, 1)
    return th.where(guided, mixed, q)
