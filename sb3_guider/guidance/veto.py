"""A collision veto on the acting values: actions predicted to collide are taken out of the argmax.

The knowledge that helps most in these worlds is "this action collides", not "this is the best action": a veto that
overrides a few per cent of the decisions lowers collisions far more than replacing actions by a teacher's choice.
:class:`SafetyVeto` is a ``q_value_hook`` of :class:`~sb3_guider.iqn.policies.IQNPolicy`: for every sample it
marks the actions whose collision probability exceeds ``threshold`` and sets their values to ``-inf``, so the
policy takes its own best action among the safe ones (the "best action under the risk threshold"). Where every
action is flagged, only the least risky ones stay (a tie keeps the agent's own choice among them). With a ``penalty``
the risk under the threshold counts too: the allowed actions are ranked by their value minus ``penalty`` times the
collision probability, in units of the state's value range, so a robot turns away while the danger is still rising
(on Maritime 89 % of the collisions under the hard veto came after every action had passed the threshold, the
chosen action's probability rising over the five decisions before).

Sources of the collision probability (:class:`CollisionRisk`):

- :class:`PGMSafetyRisk`: the PGM's safety head on the 39-D observation (deployable: no simulator, no LLM);
- :class:`~sb3_guider.guidance.simulator_teacher.SimulatorRisk`: the privileged
  :class:`~sb3_guider.guidance.simulator_teacher.SimulatorTeacher`'s
  ``doomed`` flags, from the true world (the ceiling of what a distilled safety head can give; needs the harness to
  bind the world).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch as th

from guider_envs import BatchedWorld


class CollisionRisk(Protocol):
    """Per-action collision probability of a batch of observations."""

    def collision_probability(self, observation: np.ndarray) -> np.ndarray:
        """``(n, 9)`` in ``[0, 1]`` for ``(n, 39)`` observations."""
        ...


class PGMSafetyRisk:
    """
    The safety head of a Policy Guidance Model (numpy inference, one thread, batched over the robots).

    :param pgm: A ``pgm.pt`` path or a :class:`~sb3_guider.guidance.pgm.PolicyGuidanceModel` with a safety head.
    :raises ValueError: the PGM has no safety head (it was distilled without risk labels).
    """

    def __init__(self, pgm: Any) -> None:
        from sb3_guider.guidance.pgm import NumpyPGM, PolicyGuidanceModel

        model = PolicyGuidanceModel.load(pgm) if isinstance(pgm, (str, Path)) else pgm
        if not getattr(model.config, "safety_head", False):
            where = f" {pgm}" if isinstance(pgm, (str, Path)) else ""
            raise ValueError(
                f"the PGM{where} has no safety head, so it cannot drive a collision veto; distil one with risk labels "
                "(guider distill --teacher simulator)"
            )
        self.model = NumpyPGM(model)

    def collision_probability(self, observation: np.ndarray) -> np.ndarray:
        """``(n, 9)`` predicted probability that the action leads to an unavoidable collision."""
        return self.model.collision_probability(np.asarray(observation, dtype=np.float32).reshape(-1, 39))


class SafetyVeto:
    """
    ``q_value_hook`` that removes actions predicted to collide from the argmax.

    :param risk: Source of the per-action collision probability.
    :param threshold: An action is vetoed when its probability exceeds this value, in ``(0, 1)``.
    :param penalty: ``beta >= 0``: the allowed actions get the values ``Q - beta * (max Q - min Q) * p``, the range
        over the allowed actions of each state, ``p`` the collision probability; ``0`` leaves them as they are.
    """

    def __init__(self, risk: CollisionRisk, threshold: float = 0.5, penalty: float = 0.0) -> None:
        if not 0.0 < float(threshold) < 1.0:
            raise ValueError(f"veto threshold must be in (0, 1), got {threshold!r}")
        if not (np.isfinite(float(penalty)) and float(penalty) >= 0.0):
            raise ValueError(f"veto penalty must be a finite number >= 0, got {penalty!r}")
        self.risk = risk
        self.threshold = float(threshold)
        self.penalty = float(penalty)
        self.decisions = 0
        self.overrides = 0
        self.last_probability: np.ndarray | None = None

    def bind_world(self, world: BatchedWorld) -> None:
        """Pass the harness's world on to a privileged risk source."""
        bind = getattr(self.risk, "bind_world", None)
        if callable(bind):
            bind(world)

    @staticmethod
    def allowed_actions(probability: np.ndarray, threshold: float) -> np.ndarray:
        """``(n, 9)`` actions left after a veto at ``threshold``: those at or under it, else the least risky ones."""
        safe = probability <= threshold
        least = probability <= probability.min(axis=1, keepdims=True)
        return np.where(safe.any(axis=1, keepdims=True), safe, least)

    def allowed(self, probability: np.ndarray) -> np.ndarray:
        """``(n, 9)`` actions left after this veto."""
        return self.allowed_actions(probability, self.threshold)

    def penalised(self, values: np.ndarray, allowed: np.ndarray, probability: np.ndarray) -> np.ndarray:
        """
        ``(n, 9)`` values after the veto: ``-inf`` where not allowed, the allowed ones less the risk penalty.

        :param values: ``(n, 9)`` the policy's values.
        :param allowed: ``(n, 9)`` :meth:`allowed`.
        :param probability: ``(n, 9)`` collision probabilities.
        """
        minus_inf = values.dtype.type(-np.inf)
        if self.penalty > 0.0:
            high = np.where(allowed, values, minus_inf).max(axis=1, keepdims=True)  # (n, 1)
            low = np.where(allowed, values, np.inf).min(axis=1, keepdims=True)
            values = values - (self.penalty * (high - low) * probability).astype(values.dtype)
        return np.where(allowed, values, minus_inf)

    def __call__(self, obs: th.Tensor, q_values: th.Tensor) -> th.Tensor:
        """Values with the vetoed actions at ``-inf`` (and the penalty); ``obs (n, 39)``, ``q_values (n, 9)``."""
        observation = obs.detach().cpu().numpy() if isinstance(obs, th.Tensor) else np.asarray(obs)
        probability = np.asarray(self.risk.collision_probability(observation), dtype=np.float64)  # (n, 9)
        self.last_probability = probability
        self.decisions += int(q_values.shape[0])
        if self.penalty > 0.0 or (q_values.device.type == "cpu" and not q_values.requires_grad):
            # In numpy: for 12 x 9 values the small torch operations below cost twice as much (~45 vs ~20 us here)
            values = q_values.detach().cpu().numpy()
            vetoed_values = self.penalised(values, self.allowed(probability), probability)
            self.overrides += int(np.count_nonzero(vetoed_values.argmax(axis=1) != values.argmax(axis=1)))
            return th.from_numpy(vetoed_values).to(q_values.device)
        allowed = th.as_tensor(self.allowed(probability), device=q_values.device)
        vetoed = q_values.masked_fill(~allowed, -th.inf)
        self.overrides += int((vetoed.argmax(dim=1) != q_values.argmax(dim=1)).sum())
        return vetoed

    @property
    def override_rate(self) -> float:
        """Share of the decisions so far whose action the veto changed."""
        return self.overrides / self.decisions if self.decisions else 0.0
