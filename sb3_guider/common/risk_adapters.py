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
from typing import Any

import numpy as np
import torch as th

from guider_envs import MARITIME_PHYSICS, PhysicsConfig, Situation, decode_situation, min_clearance
from guider_envs.observation import ObservationLayout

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


#: Name of the rule a :class:`FunctionRisk` falls back to when its function fails at deployment.
FALLBACK_RULE = "ada-distance"


class _CallOverrun(Exception):
    """Raised inside a risk function by the deployment timer (never escapes :class:`FunctionRisk`)."""


class _DeploymentTimer:
    """
    Interrupts a call that overruns its CPU-time budget with ``SIGVTALRM`` (``setitimer(ITIMER_VIRTUAL)``), in the
    main thread only. CPU time, not wall time: a call preempted on a loaded machine is not an overrun, so the verdict
    does not depend on the load (and a seeded evaluation stays deterministic).

    The handler is installed once, and only where ``SIGVTALRM`` has no other owner; elsewhere the CPU time is only
    measured after the call. A pure-Python loop is interrupted within the
    budget; a single C-level operation (one huge integer product) finishes first, which is why the sandbox's
    child-process limits stay the gate and this is the second line.
    """

    armed = False
    installed: bool | None = None

    @classmethod
    def available(cls) -> bool:
        import signal
        import threading

        if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "setitimer"):
            return False
        if cls.installed is None:
            try:
                if signal.getsignal(signal.SIGVTALRM) in (signal.SIG_DFL, None):
                    signal.signal(signal.SIGVTALRM, cls._handler)
                    cls.installed = True
                else:
                    cls.installed = False
            except (ValueError, OSError):
                cls.installed = False
        return bool(cls.installed) and signal.getsignal(signal.SIGVTALRM) == cls._handler

    @classmethod
    def _handler(cls, signum: int, frame: Any) -> None:
        if cls.armed:
            cls.armed = False
            raise _CallOverrun()


