"""Policies for IEQN: an implicit expectile network ``E_θ(s, τ)`` with a fraction mapper ``M_φ(s, τ)``.

The expectile network is :class:`~sb3_guider.iqn.networks.ImplicitQuantileNetwork` (same features extractor, torso,
cosine embedding and head); the mapper reuses its state embedding ``ψ(s)``. Calling the network returns *imputed
quantiles* ``Q(s, τ)[b] = E_θ(s, M_φ(s, τ)[b])[b]``, so the quantile-based hooks of
:class:`~sb3_guider.iqn.policies.IQNPolicy` (risk adapters, ``quantiles_at``, ``uncertainty``) work unchanged.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    NatureCNN,
    create_mlp,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_guider.common.risk import RiskDistortion
from sb3_guider.iqn.networks import ImplicitQuantileNetwork, MultiRobotExtractor, _batch_size
from sb3_guider.iqn.policies import IQNPolicy

#: Fractions are clamped to ``[FRACTION_EPS, 1 - FRACTION_EPS]`` before the logit of the mapper.
FRACTION_EPS = 1e-6

#: Expectile fraction of the mean (the 0.5-expectile is the mean).
MEAN_FRACTION = 0.5


def _check_arch(name: str, arch: Any) -> None:
    if not isinstance(arch, (list, tuple)) or not all(
        isinstance(width, (int, np.integer)) and not isinstance(width, bool) and width > 0 for width in arch
    ):
        raise ValueError(f"{name} must be a list of positive layer widths, got {arch!r}")


def _frozen_call(module: nn.Module, inputs: th.Tensor) -> th.Tensor:
    """``module(inputs)`` with detached parameters: gradients reach ``inputs`` but not the module's parameters."""
    params = {name: param.detach() for name, param in module.named_parameters()}
    return th.func.functional_call(module, params, (inputs,))


