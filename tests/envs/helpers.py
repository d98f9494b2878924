"""Hand-built scenarios for the simulator tests."""

from __future__ import annotations

import numpy as np

from guider_envs import MARITIME_PHYSICS, BatchedWorld, PhysicsConfig, RewardConfig, Scenario, ScenarioConfig


def make_scenario(
    starts,
    goals,
    headings,
    speeds,
    obstacles=(),
    vortices=(),
    edge_speeds=(),
    clockwise=(),
) -> Scenario:
    return Scenario(
        starts=np.asarray(starts, dtype=float).reshape(-1, 2),
        goals=np.asarray(goals, dtype=float).reshape(-1, 2),
        headings=np.asarray(headings, dtype=float),
        speeds=np.asarray(speeds, dtype=float),
        obstacles=np.asarray(obstacles, dtype=float).reshape(-1, 2),
        obstacle_radii=np.ones(len(obstacles)),
        vortex_centers=np.asarray(vortices, dtype=float).reshape(-1, 2),
        vortex_edge_speeds=np.asarray(edge_speeds, dtype=float),
        vortex_clockwise=np.asarray(clockwise, dtype=bool),
    )


def world_with(
    scenario: Scenario, physics: PhysicsConfig = MARITIME_PHYSICS, rewards: RewardConfig | None = None, max_steps: int = 1000
) -> BatchedWorld:
    config = ScenarioConfig(
        n_robots=scenario.n_robots, n_obstacles=scenario.n_obstacles, n_vortices=scenario.n_vortices, min_start_goal=0.0
    )
    world = BatchedWorld(1, config, physics, rewards, max_steps=max_steps, record_trajectories=True)
    world.load_scenario(0, scenario)
    return world
