"""The networks of IQN: the entity-wise features extractor and the implicit quantile network ``Z(s, τ)``, with the
fraction helpers they share (the policies in :mod:`sb3_guider.iqn.policies` build on them; the explicit backward of
:mod:`sb3_guider.iqn.fast` reads them)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    create_mlp,
)
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn


def _check_positive_int(name: str, value: int) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


def _batch_size(obs: PyTorchObs) -> int:
    """Number of rows of a (possibly dict) observation batch."""
    if isinstance(obs, dict):
        return int(next(iter(obs.values())).shape[0])
    return int(obs.shape[0])


def midpoint_fractions(batch_size: int, n_tau: int, device: th.device | str = "cpu") -> th.Tensor:
    """
    The fixed, sorted fraction grid ``u_k = (k + 0.5) / n_tau`` used for deterministic (reproducible) acting.

    :param batch_size: Number of rows
    :param n_tau: Number of fractions per row
    :param device: PyTorch device
    :return: Fractions, shape ``(batch_size, n_tau)``
    """
    grid = (th.arange(n_tau, device=device, dtype=th.float32) + 0.5) / n_tau
    return grid.unsqueeze(0).expand(batch_size, n_tau)


def quantile_uncertainty(quantiles: th.Tensor, taus: th.Tensor | None = None, tail_fraction: float = 0.1) -> th.Tensor:
    """
    Uncertainty ``U(s)`` of GUIDER (Eq. 2): the largest gap, over actions, between the mean of the top ``m`` and the
    mean of the bottom ``m`` quantiles, with ``m = floor(tail_fraction * n_tau)``.

    :param quantiles: Quantiles, shape ``(batch_size, n_tau, n_actions)``
    :param taus: Their fractions ``(batch_size, n_tau)``; if given the quantiles are ordered by fraction first,
        otherwise they must already be in increasing fraction order
    :param tail_fraction: Share of the fractions in each tail
    :return: One value per sample, shape ``(batch_size,)``
    """
    if quantiles.ndim != 3:
        raise ValueError(f"quantiles must have shape (batch_size, n_tau, n_actions), got {tuple(quantiles.shape)}")
    n_tau = quantiles.shape[1]
    n_tail = math.floor(tail_fraction * n_tau + 1e-9)
    if n_tail < 1:
        raise ValueError(f"tail_fraction={tail_fraction} of n_tau={n_tau} fractions leaves no quantile in the tails")
    if taus is not None:
        order = taus.argsort(dim=1)  # (batch_size, n_tau)
        quantiles = quantiles.gather(1, order.unsqueeze(-1).expand_as(quantiles))
    upper = quantiles[:, -n_tail:].mean(dim=1)  # (batch_size, n_actions)
    lower = quantiles[:, :n_tail].mean(dim=1)  # (batch_size, n_actions)
    return (upper - lower).max(dim=1).values


class MultiRobotExtractor(BaseFeaturesExtractor):
    """
    Lin et al.'s state encoder for the 39-D robot observation: three entity encoders, each Linear + activation,
    for the ego part (goal and own velocity, 4), the static obstacles (5 x [x, y, r] = 15) and the other robots
    (5 x [x, y, vx, vy] = 20), concatenated (32 + 120 + 160 = 312 features by default).

    :param observation_space: A flat ``Box`` of size ``ego_size + static_size + dynamic_size``
    :param ego_size: Leading entries of the ego part
    :param static_size: Entries of the static obstacles
    :param dynamic_size: Entries of the other robots
    :param ego_dim: Output width of the ego encoder
    :param static_dim: Output width of the static encoder
    :param dynamic_dim: Output width of the dynamic encoder
    :param activation_fn: Activation after each encoder
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        ego_size: int = 4,
        static_size: int = 15,
        dynamic_size: int = 20,
        ego_dim: int = 32,
        static_dim: int = 120,
        dynamic_dim: int = 160,
        activation_fn: type[nn.Module] = nn.ReLU,
    ) -> None:
        obs_size = int(np.prod(observation_space.shape))
        if obs_size != ego_size + static_size + dynamic_size:
            raise ValueError(
                f"MultiRobotExtractor expects {ego_size}+{static_size}+{dynamic_size} observation entries, got {obs_size}"
            )
        super().__init__(observation_space, ego_dim + static_dim + dynamic_dim)
        self.sizes = (ego_size, static_size, dynamic_size)
        self.ego_encoder = nn.Sequential(nn.Linear(ego_size, ego_dim), activation_fn())
        self.static_encoder = nn.Sequential(nn.Linear(static_size, static_dim), activation_fn())
        self.dynamic_encoder = nn.Sequential(nn.Linear(dynamic_size, dynamic_dim), activation_fn())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        ego, static, dynamic = th.flatten(observations, start_dim=1).split(self.sizes, dim=1)
        # (batch_size, ego_dim + static_dim + dynamic_dim)
        return th.cat([self.ego_encoder(ego), self.static_encoder(static), self.dynamic_encoder(dynamic)], dim=1)


