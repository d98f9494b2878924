"""``MultiRobotVecEnv``: every robot of a batch of worlds is one SB3 VecEnv slot, so any SB3 algorithm trains one
shared policy over the whole fleet (parameter sharing).

Slot semantics, per step:

- an active robot: its observation, reward, ``done=False``, ``info["active"] = True``;
- a robot that arrives, collides or hits the step cap in this step: ``done=True`` exactly once, with
  ``info["terminal_observation"]``, ``info["TimeLimit.truncated"]`` (cap or curriculum change: the buffer
  bootstraps), ``is_success``, ``collided`` and a Monitor-style ``info["episode"]``;
- a robot that finished while its world still runs: zero observation, reward 0, ``done=False``,
  ``info["active"] = False``; its action is ignored. :class:`~sb3_guider.common.buffers.MultiRobotReplayBuffer`
  never stores these transitions;
- when every robot of a world is done the world resets in place and its slots get their new first observations.

A fixed pool of ``n_slots`` slots packs ``n_slots // n_robots`` worlds of the current scenario; leftover slots are
padding (always inactive). Pick ``n_slots`` as a common multiple of the curriculum's robot counts (21 or 105 for
3/5/7) to avoid padding. With a :class:`~guider_envs.Curriculum`, stages are keyed by *joint world steps* (one world
stepping once; each VecEnv step adds the number of worlds). When a stage boundary is crossed, every robot still under
way ends its episode with ``done=True`` and ``TimeLimit.truncated=True`` (its transitions stay valid), and the worlds
are rebuilt for the new stage in the same step.

``evaluate_policy`` waits for an episode on every slot and a padding slot never ends one (reporting made-up episodes
would put them into the evaluation's mean and into SB3's ``rollout/ep_rew_mean``), so ``evaluate_policy`` (and so
``EvalCallback``) on a pool that has padding slots now, or will have at a later curriculum stage, raises a
``ValueError`` at its ``reset()`` instead of hanging: evaluate on whole worlds (``n_slots`` a multiple of every robot
count, e.g. 21 for 3/5/7), or use :class:`sb3_guider.evaluation.GuiderEvalCallback` /
:func:`sb3_guider.evaluation.evaluate`, which build their own padding-free evaluation worlds.

SB3's ``num_timesteps`` counts slot steps (``n_slots`` per VecEnv step, padding and finished slots included);
:attr:`MultiRobotVecEnv.joint_steps` counts joint world steps and drives the curriculum.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Sequence
from types import FrameType
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from guider_envs import BatchedWorld, Curriculum, PhysicsConfig, RewardConfig, ScenarioConfig
from guider_envs.config import resolve_world
from guider_envs.navigation_env import NavigationEnv
from guider_envs.world import N_ACTIONS, WorldConfigViews

KEEP_ACTION = 4  # no acceleration, no turn: what padding and finished slots "do"
_EVALUATE_POLICY_CODE = evaluate_policy.__code__
_CALLER_FRAMES = 16  # how far up reset() looks for evaluate_policy (through VecEnv wrappers)


def _called_from_evaluate_policy() -> bool:
    frame: FrameType | None = sys._getframe(2)
    for _ in range(_CALLER_FRAMES):
        if frame is None:
            return False
        if frame.f_code is _EVALUATE_POLICY_CODE:
            return True
        frame = frame.f_back
    return False


class WorldHandle(WorldConfigViews):
    """What ``get_attr``/``env_method`` reach for one slot: the world that slot belongs to."""

    def __init__(self, vec_env: MultiRobotVecEnv, world_index: int | None, robot_index: int | None) -> None:
        self._vec_env = vec_env
        self.world_index = world_index
        self.robot_index = robot_index

    @property
    def render_mode(self) -> str | None:
        return self._vec_env.render_mode

    @property
    def world(self) -> BatchedWorld:
        return self._vec_env.world

    @property
    def scenario(self) -> Any:
        return None if self.world_index is None else self._vec_env.world.scenarios[self.world_index]

    def render(self) -> np.ndarray | None:
        if self.world_index is None:
            return None
        return self._vec_env.render_world(self.world_index)


class MultiRobotVecEnv(VecEnv):
    """
    One VecEnv slot per robot over a batch of worlds.

    :param world: ``"maritime"`` or ``"terrestrial"``.
    :param scenario: Entity counts and map (ignored when ``curriculum`` is given, which then sets them).
    :param physics: Explicit physics (overrides ``world``).
    :param rewards: A :class:`~guider_envs.RewardConfig` or a preset name (``"paper"``, ``"reference"``).
    :param n_slots: Size of the slot pool. Default: ``n_worlds`` times the largest robot count.
    :param n_worlds: Worlds to pack when ``n_slots`` is not given (default 1).
    :param curriculum: Optional schedule of scenarios keyed by joint world steps.
    :param max_steps: Step cap of an episode (1000 for training, the evaluation protocols set their own).
    :param seed: Master seed of the scenario streams (``VecEnv.seed`` overrides it at the next reset).
    :param render_mode: ``None`` or ``"rgb_array"`` (one frame per world).
    """

    def __init__(
        self,
        world: str = "maritime",
        scenario: ScenarioConfig | None = None,
        physics: PhysicsConfig | None = None,
        rewards: RewardConfig | str | None = None,
        n_slots: int | None = None,
        n_worlds: int | None = None,
        curriculum: Curriculum | None = None,
        max_steps: int = 1000,
        seed: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        if curriculum is not None:
            scenario = curriculum.scenario_at(0)
        scenario, physics, rewards = resolve_world(world, scenario, physics, rewards)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        max_robots = curriculum.max_robots if curriculum is not None else scenario.n_robots
        if n_slots is None:
            n_slots = (1 if n_worlds is None else n_worlds) * max_robots
        elif n_worlds is not None:
            raise ValueError("give either n_slots or n_worlds, not both")
        if not isinstance(n_slots, int) or n_slots < max_robots:
            raise ValueError(f"n_slots={n_slots!r} must be an integer >= the largest robot count {max_robots}")
        self.curriculum = curriculum
        self.physics = physics
        self.rewards = rewards
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.joint_steps = 0
        self._seed_sequence = np.random.SeedSequence(seed)
        self._actions = np.full(n_slots, KEEP_ACTION, dtype=np.int64)
        self._start_time = time.time()
        self._n_slots = n_slots
        self._build_world(scenario)
        observation_space = spaces.Box(-np.inf, np.inf, shape=(physics.observation_size,), dtype=np.float32)
        super().__init__(n_slots, observation_space, spaces.Discrete(N_ACTIONS))

    # ------------------------------------------------------------------ slot pool

    def _build_world(self, scenario: ScenarioConfig, seed: int | np.random.SeedSequence | None = None) -> None:
        """(Re)pack the slot pool with worlds of ``scenario``; every world of the new pool draws a fresh stream."""
        n_robots = scenario.n_robots
        n_worlds = self._n_slots // n_robots
        if seed is not None:
            self._seed_sequence = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        self.world = BatchedWorld(
            n_worlds,
            scenario,
            self.physics,
            self.rewards,
            max_steps=self.max_steps,
            seed=self._seed_sequence.spawn(1)[0],
            record_trajectories=self.render_mode is not None,
        )
        self._stage = self.curriculum.stage_index(self.joint_steps) if self.curriculum is not None else 0
        self.n_used_slots = n_worlds * n_robots
        self.slot_world = np.full(self._n_slots, -1)
        self.slot_world[: self.n_used_slots] = np.repeat(np.arange(n_worlds), n_robots)
        self._handles = [
            WorldHandle(self, int(s // n_robots), int(s % n_robots))
            if s < self.n_used_slots
            else WorldHandle(self, None, None)
            for s in range(self._n_slots)
        ]

    @property
    def n_worlds(self) -> int:
        return self.world.n_worlds

    @property
    def n_robots(self) -> int:
        return self.world.n_robots

    def _flat(self, per_robot: np.ndarray, fill: Any = 0) -> np.ndarray:
        """``(n_worlds, n_robots, ...)`` -> ``(n_slots, ...)``, padding slots filled with ``fill``."""
        flat = per_robot.reshape(self.n_used_slots, *per_robot.shape[2:])
        if self.n_used_slots == self._n_slots:
            return flat
        out = np.full((self._n_slots, *per_robot.shape[2:]), fill, dtype=per_robot.dtype)
        out[: self.n_used_slots] = flat
        return out

    # ------------------------------------------------------------------ VecEnv API

    def padding_stages(self) -> list[int]:
        """Curriculum stages, from the current one on, whose worlds leave padding slots (``[0]`` for a padded pool
        without curriculum, ``[]`` when every slot belongs to a world)."""
        if self.curriculum is None:
            return [0] if self.n_used_slots < self._n_slots else []
        current = self.curriculum.stage_index(self.joint_steps)
        return [
            i for i, stage in enumerate(self.curriculum.stages) if i >= current and self._n_slots % stage.scenario.n_robots
        ]

    def _refuse_padded_evaluation(self) -> None:
        stages = self.padding_stages()
        if not stages or not _called_from_evaluate_policy():
            return
        if self.curriculum is None:
            where = f"{self._n_slots} slots hold {self.n_worlds} worlds of {self.n_robots} robots"
        else:
            robots = [self.curriculum.stages[i].scenario.n_robots for i in stages]
            where = f"{self._n_slots} slots leave padding at curriculum stage(s) {stages} ({robots} robots)"
        raise ValueError(
            f"evaluate_policy cannot evaluate this MultiRobotVecEnv: {where}, and a padding slot never ends an "
            "episode, so evaluate_policy (and EvalCallback) would wait for it forever. Evaluate on whole worlds: "
            "a pool without curriculum whose n_slots is a multiple of the robot count (e.g. MultiRobotVecEnv(world, "
            "scenario, n_worlds=k)), or use sb3_guider.evaluation.GuiderEvalCallback / sb3_guider.evaluation.evaluate, "
            "which build padding-free evaluation worlds."
        )

    def reset(self) -> VecEnvObs:
        self._refuse_padded_evaluation()
        seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
        scenario = self.curriculum.scenario_at(self.joint_steps) if self.curriculum is not None else self.world.scenario_config
        if seed is not None or scenario != self.world.scenario_config:
            self._build_world(scenario, seed)
        self.world.reset_worlds(range(self.n_worlds))
        self._reset_seeds()
        self._reset_options()
        active = self._flat(self.world.active, False)
        self.reset_infos = [{"active": bool(a)} for a in active]
        return self._flat(self.world.observe())

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions).reshape(-1)
        if actions.shape[0] != self._n_slots:
            raise ValueError(f"expected {self._n_slots} actions (one per slot), got {actions.shape[0]}")
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        world = self.world
        result = world.step(self._actions[: self.n_used_slots].reshape(world.n_worlds, world.n_robots))
        self.joint_steps += world.n_worlds

        observations = self._flat(result.observations)
        rewards = self._flat(result.rewards, 0.0)
        acted = self._flat(result.acted, False)
        truncated = self._flat(result.truncated, False)
        finished = self._flat(result.terminated, False) | truncated
        stage_change = self.curriculum is not None and self.curriculum.stage_index(self.joint_steps) != self._stage
        if stage_change:
            truncated = truncated | (acted & ~finished)  # robots still under way end their episode here
            finished = finished | acted

        infos: list[dict[str, Any]] = [{"active": bool(a)} for a in acted]
        done_slots = np.flatnonzero(finished)
        if len(done_slots):
            self._fill_terminal_infos(infos, done_slots, observations, truncated)
            observations[done_slots] = 0.0

        if stage_change:
            self._build_world(self.curriculum.scenario_at(self.joint_steps))  # type: ignore[union-attr]
            self.world.reset_worlds(range(self.n_worlds))
            observations = self._flat(self.world.observe())
            self.reset_infos = [{"active": bool(a)} for a in self._flat(self.world.active, False)]
        else:
            done_worlds = np.flatnonzero(world.world_done())
            if len(done_worlds):
                world.reset_worlds(done_worlds)
                fresh = world.observe()
                for w in done_worlds:
                    slots = np.arange(w * world.n_robots, (w + 1) * world.n_robots)
                    observations[slots] = fresh[w]
                    for s in slots:
                        self.reset_infos[s] = {"active": True}
        return observations, rewards, finished, infos

    def _fill_terminal_infos(
        self, infos: list[dict[str, Any]], slots: np.ndarray, observations: np.ndarray, truncated: np.ndarray
    ) -> None:
        world = self.world
        reached = self._flat(world.reached, False)
        collided = self._flat(world.collided, False)
        returns = self._flat(world.episode_returns, 0.0)
        lengths = self._flat(world.episode_lengths, 0)
        paths = self._flat(world.path_lengths, 0.0)
        energies = self._flat(world.energies, 0.0)
        elapsed = round(time.time() - self._start_time, 6)
        for s in slots:
            success = bool(reached[s] and not collided[s])
            info = infos[s]
            info["terminal_observation"] = observations[s].copy()
            info["TimeLimit.truncated"] = bool(truncated[s])
            info["is_success"] = success
            info["collided"] = bool(collided[s])
            info["episode"] = {
                "r": float(returns[s]),
                "l": int(lengths[s]),
                "t": elapsed,
                "time": float(lengths[s]) * world.physics.decision_period,
                "path_length": float(paths[s]),
                "energy": float(energies[s]),
            }

    def close(self) -> None:
        pass

    # ------------------------------------------------------------------ attributes and methods

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self._n_slots))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Attribute of the world each slot belongs to (see :class:`WorldHandle`), else of this VecEnv."""
        if not hasattr(WorldHandle, attr_name) and attr_name not in ("world_index", "robot_index"):
            if not hasattr(self, attr_name):
                raise AttributeError(f"MultiRobotVecEnv slots have no attribute {attr_name!r}")
            return [getattr(self, attr_name) for _ in self._indices(indices)]
        return [getattr(self._handles[i], attr_name) for i in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Slots share their configuration, so attributes are set on this VecEnv (for every slot at once)."""
        if indices is not None and sorted(self._indices(indices)) != list(range(self._n_slots)):
            raise ValueError("MultiRobotVecEnv attributes are shared by all slots; set them without indices")
        setattr(self, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call a world-level method once per world and broadcast the result to that world's slots."""
        results: dict[int | None, Any] = {}
        out = []
        for i in self._indices(indices):
            handle = self._handles[i]
            if handle.world_index not in results:
                results[handle.world_index] = getattr(handle, method_name)(*method_args, **method_kwargs)
            out.append(results[handle.world_index])
        return out

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        # The slots emit Monitor-equivalent ``info["episode"]``, which is what evaluate_policy checks Monitor for.
        return [issubclass(Monitor, wrapper_class) for _ in self._indices(indices)]

    # ------------------------------------------------------------------ rendering

    def render_world(self, world_index: int) -> np.ndarray:
        from guider_envs.rendering import render_world

        return render_world(self.world, world_index)

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One frame per world (not per slot), so a video does not tile copies of the same scene."""
        if self.render_mode != "rgb_array":
            return [None for _ in range(self.n_worlds)]
        return [self.render_world(w) for w in range(self.n_worlds)]

    def worlds_of(self, slots: Iterable[int]) -> list[int]:
        """World index of each slot (-1 for padding)."""
        return [int(self.slot_world[s]) for s in slots]


def make_multi_robot_vec_env(
    env_id: str = "guider/Maritime-v0",
    n_slots: int | None = None,
    n_worlds: int | None = None,
    curriculum: Curriculum | None = None,
    seed: int | None = None,
    render_mode: str | None = None,
    **env_kwargs: Any,
) -> MultiRobotVecEnv:
    """
    Build a :class:`MultiRobotVecEnv` from a registered gymnasium id and its kwargs (as ``gym.make`` takes them).

    >>> venv = make_multi_robot_vec_env("guider/Maritime-v0", n_worlds=4, n_robots=5, n_vortices=4)
    """
    env = gym.make(env_id, **env_kwargs)
    base = env.unwrapped
    if not isinstance(base, NavigationEnv):
        raise ValueError(f"{env_id!r} is not a guider navigation env (got {type(base).__name__})")
    env.close()
    return MultiRobotVecEnv(
        scenario=base.scenario_config,
        physics=base.physics,
        rewards=base.rewards,
        n_slots=n_slots,
        n_worlds=n_worlds,
        curriculum=curriculum,
        max_steps=base.max_steps,
        seed=seed,
        render_mode=render_mode,
    )
