"""Snapshot collection: run a behaviour policy through curriculum scenarios and record what single robots see.

A :class:`Snapshot` is one robot's 39-D ego observation at one decision, with where it came from; its
:attr:`Snapshot.situation` is the decoded :class:`~guider_envs.Situation` (robot frame, y to the LEFT). Snapshots are
deduplicated by :attr:`Snapshot.key`, a hash of the observation rounded to millimetres, which is also the key of the
label store.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from guider_envs import (
    MARITIME_PHYSICS,
    BatchedWorld,
    Curriculum,
    PhysicsConfig,
    ScenarioConfig,
    Situation,
    decode_situation,
    paper_curriculum,
)

#: Observations are rounded to this many decimals before hashing (1 mm, 1 mm/s): two snapshots closer than that are
#: the same situation for a teacher.
HASH_DECIMALS = 3


class PolicyLike(Protocol):
    """Anything with SB3's ``predict`` (IQN, the baselines, :class:`RandomPolicy`, :class:`PlannerTeacher`)."""

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """Actions ``(n,)`` for observations ``(n, obs_size)``."""
        ...


def snapshot_key(obs: np.ndarray) -> str:
    """SHA-1 (hex) of an observation rounded to :data:`HASH_DECIMALS` decimals (``-0.0`` folded into ``0.0``)."""
    rounded = np.round(np.asarray(obs, dtype=np.float64), HASH_DECIMALS) + 0.0
    return hashlib.sha1(rounded.astype("<f8").tobytes()).hexdigest()


@dataclass(frozen=True)
class Snapshot:
    """
    One robot's view at one decision.

    :param obs: The 39-D ego observation, float32.
    :param world: ``"maritime"`` or ``"terrestrial"`` (context for the teacher's prompt).
    :param meta: Provenance: curriculum stage, episode seed, step, robot index, behaviour policy.
    """

    obs: np.ndarray
    world: str = "maritime"
    meta: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def key(self) -> str:
        """Hash of the rounded observation (the dedup and label-store key)."""
        return snapshot_key(self.obs)

    @property
    def situation(self) -> Situation:
        """The decoded view (goal, velocity, obstacles and robots, nearest first)."""
        return decode_situation(self.obs)


