"""IEQN: dual expectile–quantile regression (Jullien et al., UAI 2025), built on :class:`~sb3_guider.iqn.IQN`."""

from __future__ import annotations

import math
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, Schedule

from sb3_guider.common.risk import RiskAdapter
from sb3_guider.ieqn.losses import expectile_loss, pinball_loss
from sb3_guider.ieqn.policies import (
    MEAN_FRACTION,
    CnnPolicy,
    IEQNPolicy,
    ImplicitExpectileNetwork,
    MlpPolicy,
    MultiInputPolicy,
    MultiRobotPolicy,
)
from sb3_guider.iqn.iqn import IQN

SelfIEQN = TypeVar("SelfIEQN", bound="IEQN")


class IEQN(IQN):
    """
    IEQN: jointly learned expectiles and quantiles (Jullien, Deffayet, Renders, Groth, de Rijke, UAI 2025), as
    reconstructed in ``shared/docs/algorithms.md`` §4. A subclass of :class:`~sb3_guider.iqn.IQN`: same replay,
    exploration (per-slot ε-greedy), ``train_freq`` in transitions, target copies, multi-robot VecEnv support and
    save/load; only the networks, the targets and the loss differ.

    Networks (:class:`~sb3_guider.ieqn.policies.ImplicitExpectileNetwork`): expectiles ``E_θ(s, τ)`` and a mapper
    ``M_φ(s, τ)`` from quantile fraction to expectile fraction; imputed quantiles ``Q(s, τ)[b] = E_θ(s, M_φ(s, τ)[b])[b]``.
    One update on a minibatch ``(s, a, r, s', done)``:

    1. target samples ``z_j = r + γ(1 − done) E_θ⁻(s', M_φ⁻(s', τ'_j)[a*])[a*]``, ``τ'_j ~ U(0, 1)``
       (``n_tau_target``), ``a* = argmax_b E_θ⁻(s', 0.5)[b]`` (no gradient);
    2. ``L_E`` = :func:`~sb3_guider.ieqn.losses.expectile_loss` of ``e_i = E_θ(s, τ_i)[a]`` (``n_tau_train`` fractions);
    3. ``L_Q`` = :func:`~sb3_guider.ieqn.losses.pinball_loss` of ``q_k = E_θ(s, M_φ(s, τ_k)[a])[a]`` (``n_tau_train``
       fresh fractions), training ``φ`` only unless ``quantile_loss_trains_expectiles``;
    4. ``L = L_E + λ L_Q`` (``λ = quantile_loss_weight``), Adam, gradient clipping, as IQN.

    Acting: ``argmax_b E_θ(s, 0.5)[b]`` (the mean) when risk-neutral; CVaR_α (policy ``alpha`` or ``risk_adapter``) and
    distortions average the imputed quantiles ``Q(s, α u_k)`` over ``n_tau_act`` fractions (see
    :class:`~sb3_guider.ieqn.policies.IEQNPolicy`).

    Reconstruction: the paper body and the authors' code were not available, so these parts are our reconstruction
    (``algorithms.md`` §4 and §7), not the published method:

    - the mapper's direction and parametrisation: quantile fraction → expectile fraction,
      ``M = sigmoid(logit(τ) + h_φ(ψ(s) ⊙ φ'(τ)))`` on the expectile network's state embedding ``ψ(s)``, with the last
      layer of ``h_φ`` zero-initialised (identity at the start);
    - whether ``L_Q`` also trains ``θ``: a flag, ``quantile_loss_trains_expectiles=False`` (``φ`` only) by default;
    - the loss weight ``λ = 1``;
    - the mean-greedy target action ``a* = argmax_b E_θ⁻(s', 0.5)[b]`` and mean (0.5-expectile) acting.

    :param policy: The policy model to use (MlpPolicy, MultiRobotPolicy, CnnPolicy, MultiInputPolicy)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: The learning rate, it can be a function of the current progress remaining (from 1 to 0)
    :param buffer_size: size of the replay buffer
    :param learning_starts: how many transitions to collect (random actions) before learning starts
    :param batch_size: Minibatch size for each gradient update
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1) default 1 for hard update
    :param gamma: the discount factor
    :param train_freq: Update the model every ``train_freq`` transitions. Alternatively pass a tuple of frequency and
        unit like ``(4, "transition")``, ``(5, "step")`` or ``(2, "episode")``.
    :param gradient_steps: How many gradient steps to do per ``train_freq`` (``-1``: as many as transitions collected)
    :param replay_buffer_class: Replay buffer class to use (for instance ``MultiRobotReplayBuffer``).
        If ``None``, it will be automatically selected.
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation.
    :param optimize_memory_usage: Enable a memory efficient variant of the replay buffer
    :param n_steps: When n_step > 1, uses n-step return (with the NStepReplayBuffer; with ``MultiRobotReplayBuffer``,
        its n-step version ``MultiRobotNStepReplayBuffer``)
    :param target_update_interval: update the target networks every ``target_update_interval`` transitions
    :param exploration_fraction: fraction of entire training period over which the exploration rate is reduced
    :param exploration_initial_eps: initial value of random action probability
    :param exploration_final_eps: final value of random action probability
    :param max_grad_norm: The maximum value for the gradient clipping (if None, no clipping)
    :param n_tau_train: Number of fractions ``N`` per sample of each of the two losses (drawn separately)
    :param n_tau_target: Number of target samples ``N'`` per sample
    :param n_tau_act: Number of fractions ``K`` of CVaR acting (passed to the policy)
    :param quantile_loss_weight: Weight ``λ ≥ 0`` of the quantile loss ``L_Q``
    :param quantile_loss_trains_expectiles: Let ``L_Q`` also train ``θ`` (features, torso, expectile embedding and head)
    :param risk_adapter: Optional :class:`~sb3_guider.common.risk.RiskAdapter` choosing the CVaR level of every slot
        at acting time (collection and ``predict``); its per-slot state is reset when a slot's episode starts
    :param log_uncertainty: Log ``rollout/uncertainty_mean`` (GUIDER's ``U(s)`` on the imputed quantiles)
    :param learner_process: Run the gradient updates in a second process, overlapped with acting (see :class:`IQN`)
    :param stats_window_size: Window size for the rollout logging, specifying the number of episodes to average
        the reported success rate, mean episode length, and mean reward over
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: the verbosity level: 0 no output, 1 info, 2 debug
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "MultiRobotPolicy": MultiRobotPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    quantile_net: ImplicitExpectileNetwork
    quantile_net_target: ImplicitExpectileNetwork
    policy: IEQNPolicy

    def __init__(
        self,
        policy: str | type[IEQNPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 2000,
        batch_size: int = 32,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 4,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        target_update_interval: int = 10000,
        exploration_fraction: float = 0.25,
        exploration_initial_eps: float = 0.6,
        exploration_final_eps: float = 0.05,
        max_grad_norm: float | None = 0.5,
        n_tau_train: int = 8,
        n_tau_target: int = 8,
        n_tau_act: int = 32,
        quantile_loss_weight: float = 1.0,
        quantile_loss_trains_expectiles: bool = False,
        risk_adapter: RiskAdapter | None = None,
        log_uncertainty: bool = False,
        learner_process: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        if (
            not isinstance(quantile_loss_weight, (int, float, np.integer, np.floating))
            or isinstance(quantile_loss_weight, bool)
            or not math.isfinite(quantile_loss_weight)
            or quantile_loss_weight < 0
        ):
            raise ValueError(f"quantile_loss_weight must be a finite number >= 0, got {quantile_loss_weight!r}")
        if not isinstance(quantile_loss_trains_expectiles, (bool, np.bool_)):
            raise ValueError(f"quantile_loss_trains_expectiles must be a bool, got {quantile_loss_trains_expectiles!r}")
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            target_update_interval=target_update_interval,
            exploration_fraction=exploration_fraction,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            max_grad_norm=max_grad_norm,
            n_tau_train=n_tau_train,
            n_tau_target=n_tau_target,
            n_tau_act=n_tau_act,
            risk_adapter=risk_adapter,
            log_uncertainty=log_uncertainty,
            learner_process=learner_process,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.quantile_loss_weight = float(quantile_loss_weight)
        self.quantile_loss_trains_expectiles = bool(quantile_loss_trains_expectiles)

        if _init_setup_model:
            self._setup_model()

    def _set_loss_parameters(self, huber_kappa: float, target_mode: str) -> None:
        """None of IQN's: IEQN's losses (:meth:`compute_losses`) have no Huber threshold, its target no target mode."""

    def target_quantiles(
        self,
        next_observations: th.Tensor | dict[str, th.Tensor],
        rewards: th.Tensor,
        dones: th.Tensor,
        discounts: th.Tensor | float,
    ) -> th.Tensor:
        """
        Target samples imputed by the target mapper, ``z_j = r + γ(1 − done) E_θ⁻(s', M_φ⁻(s', τ'_j)[a*])[a*]`` with
        ``τ'_j ~ U(0, 1)`` and the mean-greedy ``a* = argmax_b E_θ⁻(s', 0.5)[b]`` (no gradient).

        :param next_observations: Next observations, batch of ``batch_size``
        :param rewards: Rewards, shape ``(batch_size, 1)``
        :param dones: Termination flags, shape ``(batch_size, 1)``
        :param discounts: ``gamma`` (or ``gamma ** n`` per sample for n-step returns, shape ``(batch_size, 1)``)
        :return: Targets, shape ``(batch_size, n_tau_target)``
        """
        batch_size = rewards.shape[0]
        with th.no_grad():
            state_embedding = self.quantile_net_target.state_embedding(next_observations)  # (batch_size, embedding_dim)
            half = th.full((1, 1), MEAN_FRACTION, device=self.device)
            means = self.quantile_net_target.expectiles_from_embedding(state_embedding, half).squeeze(dim=1)
            next_actions = means.argmax(dim=1)  # (batch_size,)
            target_taus = th.rand(batch_size, self.n_tau_target, device=self.device)  # (batch_size, n_tau_target)
            next_values = self.quantile_net_target.action_quantiles_from_embedding(
                state_embedding, target_taus, next_actions
            )  # (batch_size, n_tau_target)
            return rewards + (1 - dones) * discounts * next_values

    def compute_losses(
        self, observations: PyTorchObs, actions: th.Tensor, target_samples: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        The expectile loss ``L_E`` (trains ``θ``) and the quantile loss ``L_Q`` (trains ``φ``, and ``θ`` too when
        ``quantile_loss_trains_expectiles``) of the online network on one minibatch.

        :param observations: Observations, batch of ``batch_size``
        :param actions: Actions taken, shape ``(batch_size, 1)`` or ``(batch_size,)``
        :param target_samples: Target samples ``z_j`` (no gradient), shape ``(batch_size, n_tau_target)``
        :return: ``(L_E, L_Q)``, two scalars
        """
        batch_size = target_samples.shape[0]
        state_embedding = self.quantile_net.state_embedding(observations)  # (batch_size, embedding_dim)
        index = actions.long().view(-1, 1, 1).expand(batch_size, self.n_tau_train, 1)  # (batch_size, n_tau_train, 1)

        expectile_taus = th.rand(batch_size, self.n_tau_train, device=self.device)  # (batch_size, n_tau_train)
        expectiles = self.quantile_net.expectiles_from_embedding(state_embedding, expectile_taus)
        expectiles = expectiles.gather(dim=2, index=index).squeeze(dim=2)  # (batch_size, n_tau_train)
        loss_e = expectile_loss(expectiles, target_samples, expectile_taus)

        quantile_taus = th.rand(batch_size, self.n_tau_train, device=self.device)  # (batch_size, n_tau_train)
        quantiles = self.quantile_net.action_quantiles_from_embedding(
            state_embedding, quantile_taus, actions, train_expectiles=self.quantile_loss_trains_expectiles
        )  # (batch_size, n_tau_train)
        loss_q = pinball_loss(quantiles, target_samples, quantile_taus)
        return loss_e, loss_q

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        # The learner process, if asked for (sb3_guider.iqn.fast: the explicit backward covers no IEQN network)
        if self._train_fast(gradient_steps, batch_size):
            return
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        # Update learning rate according to schedule
        self._update_learning_rate(self.policy.optimizer)

        expectile_losses, quantile_losses, losses = [], [], []
        for _ in range(gradient_steps):
            # Sample replay buffer
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            # For n-step replay, discount factor is gamma**n_steps (when no early termination)
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
            target_samples = self.target_quantiles(
                replay_data.next_observations, replay_data.rewards, replay_data.dones, discounts
            )  # (batch_size, n_tau_target)
            loss_e, loss_q = self.compute_losses(replay_data.observations, replay_data.actions, target_samples)
            loss = loss_e + self.quantile_loss_weight * loss_q
            expectile_losses.append(loss_e.item())
            quantile_losses.append(loss_q.item())
            losses.append(loss.item())

            # Optimize the policy (θ and φ share one optimizer)
            self.policy.optimizer.zero_grad()
            loss.backward()
            # Clip gradient norm
            if self.max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(self._optimized_parameters(), self.max_grad_norm)
            self.policy.optimizer.step()

        # Increase update counter
        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
        self.logger.record("train/expectile_loss", np.mean(expectile_losses))
        self.logger.record("train/quantile_loss", np.mean(quantile_losses))

    def learn(
        self: SelfIEQN,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "IEQN",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfIEQN:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
