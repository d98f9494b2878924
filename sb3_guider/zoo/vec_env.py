"""How ``python -m sb3_guider.zoo`` builds the guider envs: one :class:`~sb3_guider.MultiRobotVecEnv` per zoo VecEnv.

rl-zoo3 builds every VecEnv as ``make_vec_env(spec.make, n_envs, env_kwargs=..., vec_env_cls=...)``, i.e. it calls
``vec_env_cls(env_fns)`` with ``n_envs`` factories of the registered gym env. For the guider ids the zoo glue sets
``ExperimentManager.default_vec_env_cls`` to :class:`ZooMultiRobotVecEnv`, which calls the first factory once to read
the world configuration (scenario, physics, rewards, step cap) of the env the config asked for, closes it, and
builds **one** multi-robot VecEnv whose slots are robots. ``n_envs`` therefore counts *slots*, as everywhere in SB3:
every ``// n_envs`` of the zoo (eval, checkpoint and Optuna frequencies) stays right.

``env_kwargs`` of a guider env are :class:`~guider_envs.NavigationEnv` keywords (``n_robots``, ``n_obstacles``,
``n_vortices``, ``min_start_goal``, ``map_size``, ``rewards``, ``max_steps``) plus two VecEnv-level keys, which
:class:`ZooNavigationEnv` (the entry point the glue registers for the guider ids, in the zoo process only) accepts
and keeps for the VecEnv:

- ``curriculum``: ``"paper"`` (GUIDER Table 1, :func:`~guider_envs.paper_curriculum`; currents follow the world),
  ``"dense"`` (those three and a fourth at the test's densest conditions, :func:`~guider_envs.dense_curriculum`),
  ``"reference"`` (Lin et al.'s six stages, Maritime only), a :class:`~guider_envs.Curriculum` (python configs) or
  ``None``; with a curriculum the training env ignores the scenario keys;
- ``stage_steps``: joint world steps per stage of the paper or dense curriculum (default 500,000 / 375,000).

What each VecEnv gets depends on its *role*, which :class:`~sb3_guider.zoo.exp_manager.GuiderExperimentManager`
sets around each ``create_envs`` call (:func:`env_role`):

- ``train``: exactly ``n_envs`` slots (at least one world), with the curriculum; padding slots (``n_envs`` not a
  multiple of the robot count) are always inactive and never stored by the masked replay buffer;
- ``eval`` (``EvalCallback``, the Optuna trials' evaluations) and ``test`` (``enjoy``): no curriculum (the env runs
  the scenario of the other keys) and whole worlds only (``n`` rounded up to a multiple of the robot count),
  because ``evaluate_policy`` waits for an episode on every slot and a padding slot never ends one.
"""

from __future__ import annotations

import inspect
import math
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import HumanRendering, OrderEnforcing, PassiveEnvChecker
from stable_baselines3.common.monitor import Monitor

from guider_envs import CURRICULA, Curriculum, named_curriculum
from guider_envs.navigation_env import NavigationEnv
from sb3_guider.common.vec_env import MultiRobotVecEnv

#: The newest test env (enjoy's), whose finished episodes the wrapper reports after rl-zoo's enjoy returns.
LAST_TEST_ENV: ZooMultiRobotVecEnv | None = None
#: The entry point of the guider ids inside the zoo process (see :func:`sb3_guider.zoo.cli.use_multi_robot_vec_env`).
ZOO_ENTRY_POINT = "sb3_guider.zoo.vec_env:ZooNavigationEnv"
#: Roles of a VecEnv (see the module docstring); ``probe`` is the zoo's one-env build for the spaces under --optimize.
ROLES = ("train", "probe", "eval", "test")
# Wrappers that gym.make / make_vec_env put around the configuration env; they hold no state the VecEnv needs.
_KNOWN_WRAPPERS = (Monitor, OrderEnforcing, PassiveEnvChecker, HumanRendering)

# Outside GuiderExperimentManager.create_envs (enjoy's create_test_env) a VecEnv is a test env.
_ROLE: ContextVar[str] = ContextVar("sb3_guider_zoo_env_role", default="test")


class ZooConfigError(ValueError):
    """A configuration the zoo glue refuses, with a message naming the problem (printed without a traceback)."""


@contextmanager
def env_role(role: str) -> Iterator[None]:
    """
    Build the VecEnvs created inside the ``with`` block for ``role``.

    :param role: One of :data:`ROLES`.
    """
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    token = _ROLE.set(role)
    try:
        yield
    finally:
        _ROLE.reset(token)


