"""Implicit Quantile Networks (IQN) with CVaR acting, laid out like sb3-contrib's QR-DQN."""

from __future__ import annotations

import io
import pathlib
import warnings
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import LinearSchedule, get_parameters_by_name, polyak_update, safe_mean

from sb3_guider.common.buffers import is_multi_robot_n_step, multi_robot_n_step_buffer
from sb3_guider.common.risk import RiskAdapter
from sb3_guider.iqn.fast import FastUpdates
from sb3_guider.iqn.policies import (
    CnnPolicy,
    ImplicitQuantileNetwork,
    IQNPolicy,
    MlpPolicy,
    MultiInputPolicy,
    MultiRobotPolicy,
)
from sb3_guider.iqn.utils import (
    check_positive_int,
    has_pgm_guidance,
    quantile_huber_loss,
    refuse_joint_env,
    td_targets,
    transitions_of,
)

SelfIQN = TypeVar("SelfIQN", bound="IQN")

TARGET_MODES = ("per_tau_max", "greedy")


class IQN(FastUpdates, OffPolicyAlgorithm):
    """
    Implicit Quantile Networks (IQN) with CVaR acting.
    Paper: https://arxiv.org/abs/1806.06923 ; defaults follow Lin et al.'s multi-robot navigation code
    (RobustFieldAutonomyLab/Multi_Robot_Distributional_RL_Navigation), the base of GUIDER.

    ``train()`` below is the plain update through autograd; the speed-ups (explicit backward, on by default, compiled
    update, learner process) do the same update in less time, behind :class:`~sb3_guider.iqn.fast.FastUpdates`.

    Training is risk-neutral (``τ ~ U(0, 1)``); the CVaR level only enters at acting time, through the policy's
    ``alpha`` (scalar or one per slot, see :meth:`IQNPolicy.set_alpha`) or a ``risk_adapter``.

    Counting with several envs (e.g. one slot per robot): ``train_freq`` (as an integer or ``(n, "transition")``),
    ``target_update_interval`` and ``learning_starts`` count *transitions* (all slots together), so the replay ratio
    and the target period do not change with the number of slots. Internally the model trains every
    ``max(train_freq // n_envs, 1)`` calls to ``env.step()`` and, when ``train_freq < n_envs``, does
    ``round(gradient_steps * calls * n_envs / train_freq)`` gradient steps per training round; the target network is
    updated every ``max(target_update_interval // n_envs, 1)`` calls. ``(n, "step")`` and ``(n, "episode")`` keep
    SB3's meaning (``env.step()`` calls, episodes).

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
    :param target_update_interval: update the target network every ``target_update_interval`` transitions
    :param exploration_fraction: fraction of entire training period over which the exploration rate is reduced
    :param exploration_initial_eps: initial value of random action probability
    :param exploration_final_eps: final value of random action probability
    :param max_grad_norm: The maximum value for the gradient clipping (if None, no clipping)
    :param n_tau_train: Number of fractions ``N`` of the online network per sample in the loss
    :param n_tau_target: Number of fractions ``N'`` of the target network per sample in the loss
    :param n_tau_act: Number of fractions ``K`` for acting (passed to the policy) and for the greedy target action
    :param huber_kappa: Threshold ``κ`` of the quantile Huber loss
    :param target_mode: ``"per_tau_max"`` (Lin et al.: ``y_j = r + γ max_b Z'(s', τ'_j)[b]``, the max taken for every
        target fraction separately) or ``"greedy"`` (Dabney et al.: ``a* = argmax_b mean_k Z'(s', τ̃_k)[b]`` over
        ``n_tau_act`` fresh fractions, then ``y_j = r + γ Z'(s', τ'_j)[a*]``)
    :param risk_adapter: Optional :class:`~sb3_guider.common.risk.RiskAdapter` choosing the CVaR level of every slot
        at acting time (collection and ``predict``); its per-slot state is reset when a slot's episode starts
    :param log_uncertainty: Log ``rollout/uncertainty_mean`` (GUIDER's ``U(s)``, one extra forward pass per step)
    :param learner_process: Run the gradient updates in a second process, overlapped with acting and the simulator
        (uses two cores; acting then uses parameters one update round old): :mod:`sb3_guider.iqn.fast.learner_process`
    :param explicit_backward: Train the networks it covers (the default ones of ``MlpPolicy`` and ``MultiRobotPolicy``)
        with the hand-written backward of :mod:`sb3_guider.iqn.fast.explicit_backward`: the same gradients as
        autograd, in less time (``docs/performance.md``); other networks, and ``False``, train through autograd
    :param compile_update: With ``explicit_backward``, compile the whole gradient step with ``torch.compile`` (TD
        targets, loss and gradient, clipping, Adam on the optimizer's own state; with an optimizer other than plain
        Adam, the passes only). Needs a C++ compiler, compiles for a few seconds at the first update of each process,
        then equals the eager update up to float rounding; falls back to eager with a warning if compiling fails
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
    # Linear schedule will be defined in `_setup_model()`
    exploration_schedule: Schedule
    quantile_net: ImplicitQuantileNetwork
    quantile_net_target: ImplicitQuantileNetwork
    policy: IQNPolicy

    def __init__(
        self,
        policy: str | type[IQNPolicy],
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
        huber_kappa: float = 1.0,
        target_mode: str = "per_tau_max",
        risk_adapter: RiskAdapter | None = None,
        log_uncertainty: bool = False,
        learner_process: bool = False,
        explicit_backward: bool = True,
        compile_update: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        for name, value in (("n_tau_train", n_tau_train), ("n_tau_target", n_tau_target), ("n_tau_act", n_tau_act)):
            check_positive_int(name, value)
        check_positive_int("target_update_interval", target_update_interval)
        if target_mode not in TARGET_MODES:
            raise ValueError(f"target_mode must be one of {TARGET_MODES}, got {target_mode!r}")
        if not huber_kappa > 0:
            raise ValueError(f"huber_kappa must be > 0, got {huber_kappa!r}")
        if risk_adapter is not None and not isinstance(risk_adapter, RiskAdapter):
            raise ValueError(f"risk_adapter must implement reset(slot_mask) and alpha(observations), got {risk_adapter!r}")
        train_freq_transitions = transitions_of(train_freq)
        refuse_joint_env(type(self).__name__, env)

        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            gradient_steps,
            action_noise=None,  # No action noise
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Discrete,),
            support_multi_env=True,
        )

        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.exploration_fraction = exploration_fraction
        self.target_update_interval = target_update_interval
        # For updating the target network with multiple envs:
        self._n_calls = 0
        self.max_grad_norm = max_grad_norm
        # "epsilon" for the epsilon-greedy exploration
        self.exploration_rate = 0.0
        # (observation, actions, explored rows) -> actions: a callback's say over the epsilon-random actions
        # (PGMGuidance draws them from the PGM's prior, or vetoes the ones predicted to collide); not saved
        self.exploration_hook: Callable[[Any, np.ndarray, np.ndarray], np.ndarray] | None = None
        self.n_tau_train = n_tau_train
        self.n_tau_target = n_tau_target
        self.n_tau_act = n_tau_act
        self._set_loss_parameters(huber_kappa, target_mode)
        self.risk_adapter = risk_adapter
        self.log_uncertainty = log_uncertainty
        # How to run the update, not what it computes (sb3_guider.iqn.fast)
        self.learner_process = learner_process
        self.explicit_backward = explicit_backward
        self.compile_update = compile_update
        # train_freq in transitions (None: SB3 semantics) and the user's gradient_steps, converted in _setup_model()
        self.train_freq_transitions = train_freq_transitions
        self.gradient_steps_per_update = gradient_steps

        if "optimizer_class" not in self.policy_kwargs:
            # Lin et al. use Adam with the default betas and eps
            self.policy_kwargs["optimizer_class"] = th.optim.Adam
        if self.policy_kwargs.setdefault("n_tau_act", n_tau_act) != n_tau_act:
            raise ValueError(
                f"n_tau_act={n_tau_act} disagrees with policy_kwargs['n_tau_act']={self.policy_kwargs['n_tau_act']}"
            )

        if _init_setup_model:
            self._setup_model()

    def _set_loss_parameters(self, huber_kappa: float, target_mode: str) -> None:
        """The settings of IQN's loss and TD targets (a subclass with a loss of its own sets its own instead)."""
        self.huber_kappa = huber_kappa
        self.target_mode = target_mode

    def _setup_model(self) -> None:
        # n-step returns with the multi-robot buffers: their n-step counterparts (SB3 only upgrades its default buffer)
        self.replay_buffer_class, self.replay_buffer_kwargs = multi_robot_n_step_buffer(
            self.replay_buffer_class, self.replay_buffer_kwargs, self.n_steps, self.gamma
        )
        with warnings.catch_warnings():
            if is_multi_robot_n_step(self.replay_buffer_class):  # SB3 warns that n_steps is ignored; these buffers use it
                warnings.filterwarnings("ignore", message=r"`n_steps=\d+` is ignored because a custom `replay_buffer_class`")
            super()._setup_model()
        self._create_aliases()
        # Copy running stats, see https://github.com/DLR-RM/stable-baselines3/issues/996
        self.batch_norm_stats = get_parameters_by_name(self.quantile_net, ["running_"])
        self.batch_norm_stats_target = get_parameters_by_name(self.quantile_net_target, ["running_"])
        self.exploration_schedule = LinearSchedule(
            self.exploration_initial_eps, self.exploration_final_eps, self.exploration_fraction
        )
        self.policy.risk_adapter = self.risk_adapter

        if self.n_envs > 1 and self.n_envs > self.target_update_interval:
            warnings.warn(
                "The number of environments used is greater than the target network "
                f"update interval ({self.n_envs} > {self.target_update_interval}), "
                "therefore the target network will be updated after each call to env.step() "
                f"which corresponds to {self.n_envs} steps."
            )

    def _convert_train_freq(self) -> None:
        """Convert ``train_freq`` (counted in transitions unless a "step"/"episode" unit is given) to a ``TrainFreq``."""
        if self.train_freq_transitions is None:
            super()._convert_train_freq()
            return
        n_transitions = self.train_freq_transitions
        n_calls = max(n_transitions // self.n_envs, 1)
        self.train_freq = TrainFreq(n_calls, TrainFrequencyUnit.STEP)  # type: ignore[assignment]
        if self.gradient_steps_per_update > 0:
            self.gradient_steps = max(1, round(self.gradient_steps_per_update * n_calls * self.n_envs / n_transitions))
        else:
            self.gradient_steps = self.gradient_steps_per_update

    def _create_aliases(self) -> None:
        self.quantile_net = self.policy.quantile_net
        self.quantile_net_target = self.policy.quantile_net_target

    def _on_step(self) -> None:
        """
        Update the exploration rate and target network if needed.
        This method is called in ``collect_rollouts()`` after each step in the environment.
        """
        self._n_calls += 1
        # Account for multiple environments: each call to step() corresponds to n_envs transitions
        if self._n_calls % max(self.target_update_interval // self.n_envs, 1) == 0:
            self._update_target_network()

        self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
        self.logger.record("rollout/exploration_rate", self.exploration_rate)

    def _update_target_network(self) -> None:
        polyak_update(self.quantile_net.parameters(), self.quantile_net_target.parameters(), self.tau)
        # Copy running stats, see https://github.com/DLR-RM/stable-baselines3/issues/996
        polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

    def _target_fractions(self, batch_size: int) -> th.Tensor:
        """
        Fresh fractions ``τ'_j ~ U(0, 1)`` of the target network per sample: ``n_tau_target`` for the values, then with
        ``target_mode="greedy"`` ``n_tau_act`` more that pick ``a*`` (one pass of the target network for both), in
        one ``th.rand`` call, block after block: shape ``(batch_size, n_tau_target [+ n_tau_act])``.
        """
        widths = [self.n_tau_target, *([self.n_tau_act] if self.target_mode == "greedy" else [])]
        draws = th.rand(1, batch_size * sum(widths), device=self.device)
        blocks = draws.split([batch_size * width for width in widths], dim=1)
        blocks = [block.reshape(batch_size, width) for block, width in zip(blocks, widths, strict=True)]
        return blocks[0] if len(blocks) == 1 else th.cat(blocks, dim=1)

    def target_quantiles(
        self,
        next_observations: th.Tensor | dict[str, th.Tensor],
        rewards: th.Tensor,
        dones: th.Tensor,
        discounts: th.Tensor | float,
    ) -> th.Tensor:
        """
        TD targets ``y_j`` at ``n_tau_target`` fresh fractions ``τ'_j ~ U(0, 1)`` (no gradient), following
        ``target_mode`` (:func:`~sb3_guider.iqn.utils.td_targets`: the max over actions for every ``τ'_j``, or the
        action ``a*`` greedy for the mean over ``n_tau_act`` more fractions).

        :param next_observations: Next observations, batch of ``batch_size``
        :param rewards: Rewards, shape ``(batch_size, 1)``
        :param dones: Termination flags, shape ``(batch_size, 1)``
        :param discounts: ``gamma`` (or ``gamma ** n`` per sample for n-step returns, shape ``(batch_size, 1)``)
        :return: Targets, shape ``(batch_size, n_tau_target)``
        """
        with th.no_grad():
            target_taus = self._target_fractions(rewards.shape[0])  # (batch_size, n_tau_target [+ n_tau_act])
            next_quantiles = self.quantile_net_target(next_observations, target_taus)  # (batch_size, n, n_actions)
            return td_targets(next_quantiles, rewards, dones, discounts, self.n_tau_target, self.target_mode)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        # The speed-ups (sb3_guider.iqn.fast) take the round where one applies, by default the explicit backward of the
        # default networks: the same update as below, in less time
        if self._train_fast(gradient_steps, batch_size):
            return
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        # Update learning rate according to schedule
        self._update_learning_rate(self.policy.optimizer)

        losses = []
        for _ in range(gradient_steps):
            # Sample replay buffer
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            # For n-step replay, discount factor is gamma**n_steps (when no early termination)
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
            n_samples = replay_data.rewards.shape[0]
            target_quantiles = self.target_quantiles(
                replay_data.next_observations, replay_data.rewards, replay_data.dones, discounts
            )  # (batch_size, n_tau_target)

            # Risk-neutral fractions τ_i ~ U(0, 1) of the online network, n_tau_train per sample, also passed to the loss
            taus = th.rand(n_samples, self.n_tau_train, device=self.device)  # (batch_size, n_tau_train)
            current_quantiles = self.quantile_net(replay_data.observations, taus)  # (batch_size, n_tau_train, n_actions)
            # The quantiles of the actions taken, (batch_size, n_tau_train)
            actions = replay_data.actions.long().view(-1, 1, 1).expand(n_samples, self.n_tau_train, 1)
            current_quantiles = current_quantiles.gather(dim=2, index=actions).squeeze(dim=2)

            # Sum over the online fractions, mean over the target fractions and the batch
            loss = quantile_huber_loss(current_quantiles, target_quantiles, taus, kappa=self.huber_kappa)
            losses.append(loss.item())

            # Optimize the policy
            self.policy.optimizer.zero_grad()
            loss.backward()
            # Clip gradient norm
            if self.max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(self._optimized_parameters(), self.max_grad_norm)
            self.policy.optimizer.step()

        # Increase update counter
        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        loss_mean = sum(losses) / len(losses) if losses else float("nan")  # (np.mean of a short list: ~30 us in a round)
        self.logger.record("train/loss", loss_mean)
        self.logger.record("train/quantile_loss", loss_mean)

    def _optimized_parameters(self) -> list[th.nn.Parameter]:
        """The optimizer's parameters: the online network only (the target's have no gradient to clip), cached."""
        optimizer = self.policy.optimizer
        if getattr(self, "_clip_owner", None) is not optimizer:  # a new optimizer (load, a new policy): a new list
            self._clip_params = [p for group in optimizer.param_groups for p in group["params"]]
            self._clip_owner = optimizer
        return self._clip_params

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Get the policy action from an observation, epsilon-greedy with **one coin per slot** (sample) when not
        deterministic.

        :param observation: the input observation
        :param state: The last hidden states (unused, passed through)
        :param episode_start: The slots whose episode starts with this observation (resets the risk adapter's state)
        :param deterministic: Whether or not to return deterministic actions (no exploration, midpoint fractions).
        :return: the model's action and the next hidden state
        """
        action, state = self.policy.predict(observation, state, episode_start, deterministic)
        if deterministic or self.exploration_rate <= 0.0:
            return action, state
        # The global numpy RNG, seeded by set_random_seed(), as in DQN / QR-DQN
        n_actions = int(self.action_space.n)  # type: ignore[attr-defined]
        if action.ndim == 0:
            if np.random.rand() < self.exploration_rate:  # noqa: NPY002
                action = np.array(np.random.randint(n_actions))  # noqa: NPY002
            return action, state
        explore = np.random.rand(action.shape[0]) < self.exploration_rate  # (n_slots,)  # noqa: NPY002
        if explore.any():
            action = action.copy()
            action[explore] = np.random.randint(n_actions, size=int(explore.sum()))  # noqa: NPY002
            if self.exploration_hook is not None:
                action = self.exploration_hook(observation, action, explore)
        return action, state

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: Any = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Random actions during warm-up, then per-slot epsilon-greedy CVaR actions (see :meth:`predict`).

        :param learning_starts: Number of transitions before learning for the warm-up phase.
        :param action_noise: Unused (discrete actions)
        :param n_envs: Number of slots
        :return: The actions to take and to store in the replay buffer (identical)
        """
        if self.num_timesteps < learning_starts:
            # Warmup phase
            if self.risk_adapter is not None:
                self.risk_adapter.reset(np.asarray(self._last_episode_starts, dtype=bool))
            action = np.array([self.action_space.sample() for _ in range(n_envs)])
            return action, action
        assert self._last_obs is not None, "self._last_obs was not set"
        action, _ = self.predict(self._last_obs, episode_start=self._last_episode_starts, deterministic=False)
        if self.policy.last_alpha is not None:
            self.logger.record_mean("rollout/alpha_mean", float(np.mean(self.policy.last_alpha)))
        if self.log_uncertainty:
            self.logger.record_mean("rollout/uncertainty_mean", float(self.policy.uncertainty(self._last_obs).mean()))
        return action, action

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        # A slot starts an episode after a done, or (MultiRobotVecEnv) when it was an inactive placeholder: a world
        # that resets gives its finished robots' slots a new first observation without a done.
        inactive = np.fromiter((not info.get("active", True) for info in infos), dtype=bool, count=len(infos))
        self._last_episode_starts = np.asarray(dones, dtype=bool) | inactive

    def _update_info_buffer(self, infos: list[dict[str, Any]], dones: np.ndarray | None = None) -> None:
        super()._update_info_buffer(infos, dones)
        # Collisions of finished episodes (slots of MultiRobotVecEnv report ``collided``), for rollout/collision_rate.
        if getattr(self, "ep_collision_buffer", None) is None or self.ep_collision_buffer.maxlen != self._stats_window_size:
            self.ep_collision_buffer: deque[bool] = deque(maxlen=self._stats_window_size)
        if dones is None:
            return
        for info, done in zip(infos, dones, strict=True):
            if done and "collided" in info:
                self.ep_collision_buffer.append(bool(info["collided"]))

    def dump_logs(self) -> None:
        buffer = getattr(self, "ep_collision_buffer", None)
        if buffer:
            self.logger.record("rollout/collision_rate", safe_mean(list(buffer)))
        super().dump_logs()

    def learn(
        self: SelfIQN,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "IQN",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfIQN:
        """
        SB3's ``learn``; a run guided by a :class:`~sb3_guider.guidance.PGMGuidance` callback is logged to
        TensorBoard as ``PGM-IQN_<n>`` unless ``tb_log_name`` is given (plain runs stay ``IQN_<n>``).
        """
        if tb_log_name == "IQN" and has_pgm_guidance(callback):
            tb_log_name = "PGM-IQN"
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        Save the model; the CVaR level currently set on the policy (``policy.set_alpha``) is saved with it.

        :param path: Where to save (a path or file-like object)
        :param exclude: Parameters to exclude in addition to the default ones
        :param include: Parameters to include even if they are excluded by default
        """
        # SB3 rebuilds the policy from policy_kwargs at load time, so the acting level must be recorded there.
        self.policy_kwargs = {**self.policy_kwargs, "alpha": self.policy.alpha}
        super().save(path, exclude, include)

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + [  # noqa: RUF005
            "quantile_net",
            "quantile_net_target",
            "ep_collision_buffer",
            "_clip_params",
            "_clip_owner",
            "exploration_hook",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "policy.optimizer"]
        return state_dicts, []
