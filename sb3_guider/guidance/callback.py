"""PGM-IQN: uncertainty-gated guidance from a Policy Guidance Model during IQN's collection (GUIDER Eq. 2-4).

::

    model = IQN("MultiRobotPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer)
    model.learn(1_500_000, callback=PGMGuidance("pgm.pt"))

At every collection step, for every active slot: ``U(s)`` (Eq. 2) is tested against the slot's rolling
``percentile`` of its last ``window`` values; where it fires, the PGM's dual-confidence prior (Eq. 3) reshapes the
acting values by Eq. 4 with ``lambda`` annealed linearly from ``lam_start`` to ``lam_end`` over training
(sign-safe form by default). The replay buffer stores the guided actions; the loss is plain IQN. Guidance is off
outside collection (``model.predict`` and evaluation callbacks act unguided). The PGM becomes a frozen submodule of
the policy, so ``model.save`` keeps it and ``IQN.load`` restores it.

Logged under ``guidance/``: ``trigger_rate`` (share of active slots triggered), ``fine_share``, ``coarse_share``,
``reject_share`` (branches among triggered slots), ``threshold`` (mean rolling threshold), ``lambda``, and
``agreement`` (share of triggered slots whose guided argmax equals the unguided one).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import PyTorchObs

from sb3_guider.guidance.mixing import MixMode, UncertaintyTrigger, linear_lambda, mix_q
from sb3_guider.guidance.pgm import BRANCH_COARSE, BRANCH_FINE, BRANCH_NONE, NumpyPGM, PolicyGuidanceModel
from sb3_guider.iqn.policies import IQNPolicy, quantile_uncertainty


class PGMGuidance(BaseCallback):
    """
    Guide IQN's exploration with a Policy Guidance Model when the agent is uncertain.

    :param pgm: The model, a file saved by :meth:`PolicyGuidanceModel.save`, or ``None`` to reuse the PGM stored
        in a loaded model's policy (resuming a guided run).
    :param percentile: ``P_thres`` of the uncertainty trigger.
    :param window: ``W``, uncertainty values kept per slot.
    :param min_history: No trigger before a slot has this many values.
    :param lam_start: Mixing weight at the start of training.
    :param lam_end: Mixing weight from ``lam_end_fraction`` of training on.
    :param lam_end_fraction: Share of ``learn()``'s timesteps over which lambda anneals.
    :param mode: ``"sign_safe"`` (default) or ``"literal"`` Eq. 4.
    :param tau_fine: Fine-head threshold (default: the PGM's config).
    :param tau_coarse: Coarse-head threshold (default: the PGM's config).
    :param verbose: Verbosity.
    """

    def __init__(
        self,
        pgm: PolicyGuidanceModel | str | Path | None = None,
        percentile: float = 90.0,
        window: int = 100,
        min_history: int = 10,
        lam_start: float = 1.0,
        lam_end: float = 0.1,
        lam_end_fraction: float = 1.0,
        mode: MixMode = "sign_safe",
        tau_fine: float | None = None,
        tau_coarse: float | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if mode not in ("sign_safe", "literal"):
            raise ValueError(f"mode must be 'sign_safe' or 'literal', got {mode!r}")
        for name, value in (("lam_start", lam_start), ("lam_end", lam_end)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")
        # A path is read now, so a missing or wrong file fails here, not inside learn() after the model was built.
        self._pgm_source = pgm if pgm is None or isinstance(pgm, PolicyGuidanceModel) else PolicyGuidanceModel.load(pgm)
        self.percentile, self.window, self.min_history = percentile, window, min_history
        self.schedule = linear_lambda(lam_start, lam_end, lam_end_fraction)
        self.mode: MixMode = mode
        self.tau_fine, self.tau_coarse = tau_fine, tau_coarse
        self.trigger: UncertaintyTrigger | None = None

    def _init_callback(self) -> None:
        policy = self.model.policy
        if not isinstance(policy, IQNPolicy):
            raise TypeError(f"PGMGuidance needs an IQN-family policy, got {type(policy).__name__}")
        self.policy = policy
        source = self._pgm_source
        if source is not None:
            policy.attach_pgm(source if isinstance(source, PolicyGuidanceModel) else PolicyGuidanceModel.load(source))
        if not isinstance(policy.pgm, PolicyGuidanceModel):
            raise ValueError("no PGM given and the model's policy holds none")
        self.pgm = policy.pgm
        self.numpy_pgm = NumpyPGM(self.pgm)  # frozen during training, so one conversion serves the whole run
        # SB3 rebuilds the policy from the model's policy_kwargs at load time: record the PGM's config there, so
        # IQN.load constructs it and fills its weights from the saved state dict.
        self.model.policy_kwargs = {**self.model.policy_kwargs, "pgm_config": policy.pgm_config}
        self.trigger = UncertaintyTrigger(self.training_env.num_envs, self.window, self.percentile, self.min_history)

    def _on_rollout_start(self) -> None:
        self.policy.q_value_hook = self._guide

    def _on_rollout_end(self) -> None:
        self.policy.q_value_hook = None

    def _on_training_end(self) -> None:
        self.policy.q_value_hook = None

    def _on_step(self) -> bool:
        return True

    def _guide(self, obs: PyTorchObs, q_values: th.Tensor) -> th.Tensor:
        """The policy's acting hook: ``(n_slots, n_actions)`` values -> guided values."""
        assert self.trigger is not None
        if not isinstance(obs, th.Tensor) or q_values.shape[0] != self.trigger.n_slots:
            return q_values  # not the collection batch (e.g. a single observation): unguided
        with th.no_grad():
            active = np.flatnonzero((obs.abs().sum(dim=-1) > 0).cpu().numpy())  # inactive slots have zero obs
            if len(active) == 0:
                return q_values
            uncertainty = quantile_uncertainty(self.policy.risk_neutral_quantiles(obs[active]))  # (n_active,)
            fire = np.zeros(len(q_values), dtype=bool)
            fire[active] = self.trigger.update(uncertainty.cpu().numpy(), active)
            lam = float(self.schedule(self.model._current_progress_remaining))
            # the PGM runs on the triggered rows only (about 1 - P_thres of them), in numpy: per-step cost stays
            # a fraction of the acting forward pass
            prior = th.zeros_like(q_values)  # (B, A); weight 0 leaves untriggered rows unguided
            branch = np.full(len(q_values), BRANCH_NONE)
            rows = np.flatnonzero(fire)
            if len(rows):
                prior_rows, branch[rows] = self.numpy_pgm.guidance(obs[rows].cpu().numpy(), self.tau_fine, self.tau_coarse)
                prior[rows] = th.as_tensor(prior_rows, dtype=q_values.dtype, device=q_values.device)
            weights = th.as_tensor(lam * fire, dtype=q_values.dtype, device=q_values.device)  # (B,)
            guided = mix_q(q_values, prior, weights, self.mode)
        self._record(fire, active, branch, lam, q_values, guided)
        return guided

    def _record(
        self, fire: np.ndarray, active: np.ndarray, branch: np.ndarray, lam: float, q_values: th.Tensor, guided: th.Tensor
    ) -> None:
        logger = self.model.logger
        logger.record_mean("guidance/trigger_rate", float(fire[active].mean()))
        logger.record("guidance/lambda", lam)
        thresholds = self.trigger.last_thresholds[active] if self.trigger is not None else np.array([])
        if np.isfinite(thresholds).any():
            logger.record_mean("guidance/threshold", float(thresholds[np.isfinite(thresholds)].mean()))
        if fire.any():
            fired = branch[fire]
            logger.record_mean("guidance/fine_share", float((fired == BRANCH_FINE).mean()))
            logger.record_mean("guidance/coarse_share", float((fired == BRANCH_COARSE).mean()))
            logger.record_mean("guidance/reject_share", float((fired == BRANCH_NONE).mean()))
            same = (guided.argmax(dim=1) == q_values.argmax(dim=1)).cpu().numpy()[fire]
            logger.record_mean("guidance/agreement", float(same.mean()))
