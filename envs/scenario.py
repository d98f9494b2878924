"""Scenario generation with the reference spawn rules (``reference_lin_stack.md`` §1.3-1.5).

A :class:`Scenario` fully determines an episode: starts, goals, initial headings and speeds, obstacles and vortices.
Generation order follows the reference (robots, then vortices, then obstacles). Candidates are drawn in vectorised
blocks, the per-candidate rules that do not depend on earlier acceptances are filtered in numpy, and only the
sequential spacing rules run per accepted candidate. A request that cannot be met raises :class:`ScenarioError`
naming the rule that blocked it, after a bounded number of draws; nothing is ever silently left out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from guider_envs.config import PhysicsConfig, ScenarioConfig

_BLOCK = 256  # candidates drawn per numpy call


class ScenarioError(RuntimeError):
    """A scenario request that the spawn rules cannot satisfy."""


@dataclass(frozen=True)
class Scenario:
    """
    One episode's initial world (all positions in metres, world frame).

    :param starts: ``(n_robots, 2)``
    :param goals: ``(n_robots, 2)``
    :param headings: ``(n_robots,)`` initial heading in [0, 2 pi)
    :param speeds: ``(n_robots,)`` initial forward speed in [0, max_speed]
    :param obstacles: ``(n_obstacles, 2)`` disc centres
    :param obstacle_radii: ``(n_obstacles,)``
    :param vortex_centers: ``(n_vortices, 2)``
    :param vortex_edge_speeds: ``(n_vortices,)`` tangential speed at the core edge
    :param vortex_clockwise: ``(n_vortices,)`` bool, True for clockwise circulation
    """

    starts: np.ndarray
    goals: np.ndarray
    headings: np.ndarray
    speeds: np.ndarray
    obstacles: np.ndarray
    obstacle_radii: np.ndarray
    vortex_centers: np.ndarray
    vortex_edge_speeds: np.ndarray
    vortex_clockwise: np.ndarray

    @property
    def n_robots(self) -> int:
        return len(self.starts)

    @property
    def n_obstacles(self) -> int:
        return len(self.obstacles)

    @property
    def n_vortices(self) -> int:
        return len(self.vortex_centers)


def _min_dist(points: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Distance from each candidate ``(n, 2)`` to its nearest point ``(m, 2)``; +inf when there are no points."""
    if len(points) == 0:
        return np.full(len(candidates), np.inf)
    diff = candidates[:, None, :] - points[None, :, :]  # (n, m, 2)
    return np.sqrt((diff**2).sum(-1)).min(axis=1)


