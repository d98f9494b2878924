"""Evaluation protocols: a list of conditions read from a YAML file and validated completely at load.

A protocol file looks like::

    name: maritime
    world: maritime            # or terrestrial
    rewards: paper             # optional reward preset (only the logged return depends on it)
    defaults:                  # optional, merged into every condition
      obstacles: 6
      vortices: 6
      min_start_goal: 40.0
      max_steps: 360
      trials: 100
    conditions:
      - robots: 3
        seeds: [2103000, 2104000]   # half-open range; trial i uses seed start + i
      - name: crowded          # optional, defaults to "robots=<n>"
        robots: 12
        seeds: [2112000, 2113000]

Everything that can be wrong is reported before any episode runs, with the file and condition named: unknown or
missing keys, wrong types, non-positive trials or step caps, seed ranges shorter than the trials or overlapping the
training/evolution seeds (:mod:`sb3_guider.evaluation.seeds`), and conditions the spawn rules cannot satisfy
(checked by generating the scenario of the first seed).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from guider_envs import (
    PhysicsConfig,
    RewardConfig,
    ScenarioConfig,
    ScenarioError,
    generate_scenario,
    resolve_world,
    reward_preset,
)
from sb3_guider.common.resources import check_keys, read_yaml_mapping, resolve_config
from sb3_guider.evaluation.seeds import reserved_overlap

_TOP_KEYS = {"name", "world", "rewards", "description", "defaults", "conditions"}
_CONDITION_KEYS = {"name", "robots", "obstacles", "vortices", "min_start_goal", "max_steps", "trials", "seeds"}
_REQUIRED_CONDITION_KEYS = _CONDITION_KEYS - {"name"}


@dataclass(frozen=True)
class Condition:
    """
    One evaluation condition: a scenario request, a step cap and the seeds of its trials.

    :param name: Identifier, unique in the protocol (used in tables and result keys).
    :param robots: Robots per world.
    :param obstacles: Static obstacles per world.
    :param vortices: Vortex cores per world (0 in a world without currents).
    :param min_start_goal: Minimum start-to-goal distance (m).
    :param max_steps: Step cap of an episode; robots still under way then are timeouts.
    :param trials: Episodes of the condition; trial ``i`` uses scenario seed ``seed_start + i``.
    :param seed_start: First seed of the condition's range.
    :param seed_stop: End (exclusive) of the condition's range; ``seed_stop - seed_start >= trials``.
    """

    name: str
    robots: int
    obstacles: int
    vortices: int
    min_start_goal: float
    max_steps: int
    trials: int
    seed_start: int
    seed_stop: int

    @property
    def seeds(self) -> range:
        """The scenario seeds of the trials, in trial order."""
        return range(self.seed_start, self.seed_start + self.trials)

    def scenario_config(self) -> ScenarioConfig:
        """The scenario request of this condition."""
        return ScenarioConfig(
            n_robots=self.robots,
            n_obstacles=self.obstacles,
            n_vortices=self.vortices,
            min_start_goal=float(self.min_start_goal),
        )

    def fingerprint(self) -> dict[str, Any]:
        """What determines this condition's episodes (everything except the trial count and the range end)."""
        return {
            "name": self.name,
            "robots": self.robots,
            "obstacles": self.obstacles,
            "vortices": self.vortices,
            "min_start_goal": float(self.min_start_goal),
            "max_steps": self.max_steps,
        }


@dataclass(frozen=True)
class Protocol:
    """
    A validated evaluation protocol.

    :param name: Protocol name (shown in reports).
    :param world: ``"maritime"`` or ``"terrestrial"``.
    :param conditions: The conditions, in file order.
    :param rewards: Reward preset name (only the logged return depends on it).
    :param source: File the protocol was read from, if any (for messages).
    """

    name: str
    world: str
    conditions: tuple[Condition, ...]
    rewards: str = "paper"
    source: str | None = None

    def configs(self, condition: Condition) -> tuple[ScenarioConfig, PhysicsConfig, RewardConfig]:
        """
        Scenario, physics and reward configs of one condition.

        :param condition: A condition of this protocol.
        """
        return resolve_world(self.world, condition.scenario_config(), rewards=self.rewards)

    def condition(self, name: str) -> Condition:
        """
        The condition called ``name``.

        :param name: Condition name.
        :raises KeyError: no such condition.
        """
        for condition in self.conditions:
            if condition.name == name:
                return condition
        raise KeyError(f"protocol {self.name!r} has no condition {name!r}; it has {[c.name for c in self.conditions]}")

    def with_trials(self, trials: int) -> Protocol:
        """
        The same protocol with ``trials`` trials per condition (the first seeds of each range), e.g. for a quick run.

        :param trials: Trials per condition (>= 1 and within every condition's seed range).
        """
        if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
            raise ValueError(f"trials must be a positive integer, got {trials!r}")
        changed = []
        for condition in self.conditions:
            if trials > condition.seed_stop - condition.seed_start:
                raise ValueError(
                    f"{self._where(condition.name)}: seed range [{condition.seed_start}, {condition.seed_stop}) "
                    f"has fewer than {trials} seeds"
                )
            changed.append(dataclasses.replace(condition, trials=trials))
        return dataclasses.replace(self, conditions=tuple(changed))

    def _where(self, condition: str) -> str:
        return f"{self.source or self.name}: condition {condition!r}"


