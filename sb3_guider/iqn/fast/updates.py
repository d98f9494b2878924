"""
:class:`FastUpdates`, where IQN's speed-ups plug into its ``train()``, ``learn()`` and ``save()``.

:meth:`IQN.train <sb3_guider.iqn.IQN.train>` first offers each round to :meth:`FastUpdates._train_fast`, which runs it

1. in the learner process (``learner_process=True``, :mod:`~sb3_guider.iqn.fast.learner_process`), or
2. through the explicit backward (``explicit_backward=True``, the default, where
   :func:`~sb3_guider.iqn.fast.explicit_backward.explicit_backward_for` covers the networks), one step at a time, or
   each step in one compiled pass with ``compile_update=True`` (:meth:`~sb3_guider.iqn.fast.explicit_backward.
   ExplicitBackward.update`, when the optimizer is plain Adam over the online network), or
3. not at all: IQN's own loop then trains through autograd.

Each path draws the same batches and fractions, in the same order, as IQN's loop and does the same update; the
gradients equal autograd's up to float rounding (``tests/iqn/test_explicit_backward.py``).
"""

from __future__ import annotations

import io
import pathlib
import warnings
from collections.abc import Iterable
from typing import TypeVar

import torch as th
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_guider.common.buffers import sample_batches
from sb3_guider.iqn.fast.explicit_backward import (
    AdamState,
    ExplicitBackward,
    UpdateSettings,
    adam_state_for,
    explicit_backward_for,
)
from sb3_guider.iqn.fast.learner_process import LearnerProcess
from sb3_guider.iqn.networks import ImplicitQuantileNetwork
from sb3_guider.iqn.policies import IQNPolicy, LayerWatch
from sb3_guider.iqn.utils import td_targets

SelfFastUpdates = TypeVar("SelfFastUpdates", bound="FastUpdates")

#: With ``compile_update``, the batches of a round are sampled up to this many transitions at a time (see
#: :meth:`FastUpdates._compiled_steps`): 16,384 rows of the Maritime observation are 5 MB with the next observations.
_ROWS_PER_DRAW = 16_384

Passes = tuple[ExplicitBackward, ExplicitBackward]  # the online and the target network's