def _place_robots(config: ScenarioConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    rules = config.spawn
    low, high = rules.robot_margin, config.map_size - rules.robot_margin
    if config.min_start_goal > math.sqrt(2.0) * (high - low):
        raise ScenarioError(
            f"min_start_goal={config.min_start_goal} m cannot be met: starts and goals lie in [{low}, {high}]^2, "
            f"whose diagonal is {math.sqrt(2.0) * (high - low):.1f} m"
        )
    starts: list[np.ndarray] = []
    goals: list[np.ndarray] = []
    draws = 0
    while len(starts) < config.n_robots:
        if draws >= rules.max_draws:
            raise ScenarioError(
                f"placed only {len(starts)} of {config.n_robots} robots after {draws} draws: every robot needs "
                f"start-goal distance >= {config.min_start_goal} m and starts/goals spaced > {rules.robot_spacing} m "
                f"apart on a {config.map_size} m map"
            )
        block = rng.uniform(low, high, size=(_BLOCK, 4))
        draws += _BLOCK
        far = np.hypot(block[:, 2] - block[:, 0], block[:, 3] - block[:, 1]) >= config.min_start_goal
        for cand in block[far]:
            start, goal = cand[:2], cand[2:]
            if all(
                np.hypot(*(start - s)) > rules.robot_spacing and np.hypot(*(goal - g)) > rules.robot_spacing
                for s, g in zip(starts, goals, strict=False)
            ):
                starts.append(start)
                goals.append(goal)
                if len(starts) == config.n_robots:
                    break
    return np.array(starts), np.array(goals)


def _vortices_compatible(
    center: np.ndarray,
    speed: float,
    clockwise: bool,
    centers: list,
    speeds: list,
    clockwises: list,
    config: ScenarioConfig,
    core_radius: float,
) -> bool:
    rules = config.spawn
    for c, v, cw in zip(centers, speeds, clockwises, strict=False):
        d = float(np.hypot(*(center - c)))
        if cw == clockwise:
            # Circulation Gamma = 2 pi r_c v; each core's speed must have fallen to v_rel_max at the midpoint spacing.
            if d < core_radius * (speed + v) / rules.vortex_relative_speed:
                return False
        else:
            strong, weak = max(speed, v), min(speed, v)
            if d <= 2 * core_radius or core_radius * strong / (d - 2 * core_radius) > rules.vortex_opposite_ratio * weak:
                return False
    return True


def _place_vortices(
    config: ScenarioConfig, physics: PhysicsConfig, rng: np.random.Generator, anchors: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rules, rc = config.spawn, physics.vortex_core_radius
    centers: list[np.ndarray] = []
    speeds: list[float] = []
    clockwises: list[bool] = []
    draws = 0
    while len(centers) < config.n_vortices:
        if draws >= rules.max_draws:
            raise ScenarioError(
                f"placed only {len(centers)} of {config.n_vortices} vortices after {draws} draws: each core needs "
                f"{rc + rules.clearance} m clearance from every start and goal and the spacing rules between cores"
            )
        xy = rng.uniform(0.0, config.map_size, size=(_BLOCK, 2))
        v_edge = rng.uniform(physics.vortex_edge_speed[0], physics.vortex_edge_speed[1], size=_BLOCK)
        clockwise = rng.random(_BLOCK) < 0.5
        draws += _BLOCK
        inside = ((xy >= rc) & (xy <= config.map_size - rc)).all(axis=1)
        clear = _min_dist(anchors, xy) >= rc + rules.clearance
        for i in np.flatnonzero(inside & clear):
            if _vortices_compatible(xy[i], float(v_edge[i]), bool(clockwise[i]), centers, speeds, clockwises, config, rc):
                centers.append(xy[i])
                speeds.append(float(v_edge[i]))
                clockwises.append(bool(clockwise[i]))
                if len(centers) == config.n_vortices:
                    break
    return np.array(centers).reshape(-1, 2), np.array(speeds, dtype=float), np.array(clockwises, dtype=bool)


def _place_obstacles(
    config: ScenarioConfig, physics: PhysicsConfig, rng: np.random.Generator, anchors: np.ndarray, vortices: np.ndarray
) -> np.ndarray:
    rules = config.spawn
    r = rules.obstacle_radius
    low, high = rules.obstacle_margin, config.map_size - rules.obstacle_margin
    if low >= high:
        raise ScenarioError(f"map_size={config.map_size} m leaves no room for obstacles inside the {low} m margin")
    placed: list[np.ndarray] = []
    draws = 0
    while len(placed) < config.n_obstacles:
        if draws >= rules.max_draws:
            raise ScenarioError(
                f"placed only {len(placed)} of {config.n_obstacles} obstacles after {draws} draws: each needs "
                f"{r + rules.clearance} m clearance from every start and goal, no overlap with other obstacles and "
                f"distance > {physics.vortex_core_radius + r} m from every vortex core"
            )
        xy = rng.uniform(low, high, size=(_BLOCK, 2))
        draws += _BLOCK
        ok = (_min_dist(anchors, xy) >= r + rules.clearance) & (_min_dist(vortices, xy) > physics.vortex_core_radius + r)
        for cand in xy[ok]:
            if all(np.hypot(*(cand - p)) > 2 * r for p in placed):
                placed.append(cand)
                if len(placed) == config.n_obstacles:
                    break
    return np.array(placed).reshape(-1, 2)


def generate_scenario(
    config: ScenarioConfig, physics: PhysicsConfig, rng: np.random.Generator | int | None = None
) -> Scenario:
    """
    Draw one scenario.

    :param config: What to place.
    :param physics: World physics (vortex core radius, edge speeds, speed range, whether currents exist).
    :param rng: A generator, an integer seed, or ``None`` for ``config.seed``.
    :raises ValueError: vortices requested in a world without currents.
    :raises ScenarioError: the spawn rules cannot be met within ``config.spawn.max_draws`` draws per entity kind.
    """
    if config.n_vortices > 0 and not physics.currents:
        raise ValueError(f"n_vortices={config.n_vortices} requested for a world without currents; use 0")
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(config.seed if rng is None else rng)
    starts, goals = _place_robots(config, rng)
    anchors = np.concatenate([starts, goals])
    centers, edge_speeds, clockwise = _place_vortices(config, physics, rng, anchors)
    obstacles = _place_obstacles(config, physics, rng, anchors, centers)
    headings = rng.uniform(0.0, 2 * math.pi, size=config.n_robots)
    speeds = rng.uniform(0.0, physics.max_speed, size=config.n_robots)
    return Scenario(
        starts=starts,
        goals=goals,
        headings=headings,
        speeds=speeds,
        obstacles=obstacles,
        obstacle_radii=np.full(len(obstacles), config.spawn.obstacle_radius),
        vortex_centers=centers,
        vortex_edge_speeds=edge_speeds,
        vortex_clockwise=clockwise,
    )