class RandomPolicy:
    """
    Uniformly random actions, with SB3's ``predict`` signature.

    :param seed: Seed of the action stream.
    """

    def __init__(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """Random actions ``(n,)``."""
        obs = np.asarray(observation)
        n = obs.shape[0] if obs.ndim > 1 else 1
        actions = self.rng.integers(0, 9, size=n)
        return (actions if obs.ndim > 1 else actions[0]), state


def _act(policy: PolicyLike, obs: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """Actions ``(n,)`` of ``policy`` for ``(n, obs_size)``, each replaced by a random one with probability ``epsilon``."""
    actions, _ = policy.predict(obs.astype(np.float32), deterministic=True)
    actions = np.asarray(actions, dtype=np.int64).reshape(-1)
    if epsilon > 0:
        explore = rng.random(actions.shape) < epsilon
        actions = np.where(explore, rng.integers(0, 9, size=actions.shape), actions)
    return actions


def collect_snapshots(
    behaviour: PolicyLike,
    n_snapshots: int = 10_000,
    curriculum: Curriculum | Sequence[ScenarioConfig] | None = None,
    world: str = "maritime",
    physics: PhysicsConfig | None = None,
    n_worlds: int = 8,
    record_prob: float = 0.2,
    epsilon: float = 0.1,
    max_steps: int = 500,
    seed: int = 0,
    max_decisions: int | None = None,
    progress: bool = False,
    behaviour_name: str | None = None,
) -> list[Snapshot]:
    """
    Run ``behaviour`` through the scenarios of each curriculum stage and record deduplicated snapshots.

    Each stage contributes an equal share of ``n_snapshots``. Every active robot's observation is recorded with
    probability ``record_prob`` per decision (consecutive frames are nearly identical), and kept only if its
    :attr:`Snapshot.key` is new. Finished worlds are reset with their next scenario.

    :param behaviour: Policy driving all robots (by name: :func:`sb3_guider.evaluation.build_behaviour`).
    :param n_snapshots: How many distinct snapshots to return (fewer only if ``max_decisions`` runs out).
    :param curriculum: Stages (a :class:`Curriculum` or scenario configs); default ``paper_curriculum``.
    :param world: ``"maritime"`` or ``"terrestrial"``; picks the physics unless ``physics`` is given.
    :param physics: Physics override.
    :param n_worlds: Worlds stepped together per stage.
    :param record_prob: Per-robot, per-decision recording probability.
    :param epsilon: Share of random actions mixed into the behaviour, for state coverage.
    :param max_steps: Episode cap (decisions).
    :param seed: Master seed (scenarios, recording and exploration).
    :param max_decisions: Safety cap on batched steps per stage (default ``50 * share / (record_prob * n_worlds) + 1000``).
    :param progress: Show a tqdm bar of the snapshots kept.
    :param behaviour_name: Recorded in every snapshot's info (default the policy's class name).
    :return: Snapshots in collection order.
    """
    from guider_envs import WORLD_PHYSICS

    if world not in WORLD_PHYSICS:
        raise ValueError(f"unknown world {world!r}; choose one of {sorted(WORLD_PHYSICS)}")
    if n_snapshots < 1:
        raise ValueError(f"n_snapshots must be >= 1, got {n_snapshots}")
    if not 0.0 < record_prob <= 1.0:
        raise ValueError(f"record_prob must be in (0, 1], got {record_prob}")
    physics = physics if physics is not None else WORLD_PHYSICS[world]
    if curriculum is None:
        curriculum = paper_curriculum(currents=physics.currents)
    scenarios = [s.scenario for s in curriculum.stages] if isinstance(curriculum, Curriculum) else list(curriculum)
    policy = behaviour
    name = behaviour_name if behaviour_name is not None else type(behaviour).__name__
    rng = np.random.default_rng(seed)
    seen: set[str] = set()
    out: list[Snapshot] = []
    shares = np.diff(np.linspace(0, n_snapshots, len(scenarios) + 1).round().astype(int))
    bar: Any = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_snapshots, desc="snapshots", unit="snapshot")
    for stage, (scenario, share) in enumerate(zip(scenarios, shares, strict=True)):
        cap = max_decisions if max_decisions is not None else int(50 * share / (record_prob * n_worlds)) + 1000
        env = BatchedWorld(n_worlds, scenario, physics, max_steps=max_steps, seed=np.random.SeedSequence([seed, stage]))
        obs = env.reset()
        taken = 0
        for _ in range(cap):
            if taken >= share:
                break
            active = env.active.copy()
            flat = obs[active]
            record = np.flatnonzero(rng.random(len(flat)) < record_prob)
            where = np.argwhere(active)
            for k in record:
                snap = Snapshot(
                    flat[k].copy(),
                    world,
                    {"stage": stage, "step": int(env.steps[where[k][0]]), "robot": int(where[k][1]), "behaviour": name},
                )
                key = snap.key
                if key not in seen and taken < share:
                    seen.add(key)
                    out.append(snap)
                    taken += 1
                    if bar is not None:
                        bar.update(1)
            actions = np.full(active.shape, 4, dtype=np.int64)
            if flat.size:
                actions[active] = _act(policy, flat, epsilon, rng)
            obs = env.step(actions).observations
            done = np.flatnonzero(env.world_done())
            if done.size:
                env.reset_worlds(done)
                obs = env.observe()
    if bar is not None:
        bar.close()
    return out


def drive_fleet(
    policy: PolicyLike,
    scenario: ScenarioConfig,
    physics: PhysicsConfig = MARITIME_PHYSICS,
    n_episodes: int = 20,
    max_steps: int = 500,
    seed: int = 0,
) -> dict[str, float]:
    """
    Let ``policy`` drive every robot for ``n_episodes`` episodes (one world each, batched) and report rates.

    :param policy: The policy (by name: :func:`sb3_guider.evaluation.build_behaviour`).
    :param scenario: Scenario request of every episode.
    :param physics: World physics.
    :param n_episodes: Episodes (worlds), all run in one batch.
    :param max_steps: Step cap per episode.
    :param seed: Scenario seed.
    :return: ``success_rate``, ``collision_rate``, ``timeout_rate`` (per robot) and ``mean_steps`` of arrivals.
    """
    driver = policy
    env = BatchedWorld(n_episodes, scenario, physics, max_steps=max_steps, seed=seed)
    obs = env.reset()
    arrival_steps = np.zeros(env.active.shape)
    while env.active.any():
        active = env.active.copy()
        actions = np.full(active.shape, 4, dtype=np.int64)
        actions[active] = np.asarray(driver.predict(obs[active], deterministic=True)[0], dtype=np.int64).reshape(-1)
        result = env.step(actions)
        arrival_steps[result.reached] = env.steps[np.nonzero(result.reached)[0]]
        obs = result.observations
    reached, collided = env.reached, env.collided
    n = reached.size
    return {
        "success_rate": float(reached.sum() / n),
        "collision_rate": float(collided.sum() / n),
        "timeout_rate": float((~reached & ~collided).sum() / n),
        "mean_steps": float(arrival_steps[reached].mean()) if reached.any() else float("nan"),
        "robots": float(n),
    }


def save_snapshots(snapshots: Sequence[Snapshot], path: str | Path) -> Path:
    """Save snapshots as one ``.npz`` (observations, worlds and JSON provenance)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    obs = np.stack([s.obs for s in snapshots]).astype(np.float32) if snapshots else np.zeros((0, 39), np.float32)
    np.savez_compressed(
        path,
        obs=obs,
        world=np.array([s.world for s in snapshots]),
        meta=np.array([json.dumps(s.meta) for s in snapshots]),
    )
    return path


def load_snapshots(path: str | Path) -> list[Snapshot]:
    """Load snapshots saved by :func:`save_snapshots`."""
    with np.load(path) as data:
        return [
            Snapshot(o, str(w), json.loads(str(m))) for o, w, m in zip(data["obs"], data["world"], data["meta"], strict=True)
        ]
