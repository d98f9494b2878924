"""``SimulatorTeacher``: a privileged teacher that plans with a copy of the world itself.

Where :class:`~sb3_guider.guidance.PlannerTeacher` sees only one robot's 39-D observation, this teacher rolls the
true simulator forward: the real current field, every robot and every obstacle. For each active robot ``i`` and each
first action ``a`` it copies the world (:meth:`guider_envs.BatchedWorld.clone`) once per continuation ``c`` of a fixed
set, lets robot ``i`` take ``a`` for ``hold`` decisions and then ``c`` up to the horizon, while every other robot
repeats its most recent action (or keeps course, ``others="keep"``). All copies of all robots of all worlds are
stepped together in one engine, so a labelling call is a handful of batched steps, never a loop over robots.

Per robot it returns:

- ``risk (9,)``: the share of the continuations after ``a`` in which robot ``i`` collides within the horizon;
- ``doomed (9,)``: 1 where *every* continuation collides (no escape from ``a`` among the primitives tried): the
  label of the PGM's safety head and what a collision veto acts on;
- ``scores (9,)``: the best continuation's progress to the goal, minus a penalty for a collision and with a bonus
  for arriving early; the label is their argmax and the confidence comes from the margin to the runner-up.

It sees what no deployed robot sees; only its labels reach the student, whose input stays the 39-D observation.
As a policy (:meth:`bind_world` + :meth:`predict`) it is the ceiling of what a distilled model could learn from it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from guider_envs import BatchedWorld, ScenarioConfig
from sb3_guider.guidance.teacher import Label, action_name
from sb3_guider.guidance.veto import SafetyVeto

SIMULATOR_TEACHER_VERSION = "simulator-v1"
_KEEP = 4  # zero acceleration, straight
_CRUISE = 7  # full throttle, straight


@dataclass(frozen=True)
class SimulatorTeacherConfig:
    """
    Rollout and scoring parameters of :class:`SimulatorTeacher`.

    :param horizon: Decisions simulated per rollout (0.5 s each in both worlds); 6 = 3 s.
    :param hold: Decisions the candidate first action is held before the continuation takes over.
    :param continuations: Actions tried after the first one (each held to the horizon); the default is every
        turn with braking or keeping speed, and straight ahead at full throttle.
    :param others: What the other robots do in a rollout: ``"last"`` repeat their most recent action (given to
        :meth:`SimulatorTeacher.evaluate`; ``keep`` where unknown) or ``"keep"`` (zero acceleration, straight).
    :param collision_penalty: Score penalty of a rollout in which the robot collides.
    :param goal_bonus: Bonus of arriving within the horizon, scaled by ``2 - t / horizon`` (sooner is better).
    :param margin_scale: Score margin that gives confidence ``1 - 1/e``.
    """

    horizon: int = 6
    hold: int = 1
    continuations: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 7)
    others: Literal["last", "keep", "cruise"] = "keep"
    collision_penalty: float = 50.0
    goal_bonus: float = 10.0
    margin_scale: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, int) or self.horizon < 1 or self.horizon > 40:
            raise ValueError(f"horizon must be an integer in [1, 40] decisions, got {self.horizon!r}")
        if not isinstance(self.hold, int) or not 1 <= self.hold <= self.horizon:
            raise ValueError(f"hold must be an integer in [1, horizon={self.horizon}], got {self.hold!r}")
        if not self.continuations or any(not 0 <= int(c) < 9 for c in self.continuations):
            raise ValueError(f"continuations must be a non-empty tuple of actions in [0, 9), got {self.continuations!r}")
        if len(set(self.continuations)) != len(self.continuations):
            raise ValueError(f"continuations must not repeat an action, got {self.continuations!r}")
        if self.others not in ("last", "keep", "cruise"):
            raise ValueError(f"others must be 'last', 'keep' or 'cruise', got {self.others!r}")
        if self.margin_scale <= 0:
            raise ValueError(f"margin_scale must be > 0, got {self.margin_scale!r}")


@dataclass(frozen=True)
class WorldLabels:
    """
    The teacher's answer for every robot of a batch of worlds; robots that were inactive have zeros.

    :param actions: ``(n_worlds, n_robots)`` best first action.
    :param confidences: ``(n_worlds, n_robots)`` in ``[0, 1)``, from the score margin to the runner-up.
    :param coarse_confidences: ``(n_worlds, n_robots)``, the same margin rule against the other lateral classes.
    :param scores: ``(n_worlds, n_robots, 9)``.
    :param risk: ``(n_worlds, n_robots, 9)`` share of continuations that collide.
    :param doomed: ``(n_worlds, n_robots, 9)`` 1.0 where every continuation collides.
    :param active: ``(n_worlds, n_robots)`` the robots that were labelled.
    """

    actions: np.ndarray
    confidences: np.ndarray
    coarse_confidences: np.ndarray
    scores: np.ndarray
    risk: np.ndarray
    doomed: np.ndarray
    active: np.ndarray

    def label(self, world: int, robot: int) -> Label:
        """The :class:`Label` of one robot (for the label store)."""
        a = int(self.actions[world, robot])
        risky = int((self.doomed[world, robot] > 0).sum())
        rationale = (
            f"simulated best {a} ({action_name(a)}) score {self.scores[world, robot, a]:.2f}; "
            f"collision in every continuation for {risky}/9 first actions"
        )
        return Label(a, float(self.confidences[world, robot]), rationale, float(self.coarse_confidences[world, robot]))


@dataclass
class SimulatorTeacher:
    """
    The privileged teacher, also usable as a policy in the evaluation harness.

    :param config: Rollout and scoring parameters.
    """

    config: SimulatorTeacherConfig = field(default_factory=SimulatorTeacherConfig)

    def __post_init__(self) -> None:
        self._world: BatchedWorld | None = None
        self._last_actions: np.ndarray | None = None
        i_a, i_w = np.divmod(np.arange(9), 3)
        # a tiny preference for keeping speed and going straight, so that exact ties break the same way every time
        self._tie_break = -1e-6 * (np.abs(i_a - 1) * 2 + np.abs(i_w - 1))

    @property
    def identity(self) -> str:
        """``simulator-v1:<hash of the config>`` (the label store's teacher key)."""
        text = repr(sorted(asdict(self.config).items()))
        return f"{SIMULATOR_TEACHER_VERSION}:{hashlib.sha1(text.encode()).hexdigest()[:12]}"

    # ------------------------------------------------------------------ planning

    def evaluate(self, world: BatchedWorld, last_actions: np.ndarray | None = None) -> WorldLabels:
        """
        Roll every active robot's 9 first actions forward in copies of ``world`` and score them.

        :param world: The engine at decision time (it is not changed).
        :param last_actions: ``(n_worlds, n_robots)`` the robots' most recent actions (used with ``others="last"``).
        :return: Labels, risks and scores of every robot.
        """
        cfg = self.config
        n_w, n_r = world.active.shape
        if cfg.others == "cruise":  # straight on at full throttle (holds the top speed, where drag balances it)
            last = np.full((n_w, n_r), _CRUISE, dtype=np.int64)
        elif last_actions is None or cfg.others == "keep":
            last = np.full((n_w, n_r), _KEEP, dtype=np.int64)
        else:
            last = np.asarray(last_actions, dtype=np.int64).reshape(n_w, n_r)
            if last.min() < 0 or last.max() >= 9:
                raise ValueError("last_actions must be actions in [0, 9)")
        zeros = np.zeros((n_w, n_r, 9))
        worlds, robots = np.nonzero(world.active)  # (E,) the egos
        n_e = worlds.size
        if n_e == 0:
            empty = np.zeros((n_w, n_r))
            return WorldLabels(empty.astype(np.int64), empty, empty, zeros, zeros.copy(), zeros.copy(), world.active.copy())
        conts = np.asarray(cfg.continuations, dtype=np.int64)
        n_c = conts.size
        # copy k = ((e * 9) + a) * n_c + c
        ego = np.repeat(robots, 9 * n_c)  # (K,)
        first = np.tile(np.repeat(np.arange(9), n_c), n_e)
        then = np.tile(conts, 9 * n_e)
        source = np.repeat(worlds, 9 * n_c)
        rollout = world.clone(source)
        n_k = source.size
        rows = np.arange(n_k)
        base = last[source]  # (K, R) others repeat their last action
        start_dist = world.goal_distances[worlds, robots]  # (E,)
        collided = np.zeros(n_k, dtype=bool)
        reached_at = np.full(n_k, np.inf)
        copy_start = np.repeat(start_dist, 9 * n_c)  # (K,)
        ego_dist = copy_start.copy()
        for t in range(cfg.horizon):
            if not rollout.active[rows, ego].any():
                break
            actions = base.copy()
            actions[rows, ego] = first if t < cfg.hold else then
            result = rollout.step(actions)
            collided |= result.collided[rows, ego]
            arrive = result.reached[rows, ego] & ~result.collided[rows, ego]
            reached_at = np.where(arrive & ~np.isfinite(reached_at), t + 1.0, reached_at)
            moving = result.acted[rows, ego]
            ego_dist = np.where(moving, rollout.goal_distances[rows, ego], ego_dist)
        arrived = np.isfinite(reached_at)
        progress = np.where(arrived, copy_start, copy_start - ego_dist)
        score = (
            progress
            - cfg.collision_penalty * collided
            + cfg.goal_bonus * arrived * (2.0 - np.where(arrived, reached_at, 0.0) / cfg.horizon)
        ).reshape(n_e, 9, n_c)
        hit = collided.reshape(n_e, 9, n_c)
        best_score = score.max(axis=-1) + self._tie_break  # (E, 9)
        risk, doomed = zeros.copy(), zeros.copy()
        scores = zeros.copy()
        risk[worlds, robots] = hit.mean(axis=-1)
        doomed[worlds, robots] = hit.all(axis=-1)
        scores[worlds, robots] = best_score
        order = np.argsort(-best_score, axis=-1)
        e_rows = np.arange(n_e)
        best = order[:, 0]
        margin = best_score[e_rows, best] - best_score[e_rows, order[:, 1]]
        other_class = (np.arange(9)[None, :] % 3) != (best % 3)[:, None]
        coarse_margin = best_score[e_rows, best] - np.where(other_class, best_score, -np.inf).max(axis=-1)
        actions_out = np.zeros((n_w, n_r), dtype=np.int64)
        confidences = np.zeros((n_w, n_r))
        coarse = np.zeros((n_w, n_r))
        actions_out[worlds, robots] = best
        confidences[worlds, robots] = 1.0 - np.exp(-np.maximum(margin, 0.0) / cfg.margin_scale)
        coarse[worlds, robots] = 1.0 - np.exp(-np.maximum(coarse_margin, 0.0) / cfg.margin_scale)
        return WorldLabels(actions_out, confidences, coarse, scores, risk, doomed, world.active.copy())

    # ------------------------------------------------------------------ as a policy in the evaluation harness

    def bind_world(self, world: BatchedWorld) -> None:
        """Give the teacher the one-world engine the harness plays (called at every episode start)."""
        if world.n_worlds != 1:
            raise ValueError(f"the simulator teacher acts in a one-world engine, got {world.n_worlds} worlds")
        self._world = world
        self._last_actions = np.full((1, world.n_robots), _KEEP, dtype=np.int64)

    def reset(self, slot_mask: np.ndarray) -> None:
        """New episode: forget the robots' last actions (the harness then passes every robot's row in order)."""
        if self._world is not None:
            self._last_actions = np.full((1, self._world.n_robots), _KEEP, dtype=np.int64)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """The best simulated action of every robot of the bound world, ``(n_robots,)``."""
        if self._world is None:
            raise RuntimeError("SimulatorTeacher.predict needs the world: call bind_world(world) first")
        labels = self.evaluate(self._world, self._last_actions)
        actions = labels.actions[0]
        self._last_actions = np.where(self._world.active, labels.actions, _KEEP)
        return actions, state


# ---------------------------------------------------------------------- collection of privileged labels

#: Arrays of a privileged label set (:func:`collect_privileged_labels`), all with ``n`` rows.
LABEL_ARRAYS = ("obs", "actions", "confidences", "coarse_confidences", "risk", "doomed", "robots", "stage")


def collect_privileged_labels(
    behaviour: Any,
    scenarios: Sequence[ScenarioConfig],
    world: str = "maritime",
    teacher: SimulatorTeacher | None = None,
    n_states: int = 20_000,
    n_worlds: int = 8,
    alpha: float = 1.0,
    veto_share: float = 0.5,
    epsilon: float = 0.05,
    max_steps: int = 360,
    seed: int = 0,
    progress: bool = False,
    veto_risk: Any = None,
    veto_threshold: float = 0.5,
) -> dict[str, np.ndarray]:
    """
    Drive ``behaviour`` through ``scenarios`` and label every active robot's state with the simulator teacher.

    The states are those of the policy being guided (DAgger style): its own greedy CVaR actions, with a share of the
    worlds acting under the teacher's collision veto (the behaviour the deployed, vetoed policy shows) and a little
    ε-exploration. Every robot of every world is labelled at every decision (the teacher plans for all of them in
    one batch anyway); each scenario config gets an equal share of ``n_states``.

    :param behaviour: An IQN model or checkpoint path (acts on CVaR at ``alpha``; under the veto it takes its best
        allowed action), or anything with SB3's ``predict`` (under the veto a flagged action becomes the teacher's).
    :param scenarios: Scenario requests (their ``seed`` fields are ignored; streams come from ``seed``).
    :param world: ``"maritime"`` or ``"terrestrial"``.
    :param teacher: The teacher (default configuration if ``None``).
    :param n_states: Labelled robot states to return.
    :param n_worlds: Worlds stepped together.
    :param alpha: CVaR level of an IQN behaviour.
    :param veto_share: Share of the worlds whose robots act under the teacher's collision veto.
    :param epsilon: Share of random actions.
    :param max_steps: Episode cap.
    :param seed: Master seed (training range: scenarios, exploration).
    :param progress: Show a tqdm bar.
    :param veto_risk: The collision risk the vetoed worlds act on (a :class:`~sb3_guider.guidance.veto.CollisionRisk`,
        e.g. the previous round's PGM safety head: DAgger rounds then see the states of the deployed, vetoed policy);
        default the teacher's own ``doomed`` flags.
    :param veto_threshold: Probability above which ``veto_risk`` vetoes an action.
    :return: Arrays :data:`LABEL_ARRAYS`: ``obs (n, 39)``, ``actions (n,)``, ``confidences (n,)``,
        ``coarse_confidences (n,)``, ``risk (n, 9)``, ``doomed (n, 9)``, ``robots (n,)`` (robots in the world) and
        ``stage (n,)`` (index of the scenario config).
    """
    import torch as th

    from guider_envs import WORLD_PHYSICS

    if world not in WORLD_PHYSICS:
        raise ValueError(f"unknown world {world!r}; choose one of {sorted(WORLD_PHYSICS)}")
    if not scenarios:
        raise ValueError("collect_privileged_labels needs at least one scenario config")
    if n_states < 1 or n_worlds < 1:
        raise ValueError(f"n_states and n_worlds must be >= 1, got {n_states} and {n_worlds}")
    if not 0.0 <= veto_share <= 1.0 or not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"veto_share and epsilon must be in [0, 1], got {veto_share} and {epsilon}")
    teacher = teacher if teacher is not None else SimulatorTeacher()
    if isinstance(behaviour, str):
        from sb3_guider.iqn import IQN

        behaviour = IQN.load(behaviour, device="cpu")
    policy = getattr(behaviour, "policy", None)
    physics = WORLD_PHYSICS[world]
    rng = np.random.default_rng(seed)
    shares = np.diff(np.linspace(0, n_states, len(scenarios) + 1).round().astype(int))
    parts: dict[str, list[np.ndarray]] = {name: [] for name in LABEL_ARRAYS}
    bar: Any = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_states, desc="privileged labels", unit="state")
    for stage, (scenario, share) in enumerate(zip(scenarios, shares, strict=True)):
        env = BatchedWorld(n_worlds, scenario, physics, max_steps=max_steps, seed=np.random.SeedSequence([seed, stage]))
        obs = env.reset()
        vetoed = np.arange(n_worlds) < round(veto_share * n_worlds)  # (W,)
        last = np.full(env.active.shape, _KEEP, dtype=np.int64)
        taken = 0
        while taken < share:
            active = env.active.copy()
            labels = teacher.evaluate(env, last)
            w_idx, r_idx = np.nonzero(active)
            keep = min(len(w_idx), share - taken)
            for name, values in (
                ("obs", obs[w_idx, r_idx]),
                ("actions", labels.actions[w_idx, r_idx]),
                ("confidences", labels.confidences[w_idx, r_idx]),
                ("coarse_confidences", labels.coarse_confidences[w_idx, r_idx]),
                ("risk", labels.risk[w_idx, r_idx]),
                ("doomed", labels.doomed[w_idx, r_idx]),
                ("robots", np.full(len(w_idx), env.n_robots)),
                ("stage", np.full(len(w_idx), stage)),
            ):
                parts[name].append(np.asarray(values)[:keep])
            taken += keep
            if bar is not None:
                bar.update(keep)
            flat = obs[w_idx, r_idx].astype(np.float32)
            if veto_risk is None:
                probability, threshold = labels.doomed[w_idx, r_idx], 0.5  # (E, 9)
            else:
                probability = np.asarray(veto_risk.collision_probability(flat), dtype=np.float64)
                threshold = veto_threshold
            allowed = SafetyVeto.allowed_actions(probability, threshold)  # (E, 9), as the deployed veto
            if policy is not None:
                with th.no_grad():
                    q = policy.q_values(th.as_tensor(flat), deterministic=True, alpha=alpha).numpy()  # (E, 9)
                own = q.argmax(axis=1)
                safe = np.where(allowed, q, -np.inf).argmax(axis=1)
            else:
                own = np.asarray(behaviour.predict(flat, deterministic=True)[0], dtype=np.int64).reshape(-1)
                safe = np.where(allowed[np.arange(len(own)), own], own, labels.actions[w_idx, r_idx])
            chosen = np.where(vetoed[w_idx], safe, own)
            explore = rng.random(len(chosen)) < epsilon
            chosen = np.where(explore, rng.integers(0, 9, size=len(chosen)), chosen)
            actions = np.full(active.shape, _KEEP, dtype=np.int64)
            actions[w_idx, r_idx] = chosen
            last = actions
            obs = env.step(actions).observations
            done = np.flatnonzero(env.world_done())
            if done.size:
                env.reset_worlds(done)
                last[done] = _KEEP
                obs = env.observe()
    if bar is not None:
        bar.close()
    return {name: np.concatenate(values) for name, values in parts.items()}


class SimulatorRisk:
    """
    The simulator teacher's ``doomed`` flags of the world the harness binds (privileged; for measuring the ceiling).

    :param config: :class:`SimulatorTeacherConfig` keyword arguments.
    """

    def __init__(self, **config: Any) -> None:
        self.teacher = SimulatorTeacher(SimulatorTeacherConfig(**config))
        self.world: BatchedWorld | None = None

    def bind_world(self, world: BatchedWorld) -> None:
        """The one-world engine whose robots the observations belong to (in robot order)."""
        self.world = world

    def collision_probability(self, observation: np.ndarray) -> np.ndarray:
        """``(n_robots, 9)`` doomed flags of every robot of the bound world (rows in robot order)."""
        if self.world is None:
            raise RuntimeError("SimulatorRisk needs the world: the evaluation harness binds it (bind_world)")
        labels = self.teacher.evaluate(self.world)
        doomed = labels.doomed[0]
        if len(observation) != doomed.shape[0]:
            raise ValueError(
                f"SimulatorRisk got {len(observation)} observations for a world of {doomed.shape[0]} robots: "
                "it needs every robot's row in robot order (a stateful method)"
            )
        return doomed
