"""Policies for IQN: an implicit quantile network ``Z(s, τ)`` evaluated at explicit fractions, with CVaR acting."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    NatureCNN,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_guider.common.risk import RiskAdapter, RiskDistortion, check_alpha
from sb3_guider.iqn.networks import (
    ImplicitQuantileNetwork,
    MultiRobotExtractor,
    _batch_size,
    _check_positive_int,
    midpoint_fractions,
    quantile_uncertainty,
)


def parameter_ids(networks: Iterable[nn.Module]) -> tuple[int, ...]:
    """The ids of every module's parameters (a walk of the modules' dicts: 25 us for IQN's two networks here, 40 us
    through ``parameters()``), to notice a layer or parameter replaced inside a network."""
    ids: list[int] = []
    modules = list(networks)
    while modules:
        module = modules.pop()
        ids.extend(map(id, module._parameters.values()))
        modules.extend(child for child in module._modules.values() if child is not None)
    return tuple(ids)


class LayerWatch:
    """
    Notices a layer or parameter replaced inside ``networks`` (``net.head[0] = nn.Linear(...)``,
    ``load_state_dict(assign=True)``): :meth:`changed` compares the ids of their parameters (:func:`parameter_ids`)
    with the last call's.

    :param networks: The networks to watch
    """

    def __init__(self, networks: Iterable[nn.Module]) -> None:
        self.networks = tuple(networks)
        self._ids = parameter_ids(self.networks)

    def changed(self) -> bool:
        """Whether a parameter of the networks is another object than at the last call (or at construction)."""
        ids, self._ids = self._ids, parameter_ids(self.networks)
        return ids != self._ids


def _default_arch(features_extractor_class: type[BaseFeaturesExtractor]) -> tuple[list[int], list[int]]:
    """Default ``(torso_arch, net_arch)`` for a features extractor."""
    if issubclass(features_extractor_class, MultiRobotExtractor):
        return [], [156, 156]
    if issubclass(features_extractor_class, NatureCNN):
        return [], [512]
    return [64], [64]


#: Constructor arguments that the IQN-family policies took in earlier versions for a part that a subclass in a higher
#: layer now owns, with what to do when a zip that still passes one cannot be loaded. ``pgm_config``: the Policy
#: Guidance Model, now in the guided policies of :mod:`sb3_guider.guidance.policies`.
MOVED_ARGUMENTS: dict[str, str] = {
    "pgm_config": "the zip holds a PGM-guided model saved by an older sb3_guider; import sb3_guider.guidance before "
    "loading it (its guided policies take pgm_config), or load it with sb3_guider.guidance.load_model(IQN, path)",
}

#: ``(policy class, moved argument) -> the subclass that owns the argument``, see :func:`register_argument_owner`.
_ARGUMENT_OWNERS: dict[tuple[type, str], type] = {}


def register_argument_owner(policy_class: type[IQNPolicy], argument: str, owner: type[IQNPolicy]) -> None:
    """
    Construct ``owner`` wherever ``policy_class`` is constructed with ``argument``, one of :data:`MOVED_ARGUMENTS`:
    a zip saved before the argument moved out of ``policy_class`` names ``policy_class`` (pickled by reference) and
    holds the argument in its ``policy_kwargs``. The higher layer that defines ``owner`` registers it when it is
    imported, so that this module imports nothing of that layer.

    :param policy_class: An IQN-family policy class (that class only: each subclass has its own owner)
    :param argument: The moved constructor argument
    :param owner: A subclass of ``policy_class`` that takes ``argument``
    """
    if argument not in MOVED_ARGUMENTS:
        raise ValueError(f"{argument!r} is not a moved argument ({', '.join(MOVED_ARGUMENTS)})")
    if not issubclass(owner, policy_class):
        raise TypeError(f"{owner.__name__} must be a subclass of {policy_class.__name__}")
    _ARGUMENT_OWNERS[(policy_class, argument)] = owner


class IQNPolicy(BasePolicy):
    """
    Policy class with implicit quantile and target networks for IQN, acting on a distorted expectation.

    Acting: ``K = n_tau_act`` base fractions ``u_k`` (``u_k ~ U(0, 1)``, or the midpoint grid ``(k + 0.5) / K`` when
    ``deterministic=True``) are mapped to ``τ_k = α·u_k`` (CVaR_α, one ``α`` per sample) or to ``risk_distortion(u_k)``
    when a distortion is set; the action is ``argmax_a mean_k Z(s, τ_k)[a]``. A :class:`~sb3_guider.common.risk.RiskAdapter`
    in ``risk_adapter`` overrides ``α`` in :meth:`predict`; a ``q_value_hook`` ``(obs, values) -> values`` reshapes the
    values before the argmax (the PGM guidance during collection, a collision veto). The PGM-guided policies, which
    keep a Policy Guidance Model with the policy, are its subclasses in :mod:`sb3_guider.guidance.policies`.

    :param observation_space: Observation space
    :param action_space: Action space
    :param lr_schedule: Learning rate schedule (could be constant)
    :param n_tau_act: Number of fractions ``K`` for acting
    :param n_cos: Number of cosine features of the fraction embedding
    :param net_arch: Hidden layers of the head, after the Hadamard product
    :param torso_arch: Hidden layers between the features and the Hadamard product
    :param activation_fn: Activation function
    :param features_extractor_class: Features extractor to use.
    :param features_extractor_kwargs: Keyword arguments to pass to the features extractor.
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` by default
    :param optimizer_kwargs: Additional keyword arguments, excluding the learning rate, to pass to the optimizer
        (``None``: ``{"fused": True}`` for Adam, the fused kernel; what you pass is used as it is)
    :param alpha: CVaR level in ``(0, 1]`` for acting, a scalar or one value per sample (1 is risk-neutral)
    :param risk_distortion: Optional map ``u -> τ`` (see :mod:`sb3_guider.common.risk`) used instead of CVaR_α
    """

    quantile_net: ImplicitQuantileNetwork
    quantile_net_target: ImplicitQuantileNetwork
    action_space: spaces.Discrete

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        """
        Construct the registered owner (:func:`register_argument_owner`) instead of ``cls`` when called with a moved
        argument (:data:`MOVED_ARGUMENTS`), as ``IQN.load`` calls the class a zip saved by an older version names;
        Python then calls the owner's ``__init__`` with the same arguments.

        :param args: The constructor's positional arguments
        :param kwargs: The constructor's keyword arguments
        :return: A new, uninitialised instance of ``cls`` or of its owner
        """
        for argument in sorted(MOVED_ARGUMENTS.keys() & kwargs.keys()):
            owner = _ARGUMENT_OWNERS.get((cls, argument))
            if owner is not None:
                return super().__new__(owner)
            if not any(issubclass(cls, o) for (_, name), o in _ARGUMENT_OWNERS.items() if name == argument):
                raise TypeError(
                    f"{cls.__module__}.{cls.__qualname__} does not take {argument!r} and no registered subclass of it "
                    f"does: {MOVED_ARGUMENTS[argument]}"
                )
        return super().__new__(cls)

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
    ):
        if optimizer_class is th.optim.Adam and optimizer_kwargs is None:
            # The default: the fused Adam kernel makes a gradient step of Lin's network ~15 % faster on a CPU than the
            # per-parameter loop PyTorch picks there; same update rule. Given optimizer_kwargs are used as they are.
            optimizer_kwargs = {"fused": True}
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
        )
        _check_positive_int("n_tau_act", n_tau_act)
        _check_positive_int("n_cos", n_cos)
        default_torso, default_head = _default_arch(features_extractor_class)
        if net_arch is None:
            net_arch = default_head
        if torso_arch is None:
            torso_arch = default_torso

        self.n_tau_act = n_tau_act
        self.n_cos = n_cos
        self.net_arch = net_arch
        self.torso_arch = torso_arch
        self.activation_fn = activation_fn
        self.risk_distortion = risk_distortion
        self.risk_adapter: RiskAdapter | None = None
        self.alpha: float | np.ndarray = 1.0
        self.set_alpha(alpha)
        # Per-call acting state in a plain object: nn.Module.__setattr__ costs several microseconds per assignment,
        # and predict() runs at every environment step
        self._acting = _ActingState()

        self.net_args = {
            "observation_space": self.observation_space,
            "action_space": self.action_space,
            "net_arch": self.net_arch,
            "torso_arch": self.torso_arch,
            "n_cos": self.n_cos,
            "n_tau_act": self.n_tau_act,
            "activation_fn": self.activation_fn,
            "normalize_images": normalize_images,
        }
        self._build(lr_schedule)
        # A hook that may reshape the acting values: the PGM guidance of sb3_guider.guidance.PGMGuidance during
        # collection, or a collision veto (sb3_guider.guidance.SafetyVeto) at evaluation
        self.q_value_hook: Callable[[PyTorchObs, th.Tensor], th.Tensor] | None = None

    def _build(self, lr_schedule: Schedule) -> None:
        """
        Create the network and the optimizer.

        :param lr_schedule: Learning rate schedule
            lr_schedule(1) is the initial learning rate
        """
        self.quantile_net = self.make_quantile_net()
        self.quantile_net_target = self.make_quantile_net()
        self.quantile_net_target.load_state_dict(self.quantile_net.state_dict())
        self.quantile_net_target.set_training_mode(False)

        # Setup optimizer with initial learning rate (the target network is not optimized)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.quantile_net.parameters(),
            lr=lr_schedule(1),
            **self.optimizer_kwargs,
        )

    @property
    def device(self) -> th.device:
        quantile_net = self._modules.get("quantile_net")
        if isinstance(quantile_net, ImplicitQuantileNetwork):
            return quantile_net.device  # BaseModel's walk over all parameters costs ~10 us a call, several a step
        return super().device

    @property
    def last_alpha(self) -> np.ndarray | None:
        """CVaR levels used by the last call to :meth:`predict`, one per sample (for logging)."""
        return self._acting.last_alpha

    @last_alpha.setter
    def last_alpha(self, value: np.ndarray | None) -> None:
        self._acting.last_alpha = value

    def make_quantile_net(self) -> ImplicitQuantileNetwork:
        # Make sure we always have separate networks for features extractors etc
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        return ImplicitQuantileNetwork(**net_args).to(self.device)

    def set_alpha(self, alpha: float | np.ndarray | th.Tensor) -> None:
        """
        Set the CVaR level used for acting.

        :param alpha: A scalar in ``(0, 1]``, or one value per sample (per VecEnv slot), shape ``(n_slots,)``
        """
        check_alpha(alpha)
        if isinstance(alpha, th.Tensor):
            alpha = alpha.detach().cpu().numpy()
        if np.ndim(alpha) == 0:
            self.alpha = float(alpha)
        elif np.ndim(alpha) == 1:
            self.alpha = np.asarray(alpha, dtype=np.float32).copy()
        else:
            raise ValueError(f"alpha must be a scalar or a 1-D array (one value per slot), got shape {np.shape(alpha)}")

    def _alpha_tensor(self, batch_size: int, alpha: float | np.ndarray | None = None) -> th.Tensor:
        """The CVaR levels of a batch, shape ``(batch_size, 1)``."""
        if alpha is None:
            alpha = self.alpha
        if np.ndim(alpha) == 0:
            return th.full((batch_size, 1), float(alpha), device=self.device)
        alpha_array = np.asarray(alpha, dtype=np.float32).reshape(-1)
        if alpha_array.shape[0] != batch_size:
            raise ValueError(f"Got {alpha_array.shape[0]} CVaR levels for a batch of {batch_size} observations")
        return th.as_tensor(alpha_array, device=self.device).unsqueeze(1)

    def acting_taus(self, batch_size: int, deterministic: bool = False, alpha: float | np.ndarray | None = None) -> th.Tensor:
        """
        The fractions at which actions are evaluated.

        :param batch_size: Number of samples
        :param deterministic: Use the midpoint grid instead of uniform draws
        :param alpha: CVaR levels (scalar or ``(batch_size,)``); defaults to ``self.alpha``
        :return: Fractions, shape ``(batch_size, n_tau_act)``, or ``(1, n_tau_act)`` (the same for every sample, which
            the networks broadcast) when deterministic with one CVaR level or a distortion for all samples
        """
        if alpha is None:
            alpha = self.alpha
        if deterministic and isinstance(alpha, np.ndarray) and alpha.ndim == 1 and len(alpha) and (alpha == alpha[0]).all():
            alpha = float(alpha[0])  # one level for the whole batch (a constant risk function): the same fractions
        # One row for all samples when they share it: the fraction embedding is then computed K times, not B * K
        shared = deterministic and (self.risk_distortion is not None or np.ndim(alpha) == 0)
        rows = 1 if shared else batch_size
        if deterministic:
            base = midpoint_fractions(rows, self.n_tau_act, self.device)
        else:
            base = th.rand(batch_size, self.n_tau_act, device=self.device)
        if self.risk_distortion is not None:
            return self.risk_distortion(base)
        return self._alpha_tensor(rows, alpha) * base  # (rows, n_tau_act)

    def q_values(self, obs: PyTorchObs, deterministic: bool = False, alpha: float | np.ndarray | None = None) -> th.Tensor:
        """
        Distorted expectation of the return of every action (CVaR_α by default).

        :param obs: Observation
        :param deterministic: Use the midpoint fraction grid
        :param alpha: CVaR levels (scalar or one per sample); defaults to ``self.alpha``
        :return: Values, shape ``(batch_size, n_actions)``
        """
        taus = self.acting_taus(_batch_size(obs), deterministic, alpha)
        return self._acting_values(obs, taus)

    def _acting_values(self, obs: PyTorchObs, taus: th.Tensor) -> th.Tensor:
        """
        ``quantile_net(obs, taus).mean(dim=1)``. Without autograd, through
        :meth:`~sb3_guider.iqn.fast.explicit_backward.ExplicitBackward.mean_quantiles` where it covers the network: the
        same values up to rounding, less dispatch and one product fewer (1.26-1.34 vs 1.41-1.53 ms for the K = 32
        fractions of 21 robots here, interleaved). One row of fractions for all samples is embedded once, as the
        module does.
        """
        passes = None if th.is_grad_enabled() else self._explicit_forward()
        if passes is None:
            return self.quantile_net(obs, taus).mean(dim=1)
        return passes.mean_quantiles(obs, taus)

    def _explicit_forward(self) -> Any:
        """The :class:`~sb3_guider.iqn.fast.explicit_backward.ExplicitBackward` of ``quantile_net`` or None, cached while
        the network and its parameters stay the same objects (checked at every call, see :class:`LayerWatch`)."""
        from sb3_guider.iqn.fast.explicit_backward import ExplicitBackward, explicit_backward_for  # (imports this module)

        net = self.quantile_net
        cached = getattr(self, "_explicit_forward_cache", None)
        if cached is None or cached[0] is not net or cached[1].changed():
            passes = explicit_backward_for(net)
            cached = (net, LayerWatch((net,)), passes if isinstance(passes, ExplicitBackward) else None)
            self._explicit_forward_cache = cached
        return cached[2]

    def forward(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, obs: PyTorchObs, deterministic: bool = True, alpha: float | np.ndarray | None = None) -> th.Tensor:
        if alpha is None:
            alpha = self._acting.call_alpha
        q_values = self.q_values(obs, deterministic, alpha)  # (batch_size, n_actions)
        if self.q_value_hook is not None:
            q_values = self.q_value_hook(obs, q_values)
        return q_values.argmax(dim=1).reshape(-1)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Get the policy action from an observation; with a ``risk_adapter`` set, it first resets the adapter's state of
        the slots in ``episode_start`` and asks it for the CVaR level of every sample.

        :param observation: the input observation
        :param state: The last hidden states (unused, passed through)
        :param episode_start: The slots whose episode starts with this observation
        :param deterministic: Act on the midpoint fraction grid (reproducible) instead of random fractions
        :return: the actions and the (unchanged) state
        """
        vectorized = self.is_vectorized_observation(observation)
        batched = observation if vectorized else _add_batch_dim(observation)
        first = next(iter(batched.values())) if isinstance(batched, dict) else batched
        batch_size = len(first)
        alpha: np.ndarray | None = None
        if self.risk_adapter is not None:
            if episode_start is not None:
                self.risk_adapter.reset(np.asarray(episode_start, dtype=bool).reshape(batch_size))
            quantiles = None
            if getattr(self.risk_adapter, "needs_quantiles", False):
                quantiles = self.risk_neutral_quantiles(batched)
            alpha = np.asarray(self.risk_adapter.alpha(batched, quantiles), dtype=np.float32).reshape(-1)
            check_alpha(alpha)
        self._acting.call_alpha = alpha
        try:
            actions, state = super().predict(observation, state, episode_start, deterministic)
        finally:
            self._acting.call_alpha = None
        observe_actions = getattr(self.risk_adapter, "observe_actions", None)
        if observe_actions is not None:
            observe_actions(batched, np.asarray(actions).reshape(batch_size), lambda taus: self.quantiles_at(batched, taus))
        if alpha is not None:
            self._acting.last_alpha = alpha
        elif np.ndim(self.alpha) == 0:
            self._acting.last_alpha = np.full(batch_size, self.alpha, dtype=np.float32)
        else:
            self._acting.last_alpha = np.asarray(self.alpha, dtype=np.float32)
        return actions, state

    def risk_neutral_quantiles(self, observation: np.ndarray | dict[str, np.ndarray] | PyTorchObs) -> th.Tensor:
        """
        Quantiles at the sorted midpoint grid of ``n_tau_act`` fractions (no gradient).

        :param observation: A batch of observations (numpy or tensor)
        :return: Quantiles, shape ``(batch_size, n_tau_act, n_actions)``
        """
        obs_tensor: PyTorchObs
        if isinstance(observation, th.Tensor):
            obs_tensor = observation
        elif isinstance(observation, dict) and all(isinstance(v, th.Tensor) for v in observation.values()):
            obs_tensor = {key: th.as_tensor(value) for key, value in observation.items()}
        else:
            obs_tensor, _ = self.obs_to_tensor(observation)  # type: ignore[arg-type]
        with th.no_grad():
            passes = self._explicit_forward()
            if passes is None:
                return self.quantile_net(obs_tensor, midpoint_fractions(_batch_size(obs_tensor), self.n_tau_act, self.device))
            # The module's values bit for bit, with less dispatch and the fractions embedded once for the whole batch
            # (a risk rule that reads U(s) pays this pass at every decision)
            return passes.quantiles(obs_tensor, midpoint_fractions(1, self.n_tau_act, self.device))

    def quantiles_at(self, observation: np.ndarray | dict[str, np.ndarray], taus: np.ndarray | th.Tensor) -> np.ndarray:
        """
        Risk-neutral quantiles at the same fractions ``taus`` ``(n_tau,)`` for every sample (no gradient).

        :return: ``(batch_size, n_tau, n_actions)``
        """
        obs_tensor, _ = self.obs_to_tensor(observation)
        fractions = th.as_tensor(taus, dtype=th.float32, device=self.device).reshape(1, -1)
        with th.no_grad():
            quantiles = self.quantile_net(obs_tensor, fractions.expand(_batch_size(obs_tensor), -1))
        return quantiles.cpu().numpy()

    def uncertainty(
        self, observation: np.ndarray | dict[str, np.ndarray] | PyTorchObs, tail_fraction: float = 0.1
    ) -> np.ndarray:
        """
        Uncertainty ``U(s)`` of GUIDER Eq. 2 on the sorted midpoint grid of ``n_tau_act`` fractions:
        ``max_a`` (mean of the top ``m`` quantiles - mean of the bottom ``m``), ``m = floor(tail_fraction * n_tau_act)``.

        Larger means a wider return distribution (more uncertain). It is ``>= 0`` when the network's quantiles grow
        with the fraction, as a trained one's do; nothing enforces that, so an untrained (or barely trained)
        network can give negative values.

        :param observation: A batch of observations
        :param tail_fraction: Share of the fractions in each tail
        :return: One value per sample, a numpy array of shape ``(batch_size,)`` (as SB3's ``predict`` returns numpy)
        """
        return self._uncertainty_tensor(observation, tail_fraction).cpu().numpy()

    def _uncertainty_tensor(
        self, observation: np.ndarray | dict[str, np.ndarray] | PyTorchObs, tail_fraction: float = 0.1
    ) -> th.Tensor:
        """:meth:`uncertainty` as a tensor on the policy's device (for internal callers that stay in torch)."""
        return quantile_uncertainty(self.risk_neutral_quantiles(observation), tail_fraction=tail_fraction)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                n_tau_act=self.n_tau_act,
                n_cos=self.n_cos,
                net_arch=self.net_arch,
                torso_arch=self.torso_arch,
                activation_fn=self.activation_fn,
                lr_schedule=self._dummy_schedule,  # dummy lr schedule, not needed for loading policy alone
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                features_extractor_class=self.features_extractor_class,
                features_extractor_kwargs=self.features_extractor_kwargs,
                alpha=self.alpha,
                risk_distortion=self.risk_distortion,
            )
        )
        return data

    def set_training_mode(self, mode: bool) -> None:
        """
        Put the policy in either training or evaluation mode.
        This affects certain modules, such as batch normalisation and dropout.

        :param mode: if true, set to training mode, else set to evaluation mode
        """
        # predict() calls this at every step; walking all submodules each time costs ~10 % of a CartPole run.
        if self.training == mode and self.quantile_net.training == mode:
            return
        modules = list(self.quantile_net.modules())
        if all(type(module).train is nn.Module.train for module in modules):
            # What nn.Module.train() does to each module, without its recursive calls and __setattr__ checks (a third
            # of the cost for Lin's network; twice per training round). Modules with their own train() get it called.
            for module in modules:
                object.__setattr__(module, "training", mode)
        else:
            self.quantile_net.set_training_mode(mode)
        self.training = mode


class _ActingState:
    """What one call to :meth:`IQNPolicy.predict` hands to ``_predict`` and leaves for logging."""

    __slots__ = ("call_alpha", "last_alpha")

    def __init__(self) -> None:
        self.call_alpha: np.ndarray | None = None  # the risk adapter's levels for the call in progress
        self.last_alpha: np.ndarray | None = None  # the levels of the last call, one per sample


def _add_batch_dim(observation: np.ndarray | dict[str, np.ndarray]) -> np.ndarray | dict[str, np.ndarray]:
    if isinstance(observation, dict):
        return {key: np.expand_dims(np.asarray(value), 0) for key, value in observation.items()}
    return np.expand_dims(np.asarray(observation), 0)


MlpPolicy = IQNPolicy


class MultiRobotPolicy(IQNPolicy):
    """
    IQN policy with Lin et al.'s network for the 39-D multi-robot observation (100,453 parameters per network with
    9 actions): :class:`MultiRobotExtractor` (4→32, 15→120, 20→160, concatenated to 312), cosine embedding 64→312,
    Hadamard product, head 312→156→156→n_actions. Same parameters as :class:`IQNPolicy`.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = MultiRobotExtractor,
        **kwargs: Any,
    ):
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


class CnnPolicy(IQNPolicy):
    """
    IQN policy for image observations (``NatureCNN`` features are ``ψ(s)``, head ``[512]``).
    Same parameters as :class:`IQNPolicy`.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN,
        **kwargs: Any,
    ):
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


class MultiInputPolicy(IQNPolicy):
    """IQN policy for ``Dict`` observations (``CombinedExtractor``). Same parameters as :class:`IQNPolicy`."""

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        **kwargs: Any,
    ):
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )
