"""Risk measures for distributional agents: fraction distortions and per-slot risk adapters.

A *distortion* maps a base fraction ``u ∈ [0, 1]`` (drawn uniformly, or the fixed midpoint grid) to the quantile
fraction ``τ ∈ [0, 1]`` at which the quantile network is evaluated; averaging ``Z(s, τ)`` over the distorted
fractions gives the distorted expectation of the return (Dabney et al., 2018, §3.1)::

    taus = cvar(0.25)(th.rand(batch_size, n_tau))  # τ ~ U[0, 0.25]: CVaR_0.25

A *risk adapter* (:class:`RiskAdapter`) picks the CVaR level α of every VecEnv slot at acting time, for instance
from the distance to the closest obstacle (Ada-IQN) or from the spread of the quantiles (ART-IQN).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Protocol, runtime_checkable

import numpy as np
import torch as th

RiskDistortion = Callable[[th.Tensor], th.Tensor]


def check_alpha(alpha: float | np.ndarray | th.Tensor) -> None:
    """
    Raise a ``ValueError`` unless every CVaR level lies in ``(0, 1]``.

    :param alpha: A scalar or an array of CVaR levels
    """
    values = alpha.detach().cpu().numpy() if isinstance(alpha, th.Tensor) else np.asarray(alpha, dtype=np.float64)
    if values.size == 0 or not np.all(np.isfinite(values)) or np.any(values <= 0.0) or np.any(values > 1.0):
        raise ValueError(f"The CVaR level alpha must lie in (0, 1], got {alpha!r}")


def _cvar(u: th.Tensor, alpha: float) -> th.Tensor:
    return alpha * u


def _wang(u: th.Tensor, eta: float) -> th.Tensor:
    normal = th.distributions.Normal(th.zeros((), dtype=u.dtype, device=u.device), th.ones((), dtype=u.dtype, device=u.device))
    return normal.cdf(th.special.ndtri(u) + eta).clamp(0.0, 1.0)


def _cpw(u: th.Tensor, eta: float) -> th.Tensor:
    u_eta = u.pow(eta)
    return (u_eta / (u_eta + (1.0 - u).pow(eta)).pow(1.0 / eta)).clamp(0.0, 1.0)


def _power(u: th.Tensor, eta: float) -> th.Tensor:
    exponent = 1.0 / (1.0 + abs(eta))
    if eta >= 0:
        return u.pow(exponent)
    return 1.0 - (1.0 - u).pow(exponent)


def cvar(alpha: float) -> RiskDistortion:
    """
    Conditional value at risk: ``τ = α·u``, i.e. only the lower ``α`` tail of the return distribution counts.

    :param alpha: CVaR level in ``(0, 1]`` (1 is risk-neutral)
    :return: The distortion ``u -> τ``
    """
    check_alpha(alpha)
    return partial(_cvar, alpha=float(alpha))


def wang(eta: float) -> RiskDistortion:
    """
    Wang transform: ``τ = Φ(Φ⁻¹(u) + η)``; ``η < 0`` is risk-averse, ``η > 0`` risk-seeking.

    :param eta: Shift of the standard normal quantile
    :return: The distortion ``u -> τ``
    """
    if not np.isfinite(eta):
        raise ValueError(f"eta must be finite, got {eta!r}")
    return partial(_wang, eta=float(eta))


def cpw(eta: float) -> RiskDistortion:
    """
    Cumulative probability weighting (Tversky & Kahneman): ``τ = u^η / (u^η + (1 − u)^η)^(1/η)``.

    :param eta: Weighting exponent, ``> 0`` (Dabney et al. use 0.71)
    :return: The distortion ``u -> τ``
    """
    if not np.isfinite(eta) or eta <= 0:
        raise ValueError(f"eta must be a positive number, got {eta!r}")
    return partial(_cpw, eta=float(eta))


def power(eta: float) -> RiskDistortion:
    """
    Power formula of Dabney et al. (2018): ``τ = u^(1/(1+|η|))`` for ``η ≥ 0`` (risk-seeking),
    ``τ = 1 − (1 − u)^(1/(1+|η|))`` for ``η < 0`` (risk-averse).

    :param eta: Strength and sign of the distortion
    :return: The distortion ``u -> τ``
    """
    if not np.isfinite(eta):
        raise ValueError(f"eta must be finite, got {eta!r}")
    return partial(_power, eta=float(eta))


RISK_DISTORTIONS: dict[str, Callable[[float], RiskDistortion]] = {
    "cvar": cvar,
    "wang": wang,
    "cpw": cpw,
    "power": power,
}


def make_distortion(name: str, param: float) -> RiskDistortion:
    """
    Build a distortion by name, e.g. ``make_distortion("wang", -0.75)``.

    :param name: A key of :data:`RISK_DISTORTIONS`
    :param param: Its parameter (``alpha`` or ``eta``)
    :return: The distortion ``u -> τ``
    """
    if name not in RISK_DISTORTIONS:
        raise ValueError(f"Unknown risk distortion {name!r}, expected one of {sorted(RISK_DISTORTIONS)}")
    return RISK_DISTORTIONS[name](param)


@runtime_checkable
class RiskAdapter(Protocol):
    """
    Chooses the CVaR level of every slot at acting time.

    ``reset`` is called with a boolean mask of the slots whose episode (re)starts before ``alpha`` is asked for
    those slots' observations; per-slot state (filters, histories) must be cleared there. An adapter that wants the
    quantiles sets ``needs_quantiles = True``; it then receives the risk-neutral quantiles of the current
    observations, shape ``(n_slots, n_tau, n_actions)``, evaluated at the sorted midpoint fractions.

    An adapter that learns from the actions taken (ART-IQN) may also define
    ``observe_actions(observations, actions, quantile_fn)``; the policy calls it after choosing the actions, with
    ``quantile_fn(taus)`` evaluating the risk-neutral quantiles of those observations at the fractions ``taus``
    ``(n_tau,)``, returning ``(n_slots, n_tau, n_actions)``. During training the actions are the greedy CVaR actions
    before epsilon-exploration.
    """

    needs_quantiles: bool

    def reset(self, slot_mask: np.ndarray) -> None:
        """
        Clear the state of the slots where ``slot_mask`` is True.

        :param slot_mask: Boolean array, shape ``(n_slots,)``
        """

    def alpha(self, observations: np.ndarray | dict[str, np.ndarray], quantiles: th.Tensor | None = None) -> np.ndarray:
        """
        :param observations: The (vectorized) observations, shape ``(n_slots, *obs_shape)`` (or a dict of such)
        :param quantiles: Risk-neutral quantiles ``(n_slots, n_tau, n_actions)`` when ``needs_quantiles``
        :return: One CVaR level in ``(0, 1]`` per slot, shape ``(n_slots,)``
        """
        ...


class ConstantRisk:
    """
    The same CVaR level for every slot and every step.

    :param alpha: CVaR level in ``(0, 1]``
    """

    needs_quantiles = False

    def __init__(self, alpha: float = 1.0) -> None:
        check_alpha(alpha)
        self.alpha_value = float(alpha)

    def reset(self, slot_mask: np.ndarray) -> None:
        """Stateless: nothing to reset."""

    def alpha(self, observations: np.ndarray | dict[str, np.ndarray], quantiles: th.Tensor | None = None) -> np.ndarray:
        """Return ``alpha`` for every slot."""
        first = next(iter(observations.values())) if isinstance(observations, dict) else observations
        return np.full(len(first), self.alpha_value, dtype=np.float32)

    def __repr__(self) -> str:
        return f"ConstantRisk(alpha={self.alpha_value})"
