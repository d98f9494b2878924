"""A PettingZoo :class:`~pettingzoo.ParallelEnv` over one world: every robot is an agent with its own ego view.

========================  ==========================================================================
Agents                    ``robot_0 ... robot_{n-1}``
Action space (per agent)  ``Discrete(9)``; action ``3 i_a + i_w`` (see ``config.py``); 4 = keep
Observation (per agent)   ``Box(-inf, inf, (39,), float32)``, the ego observation of ``observation.py``
Reward (per agent)        the robot's own reward (``RewardConfig``)
Termination               the robot arrived or collided; it then leaves ``agents``
Truncation                the step cap (``max_steps``) with the robot still under way
========================  ==========================================================================

PettingZoo semantics: the dicts returned by :meth:`MultiRobotParallelEnv.step` hold exactly the agents that were
live when the step began; an agent that terminates or truncates appears once with its flag set and is removed from
:attr:`MultiRobotParallelEnv.agents` afterwards. Its last observation is its real terminal one (robots finishing in
the same step still see each other); from the next step on it has stopped and vanished from the others' perception.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from gymnasium import logger, spaces
from pettingzoo import ParallelEnv

from guider_envs.config import PhysicsConfig, RewardConfig, ScenarioConfig, resolve_world
from guider_envs.world import N_ACTIONS, BatchedWorld, WorldConfigViews

#: The action that leaves speed and heading command unchanged (zero acceleration, zero turn); given to agents
#: that are live but got no action.
KEEP_ACTION = 4


class MultiRobotParallelEnv(WorldConfigViews, ParallelEnv[str, np.ndarray, int]):
    """
    One multi-robot navigation world as a PettingZoo parallel environment.

    :param world: ``"maritime"`` (vortex currents, drag) or ``"terrestrial"`` (neither).
    :param scenario: Entity counts, map and seed. Default: ``ScenarioConfig()`` (3 robots, 2 obstacles, 2 vortices),
        without vortices when the physics has no currents.
    :param physics: Explicit physics; overrides the one of ``world``.
    :param rewards: A :class:`RewardConfig`, a preset name (``"paper"``, ``"reference"``) or ``None`` (the default
        terms).
    :param max_steps: Decision steps after which live agents are truncated.
    :param render_mode: ``None`` or ``"rgb_array"`` (which also records trajectories for the frames).
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "guider_multi_robot_v0",
        "render_modes": ["rgb_array"],
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        world: str = "maritime",
        scenario: ScenarioConfig | None = None,
        physics: PhysicsConfig | None = None,
        rewards: RewardConfig | str | None = None,
        max_steps: int = 1000,
        render_mode: str | None = None,
    ) -> None:
        scenario, physics, rewards = resolve_world(world, scenario, physics, rewards)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")

        self.world_name = world
        self.render_mode = render_mode
        self.world = BatchedWorld(
            1, scenario, physics, rewards, max_steps=max_steps, record_trajectories=render_mode is not None
        )
        n_robots = scenario.n_robots
        self.possible_agents: list[str] = [f"robot_{i}" for i in range(n_robots)]
        self.agents: list[str] = []
        self._agent_index = {agent: i for i, agent in enumerate(self.possible_agents)}
        # One space object per agent, created once: PettingZoo requires observation_space(agent) to return the same
        # object every call (seeding an action space must stick).
        obs_shape = (physics.observation_size,)
        self.observation_spaces: dict[str, spaces.Space[Any]] = {
            agent: spaces.Box(-np.inf, np.inf, shape=obs_shape, dtype=np.float32) for agent in self.possible_agents
        }
        self.action_spaces: dict[str, spaces.Space[Any]] = {
            agent: spaces.Discrete(N_ACTIONS) for agent in self.possible_agents
        }
        state_size = 8 * n_robots + 3 * scenario.n_obstacles + 3 * scenario.n_vortices
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(state_size,), dtype=np.float32)

    def observation_space(self, agent: str) -> spaces.Space[Any]:
        """
        The observation space of ``agent`` (the same object every call).

        :param agent: One of :attr:`possible_agents`.
        """
        try:
            return self.observation_spaces[agent]
        except KeyError:
            raise ValueError(f"Unknown agent {agent!r}; possible agents are {self.possible_agents}") from None

    def action_space(self, agent: str) -> spaces.Space[Any]:
        """
        The action space of ``agent`` (the same object every call).

        :param agent: One of :attr:`possible_agents`.
        """
        try:
            return self.action_spaces[agent]
        except KeyError:
            raise ValueError(f"Unknown agent {agent!r}; possible agents are {self.possible_agents}") from None

    # ------------------------------------------------------------------ episode

    def _infos(self, indices: np.ndarray) -> dict[str, dict[str, Any]]:
        reached = self.world.reached[0, indices]
        collided = self.world.collided[0, indices]
        success = (reached & ~collided).tolist()
        return {
            self.possible_agents[i]: {"is_success": s, "collided": c, "reached": r}
            for i, s, c, r in zip(indices.tolist(), success, collided.tolist(), reached.tolist(), strict=True)
        }

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """
        Start an episode with every agent live.

        :param seed: Re-seeds the world's scenario stream first; ``None`` continues the present stream.
        :param options: ``{"scenario": Scenario}`` replays an explicit scenario; other keys are ignored.
        :return: Observations and infos of every agent.
        """
        self.world.start_episode(0, seed, options)
        self.agents = self.possible_agents[:]
        obs = self.world.observe()[0]
        indices = np.arange(len(self.possible_agents))
        return dict(zip(self.agents, obs, strict=True)), self._infos(indices)

    def _joint_action(self, actions: Mapping[str, Any]) -> np.ndarray:
        """The ``(1, n_robots)`` engine action; live agents without an action keep, actions of finished agents are ignored."""
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict {{agent: action}}, got {type(actions).__name__}")
        unknown = [agent for agent in actions if agent not in self._agent_index]
        if unknown:
            raise ValueError(f"actions for unknown agents {unknown}; possible agents are {self.possible_agents}")
        live = set(self.agents)
        names = [agent for agent in actions if agent in live]
        joint = np.full((1, len(self.possible_agents)), KEEP_ACTION, dtype=np.int64)
        if not names:
            return joint
        try:
            values = np.asarray([actions[agent] for agent in names], dtype=float).reshape(len(names))
        except (TypeError, ValueError):
            raise ValueError(
                f"each action must be one integer in [0, {N_ACTIONS}), got {[actions[a] for a in names]}"
            ) from None
        bad = ~np.isfinite(values) | (np.mod(values, 1) != 0) | (values < 0) | (values >= N_ACTIONS)
        if bad.any():
            offenders = {names[i]: actions[names[i]] for i in np.flatnonzero(bad)}
            raise ValueError(f"actions must be integers in [0, {N_ACTIONS}), got {offenders}")
        joint[0, [self._agent_index[agent] for agent in names]] = values.astype(np.int64)
        return joint

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """
        Advance the world by one decision.

        :param actions: ``{agent: action}`` for live agents; a live agent without an entry keeps (action 4).
        :return: Observations, rewards, terminations, truncations and infos of the agents that were live.
        """
        if not self.agents:
            raise RuntimeError("no live agents: call reset() before step() (and again after every agent has finished)")
        joint = self._joint_action(actions)
        result = self.world.step(joint)
        indices = np.flatnonzero(result.acted[0])  # the agents live at the start of this step
        names = [self.possible_agents[i] for i in indices.tolist()]
        observations = dict(zip(names, result.observations[0, indices], strict=True))
        rewards = dict(zip(names, result.rewards[0, indices].tolist(), strict=True))
        terminations = dict(zip(names, result.terminated[0, indices].tolist(), strict=True))
        truncations = dict(zip(names, result.truncated[0, indices].tolist(), strict=True))
        infos = self._infos(indices)
        self.agents = [self.possible_agents[i] for i in np.flatnonzero(self.world.active[0]).tolist()]
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """
        The global world-frame state, float32: per robot ``[x, y, cos h, sin h, speed, goal_x, goal_y, active]``,
        then per obstacle ``[x, y, r]``, then per vortex ``[x, y, v]`` with ``v`` the edge speed, negative for
        clockwise circulation.
        """
        w = self.world
        robots = np.stack(
            [
                w.positions[0].real,
                w.positions[0].imag,
                w.headings[0].real,
                w.headings[0].imag,
                w.speeds[0],
                w.goals[0].real,
                w.goals[0].imag,
                w.active[0].astype(float),
            ],
            axis=-1,
        )
        obstacles = np.stack([w.obstacles[0].real, w.obstacles[0].imag, w.obstacle_radii[0]], axis=-1)
        signed_speed = np.where(w.vortex_clockwise[0], -w.vortex_edge_speeds[0], w.vortex_edge_speeds[0])
        vortices = np.stack([w.vortex_centers[0].real, w.vortex_centers[0].imag, signed_speed], axis=-1)
        return np.concatenate([robots.ravel(), obstacles.ravel(), vortices.ravel()]).astype(np.float32)

    def render(self) -> np.ndarray | None:
        """The present frame ``(H, W, 3)`` uint8 in ``"rgb_array"`` mode; ``None`` (with a warning) without a render mode."""
        if self.render_mode is None:
            logger.warn("MultiRobotParallelEnv.render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        from guider_envs.rendering import render_world  # matplotlib is only imported when frames are wanted

        return render_world(self.world, 0)

    def close(self) -> None:
        """Nothing to release: frames are drawn off-screen and no figure outlives a call."""