class FunctionRisk:
    """
    Wraps ``fn(situation) -> alpha`` applied to every active slot's decoded :class:`~guider_envs.Situation`.

    Outputs below ``min_alpha`` are raised to it. Deployment never stops because of the function: a call that raises,
    returns garbage (not a real number, NaN, outside [0, 1]) or overruns ``max_call_seconds`` gets the named
    fallback rule instead (:data:`FALLBACK_RULE`: Ada-IQN's ``clip(d_min / 10, min_alpha, 1)``), and the first
    failure of each kind is reported once as a ``RuntimeWarning``; :attr:`failures` counts them by kind
    (``raised``, ``output-type``, ``non-finite``, ``out-of-range``, ``overrun``). After an overrun the function is
    not called again (each further call could cost the budget again): every later call gets the fallback.
    Inactive slots (all-zero observations) get ``alpha = 1`` without calling ``fn``.

    A function whose situations need the Phase-1 network's return distribution (``s.uncertainty``,
    ``s.quantile_spread``) is built with ``needs_quantiles=True``; the policy then passes the risk-neutral
    quantiles, and each slot's situation is a :class:`~sb3_guider.common.risk_adapters.RichSituation`.

    :param fn: The risk function.
    :param min_alpha: Lower clamp of the returned levels.
    :param physics: Gives the observation layout and robot radius.
    :param max_call_seconds: CPU-time budget of one call (interrupted where possible, see :class:`_DeploymentTimer`);
        500 times the sandbox's per-call limit, so only a program that misbehaves at deployment reaches it.
    :param needs_quantiles: Ask the policy for the quantiles (the situations then carry ``U(s)`` and the spread).
    :param rich: Give the function :class:`RichSituation` views (time to collision, current estimate); implied by
        ``needs_quantiles``.
    """

    def __init__(
        self,
        fn: Callable[[Situation], float],
        min_alpha: float = MIN_ALPHA,
        physics: PhysicsConfig = MARITIME_PHYSICS,
        max_call_seconds: float = 0.05,
        needs_quantiles: bool = False,
        rich: bool = False,
    ) -> None:
        if not callable(fn):
            raise TypeError(f"fn must be callable, got {type(fn).__name__}")
        if not 0 < min_alpha <= 1:
            raise ValueError(f"min_alpha must lie in (0, 1], got {min_alpha!r}")
        if not max_call_seconds > 0:
            raise ValueError(f"max_call_seconds must be positive, got {max_call_seconds!r}")
        self.fn = fn
        self.min_alpha = float(min_alpha)
        self.physics = physics
        self.max_call_seconds = float(max_call_seconds)
        self.needs_quantiles = bool(needs_quantiles)
        self.rich = bool(rich or needs_quantiles)
        self.failures: dict[str, int] = {}
        self.disabled = False
        self._fallback = AdaRisk(min_alpha=self.min_alpha, physics=physics)
        self._water = np.zeros(0)  # dead-reckoned speed through the water per slot (rich views only)
        self._fresh = np.zeros(0, dtype=bool)  # slots whose estimate starts from the next observation

    @classmethod
    def from_file(cls, path: str | Path, name: str = "risk_alpha", *, trusted: bool = False, **kwargs: Any) -> FunctionRisk:
        """
        Load ``def <name>(s) -> float`` from a Python file, with ``math`` provided as a global.

        By default the file is untrusted (an evolved or generated program): it must pass the evolution sandbox's
        validation (:func:`sb3_guider.evolution.load_validated`) and is compiled with the restricted compiler.
        ``trusted=True`` executes a file you wrote yourself as plain Python (any function name).
        """
        if not trusted:
            if name != "risk_alpha":
                raise ValueError("untrusted programs must define risk_alpha(s); pass trusted=True for other names")
            from sb3_guider.evolution import load_validated  # the evolution package imports this module

            return load_validated(Path(path), **kwargs)
        source = Path(path).read_text()
        namespace: dict[str, object] = {"math": math}
        exec(compile(source, str(path), "exec"), namespace)
        fn = namespace.get(name)
        if not callable(fn):
            raise ValueError(f"{path} defines no function {name!r}")
        return cls(fn, **kwargs)

    def reset(self, slot_mask: np.ndarray) -> None:
        """Restart the water-speed estimate of the slots in ``slot_mask`` (the only state, of rich views)."""
        mask = np.asarray(slot_mask, dtype=bool).reshape(-1)
        self._size(len(mask))
        self._fresh |= mask

    def _size(self, n: int) -> None:
        if len(self._water) != n:
            self._water = np.zeros(n)
            self._fresh = np.ones(n, dtype=bool)

    def observe_actions(
        self,
        observations: np.ndarray | dict[str, np.ndarray],
        actions: np.ndarray,
        quantile_fn: Callable[[np.ndarray], np.ndarray],
    ) -> None:
        """Integrate the commanded accelerations into the water-speed estimate (rich views; the world's law)."""
        if not self.rich:
            return
        actions = np.asarray(actions).reshape(-1)
        self._size(len(actions))
        p = self.physics
        accel = np.asarray(p.accelerations)[actions // 3]
        u = self._water
        for _ in range(p.n_substeps):
            u = np.minimum(np.maximum(u * (1.0 - p.drag * p.dt) + accel * p.dt, 0.0), p.max_speed)
        self._water = u

    def _fail(self, kind: str, detail: str) -> None:
        self.failures[kind] = self.failures.get(kind, 0) + 1
        if self.failures[kind] == 1:
            import warnings

            name = getattr(self.fn, "__name__", repr(self.fn))
            warnings.warn(
                f"risk function {name!r} failed at deployment ({kind}: {detail}); using the fallback rule "
                f"{FALLBACK_RULE!r} for such calls" + (" and every later call" if kind == "overrun" else ""),
                RuntimeWarning,
                stacklevel=3,
            )

    def safe_call(self, situation: Situation) -> float | None:
        """
        One call of the function: its level in ``[0, 1]``, or ``None`` (recorded in :attr:`failures`) when it
        raised, returned garbage or overran its budget.

        :param situation: The slot's situation.
        """
        if self.disabled:
            return None
        import signal
        import time

        timer = _DeploymentTimer.available()
        start = time.thread_time()
        try:
            if timer:
                _DeploymentTimer.armed = True
                signal.setitimer(signal.ITIMER_VIRTUAL, self.max_call_seconds)
            try:
                value = self.fn(situation)
            finally:
                if timer:
                    _DeploymentTimer.armed = False
                    signal.setitimer(signal.ITIMER_VIRTUAL, 0.0)
        except _CallOverrun:
            self.disabled = True
            self._fail("overrun", f"interrupted after {self.max_call_seconds * 1e3:.1f} ms")
            return None
        except Exception as error:
            self._fail("raised", f"{type(error).__name__}: {error}"[:200])
            return None
        elapsed = time.thread_time() - start
        if elapsed > self.max_call_seconds:
            self.disabled = True
            self._fail("overrun", f"{elapsed * 1e3:.1f} ms (budget {self.max_call_seconds * 1e3:.1f} ms)")
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            self._fail("output-type", f"returned {type(value).__name__}")
            return None
        value = float(value)
        if not math.isfinite(value):
            self._fail("non-finite", f"returned {value}")
            return None
        if not 0.0 <= value <= 1.0:
            self._fail("out-of-range", f"returned {value}")
            return None
        return value

    def situation(
        self, observation: np.ndarray, quantiles: np.ndarray | None = None, water_speed: float | None = None
    ) -> Situation:
        """
        The view the function gets of one slot.

        :param observation: The slot's observation.
        :param quantiles: Its risk-neutral quantiles ``(n_tau, n_actions)`` when the adapter asked for them.
        :param water_speed: The slot's speed through the water (rich views; default the forward ground speed).
        """
        base = decode_situation(observation, self.physics)
        if not self.rich:
            return base
        from sb3_guider.evolution.restricted import enrich_situation  # evolution imports this module

        return enrich_situation(base, quantiles, water_speed)

    def alpha(self, observations: np.ndarray | dict[str, np.ndarray], quantiles: th.Tensor | None = None) -> np.ndarray:
        """One CVaR level per slot; the function is called once per active slot."""
        if isinstance(observations, dict):
            raise TypeError("FunctionRisk reads the flat ego observation, not a Dict observation")
        obs = np.asarray(observations)
        q = (
            None
            if quantiles is None
            else np.asarray(quantiles.detach().cpu().numpy() if isinstance(quantiles, th.Tensor) else quantiles)
        )
        alphas = np.ones(len(obs), dtype=np.float32)
        if self.rich:
            self._size(len(obs))
            layout = ObservationLayout.from_physics(self.physics)
            forward = np.clip(obs[:, layout.velocity][:, 0], 0.0, self.physics.max_speed)
            self._water = np.where(self._fresh, forward, self._water)
            self._fresh[:] = False
        for slot in np.flatnonzero(np.any(obs != 0, axis=1)):
            water = float(self._water[slot]) if self.rich else None
            value = self.safe_call(self.situation(obs[slot], None if q is None else q[slot], water))
            if value is None:
                value = float(self._fallback.alpha(obs[slot : slot + 1])[0])
            alphas[slot] = min(max(value, self.min_alpha), 1.0)
        return alphas

    def __repr__(self) -> str:
        return f"FunctionRisk({getattr(self.fn, '__name__', repr(self.fn))})"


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
