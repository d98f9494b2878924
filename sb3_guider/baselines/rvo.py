"""RVO: the reciprocal velocity obstacle baseline of GUIDER, as in the reference code (Lin et al., ``thirdparty/RVO.py``).

This is the sampling-based RVO of van den Berg, Lin & Manocha (ICRA 2008), not ORCA (RVO2): infinite cones (no time
horizon), a fixed grid of candidate velocities, and a time-to-collision penalty when every candidate is inside a
cone. See ``shared/docs/algorithms.md`` §6 and ``reference_lin_stack.md`` §5.2. Every step is vectorised over slots,
candidates and cones.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from guider_envs import DEFAULT_LAYOUT, ObservationLayout
from sb3_guider.baselines.base import ACCELERATIONS, MIN_SPEED, ROBOT_RADIUS, TURN_RATES, BaselineController, bearing

#: The reference's ``distance()`` adds 1 mm to every Euclidean distance (centre distances, speeds, |v - v_pref|);
#: it also keeps the time-to-collision finite.
DISTANCE_OFFSET = 1e-3
#: Below this goal distance (m) the goal has no direction and the preferred velocity is zero.
MIN_GOAL_DISTANCE = 1e-6


class _Cones(NamedTuple):
    """Velocity-obstacle cones of a batch, robots first then static obstacles: ``(n, n_cones[, 2])`` arrays."""

    apex: np.ndarray
    distance: np.ndarray
    radius: np.ndarray
    left: np.ndarray
    right: np.ndarray
    mask: np.ndarray


class RVOController(BaselineController):
    """
    Sampling-based reciprocal velocity obstacles (van den Berg et al. 2008, as implemented by Lin et al. 2024).

    Preferred velocity ``v_pref = max_speed g/|g|``. Each sensed robot ``B`` adds a cone with apex ``(v_A + v_B)/2``
    (reciprocal) and combined radius ``4 robot_radius`` (3.2 m, the reference doubles the contact distance); each
    static obstacle of radius ``r`` a cone with apex 0 and radius ``2 r obstacle_inflation + 2 robot_radius``
    (4.6 m for r = 1). The candidates are ``n_bearings x n_speeds`` velocities plus ``v_pref``; the admissible
    candidate (in no cone) closest to ``v_pref`` wins, otherwise the one minimising
    ``time_weight / tc + |v - v_pref|`` with ``tc`` the time to collision. The chosen velocity is tracked by turning
    towards it and accelerating by ``(v* . v_A/|v_A| - |v_A|) / decision_period``.

    :param max_speed: Speed of the preferred velocity (m/s).
    :param robot_radius: Radius of every robot (m).
    :param obstacle_inflation: Factor on the obstacle diameter (the reference's square-to-circle over-approximation).
    :param time_weight: Aggressiveness weight ``w`` of the time-to-collision penalty.
    :param bearing_step: Spacing of the candidate bearings in ``[0, 2 pi)`` (rad).
    :param n_speeds: Candidate speeds per bearing.
    :param min_candidate_speed: Smallest candidate speed (m/s); the others follow in steps of ``|v_pref| / n_speeds``.
    :param decision_period: Duration of one action (s), turns a speed change into an acceleration.
    :param layout: Slicing of the ego observation.
    :param accelerations: The three longitudinal accelerations (m/s^2) of the action set.
    :param turn_rates: The three yaw rates (rad/s) of the action set.
    :param min_speed: Below this ground speed (m/s) only positive accelerations are allowed.
    """

    def __init__(
        self,
        max_speed: float = 2.0,
        robot_radius: float = ROBOT_RADIUS,
        obstacle_inflation: float = 1.5,
        time_weight: float = 0.2,
        bearing_step: float = 0.1,
        n_speeds: int = 5,
        min_candidate_speed: float = 0.02,
        decision_period: float = 0.5,
        layout: ObservationLayout = DEFAULT_LAYOUT,
        accelerations: tuple[float, float, float] = ACCELERATIONS,
        turn_rates: tuple[float, float, float] = TURN_RATES,
        min_speed: float = MIN_SPEED,
    ) -> None:
        super().__init__(layout, accelerations, turn_rates, min_speed)
        if bearing_step <= 0 or n_speeds < 1 or decision_period <= 0:
            raise ValueError(
                f"need bearing_step > 0, n_speeds >= 1 and decision_period > 0, got {bearing_step!r}, {n_speeds!r}, "
                f"{decision_period!r}"
            )
        self.max_speed = max_speed
        self.robot_radius = robot_radius
        self.obstacle_inflation = obstacle_inflation
        self.time_weight = time_weight
        self.n_speeds = n_speeds
        self.min_candidate_speed = min_candidate_speed
        self.decision_period = decision_period
        # np.arange as in the reference, so the bearings are bit-identical: 0, 0.1, ..., 6.2 (63 values)
        self.bearings = np.arange(0.0, 2 * np.pi, bearing_step)

    # ------------------------------------------------------------------ public geometry (also used by the tests)

    def preferred_velocity(self, observations: np.ndarray) -> np.ndarray:
        """
        ``max_speed`` towards the goal, zero at the goal.

        :param observations: ``(n, obs_size)`` ego observations.
        :return: ``(n, 2)`` preferred velocities.
        """
        goal = np.asarray(observations, dtype=np.float64)[:, self.layout.goal]
        distance = _length(goal)[:, None]
        has_goal = distance > MIN_GOAL_DISTANCE
        return np.where(has_goal, self.max_speed * goal / np.where(has_goal, distance, 1.0), 0.0)

    def candidate_velocities(self, observations: np.ndarray) -> np.ndarray:
        """
        The sampled velocities, bearing-major as in the reference, with ``v_pref`` last.

        :param observations: ``(n, obs_size)`` ego observations.
        :return: ``(n, n_bearings * n_speeds + 1, 2)`` candidates.
        """
        v_pref = self.preferred_velocity(observations)
        reach = _length(v_pref) + DISTANCE_OFFSET  # (n,)
        speeds = self.min_candidate_speed + np.arange(self.n_speeds) * (reach / self.n_speeds)[:, None]  # (n, n_speeds)
        directions = np.stack([np.cos(self.bearings), np.sin(self.bearings)], axis=-1)  # (n_bearings, 2)
        grid = directions[None, :, None, :] * speeds[:, None, :, None]  # (n, n_bearings, n_speeds, 2)
        return np.concatenate([grid.reshape(len(v_pref), -1, 2), v_pref[:, None, :]], axis=1)

    def in_velocity_obstacle(self, observations: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """
        Whether velocities lie in some velocity-obstacle cone.

        :param observations: ``(n, obs_size)`` ego observations.
        :param velocities: ``(n, m, 2)`` velocities to test.
        :return: ``(n, m)`` booleans.
        """
        inside, _, _ = self._membership(self._cones(observations), velocities)
        return np.any(inside, axis=-1)

    def time_to_collision(self, observations: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        """
        Smallest time to collision over the cones containing each velocity, plus 1 ms; ``inf`` outside every cone.

        :param observations: ``(n, obs_size)`` ego observations.
        :param velocities: ``(n, m, 2)`` velocities.
        :return: ``(n, m)`` times (s).
        """
        cones = self._cones(observations)
        return self._time_to_collision(cones, *self._membership(cones, velocities))

    def select_velocity(self, observations: np.ndarray) -> np.ndarray:
        """
        The new velocity ``v*``: the admissible candidate closest to ``v_pref``, else the smallest penalty.

        :param observations: ``(n, obs_size)`` ego observations.
        :return: ``(n, 2)`` velocities.
        """
        candidates = self.candidate_velocities(observations)  # (n, n_candidates, 2)
        gap = _length(candidates - candidates[:, -1:, :]) + DISTANCE_OFFSET  # |v - v_pref|, (n, n_candidates)
        cones = self._cones(observations)
        inside, angle, relative_speed = self._membership(cones, candidates)  # (n, n_candidates, n_cones)
        admissible = ~np.any(inside, axis=-1)
        # Ties go to the first candidate in the reference order, as Python's min() does there.
        closest = np.argmin(np.where(admissible, gap, np.inf), axis=1)
        penalty = self.time_weight / self._time_to_collision(cones, inside, angle, relative_speed) + gap
        least_penalty = np.argmin(penalty, axis=1)
        choice = np.where(admissible.any(axis=1), closest, least_penalty)
        return candidates[np.arange(len(candidates)), choice]

    # ------------------------------------------------------------------ policy

    def act(self, observations: np.ndarray) -> np.ndarray:
        """
        Actions for a batch of observations.

        :param observations: ``(n_slots, obs_size)`` ego observations.
        :return: ``(n_slots,)`` int64 actions.
        """
        target = self.select_velocity(observations)
        velocity = observations[:, self.layout.velocity]
        speed = np.hypot(velocity[:, 0], velocity[:, 1])
        forward_target = np.sum(target * self.forward_direction(velocity), axis=1)
        acceleration = (forward_target - speed) / self.decision_period
        return self.motion_to_action(velocity, bearing(target), acceleration)

    # ------------------------------------------------------------------ internals

    def _cones(self, observations: np.ndarray) -> _Cones:
        """Velocity-obstacle cones of robots (reciprocal apex) and static obstacles (apex 0)."""
        parts = self.layout.split(np.asarray(observations, dtype=np.float64))
        velocity = parts["velocity"]
        robots, obstacles = parts["robots"], parts["obstacles"]
        # The reference's rob_r is already twice the robot radius, and the robot cone doubles it again.
        rob_r = 2 * self.robot_radius
        robot_apex = 0.5 * (velocity[:, None, :] + robots[..., 2:])  # (n, n_robot_slots, 2)
        robot_radius = np.full(robots.shape[:2], 2 * rob_r)
        obstacle_apex = np.zeros_like(obstacles[..., :2])
        obstacle_radius = 2 * obstacles[..., 2] * self.obstacle_inflation + rob_r  # (n, n_obstacle_slots)

        positions = np.concatenate([robots[..., :2], obstacles[..., :2]], axis=1)  # (n, n_cones, 2)
        radius = np.concatenate([robot_radius, obstacle_radius], axis=1)
        mask = np.concatenate([parts["robot_mask"], parts["obstacle_mask"]], axis=1)
        # Inside the combined radius the cone is a half-plane (half-angle pi/2): clamp as the reference does.
        distance = np.maximum(_length(positions) + DISTANCE_OFFSET, radius)
        centre = np.arctan2(positions[..., 1], positions[..., 0])
        half_angle = np.arcsin(radius / distance)
        # Edge bearings go through cos/sin and back, which wraps them to (-pi, pi] exactly like the reference.
        left, right = centre + half_angle, centre - half_angle
        return _Cones(
            apex=np.concatenate([robot_apex, obstacle_apex], axis=1),
            distance=distance,
            radius=radius,
            left=np.arctan2(np.sin(left), np.cos(left)),
            right=np.arctan2(np.sin(right), np.cos(right)),
            mask=mask,
        )

    @staticmethod
    def _membership(cones: _Cones, velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Cone membership of velocities.

        :return: ``(n, m, n_cones)`` inside (real cones only), bearing and length of ``v - apex``.
        """
        relative = velocities[:, :, None, :] - cones.apex[:, None, :, :]  # (n, m, n_cones, 2)
        angle = np.arctan2(relative[..., 1], relative[..., 0])
        relative_speed = _length(relative)
        inside = _in_between(cones.right[:, None, :], angle, cones.left[:, None, :]) & cones.mask[:, None, :]
        return inside, angle, relative_speed

    @staticmethod
    def _time_to_collision(cones: _Cones, inside: np.ndarray, angle: np.ndarray, relative_speed: np.ndarray) -> np.ndarray:
        """Reference time to collision ``(n, m)`` from the outputs of :meth:`_membership` (``algorithms.md`` §6 step 7)."""
        # Angle between the relative velocity and the cone axis; the axis is the mean of the *wrapped* edge bearings,
        # as in the reference (off by pi for a cone straddling the +-pi cut, a quirk kept on purpose).
        offset = np.abs(angle - 0.5 * (cones.left + cones.right)[:, None, :])
        distance, radius = cones.distance[:, None, :], cones.radius[:, None, :]
        miss = np.abs(distance * np.sin(offset))  # distance of the disc centre from the ray
        radius = np.where(miss >= radius, miss, radius)
        half_chord = np.abs(radius * np.cos(np.arcsin(miss / radius)))
        to_boundary = np.maximum(np.abs(distance * np.cos(offset)) - half_chord, 0.0)
        times = np.where(inside, to_boundary / (relative_speed + DISTANCE_OFFSET), np.inf)  # (n, m, n_cones)
        return times.min(axis=-1) + DISTANCE_OFFSET


def _length(vectors: np.ndarray) -> np.ndarray:
    """Euclidean length over the last axis, with the reference's arithmetic (so near-ties break the same way)."""
    return np.sqrt(vectors[..., 0] ** 2 + vectors[..., 1] ** 2)


def _in_between(right: np.ndarray, angle: np.ndarray, left: np.ndarray) -> np.ndarray:
    """
    The reference's cone test: is ``angle`` between the right and left edge bearings (all in ``(-pi, pi]``)?

    When the edges are more than pi apart the cone straddles the +-pi cut: the negative edge and a negative ``angle``
    are shifted by 2 pi before comparing.
    """
    two_pi = 2 * np.pi
    shifted = np.where(angle < 0, angle + two_pi, angle)
    plain = (right <= angle) & (angle <= left)
    left_wrapped = (left < 0) & (right > 0) & (right <= shifted) & (shifted <= left + two_pi)
    right_wrapped = (left > 0) & (right < 0) & (left <= shifted) & (shifted <= right + two_pi)
    return np.where(np.abs(right - left) <= np.pi, plain, left_wrapped | right_wrapped)