class ImplicitQuantileNetwork(BasePolicy):
    """
    Implicit quantile network for IQN: ``Z(s, τ)`` for explicitly given fractions ``τ``.

    ``ψ(s) = torso(features(s))`` (width ``D``), ``φ(τ) = activation(Linear(cos(π i τ), i = 0..n_cos-1))`` (width ``D``),
    ``Z(s, τ) = head(ψ(s) ⊙ φ(τ))``.

    :param observation_space: Observation space
    :param action_space: Action space
    :param features_extractor: Features extractor
    :param features_dim: Number of features
    :param net_arch: Hidden layers of the head, after the Hadamard product
    :param torso_arch: Hidden layers between the features and the Hadamard product (empty: the features are ``ψ(s)``)
    :param n_cos: Number of cosine features of the fraction embedding
    :param n_tau_act: Number of fractions of the risk-neutral ``_predict``
    :param activation_fn: Activation function
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    """

    action_space: spaces.Discrete
    cos_frequencies: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | None = None,
        torso_arch: list[int] | None = None,
        n_cos: int = 64,
        n_tau_act: int = 32,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
    ):
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        _check_positive_int("n_cos", n_cos)
        _check_positive_int("n_tau_act", n_tau_act)
        if net_arch is None:
            net_arch = [64]
        if torso_arch is None:
            torso_arch = [64]

        self.net_arch = net_arch
        self.torso_arch = torso_arch
        self.activation_fn = activation_fn
        self.features_dim = features_dim
        self.n_cos = n_cos
        self.n_tau_act = n_tau_act
        self.embedding_dim = torso_arch[-1] if len(torso_arch) > 0 else features_dim
        action_dim = int(self.action_space.n)  # number of actions

        self.torso = nn.Sequential(*create_mlp(features_dim, -1, torso_arch, activation_fn))
        self.tau_embedding = nn.Sequential(nn.Linear(n_cos, self.embedding_dim), activation_fn())
        self.head = nn.Sequential(*create_mlp(self.embedding_dim, action_dim, net_arch, activation_fn))
        # π·i for i = 0..n_cos-1 (i starts at 0, as in Dabney et al. and Lin et al.)
        self.register_buffer("cos_frequencies", th.arange(n_cos, dtype=th.float32) * math.pi, persistent=False)

    @property
    def device(self) -> th.device:
        """The device of the network (read from a buffer: BaseModel's walk over all parameters costs ~10 us a call)."""
        return self.cos_frequencies.device

    def embed_taus(self, taus: th.Tensor) -> th.Tensor:
        """
        :param taus: Fractions, shape ``(batch_size, n_tau)``
        :return: The fraction embedding ``φ(τ)``, shape ``(batch_size, n_tau, embedding_dim)``
        """
        cos = th.cos(taus.unsqueeze(-1) * self.cos_frequencies)  # (batch_size, n_tau, n_cos)
        return self.tau_embedding(cos)

    def forward(self, obs: PyTorchObs, taus: th.Tensor) -> th.Tensor:
        """
        Predict the quantiles at the given fractions.

        :param obs: Observation, batch of ``batch_size``
        :param taus: Fractions in ``[0, 1]``, shape ``(batch_size, n_tau)`` (or ``(1, n_tau)``, shared by all rows)
        :return: The quantiles of every action, shape ``(batch_size, n_tau, n_actions)``
        """
        state_embedding = self.torso(self.extract_features(obs, self.features_extractor))  # (batch_size, embedding_dim)
        if taus.ndim != 2 or taus.shape[0] not in (1, state_embedding.shape[0]):
            raise ValueError(
                f"taus must have shape ({state_embedding.shape[0]}, n_tau) or (1, n_tau), got {tuple(taus.shape)}"
            )
        tau_embedding = self.embed_taus(taus.to(state_embedding.dtype))  # (batch_size, n_tau, embedding_dim)
        hidden = state_embedding.unsqueeze(1) * tau_embedding  # (batch_size, n_tau, embedding_dim)
        return self.head(hidden)  # (batch_size, n_tau, n_actions)

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        # Risk-neutral greedy action on the midpoint grid
        taus = midpoint_fractions(_batch_size(observation), self.n_tau_act, self.device)
        q_values = self(observation, taus).mean(dim=1)  # (batch_size, n_actions)
        return q_values.argmax(dim=1).reshape(-1)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                torso_arch=self.torso_arch,
                features_dim=self.features_dim,
                n_cos=self.n_cos,
                n_tau_act=self.n_tau_act,
                activation_fn=self.activation_fn,
                features_extractor=self.features_extractor,
            )
        )
        return data
