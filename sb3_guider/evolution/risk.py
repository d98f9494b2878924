"""
Deployment of an evolved risk function (GUIDER Phase 2) as a risk adapter.

:class:`FunctionRisk` calls ``fn(situation) -> alpha`` for every active slot, with a CPU-time budget per call and a
fallback to Ada-IQN's rule when the function fails; :func:`load_validated` deploys an untrusted program only after it
passed the sandbox (:func:`~sb3_guider.evolution.validation.validate_program`), compiled with the restricted compiler.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from guider_envs import MARITIME_PHYSICS, PhysicsConfig, Situation, decode_situations
from guider_envs.observation import ObservationLayout
from sb3_guider.common.risk_adapters import MIN_ALPHA, AdaRisk
from sb3_guider.evolution.restricted import (
    QUANTILE_FIELDS,
    RICH_FIELDS,
    compile_program,
    enrich_situation,
    program_fields,
    quantile_statistics,
)
from sb3_guider.evolution.validation import SandboxLimits, _read_source, validate_program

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
    :param reads_situation: ``False`` for a function that reads no field of its situation (a validated program
        without view attributes, such as an evolved constant): its value cannot depend on the situation, so a
        batch decodes one and passes it to every slot's call.
    :param fields: The view attributes the function reads (a validated program's, :func:`program_fields`), or
        ``None`` (unknown: any). A function that reads only ``uncertainty`` and ``quantile_spread`` cannot depend
        on the rest of its view, so a batch decodes and enriches one view and sets only those two per slot.
    """

    def __init__(
        self,
        fn: Callable[[Situation], float],
        min_alpha: float = MIN_ALPHA,
        physics: PhysicsConfig = MARITIME_PHYSICS,
        max_call_seconds: float = 0.05,
        needs_quantiles: bool = False,
        rich: bool = False,
        reads_situation: bool = True,
        fields: frozenset[str] | None = None,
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
        self.reads_situation = bool(reads_situation or self.rich)
        self.fields = None if fields is None else frozenset(fields)
        # (the rest of the view would be decoded and enriched per slot for nothing: most of the adapter's time)
        self._quantiles_only = self.needs_quantiles and self.fields is not None and self.fields <= QUANTILE_FIELDS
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
        if not self.rich or self._quantiles_only:  # (a function that reads only U(s) never sees the estimate)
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

    def safe_call(self, situation: Situation, timer: bool | None = None) -> float | None:
        """
        One call of the function: its level in ``[0, 1]``, or ``None`` (recorded in :attr:`failures`) when it
        raised, returned garbage or overran its budget.

        With the deployment timer, the call's CPU time is the timer's: an overrun is a call it interrupted, or one
        that outlasted it inside a single C-level operation (the timer then reads 0 when it is disarmed). Without the
        timer (another thread), the thread's CPU clock is read before and after the call (two system calls, which the
        timer spares the main thread at every robot decision).

        :param situation: The slot's situation.
        :param timer: Whether the deployment timer is available (the batch asks once); default: ask.
        """
        if self.disabled:
            return None
        import signal
        import time

        timer = _DeploymentTimer.available() if timer is None else timer
        start = 0.0 if timer else time.thread_time()  # the thread's CPU clock only where the timer does not run
        remaining = self.max_call_seconds
        try:
            if timer:
                _DeploymentTimer.armed = True
                signal.setitimer(signal.ITIMER_VIRTUAL, self.max_call_seconds)
            try:
                value = self.fn(situation)
            finally:
                if timer:
                    _DeploymentTimer.armed = False
                    remaining = signal.setitimer(signal.ITIMER_VIRTUAL, 0.0)[0]  # 0.0: it expired
        except _CallOverrun:
            self.disabled = True
            self._fail("overrun", f"interrupted after {self.max_call_seconds * 1e3:.1f} ms")
            return None
        except Exception as error:
            self._fail("raised", f"{type(error).__name__}: {error}"[:200])
            return None
        overrun = (remaining <= 0.0) if timer else (time.thread_time() - start > self.max_call_seconds)
        if overrun:
            self.disabled = True
            self._fail("overrun", f"over its budget of {self.max_call_seconds * 1e3:.1f} ms of CPU time")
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
        active = np.flatnonzero(np.any(obs != 0, axis=1))
        timer = _DeploymentTimer.available()  # one thread for the whole batch
        one_view = not self.reads_situation or self._quantiles_only
        situations = decode_situations(obs[active[:1] if one_view else active], self.physics)
        if one_view:
            situations = situations * len(active)  # (decoding is most of a constant program's cost)
        stats = None if q is None else quantile_statistics(q)  # U(s) and the spread, (n_slots,) each
        # A rule that reads only those two: one enriched view, the two fields set per slot
        template = enrich_situation(situations[0]) if self._quantiles_only and stats is not None and len(active) else None
        for slot, base in zip(active, situations, strict=True):
            situation: Situation = base
            if template is not None and stats is not None:
                situation = replace(template, uncertainty=float(stats[0][slot]), quantile_spread=float(stats[1][slot]))
            elif self.rich:
                situation = enrich_situation(
                    base,
                    water_speed=float(self._water[slot]),
                    uncertainty=None if stats is None else float(stats[0][slot]),
                    quantile_spread=None if stats is None else float(stats[1][slot]),
                )
            value = self.safe_call(situation, timer)
            if value is None:
                value = float(self._fallback.alpha(obs[slot : slot + 1])[0])
            alphas[slot] = min(max(value, self.min_alpha), 1.0)
        return alphas

    def __repr__(self) -> str:
        return f"FunctionRisk({getattr(self.fn, '__name__', repr(self.fn))})"


def load_validated(path_or_source: str | os.PathLike[str], limits: SandboxLimits | None = None, **kwargs: Any) -> FunctionRisk:
    """
    Deploy an untrusted program safely: validate it, then compile it with the restricted compiler and guards.

    The returned adapter calls the guarded function in-process (microseconds per call); the child-process limits
    do not apply there, which is why the program must pass them first.

    :param path_or_source: A ``.py`` file or the program text.
    :param limits: Child-process limits of the validation.
    :param kwargs: Passed to :class:`FunctionRisk` (``min_alpha``, ``physics``).
    :raises ValueError: the program failed validation (the message names the rule and layer).
    """
    source, filename = _read_source(path_or_source)
    verdict = validate_program(source, limits)
    if not verdict.ok:
        raise ValueError(f"{filename} failed validation ({verdict.layer} layer, rule {verdict.rule}): {verdict.message}")
    return deploy_unchecked(source, filename, **kwargs)


def deploy_unchecked(source: str, filename: str = "<risk_alpha>", **kwargs: Any) -> FunctionRisk:
    """
    The deployment adapter of a program that has passed :func:`validate_program` already (the search holds the
    verdicts): restricted compile, and rich views / quantiles exactly when the program reads such fields.

    :param source: The validated program.
    :param filename: Name in tracebacks.
    :param kwargs: Passed to :class:`FunctionRisk`.
    """
    used = program_fields(source)
    kwargs.setdefault("rich", bool(used & RICH_FIELDS))
    kwargs.setdefault("needs_quantiles", bool(used & QUANTILE_FIELDS))
    kwargs.setdefault("reads_situation", bool(used))
    kwargs.setdefault("fields", used)
    return FunctionRisk(compile_program(source, filename=filename), **kwargs)
