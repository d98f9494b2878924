"""A scripted goal-seeking controller: turn towards the goal, throttle when roughly facing it.

It ignores obstacles, robots and currents, so it is a floor for comparisons and a demo driver, not a baseline of
the paper (IAPF and RVO live in ``sb3_guider.baselines``). Vectorised over any leading shape.
"""

from __future__ import annotations

import numpy as np


def steer_to_goal(
    observations: np.ndarray, turn_threshold: float = np.pi / 24, throttle_cone: float = np.pi / 4
) -> np.ndarray:
    """
    Actions ``(...)`` for observations ``(..., obs_size)``.

    :param observations: Ego observations (goal vector first).
    :param turn_threshold: Turn when the goal bearing exceeds this angle (rad); half a decision's turn by default.
    :param throttle_cone: Accelerate when the goal lies within this bearing, otherwise keep the speed.
    """
    obs = np.asarray(observations)
    bearing = np.arctan2(obs[..., 1], obs[..., 0])  # goal direction in the robot frame, left positive
    turn = np.where(bearing > turn_threshold, 2, np.where(bearing < -turn_threshold, 0, 1))  # i_w: right, none, left
    throttle = np.where(np.abs(bearing) < throttle_cone, 2, 1)  # i_a: accelerate or keep
    return (3 * throttle + turn).astype(np.int64)
