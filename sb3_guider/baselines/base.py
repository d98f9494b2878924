"""Common base of the classical baselines: an SB3 ``PolicyPredictor`` over the 39-D ego observation.

A controller turns each observation into a *desired motion* (a heading in the robot frame and a longitudinal
acceleration) and :meth:`BaselineController.motion_to_action` maps that motion onto the 9 discrete actions the same way
for every baseline (``shared/docs/algorithms.md`` §5 "Force → discrete action", §6 step 8; ``reference_lin_stack.md`` §5).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from guider_envs import DEFAULT_LAYOUT, ObservationLayout

#: Longitudinal accelerations (m/s^2), index ``i_a`` of action ``3 i_a + i_w`` (``algorithms.md`` §0).
ACCELERATIONS: tuple[float, float, float] = (-0.4, 0.0, 0.4)
#: Yaw rates (rad/s), index ``i_w``; positive turns left (``algorithms.md`` §0).
TURN_RATES: tuple[float, float, float] = (-math.pi / 6, 0.0, math.pi / 6)
#: Below this ground speed (m/s) only positive accelerations are allowed (the reference "min_vel" rule).
MIN_SPEED = 1.0
#: Collision radius of a robot (m), the same for the ego robot and the others.
ROBOT_RADIUS = 0.8
#: A vector shorter than this has no direction: its bearing is taken as 0, the robot's heading (reference code).
MIN_NORM = 1e-3


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """
    Map angles to ``[-pi, pi)``.

    :param angle: Angles (rad), any shape.
    :return: The wrapped angles, same shape.
    """
    angle = np.asarray(angle, dtype=np.float64)
    # Values already in range are returned bit for bit, others get whole turns added (what the reference's while
    # loops do), so ties in the nearest-turn-rate choice break exactly as in the reference.
    shifted = angle - 2 * np.pi * np.floor((angle + np.pi) / (2 * np.pi))
    return np.where((angle >= -np.pi) & (angle < np.pi), angle, shifted)


def bearing(vectors: np.ndarray, min_norm: float | None = MIN_NORM) -> np.ndarray:
    """
    Direction of 2-D vectors in the robot frame (rad, counter-clockwise from the x axis).

    :param vectors: ``(..., 2)`` vectors.
    :param min_norm: Vectors not longer than this get bearing 0 (the reference convention); ``None`` keeps
        ``atan2`` everywhere (``atan2(0, 0) = 0``).
    :return: ``(...)`` bearings in ``(-pi, pi]``.
    """
    angle = np.arctan2(vectors[..., 1], vectors[..., 0])
    if min_norm is None:
        return angle
    return np.where(np.hypot(vectors[..., 0], vectors[..., 1]) > min_norm, angle, 0.0)


class BaselineController(ABC):
    """
    A classical controller with the SB3 ``PolicyPredictor`` interface, batched over VecEnv slots.

    Subclasses implement :meth:`act` on ``(n_slots, obs_size)`` float64 observations; :meth:`predict` handles the
    SB3 calling convention (a single observation or a batch, recurrent ``state`` passed through). Controllers are
    deterministic, so ``deterministic`` is ignored.

    :param layout: Slicing of the ego observation (number of obstacle and robot slots).
    :param accelerations: The three longitudinal accelerations (m/s^2) of the action set.
    :param turn_rates: The three yaw rates (rad/s) of the action set, positive = left.
    :param min_speed: Below this ground speed (m/s) only positive accelerations are allowed.
    """

    def __init__(
        self,
        layout: ObservationLayout = DEFAULT_LAYOUT,
        accelerations: tuple[float, float, float] = ACCELERATIONS,
        turn_rates: tuple[float, float, float] = TURN_RATES,
        min_speed: float = MIN_SPEED,
    ) -> None:
        if len(accelerations) != 3 or len(turn_rates) != 3:
            raise ValueError(f"need 3 accelerations and 3 turn rates, got {accelerations!r} and {turn_rates!r}")
        self.layout = layout
        self.accelerations = np.asarray(accelerations, dtype=np.float64)
        self.turn_rates = np.asarray(turn_rates, dtype=np.float64)
        self.min_speed = min_speed

    @abstractmethod
    def act(self, observations: np.ndarray) -> np.ndarray:
        """
        Actions for a batch of observations.

        :param observations: ``(n_slots, obs_size)`` float64 ego observations.
        :return: ``(n_slots,)`` int64 action indices.
        """

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Get the actions for observations, like ``BasePolicy.predict``.

        :param observation: ``(obs_size,)`` or ``(n_slots, obs_size)``; zero rows (inactive slots) are allowed.
        :param state: Recurrent state; returned unchanged (the controllers are memoryless).
        :param episode_start: Unused (no memory to reset).
        :param deterministic: Unused (the controllers are deterministic).
        :return: The actions, ``()`` for a single observation or ``(n_slots,)``, int64, and ``state``.
        """
        if isinstance(observation, dict):
            raise TypeError("the classical baselines take Box observations, not dict observations")
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.layout.size:
            raise ValueError(
                f"expected observations of shape ({self.layout.size},) or (n, {self.layout.size}), got {obs.shape}"
            )
        actions = self.act(obs.reshape(-1, self.layout.size))
        return actions.astype(np.int64).reshape(obs.shape[:-1]), state

    def motion_to_action(self, velocity: np.ndarray, heading: np.ndarray, acceleration: np.ndarray) -> np.ndarray:
        """
        Map a desired motion to discrete actions (``algorithms.md`` §5 "Force → discrete action").

        The heading error ``wrap(heading - bearing(v))`` is compared with the yaw rates directly (so the robot turns
        when the error exceeds half a turn rate, pi/12), the acceleration with the nearest allowed value; below
        ``min_speed`` only positive accelerations are allowed. Ties go to the lower index, as ``np.argmin`` does.

        :param velocity: ``(n, 2)`` own ground velocity in the robot frame.
        :param heading: ``(n,)`` desired direction of motion in the robot frame (rad).
        :param acceleration: ``(n,)`` desired longitudinal acceleration (m/s^2).
        :return: ``(n,)`` int64 actions ``3 i_a + i_w``.
        """
        error = wrap_angle(heading - bearing(velocity))
        i_w = np.argmin(np.abs(self.turn_rates - error[:, None]), axis=1)  # (n,)
        gap = np.abs(self.accelerations - acceleration[:, None])  # (n, 3)
        slow = np.hypot(velocity[:, 0], velocity[:, 1]) < self.min_speed
        gap = np.where(slow[:, None] & (self.accelerations <= 0.0), np.inf, gap)
        i_a = np.argmin(gap, axis=1)
        return (len(self.turn_rates) * i_a + i_w).astype(np.int64)

    def forward_direction(self, velocity: np.ndarray) -> np.ndarray:
        """
        Unit vector of the own motion, or the robot's x axis when (nearly) at rest.

        :param velocity: ``(n, 2)`` own ground velocity in the robot frame.
        :return: ``(n, 2)`` unit vectors.
        """
        speed = np.hypot(velocity[:, 0], velocity[:, 1])[:, None]  # (n, 1)
        moving = speed > MIN_NORM
        return np.where(moving, velocity / np.where(moving, speed, 1.0), np.array([1.0, 0.0]))
