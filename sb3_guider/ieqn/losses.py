"""The two regression losses of IEQN: the asymmetric squared (expectile) loss and the L1 pinball (quantile) loss."""

from __future__ import annotations

import torch as th

REDUCTIONS = ("mean", "none")


def _check(predictions: th.Tensor, targets: th.Tensor, taus: th.Tensor, reduction: str) -> None:
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    if predictions.ndim != 2 or targets.ndim != 2 or taus.shape != predictions.shape:
        raise ValueError(
            "expected predictions and taus of shape (batch_size, n_tau) and targets of shape (batch_size, n_target_tau), "
            f"got {tuple(predictions.shape)}, {tuple(taus.shape)} and {tuple(targets.shape)}"
        )
    if predictions.shape[0] != targets.shape[0]:
        raise ValueError(f"batch sizes differ: {predictions.shape[0]} predictions vs {targets.shape[0]} targets")


def _asymmetric_loss(predictions: th.Tensor, targets: th.Tensor, taus: th.Tensor, power: int, reduction: str) -> th.Tensor:
    _check(predictions, targets, taus, reduction)
    delta = targets.unsqueeze(-2) - predictions.unsqueeze(-1)  # (batch_size, n_tau, n_target_tau)
    with th.no_grad():
        tau = taus.unsqueeze(-1)  # (batch_size, n_tau, 1)
        weight = th.where(delta < 0, 1.0 - tau, tau)  # |τ_i − 1{δ_ij < 0}|, (batch_size, n_tau, n_target_tau)
    pairwise = weight * (delta.square() if power == 2 else delta.abs())  # (batch_size, n_tau, n_target_tau)
    per_sample = pairwise.sum(dim=(1, 2)) / delta.shape[-1]  # (batch_size,)
    if reduction == "none":
        return per_sample
    return per_sample.mean()


def expectile_loss(predictions: th.Tensor, targets: th.Tensor, taus: th.Tensor, reduction: str = "mean") -> th.Tensor:
    """
    Pairwise asymmetric squared loss of expectile regression (IEQN's ``L_E``, no Huber)::

        u_ij = z_j − e_i,   L_E = mean over the batch of Σ_i (1/N') Σ_j |τ_i − 1{u_ij < 0}| · u_ij²

    For a free scalar ``e`` and samples ``z_j`` its minimiser is the ``τ``-expectile of the ``z_j``
    (the sample mean at ``τ = 0.5``).

    :param predictions: Expectiles ``e_i`` at the fractions ``taus``, shape ``(batch_size, n_tau)``
    :param targets: Target samples ``z_j`` (treated as constants), shape ``(batch_size, n_target_tau)``
    :param taus: Expectile fractions of the predictions, shape ``(batch_size, n_tau)``
    :param reduction: ``"mean"`` (a scalar) or ``"none"`` (one loss per sample, shape ``(batch_size,)``)
    :return: The loss
    """
    return _asymmetric_loss(predictions, targets, taus, 2, reduction)


def pinball_loss(predictions: th.Tensor, targets: th.Tensor, taus: th.Tensor, reduction: str = "mean") -> th.Tensor:
    """
    Pairwise L1 pinball loss of quantile regression (IEQN's ``L_Q``, no Huber)::

        v_kj = z_j − q_k,   L_Q = mean over the batch of Σ_k (1/N') Σ_j |τ_k − 1{v_kj < 0}| · |v_kj|

    For a free scalar ``q`` and samples ``z_j`` its minimiser is a ``τ``-quantile of the ``z_j``.

    :param predictions: Quantiles ``q_k`` at the fractions ``taus``, shape ``(batch_size, n_tau)``
    :param targets: Target samples ``z_j`` (treated as constants), shape ``(batch_size, n_target_tau)``
    :param taus: Quantile fractions of the predictions, shape ``(batch_size, n_tau)``
    :param reduction: ``"mean"`` (a scalar) or ``"none"`` (one loss per sample, shape ``(batch_size,)``)
    :return: The loss
    """
    return _asymmetric_loss(predictions, targets, taus, 1, reduction)