def _fail(where: str, message: str) -> ValueError:
    return ValueError(f"{where}: {message}")


def _integer(where: str, key: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(where, f"{key} must be an integer, got {value!r}")
    if value < minimum:
        raise _fail(where, f"{key} must be >= {minimum}, got {value}")
    return value


def _condition(where: str, raw: Mapping[str, Any], defaults: Mapping[str, Any]) -> Condition:
    merged = {**defaults, **raw}
    missing = sorted(_REQUIRED_CONDITION_KEYS - set(merged))
    if missing:
        raise _fail(where, f"missing key(s) {missing} (give them in the condition or in 'defaults')")
    robots = _integer(where, "robots", merged["robots"], 1)
    trials = _integer(where, "trials", merged["trials"], 1)
    min_start_goal = merged["min_start_goal"]
    if isinstance(min_start_goal, bool) or not isinstance(min_start_goal, (int, float)) or min_start_goal < 0:
        raise _fail(where, f"min_start_goal must be a non-negative number, got {min_start_goal!r}")
    seeds = merged["seeds"]
    if not isinstance(seeds, (list, tuple)) or len(seeds) != 2:
        raise _fail(where, f"seeds must be a [start, stop] pair (half-open range), got {seeds!r}")
    start = _integer(where, "seeds[0]", seeds[0], 0)
    stop = _integer(where, "seeds[1]", seeds[1], 0)
    if stop - start < trials:
        raise _fail(where, f"seed range [{start}, {stop}) holds {max(stop - start, 0)} seeds, fewer than trials={trials}")
    clash = reserved_overlap(range(start, stop))
    if clash is not None:
        raise _fail(where, f"seed range [{start}, {stop}) overlaps the {clash} seeds (see sb3_guider.evaluation.seeds)")
    name = merged.get("name", f"robots={robots}")
    if not isinstance(name, str) or not name:
        raise _fail(where, f"name must be a non-empty string, got {name!r}")
    return Condition(
        name=name,
        robots=robots,
        obstacles=_integer(where, "obstacles", merged["obstacles"], 0),
        vortices=_integer(where, "vortices", merged["vortices"], 0),
        min_start_goal=float(min_start_goal),
        max_steps=_integer(where, "max_steps", merged["max_steps"], 1),
        trials=trials,
        seed_start=start,
        seed_stop=stop,
    )


def protocol_from_dict(data: Any, source: str = "<protocol>") -> Protocol:
    """
    Build and fully validate a protocol from its parsed YAML content.

    :param data: The mapping read from the file.
    :param source: Name used in error messages (the file path).
    :raises ValueError: anything invalid, naming ``source`` and the condition.
    """
    data = check_keys(source, data, _TOP_KEYS)
    world = data.get("world")
    if world not in ("maritime", "terrestrial"):
        raise _fail(source, f"world must be 'maritime' or 'terrestrial', got {world!r}")
    rewards = data.get("rewards", "paper")
    try:
        reward_preset(str(rewards))
    except ValueError as error:
        raise _fail(source, f"rewards: {error}") from error
    defaults = check_keys(f"{source}: defaults", data.get("defaults") or {}, _REQUIRED_CONDITION_KEYS)
    raw_conditions = data.get("conditions")
    if not isinstance(raw_conditions, list) or not raw_conditions:
        raise _fail(source, "conditions must be a non-empty list")
    conditions: list[Condition] = []
    for i, raw in enumerate(raw_conditions):
        label = raw.get("name", f"robots={raw.get('robots')}") if isinstance(raw, Mapping) else str(i)
        where = f"{source}: condition {i} ({label!r})"
        conditions.append(_condition(where, check_keys(where, raw, _CONDITION_KEYS), defaults))
    names = [c.name for c in conditions]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise _fail(source, f"condition names must be unique, repeated: {duplicates} (give each a 'name')")
    name = data.get("name", Path(source).stem)
    protocol = Protocol(name=str(name), world=world, conditions=tuple(conditions), rewards=str(rewards), source=source)
    for i, condition in enumerate(conditions):
        where = f"{source}: condition {i} ({condition.name!r})"
        try:
            scenario, physics, _ = protocol.configs(condition)
            # An impossible request (too many entities for the spawn rules, vortices without currents) fails on
            # every seed in practice; trying the first one catches it now instead of inside a worker.
            generate_scenario(scenario, physics, condition.seed_start)
        except (ValueError, ScenarioError) as error:
            raise _fail(where, f"impossible condition: {error}") from error
    return protocol


def load_protocol(path: str | os.PathLike[str], trials: int | None = None) -> Protocol:
    """
    Read and validate a protocol file.

    :param path: YAML file (e.g. ``zoo_configs/eval/maritime.yml``) or the name of a shipped one (``maritime``).
    :param trials: Optional override of every condition's trial count (uses the first seeds of each range).
    :raises ValueError: the file is invalid (the message names the file, the condition and the key).
    """
    path = resolve_config(os.fspath(path), "eval", "protocol file")
    protocol = protocol_from_dict(read_yaml_mapping(path, str(path)), source=str(path))
    return protocol if trials is None else protocol.with_trials(trials)
