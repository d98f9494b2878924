"""The observation layout and the :class:`Situation` view that risk functions and baselines read.

The 39-D ego observation (robot frame: x forward along the heading, y to the left):

=========  =====================================================================================
slice      content
=========  =====================================================================================
[0:2]      goal position relative to the robot
[2:4]      own ground velocity (steering + current)
[4:19]     5 obstacle slots ``[x, y, r]``, nearest surface first; unused slots are zero
[19:39]    5 robot slots ``[x, y, vx, vy]`` (the other robot's ground velocity), nearest first
=========  =====================================================================================

A slot is padding when ``|x| < 1e-3`` and ``|y| < 1e-3`` (the reference convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from guider_envs.config import MARITIME_PHYSICS, PhysicsConfig

PADDING_EPS = 1e-3


@dataclass(frozen=True)
class ObservationLayout:
    """Named slices of the ego observation for a given number of obstacle and robot slots."""

    n_obstacle_slots: int = 5
    n_robot_slots: int = 5

    @classmethod
    def from_physics(cls, physics: PhysicsConfig) -> ObservationLayout:
        return cls(physics.n_obstacle_slots, physics.n_robot_slots)

    @property
    def goal(self) -> slice:
        return slice(0, 2)

    @property
    def velocity(self) -> slice:
        return slice(2, 4)

    @property
    def obstacles(self) -> slice:
        return slice(4, 4 + 3 * self.n_obstacle_slots)

    @property
    def robots(self) -> slice:
        start = 4 + 3 * self.n_obstacle_slots
        return slice(start, start + 4 * self.n_robot_slots)

    @property
    def size(self) -> int:
        return 4 + 3 * self.n_obstacle_slots + 4 * self.n_robot_slots

    def split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """
        Split ``(..., size)`` observations into ``goal (..., 2)``, ``velocity (..., 2)``,
        ``obstacles (..., n_obstacle_slots, 3)``, ``robots (..., n_robot_slots, 4)`` and the padding masks
        ``obstacle_mask``/``robot_mask`` (True where a slot holds a real object).
        """
        obs = np.asarray(obs)
        if obs.shape[-1] != self.size:
            raise ValueError(f"observation has {obs.shape[-1]} entries, the layout expects {self.size}")
        lead = obs.shape[:-1]
        obstacles = obs[..., self.obstacles].reshape(*lead, self.n_obstacle_slots, 3)
        robots = obs[..., self.robots].reshape(*lead, self.n_robot_slots, 4)
        return {
            "goal": obs[..., self.goal],
            "velocity": obs[..., self.velocity],
            "obstacles": obstacles,
            "robots": robots,
            "obstacle_mask": (np.abs(obstacles[..., 0]) >= PADDING_EPS) | (np.abs(obstacles[..., 1]) >= PADDING_EPS),
            "robot_mask": (np.abs(robots[..., 0]) >= PADDING_EPS) | (np.abs(robots[..., 1]) >= PADDING_EPS),
        }


DEFAULT_LAYOUT = ObservationLayout()


@dataclass(frozen=True)
class ObstacleView:
    """A perceived static obstacle, robot frame. ``clearance`` = surface-to-surface distance (m)."""

    x: float
    y: float
    radius: float
    distance: float
    clearance: float


@dataclass(frozen=True)
class RobotView:
    """A perceived robot, robot frame; ``vx, vy`` its ground velocity; ``clearance`` = distance - 2 robot radii."""

    x: float
    y: float
    vx: float
    vy: float
    distance: float
    clearance: float


@dataclass(frozen=True)
class Situation:
    """
    What one robot perceives, decoded from its observation (robot frame, metres and m/s).

    Risk functions (``def risk_alpha(s) -> float``) and classical baselines read this view. Obstacles and robots are
    ordered nearest first; ``min_clearance`` is the smallest clearance to anything perceived (+inf if nothing).
    """

    goal_x: float
    goal_y: float
    goal_distance: float
    vx: float
    vy: float
    speed: float
    obstacles: tuple[ObstacleView, ...]
    robots: tuple[RobotView, ...]
    robot_radius: float = 0.8

    @property
    def min_clearance(self) -> float:
        clearances = [o.clearance for o in self.obstacles] + [r.clearance for r in self.robots]
        return min(clearances) if clearances else float("inf")


def decode_situation(obs: np.ndarray, physics: PhysicsConfig = MARITIME_PHYSICS) -> Situation:
    """Decode one observation ``(obs_size,)`` into a :class:`Situation`."""
    obs = np.asarray(obs, dtype=float)
    if obs.ndim != 1:
        raise ValueError(f"decode_situation takes one observation (1-D), got shape {obs.shape}")
    return decode_situations(obs[None], physics)[0]


def decode_situations(obs: np.ndarray, physics: PhysicsConfig = MARITIME_PHYSICS) -> list[Situation]:
    """
    Decode a batch of observations ``(n, obs_size)`` into one :class:`Situation` each: the same views as
    :func:`decode_situation` row by row, with the distances computed for the whole batch at once (a risk function is
    called for every robot at every decision).
    """
    obs = np.asarray(obs, dtype=float)
    if obs.ndim != 2:
        raise ValueError(f"decode_situations takes a batch of observations (2-D), got shape {obs.shape}")
    parts = ObservationLayout.from_physics(physics).split(obs)
    r = physics.robot_radius
    obstacles, robots = parts["obstacles"], parts["robots"]  # (n, O, 3), (n, R, 4)
    obstacle_distance = np.hypot(obstacles[..., 0], obstacles[..., 1])  # (n, O)
    robot_distance = np.hypot(robots[..., 0], robots[..., 1])  # (n, R)
    goal, velocity = parts["goal"], parts["velocity"]  # (n, 2) each
    goal_distance, speed = np.hypot(goal[:, 0], goal[:, 1]), np.hypot(velocity[:, 0], velocity[:, 1])  # (n,) each
    situations = []
    for i in range(len(obs)):
        obstacle_views = tuple(
            ObstacleView(x, y, radius, d, d - radius - r)
            for (x, y, radius), d, real in zip(
                obstacles[i].tolist(), obstacle_distance[i].tolist(), parts["obstacle_mask"][i].tolist(), strict=True
            )
            if real
        )
        robot_views = tuple(
            RobotView(x, y, ovx, ovy, d, d - 2 * r)
            for (x, y, ovx, ovy), d, real in zip(
                robots[i].tolist(), robot_distance[i].tolist(), parts["robot_mask"][i].tolist(), strict=True
            )
            if real
        )
        (gx, gy), (vx, vy) = goal[i].tolist(), velocity[i].tolist()
        situations.append(
            Situation(
                goal_x=gx,
                goal_y=gy,
                goal_distance=float(goal_distance[i]),
                vx=vx,
                vy=vy,
                speed=float(speed[i]),
                obstacles=obstacle_views,
                robots=robot_views,
                robot_radius=r,
            )
        )
    return situations


def min_clearance(obs: np.ndarray, physics: PhysicsConfig = MARITIME_PHYSICS) -> np.ndarray:
    """Vectorised smallest surface clearance ``(...)`` from observations ``(..., obs_size)``; +inf if nothing seen."""
    parts = ObservationLayout.from_physics(physics).split(obs)
    r = physics.robot_radius
    o, ro = parts["obstacles"], parts["robots"]
    obstacle_gap = np.where(parts["obstacle_mask"], np.hypot(o[..., 0], o[..., 1]) - o[..., 2] - r, np.inf)
    robot_gap = np.where(parts["robot_mask"], np.hypot(ro[..., 0], ro[..., 1]) - 2 * r, np.inf)
    return np.minimum(obstacle_gap.min(axis=-1, initial=np.inf), robot_gap.min(axis=-1, initial=np.inf))