def current_role() -> str:
    """The role of the VecEnvs built now (``"test"`` outside :func:`env_role`)."""
    return _ROLE.get()


def make_curriculum(curriculum: Any, stage_steps: int | None, currents: bool) -> Curriculum | None:
    """
    The curriculum an ``env_kwargs`` entry asks for.

    :param curriculum: ``None``, a name of :data:`~guider_envs.CURRICULA` or a :class:`~guider_envs.Curriculum`.
    :param stage_steps: Joint world steps per stage (paper and dense curricula only).
    :param currents: Whether the world has currents (the paper and dense curricula then have vortices).
    :return: The curriculum, or ``None``.
    """
    if stage_steps is not None and (isinstance(stage_steps, bool) or not isinstance(stage_steps, int) or stage_steps < 1):
        raise ZooConfigError(f"env_kwargs stage_steps must be a positive integer, got {stage_steps!r}")
    if curriculum is None or isinstance(curriculum, Curriculum):
        if stage_steps is not None:
            raise ZooConfigError(f"env_kwargs stage_steps only applies to a named curriculum, got curriculum={curriculum!r}")
        return curriculum
    if curriculum not in CURRICULA:
        raise ZooConfigError(f"env_kwargs curriculum must be one of {CURRICULA}, a Curriculum or None, got {curriculum!r}")
    try:
        return named_curriculum(curriculum, currents, stage_steps)
    except ValueError as error:
        raise ZooConfigError(f"env_kwargs curriculum: {curriculum}: {error}") from None


_NAVIGATION_KEYS = tuple(name for name in inspect.signature(NavigationEnv.__init__).parameters if name != "self")


class ZooNavigationEnv(NavigationEnv):
    """
    :class:`~guider_envs.NavigationEnv` that also takes the VecEnv-level keys of a zoo config and keeps them for
    :class:`ZooMultiRobotVecEnv` (the zoo passes ``env_kwargs`` to the gym env only). Unknown keys are refused with
    the list of valid ones.

    :param world: ``"maritime"`` or ``"terrestrial"`` (set by the registered id).
    :param curriculum: See :func:`make_curriculum`.
    :param stage_steps: See :func:`make_curriculum`.
    :param kwargs: :class:`~guider_envs.NavigationEnv` keywords.
    """

    def __init__(self, world: str = "maritime", curriculum: Any = None, stage_steps: int | None = None, **kwargs: Any) -> None:
        unknown = sorted(set(kwargs) - set(_NAVIGATION_KEYS))
        if unknown:
            valid = sorted({*_NAVIGATION_KEYS, "curriculum", "stage_steps"} - {"world"})
            raise ZooConfigError(f"unknown env_kwargs {unknown} for a guider env; valid keys: {valid}")
        super().__init__(world=world, **kwargs)
        self.curriculum = make_curriculum(curriculum, stage_steps, currents=self.physics.currents)


def _unwrap(env: gym.Env) -> tuple[gym.Env, list[gym.Wrapper]]:
    """The innermost env and the wrappers around it, outermost first."""
    wrappers = []
    while isinstance(env, gym.Wrapper):
        wrappers.append(env)
        env = env.env
    return env, wrappers


def _close_configuration_env(env: gym.Env, wrappers: list[gym.Wrapper]) -> None:
    """Close the env read for its configuration, and delete the Monitor file it started (it never steps)."""
    files = [
        Path(w.results_writer.file_handler.name) for w in wrappers if isinstance(w, Monitor) and w.results_writer is not None
    ]
    env.close()
    for file in files:
        file.unlink(missing_ok=True)


