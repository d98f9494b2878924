"""One world as a gymnasium environment: the joint (centralised) view behind ``guider/Maritime-v0`` and
``guider/Terrestrial-v0``.

========================  ==========================================================================
Action space              ``MultiDiscrete([9] * n_robots)``; action ``3 i_a + i_w`` (see ``config.py``)
Observation space         ``Box(-inf, inf, (n_robots, 39), float32)``; one ego observation per robot
Reward                    the team sum of the per-robot rewards (per-robot values in ``info["rewards"]``)
Termination               every robot arrived or collided
Truncation                the step cap (``max_steps``) with robots still under way
========================  ==========================================================================

To train one shared policy over all robots with SB3, wrap the id in :class:`sb3_guider.MultiRobotVecEnv`
(``make_multi_robot_vec_env("guider/Maritime-v0", n_slots=...)``), which reads the configuration of this env and
gives every robot its own VecEnv slot. For multi-agent libraries use the PettingZoo facade in ``parallel_env.py``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from guider_envs.config import PhysicsConfig, RewardConfig, ScenarioConfig, resolve_world
from guider_envs.world import N_ACTIONS, BatchedWorld, WorldConfigViews


class NavigationEnv(WorldConfigViews, gym.Env):
    """
    One multi-robot navigation world with a joint action and observation.

    :param world: ``"maritime"`` (vortex currents, drag) or ``"terrestrial"`` (neither).
    :param scenario: Entity counts, map and seed; scalar overrides below take precedence.
    :param physics: Explicit physics (overrides ``world``).
    :param rewards: A :class:`RewardConfig` or a preset name (``"paper"``, ``"reference"``).
    :param max_steps: Decision steps before truncation (1000 for training, as the reference).
    :param render_mode: ``None`` or ``"rgb_array"``.
    :param n_robots: Override of ``scenario.n_robots`` (and likewise the other counts, for ``gym.make`` kwargs).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}  # noqa: RUF012  (gymnasium declares it mutable)

    def __init__(
        self,
        world: str = "maritime",
        scenario: ScenarioConfig | None = None,
        physics: PhysicsConfig | None = None,
        rewards: RewardConfig | str | None = None,
        max_steps: int = 1000,
        render_mode: str | None = None,
        n_robots: int | None = None,
        n_obstacles: int | None = None,
        n_vortices: int | None = None,
        min_start_goal: float | None = None,
        map_size: float | None = None,
    ) -> None:
        scenario, physics, rewards = resolve_world(world, scenario, physics, rewards)
        overrides = {
            k: v
            for k, v in dict(
                n_robots=n_robots,
                n_obstacles=n_obstacles,
                n_vortices=n_vortices,
                min_start_goal=min_start_goal,
                map_size=map_size,
            ).items()
            if v is not None
        }
        if overrides:
            scenario = scenario.replace(**overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.world_name = world
        self.render_mode = render_mode
        self.world = BatchedWorld(
            1, scenario, physics, rewards, max_steps=max_steps, record_trajectories=render_mode is not None
        )
        n, size = scenario.n_robots, physics.observation_size
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n, size), dtype=np.float32)
        self.action_space = spaces.MultiDiscrete([N_ACTIONS] * n)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``options={"scenario": Scenario}`` replays an explicit scenario."""
        super().reset(seed=seed)
        self.world.start_episode(0, seed, options)
        return self.world.observe()[0], {"active": self.world.active[0].copy()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        result = self.world.step(np.asarray(action).reshape(1, -1))
        done_all = not self.world.active[0].any()
        truncated = done_all and bool(result.truncated[0].any())
        info = {
            "rewards": result.rewards[0],
            "active": self.world.active[0].copy(),
            "terminated": result.terminated[0],
            "truncated": result.truncated[0],
            "reached": self.world.reached[0].copy(),
            "collided": self.world.collided[0].copy(),
        }
        return result.observations[0], float(result.rewards[0].sum()), done_all and not truncated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        from guider_envs.rendering import render_world

        return render_world(self.world, 0)