class ImplicitExpectileNetwork(ImplicitQuantileNetwork):
    """
    Expectile network ``E_θ(s, τ)`` (an :class:`ImplicitQuantileNetwork` whose outputs are read as expectiles) and
    fraction mapper ``M_φ(s, τ) = sigmoid(logit(τ) + h_φ(ψ(s) ⊙ φ'(τ))) ∈ (0, 1)^n_actions``, mapping a quantile
    fraction to the expectile fraction whose expectile is that quantile. ``ψ(s)`` is the expectile network's state
    embedding, ``φ'`` a second cosine embedding and ``h_φ`` an MLP whose last layer starts at zero (``M`` starts as the
    identity). ``θ``: features extractor, torso, ``tau_embedding``, ``head``; ``φ``: ``mapper_embedding``, ``mapper_head``.

    Calling the network gives the imputed quantiles ``Q(s, τ)[b] = E_θ(s, M_φ(s, τ)[b])[b]``.

    :param observation_space: Observation space
    :param action_space: Action space
    :param features_extractor: Features extractor
    :param features_dim: Number of features
    :param net_arch: Hidden layers of the expectile head, after the Hadamard product
    :param torso_arch: Hidden layers between the features and the Hadamard product (empty: the features are ``ψ(s)``)
    :param mapper_arch: Hidden layers of the mapper head ``h_φ``
    :param n_cos: Number of cosine features of both fraction embeddings
    :param n_tau_act: Number of fractions of acting (kept for the policy)
    :param activation_fn: Activation function
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | None = None,
        torso_arch: list[int] | None = None,
        mapper_arch: list[int] | None = None,
        n_cos: int = 64,
        n_tau_act: int = 32,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
    ):
        super().__init__(
            observation_space,
            action_space,
            features_extractor,
            features_dim,
            net_arch=net_arch,
            torso_arch=torso_arch,
            n_cos=n_cos,
            n_tau_act=n_tau_act,
            activation_fn=activation_fn,
            normalize_images=normalize_images,
        )
        if mapper_arch is None:
            mapper_arch = [64]
        _check_arch("mapper_arch", mapper_arch)
        self.mapper_arch = list(mapper_arch)
        action_dim = int(self.action_space.n)
        self.mapper_embedding = nn.Sequential(nn.Linear(n_cos, self.embedding_dim), activation_fn())
        self.mapper_head = nn.Sequential(*create_mlp(self.embedding_dim, action_dim, self.mapper_arch, activation_fn))
        last_layer = self.mapper_head[-1]
        assert isinstance(last_layer, nn.Linear)
        nn.init.zeros_(last_layer.weight)
        nn.init.zeros_(last_layer.bias)

    def mapper_parameters(self) -> Iterator[nn.Parameter]:
        """The mapper's parameters ``φ``."""
        yield from self.mapper_embedding.parameters()
        yield from self.mapper_head.parameters()

    def expectile_parameters(self) -> Iterator[nn.Parameter]:
        """The expectile network's parameters ``θ`` (every parameter that is not the mapper's)."""
        mapper_ids = {id(param) for param in self.mapper_parameters()}
        yield from (param for param in self.parameters() if id(param) not in mapper_ids)

    def state_embedding(self, obs: PyTorchObs) -> th.Tensor:
        """
        :param obs: Observation, batch of ``batch_size``
        :return: ``ψ(s)``, shape ``(batch_size, embedding_dim)``
        """
        return self.torso(self.extract_features(obs, self.features_extractor))

    @staticmethod
    def _check_taus(taus: th.Tensor, batch_size: int) -> None:
        if taus.ndim != 2 or taus.shape[0] not in (1, batch_size):
            raise ValueError(f"taus must have shape ({batch_size}, n_tau) or (1, n_tau), got {tuple(taus.shape)}")

    def expectiles_from_embedding(self, state_embedding: th.Tensor, taus: th.Tensor, frozen: bool = False) -> th.Tensor:
        """
        ``E_θ(s, τ)`` from a state embedding.

        :param state_embedding: ``ψ(s)``, shape ``(batch_size, embedding_dim)``
        :param taus: Expectile fractions, shape ``(batch_size, n_tau)`` (or ``(1, n_tau)``, shared by all rows)
        :param frozen: Evaluate the embedding and head with detached parameters (gradients still reach the inputs)
        :return: Expectiles of every action, shape ``(batch_size, n_tau, n_actions)``
        """
        self._check_taus(taus, state_embedding.shape[0])
        cos = th.cos(taus.to(state_embedding.dtype).unsqueeze(-1) * self.cos_frequencies)  # (batch_size, n_tau, n_cos)
        if frozen:
            tau_embedding = _frozen_call(self.tau_embedding, cos)  # (batch_size, n_tau, embedding_dim)
            return _frozen_call(self.head, state_embedding.unsqueeze(1) * tau_embedding)  # (batch_size, n_tau, n_actions)
        tau_embedding = self.tau_embedding(cos)  # (batch_size, n_tau, embedding_dim)
        return self.head(state_embedding.unsqueeze(1) * tau_embedding)  # (batch_size, n_tau, n_actions)

    def mapped_fractions_from_embedding(self, state_embedding: th.Tensor, taus: th.Tensor) -> th.Tensor:
        """
        ``M_φ(s, τ)`` from a state embedding.

        :param state_embedding: ``ψ(s)``, shape ``(batch_size, embedding_dim)``
        :param taus: Quantile fractions in ``[0, 1]``, shape ``(batch_size, n_tau)`` (or ``(1, n_tau)``)
        :return: Expectile fractions in ``(0, 1)`` for every action, shape ``(batch_size, n_tau, n_actions)``
        """
        self._check_taus(taus, state_embedding.shape[0])
        taus = taus.to(state_embedding.dtype).clamp(FRACTION_EPS, 1.0 - FRACTION_EPS)  # (batch_size, n_tau)
        cos = th.cos(taus.unsqueeze(-1) * self.cos_frequencies)  # (batch_size, n_tau, n_cos)
        offset = self.mapper_head(state_embedding.unsqueeze(1) * self.mapper_embedding(cos))  # (batch_size, n_tau, n_actions)
        return th.sigmoid(th.logit(taus).unsqueeze(-1) + offset)

    def quantiles_from_embedding(self, state_embedding: th.Tensor, taus: th.Tensor) -> th.Tensor:
        """
        Imputed quantiles of every action, ``Q(s, τ)[b] = E_θ(s, M_φ(s, τ)[b])[b]`` (one expectile pass at the
        ``n_tau * n_actions`` mapped fractions, then the diagonal).

        :param state_embedding: ``ψ(s)``, shape ``(batch_size, embedding_dim)``
        :param taus: Quantile fractions, shape ``(batch_size, n_tau)`` (or ``(1, n_tau)``)
        :return: Quantiles, shape ``(batch_size, n_tau, n_actions)``
        """
        batch_size, n_actions = state_embedding.shape[0], int(self.action_space.n)
        mapped = self.mapped_fractions_from_embedding(state_embedding, taus)  # (batch_size, n_tau, n_actions)
        n_tau = mapped.shape[1]
        mapped = mapped.expand(batch_size, n_tau, n_actions).reshape(batch_size, n_tau * n_actions)
        expectiles = self.expectiles_from_embedding(state_embedding, mapped)  # (batch_size, n_tau * n_actions, n_actions)
        expectiles = expectiles.view(batch_size, n_tau, n_actions, n_actions)  # [..., fraction of action b, action c]
        return expectiles.diagonal(dim1=2, dim2=3)  # (batch_size, n_tau, n_actions)

    def action_quantiles_from_embedding(
        self, state_embedding: th.Tensor, taus: th.Tensor, actions: th.Tensor, train_expectiles: bool = True
    ) -> th.Tensor:
        """
        Imputed quantiles of one action per sample, ``q_k = E_θ(s, M_φ(s, τ_k)[a])[a]``.

        :param state_embedding: ``ψ(s)``, shape ``(batch_size, embedding_dim)``
        :param taus: Quantile fractions, shape ``(batch_size, n_tau)`` (or ``(1, n_tau)``)
        :param actions: Action indices, shape ``(batch_size,)`` or ``(batch_size, 1)``
        :param train_expectiles: Let gradients reach ``θ`` (``ψ``, the expectile embedding and head); when False only
            the mapper ``φ`` gets gradients
        :return: Quantiles, shape ``(batch_size, n_tau)``
        """
        batch_size = state_embedding.shape[0]
        embedding = state_embedding if train_expectiles else state_embedding.detach()
        mapped = self.mapped_fractions_from_embedding(embedding, taus)  # (batch_size, n_tau, n_actions)
        index = actions.long().view(-1, 1, 1).expand(batch_size, mapped.shape[1], 1)  # (batch_size, n_tau, 1)
        mapped = mapped.expand(batch_size, -1, -1).gather(dim=2, index=index).squeeze(dim=2)  # (batch_size, n_tau)
        expectiles = self.expectiles_from_embedding(embedding, mapped, frozen=not train_expectiles)
        return expectiles.gather(dim=2, index=index).squeeze(dim=2)  # (batch_size, n_tau)

    def expectiles(self, obs: PyTorchObs, taus: th.Tensor) -> th.Tensor:
        """
        :param obs: Observation, batch of ``batch_size``
        :param taus: Expectile fractions, shape ``(batch_size, n_tau)`` (or ``(1, n_tau)``)
        :return: ``E_θ(s, τ)``, shape ``(batch_size, n_tau, n_actions)``
        """
        return self.expectiles_from_embedding(self.state_embedding(obs), taus)

    def mapped_fractions(self, obs: PyTorchObs, taus: th.Tensor) -> th.Tensor:
        """
        :param obs: Observation, batch of ``batch_size``
        :param taus: Quantile fractions, shape ``(batch_size, n_tau)`` (or ``(1, n_tau)``)
        :return: ``M_φ(s, τ)``, shape ``(batch_size, n_tau, n_actions)``
        """
        return self.mapped_fractions_from_embedding(self.state_embedding(obs), taus)

    def mean_values(self, obs: PyTorchObs) -> th.Tensor:
        """
        :param obs: Observation, batch of ``batch_size``
        :return: The mean return of every action, ``E_θ(s, 0.5)``, shape ``(batch_size, n_actions)``
        """
        half = th.full((1, 1), MEAN_FRACTION, device=self.device)
        return self.expectiles(obs, half).squeeze(dim=1)

    def forward(self, obs: PyTorchObs, taus: th.Tensor) -> th.Tensor:
        """
        Imputed quantiles at the given fractions.

        :param obs: Observation, batch of ``batch_size``
        :param taus: Quantile fractions in ``[0, 1]``, shape ``(batch_size, n_tau)`` (or ``(1, n_tau)``)
        :return: The quantiles of every action, shape ``(batch_size, n_tau, n_actions)``
        """
        return self.quantiles_from_embedding(self.state_embedding(obs), taus)

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        # Risk-neutral greedy action: argmax of the mean (the 0.5-expectile)
        return self.mean_values(observation).argmax(dim=1).reshape(-1)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(mapper_arch=self.mapper_arch)
        return data


