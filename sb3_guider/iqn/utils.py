"""IQN's quantile Huber loss (explicit fractions, Huber threshold ``kappa``), its TD targets and argument checks."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.type_aliases import TrainFreq


def quantile_huber_loss(
    current_quantiles: th.Tensor,
    target_quantiles: th.Tensor,
    taus: th.Tensor,
    kappa: float = 1.0,
    reduction: str = "mean",
) -> th.Tensor:
    """
    Pairwise quantile Huber loss of IQN (Dabney et al., 2018, Eq. 3 and 10)::

        ρ(δ_ij; τ_i) = |τ_i − 1{δ_ij < 0}| · H_κ(δ_ij) / κ,   δ_ij = y_j − θ_i,
        loss = mean over the batch of Σ_i (1/N') Σ_j ρ(δ_ij; τ_i)

    with ``H_κ(δ) = δ²/2`` if ``|δ| ≤ κ`` else ``κ(|δ| − κ/2)``. For ``kappa=1`` and ``reduction="mean"`` this equals
    ``sb3_contrib.common.utils.quantile_huber_loss(current, target, cum_prob=taus.unsqueeze(-1))``.

    :param current_quantiles: Predictions ``θ_i`` at the fractions ``taus``, shape ``(batch_size, n_tau)``
    :param target_quantiles: Targets ``y_j`` (no gradient), shape ``(batch_size, n_target_tau)``
    :param taus: Fractions of the predictions, shape ``(batch_size, n_tau)``
    :param kappa: Huber threshold, ``> 0``
    :param reduction: ``"mean"`` (a scalar) or ``"none"`` (one loss per sample, shape ``(batch_size,)``)
    :return: The loss
    """
    if kappa <= 0:
        raise ValueError(f"kappa must be > 0, got {kappa!r}")
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    if current_quantiles.ndim != 2 or target_quantiles.ndim != 2 or taus.shape != current_quantiles.shape:
        raise ValueError(
            "expected current_quantiles and taus of shape (batch_size, n_tau) and target_quantiles of shape "
            f"(batch_size, n_target_tau), got {tuple(current_quantiles.shape)}, {tuple(taus.shape)} "
            f"and {tuple(target_quantiles.shape)}"
        )
    if current_quantiles.shape[0] != target_quantiles.shape[0]:
        raise ValueError(
            f"batch sizes differ: {current_quantiles.shape[0]} predictions vs {target_quantiles.shape[0]} targets"
        )
    n_target_tau = target_quantiles.shape[-1]
    # Fewer, fused kernels than spelling out δ, |δ| and H_κ (a third of the loss's cost in a gradient step), same values
    current = current_quantiles.unsqueeze(-1).expand(-1, -1, n_target_tau)  # (batch_size, n_tau, n_target_tau)
    target = target_quantiles.unsqueeze(-2).expand_as(current)  # (batch_size, n_tau, n_target_tau)
    huber = F.huber_loss(current, target, reduction="none", delta=kappa)  # H_κ(δ_ij)
    with th.no_grad():
        tau = taus.unsqueeze(-1)  # (batch_size, n_tau, 1)
        weight = th.where(target < current, 1.0 - tau, tau)  # |τ_i − 1{δ_ij < 0}|, (batch_size, n_tau, n_target_tau)
    per_sample = (weight * huber).sum(dim=(1, 2)) / (kappa * n_target_tau)  # (batch_size,)
    if reduction == "none":
        return per_sample
    return per_sample.mean()


def td_targets(
    next_quantiles: th.Tensor,
    rewards: th.Tensor,
    dones: th.Tensor,
    discounts: th.Tensor | float,
    n_tau_target: int,
    target_mode: str,
) -> th.Tensor:
    """
    TD targets ``y_j = r + (1 − done) γ Z'(s', τ'_j)[a']`` from the target network's quantiles of the next states.

    :param next_quantiles: ``Z'(s', ·)`` at the ``n_tau_target`` target fractions, followed (``target_mode="greedy"``)
        by the fractions that pick the greedy action, shape ``(batch_size, n_tau, n_actions)``
    :param rewards: Rewards, shape ``(batch_size, 1)``
    :param dones: Termination flags, shape ``(batch_size, 1)``
    :param discounts: ``gamma``, or one discount per sample, shape ``(batch_size, 1)``
    :param n_tau_target: Number of target fractions ``N'``
    :param target_mode: ``"per_tau_max"`` (``a'`` maximizes each target fraction separately) or ``"greedy"``
        (``a' = argmax_b`` of the mean over the remaining fractions)
    :return: Targets, shape ``(batch_size, n_tau_target)``
    """
    values = next_quantiles[:, :n_tau_target]  # (batch_size, n_tau_target, n_actions)
    if target_mode == "greedy":
        batch_size = next_quantiles.shape[0]
        next_actions = next_quantiles[:, n_tau_target:].mean(dim=1).argmax(dim=1)  # (batch_size,)
        index = next_actions.view(-1, 1, 1).expand(batch_size, n_tau_target, 1)
        next_values = values.gather(dim=2, index=index).squeeze(dim=2)  # (batch_size, n_tau_target)
    else:
        next_values = values.max(dim=2).values  # (batch_size, n_tau_target)
    return rewards + (1 - dones) * discounts * next_values


def check_positive_int(name: str, value: Any) -> None:
    """Raise a ValueError naming ``name`` unless ``value`` is a positive integer (a bool is not one)."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


def transitions_of(train_freq: int | tuple[int, str] | TrainFreq) -> int | None:
    """The training period in transitions, or None when ``train_freq`` uses SB3's "step" / "episode" units."""
    if isinstance(train_freq, TrainFreq):
        return None
    if isinstance(train_freq, tuple):
        if len(train_freq) != 2:
            raise ValueError(f"train_freq must be an int or a (frequency, unit) tuple, got {train_freq!r}")
        if train_freq[1] != "transition":
            return None
        train_freq = train_freq[0]
    check_positive_int("train_freq", train_freq)
    return int(train_freq)


def refuse_joint_env(algorithm: str, env: Any) -> None:
    """
    A guider env id or a joint env (one ``MultiDiscrete`` action per robot) is not what the algorithm learns on:
    say what to build instead of SB3's action-space assertion.
    """
    from gymnasium import spaces

    if isinstance(env, str):
        from guider_envs.registration import ENV_IDS

        if env.split(":")[-1] not in ENV_IDS:
            return
        what, env_id = f"{env!r} (gym.make)", env.split(":")[-1]
    elif isinstance(getattr(env, "action_space", None), spaces.MultiDiscrete):
        what, env_id = f"a {type(env).__name__} with action space {env.action_space}", "guider/Maritime-v0"
    else:
        return
    raise ValueError(
        f"{algorithm} learns on one VecEnv slot per robot, but {what} is one joint env with a MultiDiscrete action "
        f"(one action per robot): pass sb3_guider.make_multi_robot_vec_env({env_id!r}) or a MultiRobotVecEnv instead"
    )


def has_pgm_guidance(callback: Any) -> bool:
    """Whether ``callback`` (a callback, a list of them or a CallbackList) holds a PGMGuidance."""
    if isinstance(callback, (list, tuple)):
        return any(has_pgm_guidance(c) for c in callback)
    inner = getattr(callback, "callbacks", None)
    if isinstance(inner, list):
        return any(has_pgm_guidance(c) for c in inner)
    return type(callback).__name__ == "PGMGuidance"  # by name: the guidance package imports this module
