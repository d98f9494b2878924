"""The world engine: all robots of a batch of independent worlds, stepped together with numpy.

State is held as arrays of shape ``(n_worlds, n_robots)`` (positions, headings and velocities as complex numbers, so
that a rotation is one multiplication), obstacles as ``(n_worlds, n_obstacles)`` and vortex cores as
``(n_worlds, n_vortices)``. Nothing on the step path loops in Python over robots, obstacles or vortices; the only
Python loop is over the ``n_substeps`` integration sub-steps. All worlds of one engine share one
:class:`ScenarioConfig` (same entity counts); a curriculum stage change builds a new engine.

Physics per sub-step, in the reference order (``reference_lin_stack.md`` §1.2):

1. ground velocity ``v = u * heading + c(p)`` with ``c`` the Rankine vortex current at the robot's position;
2. ``p += v dt``;
3. ``u = clip(u + (a - k u) dt, 0, u_max)``;
4. ``heading *= exp(i w dt)`` (``angular_mode="rate"``) or through an integrated yaw rate (``"acceleration"``).

Collisions and arrivals are checked once per decision, after every robot has moved. A robot that arrives or collides
is deactivated: it stops, vanishes from the others' perception and collision checks, and its observation is zero.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from guider_envs.config import MARITIME_PHYSICS, PhysicsConfig, RewardConfig, ScenarioConfig
from guider_envs.scenario import Scenario, generate_scenario

N_ACTIONS = 9


@dataclass(frozen=True)
class StepResult:
    """
    What one decision step produced, per robot, all of shape ``(n_worlds, n_robots)`` except ``observations``.

    :param observations: ``(n_worlds, n_robots, obs_size)`` float32; zero for inactive robots.
    :param rewards: float32, 0 for robots that were already inactive.
    :param acted: robots that were active during this step (their transition is real).
    :param terminated: robots that arrived or collided in this step.
    :param truncated: robots stopped by the step cap in this step.
    :param reached: robots that arrived in this step.
    :param collided: robots that collided in this step.
    """

    observations: np.ndarray
    rewards: np.ndarray
    acted: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    reached: np.ndarray
    collided: np.ndarray


class BatchedWorld:
    """
    A batch of independent navigation worlds.

    :param n_worlds: Number of independent worlds stepped together.
    :param scenario: What each world contains (robot, obstacle and vortex counts, map, spacing rules).
    :param physics: Dynamics and perception; :data:`MARITIME_PHYSICS` or :data:`TERRESTRIAL_PHYSICS`.
    :param rewards: Reward terms.
    :param max_steps: Decision steps after which a world's remaining robots are truncated.
    :param seed: Master seed; world ``w`` draws its scenarios from the ``w``-th child of ``SeedSequence(seed)``.
        ``None`` uses ``scenario.seed``.
    :param record_trajectories: Keep every robot's positions since the last reset (for rendering).
    """

    def __init__(
        self,
        n_worlds: int,
        scenario: ScenarioConfig,
        physics: PhysicsConfig = MARITIME_PHYSICS,
        rewards: RewardConfig | None = None,
        max_steps: int = 1000,
        seed: int | np.random.SeedSequence | None = None,
        record_trajectories: bool = False,
    ) -> None:
        if not isinstance(n_worlds, int) or isinstance(n_worlds, bool) or n_worlds < 1:
            raise ValueError(f"n_worlds must be a positive integer, got {n_worlds!r}")
        if not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
        if scenario.n_vortices > 0 and not physics.currents:
            raise ValueError(f"n_vortices={scenario.n_vortices} requested for a world without currents; use 0")
        self.n_worlds = n_worlds
        self.scenario_config = scenario
        self.physics = physics
        self.rewards = rewards if rewards is not None else RewardConfig()
        self.max_steps = max_steps
        self.record_trajectories = record_trajectories
        self.n_robots = scenario.n_robots
        self.n_obstacles = scenario.n_obstacles
        self.n_vortices = scenario.n_vortices
        self.observation_size = physics.observation_size

        accelerations = np.repeat(np.asarray(physics.accelerations, dtype=float), 3)  # index 3 i_a + i_w
        turns = np.tile(np.asarray(physics.turn_rates, dtype=float), 3)
        self._accel_table = accelerations
        self._turn_table = turns
        self._rotation_table = np.exp(1j * turns * physics.dt)  # heading rotation per sub-step in "rate" mode
        a_max, w_max = np.abs(accelerations).max(), np.abs(turns).max()
        self._energy_table = np.abs(accelerations) / (a_max or 1.0) + np.abs(turns) / (w_max or 1.0)

        shape = (n_worlds, self.n_robots)
        self.positions = np.zeros(shape, dtype=complex)
        self.headings = np.ones(shape, dtype=complex)  # unit complex numbers exp(i theta)
        self.speeds = np.zeros(shape)
        self.yaw_rates = np.zeros(shape)
        self.currents = np.zeros(shape, dtype=complex)  # current at each robot's position, reused by the next step
        self.ground_velocities = np.zeros(shape, dtype=complex)
        self.goals = np.zeros(shape, dtype=complex)
        self.goal_distances = np.zeros(shape)
        self.active = np.zeros(shape, dtype=bool)
        self.reached = np.zeros(shape, dtype=bool)
        self.collided = np.zeros(shape, dtype=bool)
        self.steps = np.zeros(n_worlds, dtype=np.int64)
        self.episode_returns = np.zeros(shape)
        self.episode_lengths = np.zeros(shape, dtype=np.int64)
        self.path_lengths = np.zeros(shape)
        self.energies = np.zeros(shape)
        self.obstacles = np.zeros((n_worlds, self.n_obstacles), dtype=complex)
        self.obstacle_radii = np.zeros((n_worlds, self.n_obstacles))
        self._obstacle_sensing = np.zeros((n_worlds, self.n_obstacles))  # an obstacle is seen within sensor_range + r
        self.vortex_centers = np.zeros((n_worlds, self.n_vortices), dtype=complex)
        self.vortex_edge_speeds = np.zeros((n_worlds, self.n_vortices))
        self.vortex_clockwise = np.zeros((n_worlds, self.n_vortices), dtype=bool)
        # signed v_edge * r_c of each core (negative for clockwise), see _current
        self._k_outside = np.zeros((n_worlds, self.n_vortices))
        # index grids for gathering the k nearest objects of every robot with one fancy index
        self._world_grid = np.arange(n_worlds)[:, None, None]
        self._robot_grid = np.arange(self.n_robots)[None, :, None]
        self._not_self = ~np.eye(self.n_robots, dtype=bool)
        self.scenarios: list[Scenario | None] = [None] * n_worlds
        self.trajectories = np.zeros((n_worlds, max_steps + 1, self.n_robots), dtype=complex) if record_trajectories else None
        self._rngs: list[np.random.Generator] = []
        self.seed(scenario.seed if seed is None else seed)

    # ------------------------------------------------------------------ seeding and resets

    def seed(self, seed: int | np.random.SeedSequence | None) -> None:
        """Re-seed the scenario streams of all worlds (takes effect at their next reset)."""
        sequence = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        children = sequence.spawn(self.n_worlds)
        self._rngs = [np.random.default_rng(child) for child in children]

    def reset(self, seed: int | np.random.SeedSequence | None = None) -> np.ndarray:
        """Reset every world (re-seeding first if ``seed`` is given) and return ``(n_worlds, n_robots, obs_size)``."""
        if seed is not None:
            self.seed(seed)
        self.reset_worlds(range(self.n_worlds))
        return self.observe()

    def reset_worlds(self, indices: Sequence[int] | np.ndarray, seeds: Sequence[int] | None = None) -> None:
        """
        Start a new episode in some worlds. Their next scenario comes from their own stream, or from ``seeds``.

        With explicit seeds, world ``indices[k]`` gets exactly ``generate_scenario(config, physics, seeds[k])``, so
        the same seed gives the same scenario whatever the batch size or world index.
        """
        indices = list(indices)
        if seeds is not None and len(seeds) != len(indices):
            raise ValueError(f"got {len(seeds)} seeds for {len(indices)} worlds")
        for k, w in enumerate(indices):
            rng = self._rngs[w] if seeds is None else np.random.default_rng(seeds[k])
            self.load_scenario(w, generate_scenario(self.scenario_config, self.physics, rng))

    def start_episode(self, world: int, seed: int | None = None, options: Mapping[str, Any] | None = None) -> None:
        """
        Start an episode in one world for an env facade's ``reset(seed, options)``: re-seed its stream if ``seed`` is
        given, then load ``options["scenario"]`` if present, else draw the next scenario (other option keys are ignored).
        """
        if options is not None and not isinstance(options, Mapping):
            raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
        scenario = (options or {}).get("scenario")
        if scenario is not None and not isinstance(scenario, Scenario):
            raise ValueError(f"options['scenario'] must be a guider_envs.Scenario, got {type(scenario).__name__}")
        if seed is not None:
            self._rngs[world] = np.random.default_rng(np.random.SeedSequence(seed).spawn(self.n_worlds)[world])
        if scenario is not None:
            self.load_scenario(world, scenario)
        else:
            self.reset_worlds([world])

    def load_scenario(self, world: int, scenario: Scenario) -> None:
        """Put world ``world`` at the start of ``scenario`` (used to replay identical scenarios across methods)."""
        counts = (scenario.n_robots, scenario.n_obstacles, scenario.n_vortices)
        if counts != (self.n_robots, self.n_obstacles, self.n_vortices):
            raise ValueError(
                f"scenario has (robots, obstacles, vortices) = {counts}, "
                f"this world expects {(self.n_robots, self.n_obstacles, self.n_vortices)}"
            )
        w = world
        self.scenarios[w] = scenario
        self.positions[w] = scenario.starts[:, 0] + 1j * scenario.starts[:, 1]
        self.goals[w] = scenario.goals[:, 0] + 1j * scenario.goals[:, 1]
        self.headings[w] = np.exp(1j * scenario.headings)
        self.speeds[w] = scenario.speeds
        self.yaw_rates[w] = 0.0
        self.obstacles[w] = scenario.obstacles[:, 0] + 1j * scenario.obstacles[:, 1]
        self.obstacle_radii[w] = scenario.obstacle_radii
        self._obstacle_sensing[w] = self.physics.sensor_range + scenario.obstacle_radii
        self.vortex_centers[w] = scenario.vortex_centers[:, 0] + 1j * scenario.vortex_centers[:, 1]
        self.vortex_edge_speeds[w] = scenario.vortex_edge_speeds
        self.vortex_clockwise[w] = scenario.vortex_clockwise
        sign = np.where(scenario.vortex_clockwise, -1.0, 1.0)
        self._k_outside[w] = sign * scenario.vortex_edge_speeds * self.physics.vortex_core_radius
        self.active[w] = True
        self.reached[w] = False
        self.collided[w] = False
        self.steps[w] = 0
        self.episode_returns[w] = 0.0
        self.episode_lengths[w] = 0
        self.path_lengths[w] = 0.0
        self.energies[w] = 0.0
        self.goal_distances[w] = np.abs(self.goals[w] - self.positions[w])
        self.currents[w] = self._current(self.positions[w : w + 1], w)[0]
        self.ground_velocities[w] = self.speeds[w] * self.headings[w] + self.currents[w]
        if self.trajectories is not None:
            self.trajectories[w] = self.positions[w]

    # ------------------------------------------------------------------ physics

    def _current(self, points: np.ndarray, world: int | None = None) -> np.ndarray:
        """Current at complex ``points`` of shape ``(n_worlds, n_points)`` (or ``(1, n_points)`` of one world)."""
        if self.n_vortices == 0 or not self.physics.currents:
            return np.zeros(points.shape, dtype=complex)
        w = slice(None) if world is None else slice(world, world + 1)
        rel = points[:, :, None] - self.vortex_centers[w, None, :]  # (W, P, V)
        d2 = rel.real * rel.real + rel.imag * rel.imag
        # Rankine: speed v_edge d / r_c inside the core, v_edge r_c / d outside. As a factor on i * rel that is
        # v_edge r_c / max(d^2, r_c^2) in both regions (the two branches meet at d = r_c).
        factor = self._k_outside[w, None, :] / np.maximum(d2, self.physics.vortex_core_radius**2)
        return 1j * np.einsum("wpv,wpv->wp", factor, rel)  # (W, P); einsum skips the (W, P, V) temporary

    def current_at(self, world: int, points: np.ndarray) -> np.ndarray:
        """Current velocity ``(n, 2)`` at world-frame ``points`` ``(n, 2)`` of one world (for rendering and tests)."""
        z = (points[:, 0] + 1j * points[:, 1])[None, :]
        c = self._current(z, world)[0]
        return np.stack([c.real, c.imag], axis=-1)

    def step(self, actions: np.ndarray) -> StepResult:
        """
        Advance every world by one decision (``n_substeps`` sub-steps).

        :param actions: ``(n_worlds, n_robots)`` integers in ``[0, 9)``; entries of inactive robots are ignored.
        """
        actions = np.asarray(actions)
        if actions.shape != self.active.shape:
            raise ValueError(f"actions must have shape {self.active.shape} (n_worlds, n_robots), got {actions.shape}")
        if actions.dtype.kind not in "iu":
            if not np.all(np.mod(actions, 1) == 0):
                raise ValueError("actions must be integers in [0, 9)")
            actions = actions.astype(np.int64)
        acted = self.active.copy()
        actions = np.where(acted, actions, 4)  # inactive robots "keep" (and are frozen below)
        if actions.min() < 0 or actions.max() >= N_ACTIONS:
            raise ValueError(f"actions must be in [0, {N_ACTIONS}), got values in [{actions.min()}, {actions.max()}]")
        physics = self.physics
        dt = physics.dt
        accel_dt = self._accel_table[actions] * dt  # (W, R)
        decay = 1.0 - physics.drag * dt  # u + (a - k u) dt = u (1 - k dt) + a dt
        moving_dt = dt * acted  # inactive robots do not move, not even with the current
        start = self.positions.copy()

        positions, headings, speeds, yaw = self.positions, self.headings, self.speeds, self.yaw_rates
        current = self.currents  # computed at the end of the previous step, at the present positions
        if physics.angular_mode == "rate":
            rotation = self._rotation_table[actions]
        else:
            turn_accel = self._turn_table[actions]
        for substep in range(physics.n_substeps):
            if substep > 0:
                current = self._current(positions)
            positions = positions + (speeds * headings + current) * moving_dt
            speeds = np.minimum(np.maximum(speeds * decay + accel_dt, 0.0), physics.max_speed)
            if physics.angular_mode == "rate":
                headings = headings * rotation
            else:
                yaw = np.minimum(np.maximum(yaw + turn_accel * dt, -physics.max_turn_rate), physics.max_turn_rate)
                headings = headings * np.exp(1j * yaw * dt)
        headings = headings / np.abs(headings)  # keep unit length against rounding drift
        self.positions, self.headings, self.speeds, self.yaw_rates = positions, headings, speeds, yaw
        self.steps += 1

        # Arrivals and collisions, against robots that were active during the step.
        goal_distances = np.abs(self.goals - positions)
        reached = acted & (goal_distances <= physics.goal_radius)
        collided = acted & self._collisions(acted)
        terminated = reached | collided
        truncated = acted & ~terminated & (self.steps >= self.max_steps)[:, None]

        rw = self.rewards
        rewards = rw.time_penalty + rw.progress_weight * (self.goal_distances - goal_distances)
        rewards = np.where(collided, rewards + rw.collision, np.where(reached, rewards + rw.goal, rewards))
        rewards = np.where(acted, rewards, 0.0).astype(np.float32)
        self.goal_distances = goal_distances

        self.episode_returns += rewards
        self.episode_lengths += acted
        self.path_lengths += np.abs(positions - start)
        self.energies += self._energy_table[actions] * acted
        self.reached |= reached
        self.collided |= collided
        self.active = acted & ~(terminated | truncated)
        self.currents = self._current(self.positions)
        self.ground_velocities = self.speeds * self.headings + self.currents
        # Robots that finish in this step still see and are seen in this step's observation (their terminal one);
        # from the next step on they are gone, as in the reference code, where the caller deactivates them.
        observations = self.observe(visible=acted)
        self.speeds = np.where(self.active, self.speeds, 0.0)
        self.yaw_rates = np.where(self.active, self.yaw_rates, 0.0)
        self.ground_velocities = np.where(self.active, self.ground_velocities, 0.0)
        if self.trajectories is not None:
            self.trajectories[np.arange(self.n_worlds), np.minimum(self.steps, self.max_steps)] = self.positions
        return StepResult(
            observations=observations,
            rewards=rewards,
            acted=acted,
            terminated=terminated,
            truncated=truncated,
            reached=reached,
            collided=collided,
        )

    def _collisions(self, acted: np.ndarray) -> np.ndarray:
        r = self.physics.robot_radius
        hit = np.zeros(acted.shape, dtype=bool)
        if self.n_obstacles:
            gap = (
                np.abs(self.obstacles[:, None, :] - self.positions[:, :, None]) - self.obstacle_radii[:, None, :] - r
            )  # (W,R,O)
            hit |= (gap <= 0).any(axis=-1)
        if self.n_robots > 1:
            dist = np.abs(self.positions[:, None, :] - self.positions[:, :, None])  # (W, R, R)
            close = (dist <= 2 * r) & acted[:, None, :] & self._not_self
            hit |= close.any(axis=-1)
        return hit

    # ------------------------------------------------------------------ perception

    def observe(self, visible: np.ndarray | None = None) -> np.ndarray:
        """
        The 39-D ego observation of every robot, ``(n_worlds, n_robots, obs_size)`` float32 (see ``observation.py``).

        :param visible: ``(n_worlds, n_robots)`` robots that are perceived and get an observation (others are zero);
            defaults to the active robots.
        """
        visible = self.active if visible is None else visible
        physics = self.physics
        n_w, n_r = self.active.shape
        to_ego = self.headings.conj()  # rotation world -> robot frame, (W, R)
        obs = np.zeros((n_w, n_r, self.observation_size), dtype=np.float32)
        goal = (self.goals - self.positions) * to_ego
        vel = self.ground_velocities * to_ego
        obs[..., 0], obs[..., 1] = goal.real, goal.imag
        obs[..., 2], obs[..., 3] = vel.real, vel.imag

        wi, ri = self._world_grid, self._robot_grid
        n_os = physics.n_obstacle_slots
        if self.n_obstacles and n_os:
            rel = self.obstacles[:, None, :] - self.positions[:, :, None]  # (W, R, O)
            dist = np.abs(rel)
            radii = self.obstacle_radii[:, None, :]  # (W, 1, O)
            seen = dist <= self._obstacle_sensing[:, None, :]
            key = np.where(seen, dist - radii, np.inf)  # surface distance; the common robot radius does not change the order
            order = np.argsort(key, axis=-1, kind="stable")[..., :n_os]  # (W, R, k), k = min(O, slots)
            valid = seen[wi, ri, order]
            ego = rel[wi, ri, order] * to_ego[..., None] * valid
            k = order.shape[-1]
            block = obs[..., 4 : 4 + 3 * k].reshape(n_w, n_r, k, 3)
            block[..., 0], block[..., 1] = ego.real, ego.imag
            block[..., 2] = self.obstacle_radii[wi, order] * valid

        n_rs = physics.n_robot_slots
        if n_r > 1 and n_rs:
            base = 4 + 3 * n_os
            rel = self.positions[:, None, :] - self.positions[:, :, None]  # (W, R, R): [w, i, j] = p_j - p_i
            dist = np.abs(rel)
            seen = visible[:, None, :] & self._not_self & (dist <= physics.sensor_range + physics.robot_detect_radius)
            order = np.argsort(np.where(seen, dist, np.inf), axis=-1, kind="stable")[..., :n_rs]  # (W, R, k)
            valid = seen[wi, ri, order]
            ego = rel[wi, ri, order] * to_ego[..., None] * valid
            other_vel = self.ground_velocities[wi, order] * to_ego[..., None] * valid
            k = order.shape[-1]
            block = obs[..., base : base + 4 * k].reshape(n_w, n_r, k, 4)
            block[..., 0], block[..., 1] = ego.real, ego.imag
            block[..., 2], block[..., 3] = other_vel.real, other_vel.imag

        obs[~visible] = 0.0
        return obs

    # ------------------------------------------------------------------ copies

    def clone(self, index: Sequence[int] | np.ndarray, record_trajectories: bool = False) -> BatchedWorld:
        """
        A new engine whose world ``k`` is an exact copy of this engine's world ``index[k]`` at this moment.

        Copies are independent (stepping one changes nothing here) and share the configuration; they are what a
        planner with the true simulator rolls forward (``index`` may repeat a world many times). Their scenario
        streams are those of the source worlds at the time of the copy.

        :param index: Source world of every copy, ``(n_copies,)``.
        :param record_trajectories: Record the copies' paths from this moment on.
        """
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        if index.size == 0:
            raise ValueError("clone needs at least one source world")
        if index.min() < 0 or index.max() >= self.n_worlds:
            raise ValueError(f"clone index must lie in [0, {self.n_worlds}), got values in [{index.min()}, {index.max()}]")
        copy = object.__new__(BatchedWorld)  # no re-seeding: the copies' streams are taken from the sources
        for name, value in self.__dict__.items():
            if (
                isinstance(value, np.ndarray)
                and value.ndim
                and value.shape[0] == self.n_worlds
                and name
                not in (
                    "_world_grid",
                    "_robot_grid",
                    "_not_self",
                    "_accel_table",
                    "_turn_table",
                    "_rotation_table",
                    "_energy_table",
                    "trajectories",
                )
            ):
                copy.__dict__[name] = value[index]  # fancy indexing copies
            else:
                copy.__dict__[name] = value
        copy.n_worlds = int(index.size)
        copy._world_grid = np.arange(copy.n_worlds)[:, None, None]
        copy.scenarios = [self.scenarios[w] for w in index]
        copy._rngs = [self._rngs[w] for w in index]
        copy.record_trajectories = record_trajectories
        copy.trajectories = None
        if record_trajectories:
            copy.trajectories = np.zeros((copy.n_worlds, self.max_steps + 1, self.n_robots), dtype=complex)
            copy.trajectories[np.arange(copy.n_worlds), np.minimum(copy.steps, self.max_steps)] = copy.positions
        return copy

    # ------------------------------------------------------------------ views

    def world_done(self) -> np.ndarray:
        """``(n_worlds,)`` True where no robot is active any more."""
        return np.logical_not(self.active.any(axis=1))

    def positions_xy(self, world: int) -> np.ndarray:
        """Robot positions ``(n_robots, 2)`` of one world."""
        return np.stack([self.positions[world].real, self.positions[world].imag], axis=-1)

    def headings_rad(self, world: int) -> np.ndarray:
        """Robot headings in [0, 2 pi) of one world."""
        return np.mod(np.angle(self.headings[world]), 2 * np.pi)

    def trajectory(self, world: int) -> np.ndarray:
        """Positions since the last reset, ``(steps + 1, n_robots, 2)``; needs ``record_trajectories=True``."""
        if self.trajectories is None:
            raise RuntimeError("this world was built with record_trajectories=False")
        z = self.trajectories[world, : min(int(self.steps[world]), self.max_steps) + 1]
        return np.stack([z.real, z.imag], axis=-1)


class WorldConfigViews:
    """Read-only views of the configuration of ``self.world``, shared by the env facades."""

    world: BatchedWorld

    @property
    def scenario_config(self) -> ScenarioConfig:
        """The scenario request of the underlying world."""
        return self.world.scenario_config

    @property
    def physics(self) -> PhysicsConfig:
        """The physics of the underlying world."""
        return self.world.physics

    @property
    def rewards(self) -> RewardConfig:
        """The reward terms of the underlying world."""
        return self.world.rewards

    @property
    def max_steps(self) -> int:
        """Decision steps before truncation."""
        return self.world.max_steps