class IEQNPolicy(IQNPolicy):
    """
    Policy class for IEQN: an :class:`ImplicitExpectileNetwork` (expectiles + fraction mapper) and its target copy,
    both under the names ``quantile_net`` / ``quantile_net_target`` of :class:`~sb3_guider.iqn.policies.IQNPolicy`
    (calling them gives imputed quantiles; one optimizer trains ``θ`` and ``φ``).

    Acting: risk-neutral (``alpha = 1``, no distortion) is ``argmax_b E_θ(s, 0.5)[b]``, one pass at the mean fraction.
    Otherwise (CVaR ``alpha < 1``, scalar or per sample, or a ``risk_distortion``) the action is
    ``argmax_b mean_k Q(s, τ_k)[b]`` over the imputed quantiles at ``τ_k = α·u_k`` (or ``risk_distortion(u_k)``),
    ``K = n_tau_act`` base fractions ``u_k`` (uniform, or the midpoint grid when ``deterministic=True``). Samples with
    ``alpha = 1`` in a per-sample batch use the mean. Risk adapters, ``quantiles_at`` and ``uncertainty`` see the
    imputed quantiles.

    :param observation_space: Observation space
    :param action_space: Action space
    :param lr_schedule: Learning rate schedule (could be constant)
    :param n_tau_act: Number of fractions ``K`` for CVaR acting
    :param n_cos: Number of cosine features of the fraction embeddings
    :param net_arch: Hidden layers of the expectile head, after the Hadamard product
    :param torso_arch: Hidden layers between the features and the Hadamard product
    :param activation_fn: Activation function
    :param features_extractor_class: Features extractor to use.
    :param features_extractor_kwargs: Keyword arguments to pass to the features extractor.
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` by default
    :param optimizer_kwargs: Additional keyword arguments, excluding the learning rate, to pass to the optimizer
    :param alpha: CVaR level in ``(0, 1]`` for acting, a scalar or one value per sample (1 is risk-neutral)
    :param risk_distortion: Optional map ``u -> τ`` (see :mod:`sb3_guider.common.risk`) used instead of CVaR_α
    :param mapper_arch: Hidden layers of the mapper head ``h_φ`` (default ``[64]``)
    """

    quantile_net: ImplicitExpectileNetwork
    quantile_net_target: ImplicitExpectileNetwork

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        n_tau_act: int = 32,
        n_cos: int = 64,
        net_arch: list[int] | None = None,
        torso_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        alpha: float | np.ndarray = 1.0,
        risk_distortion: RiskDistortion | None = None,
        mapper_arch: list[int] | None = None,
    ):
        if mapper_arch is None:
            mapper_arch = [64]
        _check_arch("mapper_arch", mapper_arch)
        # Set before the parent's __init__, which builds the networks
        self.mapper_arch = list(mapper_arch)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            n_tau_act,
            n_cos,
            net_arch,
            torso_arch,
            activation_fn,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images,
            optimizer_class,
            optimizer_kwargs,
            alpha,
            risk_distortion,
        )

    def make_quantile_net(self) -> ImplicitExpectileNetwork:
        # Make sure we always have separate networks for features extractors etc
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        return ImplicitExpectileNetwork(**net_args, mapper_arch=self.mapper_arch).to(self.device)

    def q_values(self, obs: PyTorchObs, deterministic: bool = False, alpha: float | np.ndarray | None = None) -> th.Tensor:
        """
        Value of every action: the mean ``E_θ(s, 0.5)`` when risk-neutral, else the distorted expectation (CVaR_α by
        default) of the imputed quantiles.

        :param obs: Observation
        :param deterministic: Use the midpoint fraction grid for CVaR acting
        :param alpha: CVaR levels (scalar or one per sample); defaults to ``self.alpha``
        :return: Values, shape ``(batch_size, n_actions)``
        """
        batch_size = _batch_size(obs)
        state_embedding = self.quantile_net.state_embedding(obs)  # (batch_size, embedding_dim)
        half = th.full((1, 1), MEAN_FRACTION, device=self.device)
        mean = self.quantile_net.expectiles_from_embedding(state_embedding, half).squeeze(dim=1)  # (batch_size, n_actions)
        alphas: th.Tensor | None = None
        if self.risk_distortion is None:
            alphas = self._alpha_tensor(batch_size, alpha)  # (batch_size, 1)
            if bool((alphas >= 1.0).all()):
                return mean
        taus = self.acting_taus(batch_size, deterministic, alpha)  # (batch_size, n_tau_act)
        distorted = self.quantile_net.quantiles_from_embedding(state_embedding, taus).mean(dim=1)  # (batch_size, n_actions)
        if alphas is None:
            return distorted
        return th.where(alphas >= 1.0, mean, distorted)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(mapper_arch=self.mapper_arch)
        return data


MlpPolicy = IEQNPolicy


class MultiRobotPolicy(IEQNPolicy):
    """
    IEQN policy with Lin et al.'s network for the 39-D multi-robot observation (:class:`MultiRobotExtractor`,
    no torso, expectile head ``[156, 156]``). Same (keyword) parameters as :class:`IEQNPolicy`.
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Discrete, lr_schedule: Schedule, **kwargs: Any):
        kwargs.setdefault("features_extractor_class", MultiRobotExtractor)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)


class CnnPolicy(IEQNPolicy):
    """IEQN policy for image observations (``NatureCNN``). Same (keyword) parameters as :class:`IEQNPolicy`."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Discrete, lr_schedule: Schedule, **kwargs: Any):
        kwargs.setdefault("features_extractor_class", NatureCNN)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)


class MultiInputPolicy(IEQNPolicy):
    """IEQN policy for ``Dict`` observations (``CombinedExtractor``). Same (keyword) parameters as :class:`IEQNPolicy`."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Discrete, lr_schedule: Schedule, **kwargs: Any):
        kwargs.setdefault("features_extractor_class", CombinedExtractor)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
