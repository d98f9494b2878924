"""IAPF: the improved artificial potential field baseline of GUIDER, as in the reference code (Lin et al., ``APF.py``).

"Improved" means two fixes of the textbook APF: the obstacle repulsion is scaled by a power of the goal distance, so
the field vanishes at the goal (the "goal non-reachable with obstacles nearby" problem), and approaching robots add a
repulsion driven by the closing speed. See ``shared/docs/algorithms.md`` §5 and ``reference_lin_stack.md`` §5.1.
"""

from __future__ import annotations

import numpy as np

from guider_envs import DEFAULT_LAYOUT, ObservationLayout
from sb3_guider.baselines.base import ACCELERATIONS, MIN_SPEED, ROBOT_RADIUS, TURN_RATES, BaselineController

#: Clearances are floored here (m) so that a robot touching an object gets a huge but finite push; sensed objects
#: of active robots always have a clearance >= 0, so the floor only matters at contact.
MIN_CLEARANCE = 1e-3
#: Below this goal distance (m) the goal has no direction and the goal-distance repulsion term is dropped.
MIN_GOAL_DISTANCE = 1e-6


class IAPFController(BaselineController):
    """
    Improved artificial potential field (Fan et al. 2020 as implemented by Lin et al. 2024, ``algorithms.md`` §5).

    With goal vector ``g`` (``D_g = |g|``), the force is ``k_att g`` plus, for each object at ``p`` with radius ``rho``
    and clearance ``d = |p| - rho - robot_radius < influence_distance``, with ``c = 1/d - 1/influence_distance``:

    - ``k_rep c D_g^n / d^2`` away from the object,
    - ``(n/2) k_rep c^2 D_g^(n-1)`` along ``-g/D_g`` (the reference code's sign; ``fix_goal_term_sign=True`` uses the
      textbook gradient direction ``+g/D_g``).

    Static obstacles always repel; another robot repels (with ``rho = robot_radius``, plus ``-k_v v_c / d`` along its
    direction) only while the closing speed ``v_c = (v - v_j) . p/|p|`` is >= 0. The force's direction is the desired
    heading and its projection on the own motion, divided by ``mass``, the desired acceleration.

    :param k_att: Attraction gain (N/m).
    :param k_rep: Repulsion gain.
    :param k_v: Gain of the closing-speed repulsion of robots.
    :param mass: Robot mass (kg), turns the force into an acceleration.
    :param influence_distance: Objects with a clearance at or beyond this (m) exert nothing (``d0``).
    :param exponent: Power ``n`` of the goal distance in the repulsion.
    :param robot_radius: Radius of the ego robot and of the other robots (m).
    :param fix_goal_term_sign: Point the goal-distance repulsion term towards the goal (textbook) instead of away
        from it (reference code, default).
    :param layout: Slicing of the ego observation.
    :param accelerations: The three longitudinal accelerations (m/s^2) of the action set.
    :param turn_rates: The three yaw rates (rad/s) of the action set.
    :param min_speed: Below this ground speed (m/s) only positive accelerations are allowed.
    """

    def __init__(
        self,
        k_att: float = 50.0,
        k_rep: float = 500.0,
        k_v: float = 1.0,
        mass: float = 500.0,
        influence_distance: float = 15.0,
        exponent: float = 2.0,
        robot_radius: float = ROBOT_RADIUS,
        fix_goal_term_sign: bool = False,
        layout: ObservationLayout = DEFAULT_LAYOUT,
        accelerations: tuple[float, float, float] = ACCELERATIONS,
        turn_rates: tuple[float, float, float] = TURN_RATES,
        min_speed: float = MIN_SPEED,
    ) -> None:
        super().__init__(layout, accelerations, turn_rates, min_speed)
        if mass <= 0 or influence_distance <= 0:
            raise ValueError(f"mass and influence_distance must be > 0, got {mass!r} and {influence_distance!r}")
        self.k_att = k_att
        self.k_rep = k_rep
        self.k_v = k_v
        self.mass = mass
        self.influence_distance = influence_distance
        self.exponent = exponent
        self.robot_radius = robot_radius
        self.fix_goal_term_sign = fix_goal_term_sign

    def forces(self, observations: np.ndarray) -> np.ndarray:
        """
        Total potential-field force on each robot.

        :param observations: ``(n, obs_size)`` ego observations.
        :return: ``(n, 2)`` forces in the robot frame.
        """
        parts = self.layout.split(np.asarray(observations, dtype=np.float64))
        goal, velocity = parts["goal"], parts["velocity"]

        obstacles = parts["obstacles"]  # (n, n_obstacle_slots, 3)
        force = self.k_att * goal + self._position_repulsion(
            obstacles[..., :2], obstacles[..., 2], goal, parts["obstacle_mask"]
        )

        robots = parts["robots"]  # (n, n_robot_slots, 4)
        positions = robots[..., :2]
        distance, unit = _distance_and_direction(positions, parts["robot_mask"])
        closing_speed = np.sum((velocity[:, None, :] - robots[..., 2:]) * unit, axis=-1)  # (n, n_robot_slots)
        # Receding robots exert nothing, neither position nor velocity repulsion (reference behaviour).
        approaching = parts["robot_mask"] & (closing_speed >= 0.0)
        force += self._position_repulsion(positions, np.full(distance.shape, self.robot_radius), goal, approaching)
        clearance = np.maximum(distance - 2 * self.robot_radius, MIN_CLEARANCE)
        velocity_push = np.where(approaching, -self.k_v * closing_speed / clearance, 0.0)  # (n, n_robot_slots)
        force += np.sum(velocity_push[..., None] * unit, axis=1)
        return force

    def act(self, observations: np.ndarray) -> np.ndarray:
        """
        Actions for a batch of observations.

        :param observations: ``(n_slots, obs_size)`` ego observations.
        :return: ``(n_slots,)`` int64 actions.
        """
        force = self.forces(observations)
        velocity = observations[:, self.layout.velocity]
        acceleration = np.sum(force / self.mass * self.forward_direction(velocity), axis=1)
        # No minimum norm on the force: the reference takes atan2 of it directly (atan2(0, 0) = 0, straight on).
        heading = np.arctan2(force[:, 1], force[:, 0])
        return self.motion_to_action(velocity, heading, acceleration)

    def _position_repulsion(self, positions: np.ndarray, radii: np.ndarray, goal: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """
        Sum of the goal-scaled position repulsions of the objects selected by ``mask``.

        :param positions: ``(n, k, 2)`` object centres.
        :param radii: ``(n, k)`` object radii.
        :param goal: ``(n, 2)`` goal vectors.
        :param mask: ``(n, k)`` which objects act.
        :return: ``(n, 2)`` summed force.
        """
        distance, unit = _distance_and_direction(positions, mask)
        clearance = np.maximum(distance - radii - self.robot_radius, MIN_CLEARANCE)  # (n, k)
        acting = mask & (clearance < self.influence_distance)
        closeness = np.where(acting, 1.0 / clearance - 1.0 / self.influence_distance, 0.0)  # c = 1/d - 1/d0

        goal_distance = np.hypot(goal[:, 0], goal[:, 1])[:, None]  # (n, 1)
        has_goal = goal_distance > MIN_GOAL_DISTANCE
        goal_unit = np.where(has_goal, goal / np.where(has_goal, goal_distance, 1.0), 0.0)  # (n, 2)
        goal_sign = 1.0 if self.fix_goal_term_sign else -1.0

        away = self.k_rep * closeness * goal_distance**self.exponent / clearance**2  # (n, k)
        goal_term = (self.exponent / 2) * self.k_rep * closeness**2 * goal_distance ** (self.exponent - 1)  # (n, k)
        return -np.sum(away[..., None] * unit, axis=1) + goal_sign * np.sum(goal_term, axis=1)[:, None] * goal_unit


def _distance_and_direction(positions: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Centre distances and unit directions of objects; padding slots get distance 1 and direction 0 (no NaN).

    :param positions: ``(n, k, 2)`` relative positions.
    :param mask: ``(n, k)`` real slots.
    :return: ``(n, k)`` distances and ``(n, k, 2)`` unit vectors.
    """
    distance = np.where(mask, np.hypot(positions[..., 0], positions[..., 1]), 1.0)
    unit = np.where(mask[..., None], positions / distance[..., None], 0.0)
    return distance, unit
