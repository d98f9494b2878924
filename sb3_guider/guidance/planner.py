"""``PlannerTeacher``: a short-horizon lookahead over the 9 actions, from the robot's own observation only.

For every snapshot it simulates, in the robot frame at decision time, 81 two-phase action sequences (first action
``a1`` for one decision, then ``a2`` held to the horizon) with the robot's own dynamics (``u' = a - k u``, yaw rate),
while obstacles stay fixed and the other robots keep their observed velocity. It does not know the current field:
its forward speed is the along-heading part of its observed ground velocity, and by default
(``drift="observed"``) the observed sideways part is assumed to stay constant over the horizon (``drift="none"``: no
drift at all). Each sequence is scored on progress to the goal, heading at the horizon, clearance and collision
risk; an action's score is that of its best continuation. The label is the best first action and its confidence
comes from the margin to the runner-up: ``1 - exp(-margin / margin_scale)``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from guider_envs import DEFAULT_LAYOUT, MARITIME_PHYSICS, PhysicsConfig
from sb3_guider.guidance.teacher import Label, LabelFailure, action_name

if TYPE_CHECKING:
    from sb3_guider.guidance.snapshots import Snapshot

PLANNER_VERSION = "planner-v1"


@dataclass(frozen=True)
class PlannerConfig:
    """
    Lookahead and scoring parameters of :class:`PlannerTeacher`.

    :param horizon: Decisions simulated (the first with ``a1``, the rest with ``a2``).
    :param substeps: Integration sub-steps per decision (collision checks at each).
    :param drift: ``"none"`` (no current assumed) or ``"observed"`` (the observed sideways velocity persists).
    :param progress_weight: Score per metre of goal distance gained over the horizon.
    :param heading_weight: Penalty per radian of goal bearing left at the horizon.
    :param clearance_weight: Reward per metre of minimum clearance, up to ``clearance_cap``.
    :param clearance_cap: Clearance (m) beyond which more room earns nothing.
    :param safety_margin: Clearance (m) under which the quadratic risk penalty starts.
    :param risk_weight: Weight of ``sum_t discount^t max(0, margin - gap_t)^2``.
    :param collision_penalty: Penalty of a predicted contact (doubled for a contact at the first sub-step).
    :param goal_bonus: Bonus of reaching the goal radius within the horizon, scaled by ``2 - t_reach / horizon`` so
        that arriving sooner is better (without it, "arrive at some point" ties every action and the robot dawdles).
    :param discount: Per-sub-step discount of the risk term (near risks weigh more).
    :param margin_scale: Score margin giving confidence ``1 - 1/e``.
    """

    horizon: int = 6
    substeps: int = 2
    drift: Literal["none", "observed"] = "observed"
    progress_weight: float = 1.0
    heading_weight: float = 1.5
    clearance_weight: float = 0.3
    clearance_cap: float = 3.0
    safety_margin: float = 1.5
    risk_weight: float = 2.0
    collision_penalty: float = 50.0
    goal_bonus: float = 10.0
    discount: float = 0.95
    margin_scale: float = 0.5


class PlannerTeacher:
    """
    The embedded teacher (default where no LLM endpoint is configured); also an SB3-style policy through
    :meth:`predict`, so it can drive robots and be evaluated.

    :param config: Lookahead and scoring parameters.
    :param physics: Own dynamics and geometry (drag, action set, radii, goal radius); the current field is not used.
    """

    def __init__(self, config: PlannerConfig | None = None, physics: PhysicsConfig = MARITIME_PHYSICS) -> None:
        self.config = config if config is not None else PlannerConfig()
        self.physics = physics
        if self.config.horizon < 1 or self.config.substeps < 1:
            raise ValueError("horizon and substeps must be >= 1")
        if self.config.drift not in ("none", "observed"):
            raise ValueError(f"drift must be 'none' or 'observed', got {self.config.drift!r}")
        acc = np.repeat(np.asarray(physics.accelerations, dtype=float), 3)  # fine action 3 i_a + i_w
        turn = np.tile(np.asarray(physics.turn_rates, dtype=float), 3)
        # sequences s = 9 a1 + a2, (81,)
        self._a1 = np.repeat(np.arange(9), 9)
        self._a2 = np.tile(np.arange(9), 9)
        self._acc, self._turn = acc, turn
        # tiny preference for keeping speed and going straight, so exact ties (e.g. throttle at max speed) break the
        # same way every time and the labels stay learnable
        i_a, i_w = np.divmod(np.arange(9), 3)
        self._tie_break = -1e-6 * (np.abs(i_a - 1) * 2 + np.abs(i_w - 1))

    @property
    def identity(self) -> str:
        """``planner-v1:<hash of the config and physics>``."""
        text = repr((sorted(asdict(self.config).items()), repr(self.physics)))
        return f"{PLANNER_VERSION}:{hashlib.sha1(text.encode()).hexdigest()[:12]}"

    # ------------------------------------------------------------------ scoring

    def scores(self, observations: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """
        Score of every first action.

        :param observations: ``(n, 39)`` ego observations.
        :return: ``scores (n, 9)`` and per-action diagnostics (``min_gap``, ``collides``, ``progress``) of the best
            continuation, each ``(n, 9)``.
        """
        cfg, ph = self.config, self.physics
        parts = DEFAULT_LAYOUT.split(np.asarray(observations, dtype=np.float64).reshape(-1, DEFAULT_LAYOUT.size))
        n = parts["goal"].shape[0]
        goal = parts["goal"][:, 0] + 1j * parts["goal"][:, 1]  # (n,)
        vel = parts["velocity"][:, 0] + 1j * parts["velocity"][:, 1]
        u = np.clip(vel.real, 0.0, ph.max_speed)  # forward speed estimate: the along-heading ground velocity
        drift = 1j * vel.imag if cfg.drift == "observed" else np.zeros(n, dtype=complex)
        obst = parts["obstacles"][..., 0] + 1j * parts["obstacles"][..., 1]  # (n, O)
        obst_r = np.where(parts["obstacle_mask"], parts["obstacles"][..., 2], 0.0)
        obst_ok = parts["obstacle_mask"]
        rob = parts["robots"][..., 0] + 1j * parts["robots"][..., 1]  # (n, R)
        rob_v = parts["robots"][..., 2] + 1j * parts["robots"][..., 3]
        rob_ok = parts["robot_mask"]

        dt = ph.decision_period / cfg.substeps
        n_t = cfg.horizon * cfg.substeps
        p = np.zeros((n, 81), dtype=complex)  # position in the decision-time ego frame
        heading = np.ones((n, 81), dtype=complex)
        speed = np.repeat(u[:, None], 81, axis=1)
        d0 = np.abs(goal)
        min_gap = np.full((n, 81), np.inf)
        risk = np.zeros((n, 81))
        collides = np.zeros((n, 81), dtype=bool)
        first_contact = np.zeros((n, 81), dtype=bool)
        reached = np.zeros((n, 81), dtype=bool)
        reach_time = np.full((n, 81), float(n_t))
        for t in range(n_t):
            seq_action = self._a1 if t < cfg.substeps else self._a2  # (81,)
            acc, turn = self._acc[seq_action], self._turn[seq_action]
            # same update order as the world: move, then speed, then heading
            p = p + (speed * heading + drift[:, None]) * dt
            speed = np.clip(speed + (acc - ph.drag * speed) * dt, 0.0, ph.max_speed)
            heading = heading * np.exp(1j * turn * dt)
            time = (t + 1) * dt
            gap = np.full((n, 81), np.inf)
            if obst.shape[1]:
                g_o = np.abs(p[:, :, None] - obst[:, None, :]) - obst_r[:, None, :] - ph.robot_radius  # (n, 81, O)
                gap = np.minimum(gap, np.where(obst_ok[:, None, :], g_o, np.inf).min(axis=-1))
            if rob.shape[1]:
                q = rob + rob_v * time  # (n, R), constant velocity
                g_r = np.abs(p[:, :, None] - q[:, None, :]) - 2 * ph.robot_radius
                gap = np.minimum(gap, np.where(rob_ok[:, None, :], g_r, np.inf).min(axis=-1))
            live = ~reached & ~collides  # nothing counts after arrival or contact
            hit = live & (gap <= 0)
            if t == 0:
                first_contact = hit
            collides |= hit
            min_gap = np.where(live, np.minimum(min_gap, gap), min_gap)
            shortfall = np.maximum(0.0, cfg.safety_margin - np.where(np.isfinite(gap), gap, cfg.safety_margin))
            risk += np.where(live, cfg.discount**t * shortfall**2, 0.0)
            arrive = live & ~hit & (np.abs(goal[:, None] - p) <= ph.goal_radius)
            reach_time = np.where(arrive, t + 1.0, reach_time)
            reached |= arrive

        to_goal = goal[:, None] - p
        progress = np.where(reached, d0[:, None], d0[:, None] - np.abs(to_goal))
        bearing_left = np.abs(np.angle(to_goal * heading.conj()))
        bearing_left = np.where(reached, 0.0, bearing_left)
        clearance = np.minimum(np.where(np.isfinite(min_gap), min_gap, cfg.clearance_cap), cfg.clearance_cap)
        score = (
            cfg.progress_weight * progress
            - cfg.heading_weight * bearing_left
            + cfg.clearance_weight * np.maximum(clearance, 0.0)
            - cfg.risk_weight * risk
            - cfg.collision_penalty * (collides.astype(float) + first_contact)
            + cfg.goal_bonus * reached * (2.0 - reach_time / n_t)
        ).reshape(n, 9, 9)  # (n, a1, a2)
        best_next = score.argmax(axis=-1)  # (n, 9)
        pick = (np.arange(n)[:, None], np.arange(9)[None, :], best_next)
        diagnostics = {
            "min_gap": min_gap.reshape(n, 9, 9)[pick],
            "collides": collides.reshape(n, 9, 9)[pick],
            "progress": progress.reshape(n, 9, 9)[pick],
        }
        return score.max(axis=-1) + self._tie_break, diagnostics

    def decide(self, observations: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """
        Best action, confidence and scores.

        :param observations: ``(n, 39)``.
        :return: ``actions (n,)``, ``confidences (n,)`` in ``[0, 1)``, ``scores (n, 9)``, diagnostics (also
            ``coarse_confidence (n,)``: the same margin rule between the best action and the best of the other two
            lateral classes).
        """
        scores, diag = self.scores(observations)
        order = np.argsort(-scores, axis=-1)
        rows = np.arange(scores.shape[0])
        best = order[:, 0]
        margin = scores[rows, best] - scores[rows, order[:, 1]]
        confidence = 1.0 - np.exp(-np.maximum(margin, 0.0) / self.config.margin_scale)
        other_class = (np.arange(9)[None, :] % 3) != (best % 3)[:, None]  # (n, 9)
        coarse_margin = scores[rows, best] - np.where(other_class, scores, -np.inf).max(axis=-1)
        diag["coarse_confidence"] = 1.0 - np.exp(-np.maximum(coarse_margin, 0.0) / self.config.margin_scale)
        return best, confidence, scores, diag

    # ------------------------------------------------------------------ Teacher and policy interfaces

    def label(self, snapshots: Sequence[Snapshot]) -> list[Label | LabelFailure]:
        """One :class:`Label` per snapshot (the planner never fails on a valid observation)."""
        if not snapshots:
            return []
        obs = np.stack([s.obs for s in snapshots])
        actions, conf, scores, diag = self.decide(obs)
        labels: list[Label | LabelFailure] = []
        for i, a in enumerate(actions):
            runner_up = int(np.argsort(-scores[i])[1])
            rationale = (
                f"best {int(a)} ({action_name(int(a))}) score {scores[i, a]:.2f}, runner-up {runner_up} "
                f"({action_name(runner_up)}) score {scores[i, runner_up]:.2f}; predicted min clearance "
                f"{diag['min_gap'][i, a]:.2f} m, progress {diag['progress'][i, a]:.2f} m, "
                f"contact predicted for {int(diag['collides'][i].sum())}/9 actions"
            )
            coarse = float(np.clip(diag["coarse_confidence"][i], 0.0, 1.0))
            labels.append(Label(int(a), float(np.clip(conf[i], 0.0, 1.0)), rationale, coarse))
        return labels

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3 ``predict``: actions ``(n,)`` for ``(n, 39)`` (or one action for ``(39,)``)."""
        obs = np.asarray(observation)
        actions = self.decide(obs.reshape(-1, DEFAULT_LAYOUT.size))[0]
        return (actions if obs.ndim > 1 else actions[0]), state
