"""PGM-IQN: uncertainty-gated guidance from a Policy Guidance Model during IQN's collection (GUIDER Eq. 2-4).

::

    model = IQN("MultiRobotPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer)
    model.learn(1_500_000, callback=PGMGuidance("pgm.pt"))

At every collection step, for every active slot: ``U(s)`` (Eq. 2) is tested against the slot's rolling
``percentile`` of its last ``window`` values; where it fires, the PGM's dual-confidence prior (Eq. 3) reshapes the
acting values by Eq. 4 with ``lambda`` annealed linearly from ``lam_start`` to ``lam_end`` over training
(sign-safe form by default). The replay buffer stores the guided actions; the loss is plain IQN. Guidance is off
outside collection (``model.predict`` and evaluation callbacks act unguided). The model's policy becomes the guided
policy of its class (:mod:`sb3_guider.guidance.policies`), which holds the PGM as a frozen submodule, so
``model.save`` keeps it and ``IQN.load`` restores it.

Beyond the paper (options, off by default so that the paper's form stays as it is):

- ``veto_threshold``: a training-time collision veto from the PGM's safety head. Every active slot's actions whose
  predicted collision probability exceeds the threshold are taken out of the argmax (the best action under the
  threshold is taken; where none is under it, the least risky), and an ε-random action that is flagged is replaced
  by that same action. The replay buffer stores the action actually executed, so the vetoed transitions are
  ordinary off-policy experience for the IQN loss; what the agent no longer sees is the collision the veto avoided.
- ``guided_exploration``: a triggered slot whose ε coin lands draws its random action from the accepted PGM prior
  instead of uniformly (the warm-up before ``learning_starts`` stays uniformly random).
- ``mode="additive"``: the mixing form in which a recommended action with the lowest Q can still win
  (:func:`~sb3_guider.guidance.mixing.mix_q`).

Logged under ``guidance/``: ``trigger_rate`` (share of active slots triggered), ``fine_share``, ``coarse_share``,
``reject_share`` (branches among triggered slots), ``threshold`` (mean rolling threshold), ``lambda``,
``agreement`` (share of triggered slots whose guided argmax equals the unguided one) and, with the options,
``veto_rate`` (share of active slots whose greedy action the veto changed) and ``guided_explore`` (share of the
ε-random actions drawn from the prior).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import PyTorchObs

from sb3_guider.guidance.mixing import MIX_MODES, MixMode, UncertaintyTrigger, linear_lambda, mix_q
from sb3_guider.guidance.pgm import BRANCH_COARSE, BRANCH_FINE, BRANCH_NONE, NumpyPGM, PolicyGuidanceModel
from sb3_guider.guidance.policies import GuidedIQNPolicy, guide_policy
from sb3_guider.guidance.veto import SafetyVeto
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
    :param mode: ``"sign_safe"`` (default), ``"literal"`` Eq. 4, or ``"additive"``.
    :param tau_fine: Fine-head threshold (default: the PGM's config).
    :param tau_coarse: Coarse-head threshold (default: the PGM's config).
    :param veto_threshold: Collision probability above which the safety head vetoes an action during collection
        (``None``: no veto); the PGM must have a safety head.
    :param guided_exploration: Draw a triggered slot's ε-random action from the PGM prior.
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
        veto_threshold: float | None = None,
        guided_exploration: bool = False,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if mode not in MIX_MODES:
            raise ValueError(f"mode must be one of {', '.join(MIX_MODES)}, got {mode!r}")
        if veto_threshold is not None and not 0.0 < veto_threshold < 1.0:
            raise ValueError(f"veto_threshold must be in (0, 1) or None, got {veto_threshold!r}")
        for name, value in (("lam_start", lam_start), ("lam_end", lam_end)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")
        # A path is read now, so a missing or wrong file fails here, not inside learn() after the model was built.
        self._pgm_source = pgm if pgm is None or isinstance(pgm, PolicyGuidanceModel) else PolicyGuidanceModel.load(pgm)
        self.percentile, self.window, self.min_history = percentile, window, min_history
        self.schedule = linear_lambda(lam_start, lam_end, lam_end_fraction)
        self.mode: MixMode = mode
        self.tau_fine, self.tau_coarse = tau_fine, tau_coarse
        self.veto_threshold, self.guided_exploration = veto_threshold, guided_exploration
        self.trigger: UncertaintyTrigger | None = None
        # what the last collection step decided, for the exploration hook: triggered rows, their prior, safe greedy
        self._fire = np.zeros(0, dtype=bool)
        self._prior = np.zeros((0, 9))
        self._safe_action: np.ndarray | None = None
        self._allowed: np.ndarray | None = None

    def _init_callback(self) -> None:
        policy = self.model.policy
        if not isinstance(policy, IQNPolicy):
            raise TypeError(f"PGMGuidance needs an IQN-family policy, got {type(policy).__name__}")
        source = self._pgm_source
        if source is not None:
            policy = guide_policy(policy, source)  # the model's policy becomes the guided one of its class
        if not isinstance(policy, GuidedIQNPolicy) or not isinstance(policy.pgm, PolicyGuidanceModel):
            raise ValueError("no PGM given and the model's policy holds none")
        self.policy = policy
        self.pgm = policy.pgm
        if self.veto_threshold is not None and self.pgm.safety_head is None:
            raise ValueError(
                "veto_threshold needs a PGM with a safety head (guider distill --teacher simulator makes one); "
                "this PGM has only the fine and coarse heads"
            )
        self.numpy_pgm = NumpyPGM(self.pgm)  # frozen during training, so one conversion serves the whole run
        # SB3 rebuilds the policy from the model's policy_class and policy_kwargs at load time: name the guided class
        # and record the PGM's config there, so IQN.load constructs the PGM and fills its weights from the state dict.
        self.model.policy_class = type(policy)
        self.model.policy_kwargs = {**self.model.policy_kwargs, "pgm_config": policy.pgm_config}
        self.trigger = UncertaintyTrigger(self.training_env.num_envs, self.window, self.percentile, self.min_history)

    def _on_rollout_start(self) -> None:
        self.policy.q_value_hook = self._guide
        if self.veto_threshold is not None or self.guided_exploration:
            self._set_exploration_hook(self._explore)

    def _on_rollout_end(self) -> None:
        self.policy.q_value_hook = None
        self._set_exploration_hook(None)

    def _on_training_end(self) -> None:
        self.policy.q_value_hook = None
        self._set_exploration_hook(None)

    def _on_step(self) -> bool:
        return True

    def _set_exploration_hook(self, hook: Any) -> None:
        if hasattr(self.model, "exploration_hook"):  # IQN and IEQN; another algorithm keeps its own exploration
            setattr(self.model, "exploration_hook", hook)  # noqa: B010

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
            self._fire, self._prior = fire, prior.cpu().numpy()
            if self.veto_threshold is not None:
                allowed = np.ones(q_values.shape, dtype=bool)  # (B, A); inactive rows untouched
                probability = self.numpy_pgm.collision_probability(obs[active].cpu().numpy())
                allowed[active] = SafetyVeto.allowed_actions(probability, self.veto_threshold)
                vetoed = guided.masked_fill(~th.as_tensor(allowed, device=guided.device), -th.inf)
                changed = (vetoed.argmax(dim=1) != guided.argmax(dim=1)).cpu().numpy()
                self.model.logger.record_mean("guidance/veto_rate", float(changed[active].mean()))
                guided, self._allowed = vetoed, allowed
                self._safe_action = vetoed.argmax(dim=1).cpu().numpy()
        self._record(fire, active, branch, lam, q_values, guided)
        return guided

    def _explore(self, observation: np.ndarray, actions: np.ndarray, explored: np.ndarray) -> np.ndarray:
        """IQN's exploration hook: the ε-random actions of the last collection step -> guided or vetoed ones."""
        if len(self._fire) != len(actions):
            return actions  # not the collection batch
        actions = actions.copy()
        if self.guided_exploration:
            rows = np.flatnonzero(explored & self._fire & (self._prior.sum(axis=1) > 0))
            if len(rows):
                p = self._prior[rows] / self._prior[rows].sum(axis=1, keepdims=True)  # (n, A)
                u = np.random.rand(len(rows), 1)  # the global RNG, as IQN's own ε coins  # noqa: NPY002
                actions[rows] = np.minimum((p.cumsum(axis=1) < u).sum(axis=1), p.shape[1] - 1)
            self.model.logger.record_mean("guidance/guided_explore", len(rows) / max(int(explored.sum()), 1))
        if self._allowed is not None and self._safe_action is not None:
            rows = np.flatnonzero(explored)
            flagged = rows[~self._allowed[rows, actions[rows]]]
            actions[flagged] = self._safe_action[flagged]
        return actions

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