class FastUpdates(OffPolicyAlgorithm):
    """
    The speed-ups of :class:`~sb3_guider.iqn.IQN`'s update (see the module docstring), as a base class of IQN: its
    ``learn()`` stops the learner process and brings its state back, its ``save()`` syncs it first, and
    :meth:`_train_fast` runs a round where a speed-up applies. Reads IQN's settings and ``_target_fractions``.
    """

    # Set by IQN.__init__ (the speed-ups read them)
    policy: IQNPolicy
    quantile_net: ImplicitQuantileNetwork
    quantile_net_target: ImplicitQuantileNetwork
    n_tau_train: int
    n_tau_target: int
    n_tau_act: int
    huber_kappa: float
    target_mode: str
    max_grad_norm: float | None
    learner_process: bool
    explicit_backward: bool
    compile_update: bool
    _learner: LearnerProcess | None = None  # the learner process of the current learn() call, started on first use

    def _target_fractions(self, batch_size: int) -> th.Tensor:
        raise NotImplementedError  # IQN's

    def _optimized_parameters(self) -> list[th.nn.Parameter]:
        raise NotImplementedError  # IQN's

    def _train_fast(self, gradient_steps: int, batch_size: int) -> bool:
        """Run a ``train()`` round through a speed-up, if one applies; whether one did."""
        if self.learner_process:  # started at the first round of each learn() call, stopped at its end
            if self._learner is None:
                self._learner = LearnerProcess(self, n_threads=th.get_num_threads())  # type: ignore[arg-type]
            self._learner.update(self, gradient_steps, batch_size)  # type: ignore[arg-type]
            return True
        passes = self._explicit_passes(check_layers=True)
        if passes is None:
            return False
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        # Update learning rate according to schedule
        self._update_learning_rate(self.policy.optimizer)
        adam = self._compiled_update_state(passes)
        if adam is not None:  # each step in one compiled pass
            losses = self._compiled_steps(passes, adam, self._update_settings(), gradient_steps, batch_size)
        else:
            losses = [self._explicit_step(passes, batch_size) for _ in range(gradient_steps)]
        # The bookkeeping of IQN.train
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        loss = sum(losses) / len(losses) if losses else float("nan")  # (np.mean of a short list: ~30 us in a round)
        self.logger.record("train/loss", loss)
        self.logger.record("train/quantile_loss", loss)
        return True

    @th.no_grad()  # nothing records a graph: the passes are explicit
    def _explicit_step(self, passes: Passes, batch_size: int) -> float:
        """One gradient step of IQN's loop, its passes explicit (compiled or not), then ``optimizer.step()``."""
        # Sample replay buffer
        replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
        # For n-step replay, discount factor is gamma**n_steps (when no early termination)
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
        n_samples = replay_data.rewards.shape[0]
        target_taus = self._target_fractions(n_samples)  # (batch_size, n_tau_target [+ n_tau_act])
        next_quantiles = passes[1].quantiles(replay_data.next_observations, target_taus)  # (batch_size, n, n_actions)
        target_quantiles = td_targets(
            next_quantiles, replay_data.rewards, replay_data.dones, discounts, self.n_tau_target, self.target_mode
        )  # (batch_size, n_tau_target)
        taus = th.rand(n_samples, self.n_tau_train, device=self.device)  # (batch_size, n_tau_train)
        # The loss, and its gradient written into the parameters' .grad
        loss = passes[0].loss_and_gradients(
            replay_data.observations, replay_data.actions, taus, target_quantiles, self.huber_kappa
        )
        # Clip gradient norm
        if self.max_grad_norm is not None:
            th.nn.utils.clip_grad_norm_(self._optimized_parameters(), self.max_grad_norm)
        self.policy.optimizer.step()
        return loss.item()

    def _compiled_steps(
        self, passes: Passes, adam: AdamState, settings: UpdateSettings, gradient_steps: int, batch_size: int
    ) -> list[float]:
        """
        A round of ``gradient_steps`` through the compiled update (:meth:`ExplicitBackward.update`), the batches and
        fractions of up to ``_ROWS_PER_DRAW`` samples drawn at once (:func:`sample_batches`, :meth:`_step_fractions`:
        the same draws, in the same order, as one step at a time), so that nothing runs between two compiled steps
        but the next call; returns the losses.
        """
        losses: list[float] = []
        steps_per_draw = max(1, _ROWS_PER_DRAW // batch_size)
        for first in range(0, gradient_steps, steps_per_draw):
            n_steps = min(steps_per_draw, gradient_steps - first)
            replay_data = sample_batches(self.replay_buffer, batch_size, n_steps, env=self._vec_normalize_env)  # type: ignore[arg-type]
            # For n-step replay, discount factor is gamma**n_steps (when no early termination)
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
            target_taus, taus = self._step_fractions(n_steps, batch_size)
            losses += passes[0].update(
                replay_data.observations, replay_data.actions, taus, passes[1], replay_data.next_observations,
                target_taus, replay_data.rewards, replay_data.dones, discounts, settings, adam, n_steps=n_steps,
            ).tolist()  # fmt: skip
        return losses

    def _step_fractions(self, n_steps: int, batch_size: int) -> tuple[th.Tensor, th.Tensor]:
        """
        The target fractions (as :meth:`IQN._target_fractions <sb3_guider.iqn.IQN._target_fractions>` draws them)
        and then the online fractions of each of ``n_steps`` steps, in one ``th.rand`` call that fills them in the
        order of one step at a time, block after block (on the CPU generator, the same numbers as one call per block
        and step): ``(n_steps * batch_size, n_tau_target [+ n_tau_act])`` and ``(n_steps * batch_size,
        n_tau_train)``, views for one step, copies for more.
        """
        widths = [self.n_tau_target, *([self.n_tau_act] if self.target_mode == "greedy" else []), self.n_tau_train]
        draws = th.rand(n_steps, batch_size * sum(widths), device=self.device)  # each row: one step's draws
        blocks = draws.split([batch_size * width for width in widths], dim=1)
        *target, online = [block.reshape(n_steps * batch_size, width) for block, width in zip(blocks, widths, strict=True)]
        return target[0] if len(target) == 1 else th.cat(target, dim=1), online

    def _update_settings(self) -> UpdateSettings:
        return UpdateSettings(self.huber_kappa, self.n_tau_target, self.target_mode, self.max_grad_norm)

    def _explicit_passes(self, check_layers: bool = False) -> Passes | None:
        """
        The online and target networks' :class:`ExplicitBackward`, or None to train through autograd; cached per
        network object.

        :param check_layers: Also rebuild them if a layer inside a network was replaced (:class:`LayerWatch`;
            ``train()`` checks once per round)
        """
        if not self.explicit_backward:
            return None
        networks = (self.quantile_net, self.quantile_net_target)
        key = (*networks, self.compile_update)
        cached = getattr(self, "_explicit_cache", None)
        if cached is not None and cached[0] == key and not (check_layers and cached[1].changed()):
            return cached[2]
        online = explicit_backward_for(networks[0], compile=self.compile_update)
        target = explicit_backward_for(networks[1], compile=self.compile_update)
        passes = (online, target) if isinstance(online, ExplicitBackward) and isinstance(target, ExplicitBackward) else None
        self._explicit_cache = (key, LayerWatch(networks), passes)
        return passes

    def _compiled_update_state(self, passes: Passes | None) -> AdamState | None:
        """
        With ``compile_update``, the optimizer's state for :meth:`ExplicitBackward.update` (the whole step compiled),
        or None where the step runs in parts (no explicit passes, an optimizer other than plain Adam over the online
        network: :func:`adam_state_for` says why).
        """
        if not self.compile_update or passes is None:
            return None
        adam = adam_state_for(self.policy.optimizer, passes[0].parameters)
        return adam if isinstance(adam, AdamState) else None

    def learn(
        self: SelfFastUpdates,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "run",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfFastUpdates:
        """SB3's ``learn``, then the learner process's state brought back and the process stopped (if one ran)."""
        try:
            super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
        except BaseException:
            try:  # keep what the learner process learned, so that the interrupted model can still be saved
                self._stop_learner()
            except Exception as error:  # the original exception matters more
                warnings.warn(f"could not bring the learner process's state back: {error}", stacklevel=2)
            raise
        self._stop_learner()
        return self

    def _stop_learner(self) -> None:
        """Bring the learner process's state back and stop it (nothing to do without one)."""
        learner, self._learner = self._learner, None
        if learner is None:
            return
        try:
            if not learner.failed:
                learner.sync(self)  # type: ignore[arg-type]
        finally:
            learner.close()

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """SB3's ``save``; mid-learn (a checkpoint) with the learner process's current state, brought back first."""
        if self._learner is not None:
            self._learner.sync(self)  # type: ignore[arg-type]
        super().save(path, exclude, include)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_learner", "_explicit_cache"]