class ZooMultiRobotVecEnv(MultiRobotVecEnv):
    """
    rl-zoo3's ``vec_env_cls`` for the guider envs: ``ZooMultiRobotVecEnv(env_fns)`` is **one**
    :class:`~sb3_guider.MultiRobotVecEnv` with ``len(env_fns)`` robot slots, configured like the env the first
    factory builds (see the module docstring for the slot count and the curriculum of each role).

    :param env_fns: The factories ``make_vec_env`` made (only the first one is called, once).
    :param vec_env_kwargs: Must be empty (rl-zoo3 passes none).
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]], **vec_env_kwargs: Any) -> None:
        if vec_env_kwargs:
            raise ZooConfigError(f"the guider VecEnv takes no vec_env_kwargs, got {sorted(vec_env_kwargs)}")
        if len(env_fns) < 1:
            raise ZooConfigError("n_envs must be >= 1")
        env = env_fns[0]()
        base, wrapper_objects = _unwrap(env)
        _close_configuration_env(env, wrapper_objects)
        wrappers = [type(w) for w in wrapper_objects]
        if not isinstance(base, NavigationEnv):
            raise ZooConfigError(f"ZooMultiRobotVecEnv builds guider navigation envs only, got {type(base).__name__}")
        extra = [cls.__name__ for cls in wrappers if not issubclass(cls, _KNOWN_WRAPPERS)]
        if extra:
            # The sims are stepped by the VecEnv itself, so a gym.Wrapper around one robot's env would never run.
            raise ZooConfigError(
                f"env_wrapper {extra} cannot wrap a guider env (its robots are VecEnv slots, not gym envs); "
                "use vec_env_wrapper for slot-level wrappers"
            )
        role = current_role()
        training = role in ("train", "probe")
        curriculum = getattr(base, "curriculum", None) if training else None
        scenario = base.scenario_config
        n_robots = curriculum.max_robots if curriculum is not None else scenario.n_robots
        requested = len(env_fns)
        if training:
            n_slots = max(requested, n_robots)
            if requested < n_robots and role == "train":
                warnings.warn(
                    f"n_envs={requested} is fewer than the {n_robots} robots of one world: using {n_slots} slots. "
                    "For guider envs n_envs counts VecEnv slots (one per robot); set it to a multiple of the robot "
                    "count, or rl-zoo's eval/save frequencies (divided by n_envs) are off"
                )
            elif curriculum is None and n_slots % n_robots:
                warnings.warn(
                    f"n_envs={n_slots} is not a multiple of {n_robots} robots: {n_slots % n_robots} slot(s) are "
                    "padding (never active, never stored)"
                )
        else:
            # Whole worlds only: evaluate_policy waits for an episode on every slot, and padding never ends one.
            n_slots = math.ceil(requested / n_robots) * n_robots
        # Training and evaluation never render; a test env renders frames only when rgb_array was asked for
        # (gym.make turns render_mode="human" into rgb_array + HumanRendering; a VecEnv cannot show those).
        render_mode = None if training or role == "eval" or HumanRendering in wrappers else base.render_mode
        super().__init__(
            scenario=scenario,
            physics=base.physics,
            rewards=base.rewards,
            n_slots=n_slots,
            curriculum=curriculum,
            max_steps=base.max_steps,
            render_mode=render_mode,
        )
        self.role = role
        #: ``(reward, length, success, collided)`` of every robot episode a test env finished (enjoy's statistics).
        self.finished_episodes: list[tuple[float, int, bool, bool]] = []
        if role == "test":
            global LAST_TEST_ENV
            LAST_TEST_ENV = self
        if role != "probe":
            print(f"[sb3_guider.zoo] {role} env: {self.describe()}")

    def step_wait(self) -> Any:
        """The VecEnv step; a test env also records the robot episodes that ended."""
        result = super().step_wait()
        if self.role == "test":
            for info in result[3]:
                episode = info.get("episode")
                if episode is not None:
                    record = (float(episode["r"]), int(episode["l"]), bool(info.get("is_success")), bool(info.get("collided")))
                    self.finished_episodes.append(record)
        return result

    def episode_summary(self) -> str | None:
        """
        One line of statistics of the robot episodes finished so far (what rl-zoo's enjoy prints for one env only),
        or ``None`` if none finished.
        """
        if not self.finished_episodes:
            return None
        rewards, lengths, success, collided = np.array(self.finished_episodes, dtype=float).T
        return (
            f"{len(rewards)} robot episodes ({self.n_worlds} world(s) x {self.n_robots} robots): mean reward "
            f"{rewards.mean():.2f} +/- {rewards.std():.2f}, mean length {lengths.mean():.1f} steps, "
            f"success {success.mean():.1%}, collision {collided.mean():.1%}"
        )

    def describe(self) -> str:
        """One line: slots, worlds, robots, padding and curriculum."""
        padding = self.num_envs - self.n_used_slots
        text = f"MultiRobotVecEnv with {self.num_envs} slots = {self.n_worlds} world(s) x {self.n_robots} robots"
        if padding:
            text += f" + {padding} padding"
        if self.curriculum is not None:
            text += f", {self.curriculum!r}"
        return text
