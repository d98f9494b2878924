"""
Optuna studies of PGM-IQN's guidance settings: what ``guider tune`` runs (its ``--help`` describes the study, the
scaling out and the seeding); :func:`run_tune` with a :class:`TuneSettings` from Python.

Trials are handed out as tickets (WAITING trials claimed under a lock, :func:`claim_trial`) so that a study shared
by many processes ends with exactly its total, no trial lost and none run twice. Optuna's own mechanisms do not give
that. Measured with Optuna 5.1.0 (``python benchmarks/optuna_max_trials.py --repeats 30``: two processes start
together on a fresh study of 8 trials, objectives sleep up to 50 ms, 30 repetitions per storage and variant;
``docs/tune.md`` has the table):

- ``Study.optimize`` with ``MaxTrialsCallback(8)`` (it counts COMPLETE trials) ran 9 trials in 29 of 30 studies on
  SQLite (the default storage) and in 30 of 30 on the journal file: the process that sees 7 complete starts another
  while the other process still runs the 8th;
- counting RUNNING and WAITING trials too (``states=(COMPLETE, PRUNED, RUNNING, WAITING)``) still ran 9 in 14 of 30
  on SQLite, and on the journal file in 8 of 100 with sleeps of up to 10 ms (both processes count 7 trials at once,
  then both create one): a check, then a create, with nothing atomic between;
- ``Study.ask`` on enqueued trials (Optuna's queue, which the defaults trial and ``RetryHeartbeatStaleTrialCallback``'s
  retries use) gave one trial to both processes in 22 of 30 studies on SQLite (its ``WAITING -> RUNNING`` is a read
  then a write, and SQLite ignores the row lock), and creates a new trial whenever the queue is empty;
- heartbeats, which fail a killed process's trial so that ``RetryHeartbeatStaleTrialCallback`` (formerly
  ``RetryFailedTrialCallback``) retries it, exist for RDB storages only (``JournalStorage`` has none in 5.1.0), and
  only ``Study.optimize`` runs them.

So the tickets stay, and so does the check of a trial's recorded process after a kill (:func:`fail_dead_running`),
which works on every storage; both use Optuna's public API (``Study.ask`` under the claim lock, ``Study.tell`` for
FAIL), but for the parameters an enqueued trial was given (its ``fixed_params`` system attribute).
"""

from __future__ import annotations

import contextlib
import inspect
import json
import math
import os
import random
import socket
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import optuna
from optuna.distributions import BaseDistribution
from optuna.trial import FrozenTrial, TrialState

from guider_envs import WORLD_PHYSICS
from sb3_guider.common.resources import check_keys, read_yaml_mapping, resolve_config
from sb3_guider.common.stages import config_hash, file_digest
from sb3_guider.evaluation.seeds import TUNING_HELDOUT_SEEDS, TUNING_SEEDS
from sb3_guider.experiments.training import (
    RESERVED_KEYS,
    RUN_DEFAULTS,
    RUN_KEYS,
    SCHEDULE_KEYS,
    algorithm_class,
    build_model,
    curriculum_vec_env,
    load_preset,
    timesteps_for,
)

if TYPE_CHECKING:
    from optuna.storages import BaseStorage

    from sb3_guider.evaluation import EpisodeRecord, Protocol

#: Top-level keys of a tune preset.
PRESET_KEYS = frozenset(
    {
        "description",
        "env",
        "train_config",
        *RUN_KEYS,
        "n_trials",
        "objective",
        "scenario",
        "chunks",
        "trials_per_chunk",
        "heldout_trials",
        "top_k",
        "sampler",
        "pruner",
        "search_space",
    }
)
#: Keys of the deployment scenario (one condition: the trials' fitness scenario).
SCENARIO_KEYS = ("robots", "obstacles", "vortices", "min_start_goal", "max_steps")
SCENARIO_DEFAULTS: dict[str, Any] = {"robots": 12, "obstacles": 4, "min_start_goal": 40.0, "max_steps": 360}
#: TPESampler options a preset may set.
SAMPLER_KEYS = frozenset({"n_startup_trials", "n_ei_candidates", "multivariate", "group", "constant_liar"})
#: Pruners and their options (``type: none`` disables pruning).
PRUNER_KEYS: dict[str, frozenset[str]] = {
    "median": frozenset({"n_startup_trials", "n_warmup_steps", "interval_steps", "n_min_trials"}),
    "percentile": frozenset({"percentile", "n_startup_trials", "n_warmup_steps", "interval_steps", "n_min_trials"}),
    "threshold": frozenset({"lower", "upper", "n_warmup_steps", "interval_steps"}),
    "none": frozenset(),
}
#: Objectives: name -> direction. ``fitness`` is Eq. 5.
OBJECTIVES = {"fitness": "maximize", "tsr": "maximize", "isr": "maximize", "cr": "minimize"}
#: Keys of one search-space entry.
PARAM_KEYS = frozenset({"low", "high", "log", "step", "choices"})
#: Valid values of the guidance arguments (a search range must stay inside them): (low, high, low is open).
GUIDANCE_LIMITS: dict[str, tuple[float, float, bool]] = {
    "percentile": (0.0, 100.0, False),
    "lam_start": (0.0, 1.0, False),
    "lam_end": (0.0, 1.0, False),
    "lam_end_fraction": (0.0, 1.0, True),
    "tau_fine": (0.0, 1.0, False),
    "tau_coarse": (0.0, 1.0, False),
    "window": (1, math.inf, False),
    "min_history": (1, math.inf, False),
}
#: Float-valued guidance arguments whose constructor default is ``None`` (the PGM's own thresholds).
PGM_THRESHOLDS = ("tau_fine", "tau_coarse")
#: Study user attribute holding the study's configuration (a process with another one is refused).
CONFIG_ATTR = "guider_tune"
#: Seconds a process waits for the set-up lock of a study before giving up.
LOCK_TIMEOUT = 300.0


# ---------------------------------------------------------------------- presets


def guidance_defaults() -> dict[str, Any]:
    """The keyword arguments of :class:`~sb3_guider.guidance.PGMGuidance` with their defaults (but ``pgm``, ``verbose``)."""
    from sb3_guider.guidance import PGMGuidance

    parameters = inspect.signature(PGMGuidance.__init__).parameters
    return {k: p.default for k, p in parameters.items() if k not in ("self", "pgm", "verbose")}


def algorithm_defaults(algo: str = "iqn") -> dict[str, Any]:
    """The constructor arguments of the algorithm a search space may contain, with their defaults."""
    parameters = inspect.signature(algorithm_class(algo).__init__).parameters
    return {k: p.default for k, p in parameters.items() if k not in ("self", *RESERVED_KEYS)}


@dataclass(frozen=True)
class ParamSpec:
    """
    One dimension of the search space.

    :param name: A :class:`~sb3_guider.guidance.PGMGuidance` argument (``percentile``, ``tau_fine``...) or an IQN
        constructor argument.
    :param kind: ``"float"``, ``"int"`` or ``"categorical"``.
    :param low: Lower bound (numbers).
    :param high: Upper bound (numbers).
    :param log: Sample on a log scale.
    :param step: Discretisation step (``None``: continuous for floats, 1 for ints).
    :param choices: The values of a categorical dimension.
    """

    name: str
    kind: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: tuple[Any, ...] = ()

    def distribution(self) -> BaseDistribution:
        """The Optuna distribution (raises ``ValueError`` for an invalid range, e.g. ``log`` with ``low <= 0``)."""
        from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

        if self.kind == "categorical":
            return CategoricalDistribution(self.choices)
        assert self.low is not None
        assert self.high is not None
        if self.kind == "int":
            return IntDistribution(int(self.low), int(self.high), log=self.log, step=int(self.step or 1))
        return FloatDistribution(float(self.low), float(self.high), log=self.log, step=self.step)

    def suggest(self, trial: optuna.Trial) -> Any:
        """Sample (or, for an enqueued trial, read) the value of this dimension."""
        if self.kind == "categorical":
            return trial.suggest_categorical(self.name, self.choices)
        assert self.low is not None
        assert self.high is not None
        if self.kind == "int":
            return trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log, step=int(self.step or 1))
        return trial.suggest_float(self.name, float(self.low), float(self.high), log=self.log, step=self.step)

    def contains(self, value: Any) -> bool:
        """Whether ``value`` is a point of this dimension (the defaults must be one)."""
        if self.kind == "categorical":
            return value in self.choices
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        assert self.low is not None
        assert self.high is not None
        return bool(self.low <= value <= self.high)

    def to_dict(self) -> dict[str, Any]:
        """JSON form (part of the study's fingerprint)."""
        if self.kind == "categorical":
            return {"choices": list(self.choices)}
        return {"kind": self.kind, "low": self.low, "high": self.high, "log": self.log, "step": self.step}


@dataclass(frozen=True)
class TunePreset:
    """
    A validated tune preset (``zoo_configs/tune/*.yml``).

    :param name: The file's stem (the default study name).
    :param source: The file.
    :param env: ``"maritime"`` or ``"terrestrial"``.
    :param n_timesteps: Training budget of a trial (slot steps).
    :param n_slots: VecEnv slots.
    :param stage_steps: Joint world steps per curriculum stage.
    :param hyperparameters: IQN constructor arguments (from ``train_config``).
    :param n_trials: The study's total number of trials (``--total-trials`` overrides it), or ``None``.
    :param objective: A key of :data:`OBJECTIVES`.
    :param scenario: The deployment scenario (:data:`SCENARIO_KEYS`).
    :param chunks: Evaluation chunks of a trial (one report to the pruner after each).
    :param trials_per_chunk: Episodes per chunk.
    :param heldout_trials: Episodes of the held-out re-check.
    :param top_k: Complete trials re-checked.
    :param sampler: TPESampler keyword arguments.
    :param pruner: ``{"type": ..., **options}``.
    :param search_space: The dimensions, in file order.
    """

    name: str
    source: str
    env: str
    n_timesteps: int
    n_slots: int
    stage_steps: int
    hyperparameters: dict[str, Any]
    n_trials: int | None
    objective: str
    scenario: dict[str, Any]
    chunks: int
    trials_per_chunk: int
    heldout_trials: int
    top_k: int
    sampler: dict[str, Any] = field(default_factory=dict)
    pruner: dict[str, Any] = field(default_factory=lambda: {"type": "median"})
    search_space: tuple[ParamSpec, ...] = ()

    @property
    def direction(self) -> str:
        """``"maximize"`` or ``"minimize"``."""
        return OBJECTIVES[self.objective]

    def fingerprint(self) -> dict[str, Any]:
        """What determines the trials' values: everything but the trial count and the re-check settings."""
        return {
            "env": self.env,
            "n_timesteps": self.n_timesteps,
            "n_slots": self.n_slots,
            "stage_steps": self.stage_steps,
            "hyperparameters": {k: list(v) if isinstance(v, tuple) else v for k, v in self.hyperparameters.items()},
            "objective": self.objective,
            "scenario": self.scenario,
            "chunks": self.chunks,
            "trials_per_chunk": self.trials_per_chunk,
            "sampler": self.sampler,
            "pruner": self.pruner,
            "search_space": {p.name: p.to_dict() for p in self.search_space},
        }

    def protocol(self, heldout: bool = False) -> Protocol:
        """
        The deployment scenarios: ``chunks x trials_per_chunk`` tuning seeds, or ``heldout_trials`` held-out seeds.

        Built directly rather than with ``protocol_from_dict``, which refuses the tuning seeds for test protocols.

        :param heldout: The held-out re-check's scenarios instead of the tuning ones.
        """
        from sb3_guider.evaluation import Condition, Protocol

        seeds = TUNING_HELDOUT_SEEDS if heldout else TUNING_SEEDS
        trials = self.heldout_trials if heldout else self.chunks * self.trials_per_chunk
        condition = Condition(
            name="heldout" if heldout else "tuning",
            trials=trials,
            seed_start=seeds.start,
            seed_stop=seeds.start + trials,
            **self.scenario,
        )
        return Protocol(name=f"tune-{self.env}-{condition.name}", world=self.env, conditions=(condition,))


def _fail(where: str, message: str) -> ValueError:
    return ValueError(f"{where}: {message}")


def _positive_int(where: str, key: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _fail(where, f"{key} must be an integer >= {minimum}, got {value!r}")
    return value


def _number(where: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(where, f"{key} must be a number, got {value!r} (YAML needs '1.0e-4', not '1e-4')")
    return float(value)


def _param_spec(where: str, name: str, raw: Any, default: Any) -> ParamSpec:
    where = f"{where}: search_space.{name}"
    raw = check_keys(where, raw, PARAM_KEYS)
    if "choices" in raw:
        if set(raw) != {"choices"} or not isinstance(raw["choices"], list) or not raw["choices"]:
            raise _fail(where, "a categorical dimension is {choices: [a, b, ...]} and nothing else")
        spec = ParamSpec(name, "categorical", choices=tuple(raw["choices"]))
    else:
        if "low" not in raw or "high" not in raw:
            raise _fail(where, "give low and high (or choices)")
        low, high = _number(where, "low", raw["low"]), _number(where, "high", raw["high"])
        # the default's type decides int vs float: percentile 75..97 written as integers is still a float
        is_int = isinstance(default, int) and not isinstance(default, bool) and name not in PGM_THRESHOLDS
        if is_int and not (float(raw["low"]).is_integer() and float(raw["high"]).is_integer()):
            raise _fail(where, f"{name} is an integer: low and high must be integers")
        log = raw.get("log", False)
        if not isinstance(log, bool):
            raise _fail(where, f"log must be true or false, got {log!r}")
        step = None if raw.get("step") is None else _number(where, "step", raw["step"])
        spec = ParamSpec(name, "int" if is_int else "float", int(low) if is_int else low, int(high) if is_int else high,
                         log, step)  # fmt: skip
    try:
        spec.distribution()
    except ValueError as error:
        raise _fail(where, str(error)) from error
    limits = GUIDANCE_LIMITS.get(name)
    if limits is not None:
        lo, hi, open_low = limits
        points = spec.choices if spec.kind == "categorical" else (spec.low, spec.high)
        for point in points:
            if (
                isinstance(point, bool)
                or not isinstance(point, (int, float))
                or not ((lo < point if open_low else lo <= point) and point <= hi)
            ):
                raise _fail(where, f"{point!r} is not a valid {name} (must lie in {'(' if open_low else '['}{lo}, {hi}])")
    if name == "mode" and not set(spec.choices) <= {"sign_safe", "literal"}:
        raise _fail(where, "mode choices must be 'sign_safe' and/or 'literal'")
    return spec


def _run_settings(where: str, file: Path, data: dict[str, Any]) -> tuple[dict[str, int], dict[str, Any]]:
    """The run keys (tune preset over ``train_config`` over the defaults) and the IQN hyperparameters."""
    run: dict[str, Any] = {}
    hyper: dict[str, Any] = {}
    if data.get("train_config") is not None:
        if not isinstance(data["train_config"], str):
            raise _fail(where, f"train_config must be a path, got {data['train_config']!r}")
        train_path = (file.parent / data["train_config"]).resolve()
        if not train_path.is_file():
            raise _fail(where, f"train_config: no file {str(train_path)!r} (paths are relative to the tune preset)")
        run, hyper = load_preset(train_path, "iqn")
        schedule = sorted(set(run) & set(SCHEDULE_KEYS))
        if schedule:
            keys = ", ".join(schedule)
            raise _fail(where, f"train_config {train_path.name}: {keys} is not supported by tune (the paper curriculum only)")
    settings = {**RUN_DEFAULTS, **run}
    for key in RUN_KEYS:
        if key in data:
            settings[key] = _positive_int(where, key, data[key])
    if "n_timesteps" not in settings:
        raise _fail(where, "give n_timesteps (slot steps per trial) here or in train_config")
    return settings, hyper


def _scenario(where: str, env: str, raw: Any) -> dict[str, Any]:
    where = f"{where}: scenario"
    scenario = {**SCENARIO_DEFAULTS, "vortices": 6 if env == "maritime" else 0, **check_keys(where, raw, SCENARIO_KEYS)}
    for key in ("robots", "max_steps"):
        _positive_int(where, key, scenario[key])
    for key in ("obstacles", "vortices"):
        _positive_int(where, key, scenario[key], minimum=0)
    scenario["min_start_goal"] = _number(where, "min_start_goal", scenario["min_start_goal"])
    if env == "terrestrial" and scenario["vortices"] != 0:
        raise _fail(where, "vortices must be 0 in the terrestrial world (no currents)")
    return scenario


def _counts(where: str, data: dict[str, Any]) -> dict[str, int]:
    counts = {
        key: _positive_int(where, key, data.get(key, default))
        for key, default in (("chunks", 5), ("trials_per_chunk", 10), ("heldout_trials", 50), ("top_k", 3))
    }
    if counts["chunks"] * counts["trials_per_chunk"] > len(TUNING_SEEDS):
        raise _fail(where, f"chunks x trials_per_chunk exceeds the {len(TUNING_SEEDS):,} tuning seeds")
    if counts["heldout_trials"] > len(TUNING_HELDOUT_SEEDS):
        raise _fail(where, f"heldout_trials exceeds the {len(TUNING_HELDOUT_SEEDS):,} held-out seeds")
    return counts


def _pruner(where: str, raw: Any) -> dict[str, Any]:
    pruner = dict(check_keys(f"{where}: pruner", raw))
    kind = pruner.pop("type", "median")
    if kind not in PRUNER_KEYS:
        raise _fail(where, f"pruner.type must be one of {sorted(PRUNER_KEYS)}, got {kind!r}")
    check_keys(f"{where}: pruner ({kind})", pruner, PRUNER_KEYS[kind])
    try:
        make_pruner({"type": kind, **pruner})  # bad values (a percentile of 120) fail now
    except ValueError as error:
        raise _fail(where, str(error)) from error
    return {"type": kind, **pruner}


def _search_space(where: str, raw: Any, hyper: dict[str, Any]) -> tuple[ParamSpec, ...]:
    space_raw = check_keys(f"{where}: search_space", raw)
    if not space_raw:
        raise _fail(where, "search_space is empty: name at least one parameter, e.g. percentile: {low: 75.0, high: 97.0}")
    guidance, algorithm = guidance_defaults(), algorithm_defaults()
    specs = []
    for name, entry in space_raw.items():
        if name not in guidance and name not in algorithm:
            raise _fail(where, f"search_space: unknown parameter {name!r}; allowed: {sorted(set(guidance) | set(algorithm))}")
        default = guidance[name] if name in guidance else hyper.get(name, algorithm[name])
        specs.append(_param_spec(where, name, entry, default))
    return tuple(specs)


def load_tune_preset(path: str | os.PathLike[str]) -> TunePreset:
    """
    Read and check a tune preset; every error names the file and the key.

    :param path: The YAML file, or the name of a shipped one (``quick``, ``maritime``).
    """
    file = resolve_config(os.fspath(path), "tune", "--config")
    where = f"--config {file}"
    data = check_keys(where, read_yaml_mapping(file, where), PRESET_KEYS)
    env = data.get("env", "maritime")
    if env not in ("maritime", "terrestrial"):
        raise _fail(where, f"env must be maritime or terrestrial, got {env!r}")
    settings, hyper = _run_settings(where, file, data)
    n_trials = data.get("n_trials")
    if n_trials is not None:
        n_trials = _positive_int(where, "n_trials", n_trials)
    objective = data.get("objective", "fitness")
    if objective not in OBJECTIVES:
        raise _fail(where, f"objective must be one of {sorted(OBJECTIVES)}, got {objective!r}")
    preset = TunePreset(
        name=file.stem,
        source=str(file),
        env=env,
        n_timesteps=settings["n_timesteps"],
        n_slots=settings["n_slots"],
        stage_steps=settings["stage_steps"],
        hyperparameters=hyper,
        n_trials=n_trials,
        objective=objective,
        scenario=_scenario(where, env, data.get("scenario", {})),
        sampler=dict(check_keys(f"{where}: sampler", data.get("sampler", {}), SAMPLER_KEYS)),
        pruner=_pruner(where, data.get("pruner", {"type": "median"})),
        search_space=_search_space(where, data.get("search_space", {}), hyper),
        **_counts(where, data),
    )
    _check_guidance_pair(where, preset)
    _check_scenario(where, preset)
    return preset


def _check_guidance_pair(where: str, preset: TunePreset) -> None:
    """``min_history <= window`` must hold for every sampled pair (UncertaintyTrigger refuses it otherwise)."""
    defaults = guidance_defaults()
    space = {p.name: p for p in preset.search_space}

    def extreme(name: str, pick: Any) -> Any:
        spec = space.get(name)
        if spec is None:
            return defaults[name]
        return pick(spec.choices) if spec.kind == "categorical" else pick((spec.low, spec.high))

    min_history, window = extreme("min_history", max), extreme("window", min)
    if min_history is not None and window is not None and min_history > window:
        raise _fail(where, f"search_space: min_history can reach {min_history} but window can be as small as {window}")


def _check_scenario(where: str, preset: TunePreset) -> None:
    """The deployment scenario must be one the spawn rules can satisfy (checked on the first seed of each range)."""
    from guider_envs import ScenarioError, generate_scenario, resolve_world

    for heldout in (False, True):
        protocol = preset.protocol(heldout)
        condition = protocol.conditions[0]
        scenario, physics, _ = resolve_world(preset.env, condition.scenario_config())
        try:
            generate_scenario(scenario, physics, condition.seed_start)
        except ScenarioError as error:
            raise _fail(where, f"the scenario cannot be generated: {error}") from error


def default_params(preset: TunePreset, pgm_config: Any) -> dict[str, Any]:
    """
    The current defaults of the searched parameters: the first trial of every study.

    Guidance arguments take :class:`~sb3_guider.guidance.PGMGuidance`'s defaults (the thresholds ``tau_f``/``tau_c``:
    the PGM's own config, which PGMGuidance uses when given none); IQN arguments the ``train_config`` value, else
    the constructor's default.

    :param preset: The preset.
    :param pgm_config: The PGM's :class:`~sb3_guider.guidance.PGMConfig`.
    :raises ValueError: a default lies outside its search range.
    """
    guidance, algorithm = guidance_defaults(), algorithm_defaults()
    params = {}
    for spec in preset.search_space:
        if spec.name in PGM_THRESHOLDS:
            value = getattr(pgm_config, spec.name)
        elif spec.name in guidance:
            value = guidance[spec.name]
        else:
            value = preset.hyperparameters.get(spec.name, algorithm[spec.name])
        if not spec.contains(value):
            raise ValueError(
                f"--config {preset.source}: the default {spec.name}={value!r} (the first trial) lies outside its search "
                f"range {spec.to_dict()}; widen the range"
            )
        params[spec.name] = float(value) if spec.kind == "float" else value
    return params


# ---------------------------------------------------------------------- storage


def _display_url(url: str) -> str:
    """The URL without its password (for messages and files)."""
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return url.split("@")[-1] if "@" in url else url


def open_storage(url: str | None, out: Path, retries: int = 10) -> tuple[BaseStorage, str]:
    """
    Open (and create if needed) the study's storage.

    :param url: ``None`` (``sqlite:///OUT/study.db``), a path ending in ``.log``/``.journal`` (Optuna's journal
        file), or an RDB URL (``sqlite:///...``, ``postgresql://...``, ``mysql://...``).
    :param out: The study folder.
    :param retries: Attempts at opening an RDB: processes that create its tables at the same moment can collide
        (a duplicate schema-version row, a locked SQLite file), and the loser simply retries.
    :return: ``(storage, description without password)``.
    """
    if url is None:
        out.mkdir(parents=True, exist_ok=True)
        url = f"sqlite:///{out / 'study.db'}"
    if "://" not in url:
        if not url.endswith((".log", ".journal")):
            raise ValueError(
                f"--storage {url!r} is neither a URL (sqlite:///PATH, postgresql://USER:PASS@HOST/DB) nor a journal file "
                "(a path ending in .log or .journal)"
            )
        path = Path(url)
        path.parent.mkdir(parents=True, exist_ok=True)
        from optuna.storages.journal import JournalFileBackend

        return optuna.storages.JournalStorage(JournalFileBackend(str(path))), f"journal file {path}"

    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, SQLAlchemyError

    shown = _display_url(url)
    try:
        parsed = make_url(url)
    except ArgumentError as error:
        raise ValueError(f"--storage {shown!r} is not a valid database URL: {error}") from error
    engine_kwargs: dict[str, Any] = {}
    if parsed.get_backend_name() == "sqlite":
        if parsed.database in (None, "", ":memory:"):
            raise ValueError(f"--storage {shown!r}: an in-memory SQLite database cannot be shared; give sqlite:///PATH")
        Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
        # SQLite serialises writers with a file lock: wait for it rather than fail with "database is locked"
        engine_kwargs = {"connect_args": {"timeout": 60}}
    for attempt in range(retries):
        try:
            return optuna.storages.RDBStorage(url, engine_kwargs=engine_kwargs), shown
        except ImportError as error:
            raise ValueError(
                f"--storage {shown!r}: the database driver is not installed ({error.__cause__}){_driver_hint(url)}"
            ) from error
        except ArgumentError as error:  # an unknown dialect or driver name
            raise ValueError(f"--storage {shown!r} is not a usable database URL: {error}") from error
        except SQLAlchemyError as error:
            permanent = ("could not translate host name", "Connection refused", "password authentication failed")
            if attempt == retries - 1 or any(text in str(error) for text in permanent):
                raise ValueError(f"--storage {shown!r}: cannot open the database: {error}") from error
            time.sleep(0.2 + random.random())
    raise AssertionError("unreachable")


def _driver_hint(url: str) -> str:
    """How to install the driver of a PostgreSQL URL (SQLAlchemy 2.1 reads ``postgresql://`` as psycopg 3)."""
    from sqlalchemy.engine import make_url

    packages = {"psycopg": "'psycopg[binary]'", "psycopg2": "psycopg2-binary"}
    try:
        driver = make_url(url).get_dialect().driver
    except Exception:
        return ""
    return f"; pip install {packages[driver]}" if driver in packages else ""


@contextlib.contextmanager
def study_lock(storage: BaseStorage, name: str, timeout: float = LOCK_TIMEOUT) -> Iterator[None]:
    """
    A lock shared by every process on ``storage``: holding it is owning a study called ``name``.

    Creating a study of a taken name fails atomically in every Optuna storage (RDB, journal), so that creation is
    the acquire and the study's deletion the release; the lock study exists only while a process sets a study up.

    :param storage: The storage.
    :param name: The lock study's name.
    :param timeout: Seconds to wait for another holder.
    """
    from optuna.exceptions import DuplicatedStudyError
    from optuna.study import StudyDirection

    deadline = time.monotonic() + timeout
    while True:
        try:
            lock_id = storage.create_new_study([StudyDirection.MINIMIZE], name)
            break
        except DuplicatedStudyError:
            if time.monotonic() > deadline:
                raise ValueError(
                    f"the set-up lock {name!r} has been held for over {timeout:.0f} s; if no other guider tune is starting, "
                    f"a crashed one left it: optuna delete-study --storage URL --study-name {name!r}"
                ) from None
            time.sleep(0.05 + 0.1 * random.random())
    try:
        yield
    finally:
        storage.delete_study(lock_id)


class TrialSeededSampler(optuna.samplers.BaseSampler):
    """
    A TPE sampler re-seeded for every trial from ``(seed, trial number)``.

    A plain ``TPESampler(seed=s)`` in several processes proposes the same random start-up points in each of them
    (the trials just get different numbers); seeding per trial makes a trial's draws depend on its number only, so
    they differ between trials and are the same whichever process runs the trial. Everything else is TPE's: it
    reads the history from the storage at every draw.

    :param seed: The study seed.
    :param kwargs: ``TPESampler`` keyword arguments.
    """

    def __init__(self, seed: int, **kwargs: Any) -> None:
        self.seed, self.kwargs = seed, kwargs
        self._sampler = self._make(0)

    def _make(self, number: int) -> optuna.samplers.TPESampler:
        state = np.random.SeedSequence([self.seed, number]).generate_state(1)[0]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # multivariate / group
            return optuna.samplers.TPESampler(seed=int(state), **self.kwargs)

    def before_trial(self, study: optuna.Study, trial: FrozenTrial) -> None:
        """Start the trial with a TPE sampler of its own seed."""
        self._sampler = self._make(trial.number)
        self._sampler.before_trial(study, trial)

    def infer_relative_search_space(self, study: optuna.Study, trial: FrozenTrial) -> dict[str, BaseDistribution]:
        """TPE's."""
        return self._sampler.infer_relative_search_space(study, trial)

    def sample_relative(
        self, study: optuna.Study, trial: FrozenTrial, search_space: dict[str, BaseDistribution]
    ) -> dict[str, Any]:
        """TPE's."""
        return self._sampler.sample_relative(study, trial, search_space)

    def sample_independent(
        self, study: optuna.Study, trial: FrozenTrial, param_name: str, param_distribution: BaseDistribution
    ) -> Any:
        """TPE's."""
        return self._sampler.sample_independent(study, trial, param_name, param_distribution)

    def after_trial(self, study: optuna.Study, trial: FrozenTrial, state: TrialState, values: Sequence[float] | None) -> None:
        """TPE's."""
        self._sampler.after_trial(study, trial, state, values)


def make_pruner(options: dict[str, Any]) -> optuna.pruners.BasePruner:
    """The preset's pruner (``{"type": "median" | "percentile" | "threshold" | "none", **options}``)."""
    kwargs = {k: v for k, v in options.items() if k != "type"}
    kind = options.get("type", "median")
    if kind == "none":
        return optuna.pruners.NopPruner()
    cls = {
        "median": optuna.pruners.MedianPruner,
        "percentile": optuna.pruners.PercentilePruner,
        "threshold": optuna.pruners.ThresholdPruner,
    }[kind]
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as error:
        raise ValueError(f"pruner {options}: {error}") from error


# ---------------------------------------------------------------------- scoring


def score_episodes(episodes: Sequence[EpisodeRecord], max_steps: int, decision_period: float) -> dict[str, float]:
    """
    Eq. 5 and its terms over a pool of episodes.

    :param episodes: The pool.
    :param max_steps: The step cap: when no robot arrives, ACT is taken as the cap's duration (the worst case), as
        the evolution's deployment fitness does, so a trial is not rewarded for it.
    :param decision_period: Seconds per decision of the world (:attr:`~guider_envs.PhysicsConfig.decision_period`).
    :return: ``fitness``, ``tsr``, ``isr``, ``cr``, ``act`` and ``episodes``.
    """
    from sb3_guider.evaluation import condition_metrics
    from sb3_guider.evaluation.metrics import paper_fitness

    metrics = condition_metrics(episodes)
    act = metrics["act"] if math.isfinite(metrics["act"]) else max_steps * decision_period
    return {
        "fitness": paper_fitness(metrics["tsr"], metrics["cr"], act),
        "tsr": metrics["tsr"],
        "isr": metrics["isr"],
        "cr": metrics["cr"],
        "act": act,
        "episodes": metrics["episodes"],
    }


# ---------------------------------------------------------------------- the study


@dataclass
class TuneContext:
    """
    Everything a trial needs.

    :param preset: The preset.
    :param out: The study folder.
    :param pgm: The PGM file.
    :param seed: Study seed.
    :param device: Torch device.
    :param verbose: Verbosity.
    """

    preset: TunePreset
    out: Path
    pgm: Path
    seed: int
    device: str = "cpu"
    verbose: int = 0

    def model_path(self, number: int) -> Path:
        """Where trial ``number`` saves its model."""
        return self.out / "trials" / f"{number:04d}" / "model.zip"


def train_trial(ctx: TuneContext, params: dict[str, Any], folder: Path) -> Path:
    """
    Train PGM-IQN with one trial's parameters on the curriculum (as ``guider train --guidance``).

    :param ctx: The study.
    :param params: Sampled parameters (guidance and IQN arguments).
    :param folder: The trial's folder (``model.zip``, ``curve.csv``).
    :return: The saved model.
    """
    from sb3_guider.common.callbacks import LearningCurveCallback, TrainingProgressCallback
    from sb3_guider.guidance import PGMGuidance

    preset = ctx.preset
    guidance_keys = guidance_defaults()
    guidance = {k: v for k, v in params.items() if k in guidance_keys}
    hyper = {**preset.hyperparameters, **{k: v for k, v in params.items() if k not in guidance_keys}}
    venv = curriculum_vec_env(preset.env, preset.n_slots, preset.stage_steps, ctx.seed)
    model = build_model("iqn", venv, hyper, ctx.seed, ctx.device, ctx.verbose)
    curve_every = max(preset.n_timesteps // preset.n_slots // 100, 1)  # about 100 rows per learning curve
    callbacks = [
        PGMGuidance(ctx.pgm, verbose=ctx.verbose, **guidance),
        LearningCurveCallback(folder / "curve.csv", curve_every),
        TrainingProgressCallback(desc=f"trial {folder.name}"),  # a bar on stderr: a trial trains for minutes
    ]
    model.learn(preset.n_timesteps, callback=callbacks, tb_log_name="PGM-IQN")
    path = folder / "model.zip"
    model.save(path)
    venv.close()
    return path


def objective(trial: optuna.Trial, ctx: TuneContext) -> float:
    """
    One trial: sample, train, deploy chunk by chunk with a report after each.

    :param trial: The claimed trial.
    :param ctx: The study.
    :raises optuna.TrialPruned: the pruner stopped it (its model and metrics so far are kept).
    """
    from sb3_guider.evaluation import MethodSpec, run_unit, work_units

    preset = ctx.preset
    params = {spec.name: spec.suggest(trial) for spec in preset.search_space}
    model_path = ctx.model_path(trial.number)
    trial.set_user_attr("model", str(model_path.relative_to(ctx.out)))
    trial.set_user_attr(WORKER_ATTR, this_worker())  # (claim_trial set it already; a trial claimed by hand too)
    print(f"[tune] trial {trial.number}: {json.dumps(params)}", flush=True)
    train_trial(ctx, params, model_path.parent)

    spec = MethodSpec("iqn", {"checkpoint": str(model_path), "device": ctx.device}, label=f"trial {trial.number}")
    episodes: list[EpisodeRecord] = []
    scores: dict[str, float] = {}
    for step, unit in enumerate(work_units([spec], preset.protocol(), chunk_size=preset.trials_per_chunk)):
        episodes += run_unit(unit)
        scores = score_episodes(episodes, preset.scenario["max_steps"], WORLD_PHYSICS[preset.env].decision_period)
        trial.report(scores[preset.objective], step)
        print(f"[tune] trial {trial.number} chunk {step + 1}/{preset.chunks}: {_format_scores(scores)}", flush=True)
        if trial.should_prune():
            trial.set_user_attr("tuning", scores)
            raise optuna.TrialPruned(f"pruned after chunk {step + 1} ({preset.objective}={scores[preset.objective]:.4f})")
    trial.set_user_attr("tuning", scores)
    return scores[preset.objective]


def _format_scores(scores: dict[str, float]) -> str:
    return " ".join(f"{k}={v:.3f}" for k, v in scores.items() if k != "episodes")


def claim_trial(study: optuna.Study, storage: BaseStorage) -> optuna.Trial | None:
    """
    Atomically take a WAITING trial (a ticket) of the study, or ``None`` when none is left.

    ``Study.ask`` takes the first WAITING trial, but creates a new trial when it finds none (overshooting the total
    when several processes race for the last ticket), and its ``WAITING -> RUNNING`` transition is a read then a
    write that SQLite does not lock (it ignores the row lock Optuna asks for), so two processes can both take one
    ticket (seen: two runs of one trial number writing one model file; measured by
    ``benchmarks/optuna_max_trials.py``). So ``ask`` is called only under a :func:`study_lock` and only when a WAITING
    trial is there: no other claimer can take it meanwhile.

    :param study: The study.
    :param storage: The storage the study is on (the lock lives there).
    """
    with study_lock(storage, f"{study.study_name}.guider-claim-lock"):
        waiting = {t.number for t in study.get_trials(deepcopy=False, states=(TrialState.WAITING,))}
        if not waiting:
            return None
        trial = study.ask()
        if trial.number not in waiting:  # a process outside the lock (not guider tune) took the tickets meanwhile
            study.tell(trial, state=TrialState.FAIL)  # a failed trial does not count towards the total
            return None
        # whose it is, at once: a later run can then tell a trial of a killed process from a live one
        trial.set_user_attr(WORKER_ATTR, this_worker())
        trial.set_user_attr(WORKER_START_ATTR, _process_start(os.getpid()))
        trial.set_user_attr(WORKER_PIDNS_ATTR, _pid_namespace())
        return trial


def run_trial(study: optuna.Study, trial: optuna.Trial, ctx: TuneContext) -> str:
    """
    Run a claimed trial and tell the study its outcome.

    :return: The final state's name (``COMPLETE``, ``PRUNED``); a failure is told as ``FAIL`` and re-raised.
    """

    try:
        value = objective(trial, ctx)
    except optuna.TrialPruned as pruned:
        study.tell(trial, state=TrialState.PRUNED)
        print(f"[tune] trial {trial.number} {pruned}", flush=True)
        return "PRUNED"
    except BaseException:
        # told FAIL, so it does not stay RUNNING; the next run of the command issues a ticket in its place
        study.tell(trial, state=TrialState.FAIL)
        raise
    study.tell(trial, value)
    print(f"[tune] trial {trial.number} complete: {ctx.preset.objective}={value:.4f}", flush=True)
    return "COMPLETE"


def issue_tickets(study: optuna.Study, total: int, defaults: dict[str, Any]) -> int:
    """
    Top the study up to ``total`` trials that are not failed: the defaults first in a new study, then blank tickets.

    Call it under :func:`study_lock`: two processes topping up at once would both add the missing tickets.

    :param study: The study.
    :param total: Trials the study must end with (failed ones do not count, so a rerun replaces them).
    :param defaults: Parameters of the first trial.
    :return: Tickets issued now.
    """

    trials = study.get_trials(deepcopy=False)
    issued = 0
    if not trials:
        study.enqueue_trial(defaults, user_attrs={"defaults": True})
        issued = 1
    alive = sum(t.state != TrialState.FAIL for t in trials) + issued
    for _ in range(total - alive):
        study.enqueue_trial({})  # TPE samples every parameter when the trial starts
        issued += 1
    return issued


#: User attributes of a claimed trial: ``host:pid`` of the process that runs it, that process's start time and its pid
#: namespace (containers sharing a host name and a storage have pids of their own).
WORKER_ATTR, WORKER_START_ATTR, WORKER_PIDNS_ATTR = "worker", "worker_start", "worker_pidns"


def _pid_namespace() -> str | None:
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return None


def this_worker() -> str:
    """``host:pid`` of this process."""
    return f"{socket.gethostname()}:{os.getpid()}"


def _process_start(pid: int) -> str | None:
    """The start time of process ``pid`` (``/proc``; ``None`` elsewhere or when it is gone): tells a reused pid."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]  # field 22, after the name
    except (OSError, IndexError):
        return None


def worker_alive(worker: str | None, start: str | None = None) -> bool | None:
    """
    Whether the process ``worker`` (``host:pid``) still runs: ``None`` when this process cannot tell (another host,
    no record).
    """
    if not worker or ":" not in worker:
        return None
    host, _, pid_text = worker.rpartition(":")
    if host != socket.gethostname() or not pid_text.isdigit():
        return None
    pid = int(pid_text)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # it exists, under another user
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True  # no /proc: the pid exists
    if state in ("Z", "X"):  # killed, not yet reaped
        return False
    return start is None or _process_start(pid) == start  # another process with a reused pid is not the owner


def fail_dead_running(study: optuna.Study) -> list[int]:
    """
    Fail the RUNNING trials whose process is gone from this machine (killed, crashed) and enqueue their parameters
    again (with their ``defaults`` mark), so that the study still ends with its total. Trials of live processes, and
    of processes this one cannot check (another machine), stay RUNNING. Call it under the set-up lock.

    :return: The numbers of the trials failed.
    """
    numbers = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        namespace = trial.user_attrs.get(WORKER_PIDNS_ATTR)
        if namespace is not None and namespace != _pid_namespace():
            continue  # its pid means nothing here
        if worker_alive(trial.user_attrs.get(WORKER_ATTR), trial.user_attrs.get(WORKER_START_ATTR)) is not False:
            continue
        if _tell_failed(study, trial.number):
            attrs = {"retry_of": trial.number}
            if trial.user_attrs.get("defaults"):
                attrs["defaults"] = True
            # what it sampled, or (killed before sampling) what it was enqueued with, such as the defaults (Optuna
            # keeps those in the system attribute "fixed_params"; there is no public accessor)
            params = {**trial.system_attrs.get("fixed_params", {}), **trial.params}
            study.enqueue_trial(params, user_attrs=attrs, skip_if_exists=False)
            numbers.append(trial.number)
    return numbers


def fail_running(study: optuna.Study) -> list[int]:
    """
    Mark the study's RUNNING trials FAIL: the trials of crashed or killed processes, which would stay RUNNING forever.

    Only safe while no other process works on the study (it would lose its trial). The next ticket top-up replaces
    them, since failed trials do not count towards the total.

    :return: The numbers of the trials failed.
    """
    numbers = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if _tell_failed(study, trial.number):
            numbers.append(trial.number)
    return numbers


def _tell_failed(study: optuna.Study, number: int) -> bool:
    """Tell the RUNNING trial ``number`` FAIL; ``False`` when it has finished meanwhile (its process told it)."""
    from optuna.exceptions import UpdateFinishedTrialError

    try:
        study.tell(number, state=TrialState.FAIL)
    except (ValueError, UpdateFinishedTrialError):  # "Cannot tell a COMPLETE trial", or finished between read and write
        return False
    return True


def setup_study(
    storage: BaseStorage,
    name: str,
    ctx: TuneContext,
    fingerprint: dict[str, Any],
    total: int,
    fail_stale: bool = False,
) -> optuna.Study:
    """
    Create or load the study, check its configuration and issue its tickets, all under the set-up lock.

    :param storage: The storage.
    :param name: Study name.
    :param ctx: The study's context.
    :param fingerprint: The configuration every process of the study must share.
    :param total: Trials the study must end with.
    :param fail_stale: First mark the RUNNING trials FAIL (:func:`fail_running`), so that they are run again.
    :raises ValueError: the study exists with another configuration.
    """
    preset = ctx.preset
    digest = config_hash(fingerprint)
    with study_lock(storage, f"{name}.guider-setup-lock"):
        study = optuna.create_study(
            storage=storage,
            study_name=name,
            sampler=TrialSeededSampler(ctx.seed, **preset.sampler),
            pruner=make_pruner(preset.pruner),
            direction="maximize" if preset.direction == "maximize" else "minimize",
            load_if_exists=True,
        )
        stored = study.user_attrs.get(CONFIG_ATTR)
        if stored is None:
            study.set_user_attr(CONFIG_ATTR, {"hash": digest, "config": fingerprint})
        elif stored.get("hash") != digest:
            old = stored.get("config", {})
            changed = sorted(k for k in set(old) | set(fingerprint) if old.get(k) != fingerprint.get(k))
            raise ValueError(
                f"study {name!r} exists with a different {', '.join(changed) or 'configuration'}; use another --study-name "
                "or the same preset, PGM and --seed"
            )
        if study.direction.name.lower() != preset.direction:
            raise ValueError(f"study {name!r} is to {study.direction.name.lower()}, the objective to {preset.direction}")
        if failed := fail_dead_running(study):
            print(
                f"[tune] trial(s) {failed} were RUNNING in a process that is gone (killed?): marked FAIL, their "
                "parameters enqueued again",
                flush=True,
            )
        if fail_stale and (failed := fail_running(study)):
            print(f"[tune] marked the RUNNING trial(s) {failed} FAIL; they are issued again", flush=True)
        defaults = default_params(preset, _pgm_config(ctx.pgm))
        issued = issue_tickets(study, total, defaults)
    if issued:
        print(f"[tune] issued {issued} trial(s): the study now has {total} trial(s) to run or done", flush=True)
    return study


def _pgm_config(path: Path) -> Any:
    from sb3_guider.guidance import PolicyGuidanceModel

    return PolicyGuidanceModel.load(path).config


# ---------------------------------------------------------------------- the re-check


def _entry(trial: FrozenTrial, objective_name: str) -> dict[str, Any]:
    return {
        "trial": trial.number,
        "state": trial.state.name,
        "defaults": bool(trial.user_attrs.get("defaults", False)),
        "params": trial.params,
        "tuning": trial.user_attrs.get("tuning", {objective_name: trial.value}),
        "model": trial.user_attrs.get("model"),
    }


def recheck(study: optuna.Study, ctx: TuneContext, workers: int = 1, fingerprint_hash: str = "") -> dict[str, Any]:
    """
    Re-score the ``top_k`` complete trials and the defaults trial on the held-out scenarios; write ``best.json``/``.md``.

    The best trial is the one best on the held-out scenarios (the tuning ranking is biased upwards by the choice).

    :param study: The finished study.
    :param ctx: The study's context (models under ``ctx.out``).
    :param workers: Evaluation worker processes.
    :param fingerprint_hash: The study's configuration hash (recorded, and used to reuse an up-to-date file).
    :return: The ``best.json`` content.
    """

    from sb3_guider.evaluation import MethodSpec, evaluate

    preset = ctx.preset
    maximize = preset.direction == "maximize"
    complete = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)) if t.value is not None]
    ranked = sorted(complete, key=lambda t: (-t.value if maximize else t.value, t.number))  # type: ignore[operator]
    candidates = ranked[: preset.top_k]
    candidates += [t for t in complete if t.user_attrs.get("defaults") and t not in candidates]  # the baseline
    heldout = preset.protocol(heldout=True).conditions[0]
    states = {s.name.lower(): len(study.get_trials(deepcopy=False, states=(s,))) for s in TrialState}
    summary: dict[str, Any] = {
        "study_name": study.study_name,
        "config_hash": fingerprint_hash,
        "objective": preset.objective,
        "direction": preset.direction,
        "tuning_seeds": [TUNING_SEEDS.start, TUNING_SEEDS.start + preset.chunks * preset.trials_per_chunk],
        "heldout_seeds": [heldout.seed_start, heldout.seed_stop],
        "trials": {k: v for k, v in states.items() if v},
        "checked": sorted(t.number for t in candidates),
    }
    best_file = ctx.out / "best.json"
    if best_file.is_file():
        previous = json.loads(best_file.read_text())
        if {k: previous.get(k) for k in summary} == summary:
            print(f"[tune] {best_file} is up to date", flush=True)
            return dict(previous)

    entries = [_entry(t, preset.objective) for t in candidates]
    if entries:
        specs = []
        for entry in entries:
            path = ctx.out / entry["model"]
            if not path.is_file():
                raise ValueError(
                    f"trial {entry['trial']}'s model {path} is missing (run on another machine? share or copy "
                    f"{ctx.out / 'trials'} and rerun with --n-trials 0)"
                )
            specs.append(MethodSpec("iqn", {"checkpoint": str(path), "device": ctx.device}, label=f"trial {entry['trial']}"))
        results = evaluate(specs, preset.protocol(heldout=True), workers=workers, progress=False)
        for entry, spec in zip(entries, specs, strict=True):
            entry["heldout"] = score_episodes(
                results.episodes_of(spec), preset.scenario["max_steps"], WORLD_PHYSICS[preset.env].decision_period
            )
        entries.sort(
            key=lambda e: (-e["heldout"][preset.objective] if maximize else e["heldout"][preset.objective], e["trial"])
        )
    importances = None
    if len(complete) >= 2:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "importances will be equal" with few trials
                importances = {k: float(v) for k, v in optuna.importance.get_param_importances(study).items()}
        except (RuntimeError, ValueError):
            importances = None  # e.g. every complete trial has the same parameters
    summary.update(
        best=entries[0] if entries else None,
        ranking=entries,
        defaults=next((e for e in entries if e["defaults"]), None),
        importances=importances,
    )
    _write_atomic(best_file, json.dumps(summary, indent=2))
    _write_atomic(ctx.out / "best.md", markdown_summary(summary))
    return summary


def markdown_summary(summary: dict[str, Any]) -> str:
    """The human-readable ``best.md`` of a ``best.json``."""
    objective_name = summary["objective"]
    trials = ", ".join(f"{v} {k}" for k, v in summary["trials"].items())
    tuning, heldout = summary["tuning_seeds"], summary["heldout_seeds"]
    lines = [
        f"# guider tune: study `{summary['study_name']}`",
        "",
        f"Objective: `{objective_name}` ({summary['direction']}; `fitness` is Eq. 5, TSR - 2 CR - 0.5 ACT/60). "
        f"Trials: {trials}. Tuning scenarios: seeds [{tuning[0]}, {tuning[1]}); held-out re-check: seeds "
        f"[{heldout[0]}, {heldout[1]}).",
        "",
    ]
    if not summary["ranking"]:
        lines.append("No trial completed: nothing to re-check.")
        return "\n".join(lines) + "\n"
    lines += [
        f"| rank | trial | tuning {objective_name} | held-out {objective_name} | held-out TSR | held-out CR "
        "| held-out ACT (s) | parameters |",
        "|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for rank, entry in enumerate(summary["ranking"], start=1):
        h = entry["heldout"]
        params = ", ".join(f"{k}={_short(v)}" for k, v in entry["params"].items())
        label = f"{entry['trial']} (defaults)" if entry["defaults"] else str(entry["trial"])
        tuning_value = entry["tuning"].get(objective_name)
        lines.append(
            f"| {rank} | {label} | {_short(tuning_value)} | {h[objective_name]:.4f} | {h['tsr']:.1%} | {h['cr']:.1%} "
            f"| {h['act']:.1f} | {params} |"
        )
    best = summary["best"]
    lines += ["", f"Best on the held-out scenarios: trial {best['trial']}, model `{best['model']}`."]
    if summary.get("importances"):
        shares = ", ".join(f"{k} {v:.2f}" for k, v in summary["importances"].items())
        lines += [
            "",
            f"Parameter importances (Optuna's default evaluator, PED-ANOVA, over the complete trials; with few trials "
            f"they are noise): {shares}.",
        ]
    return "\n".join(lines) + "\n"


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return "-" if value is None else str(value)


def _write_atomic(path: Path, text: str) -> None:
    # several processes may finish the study at the same moment: each replaces the file whole
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# ---------------------------------------------------------------------- the command


@dataclass(frozen=True)
class TuneSettings:
    """
    Settings of :func:`run_tune`: the options of ``guider tune`` (see its ``--help``), as Python values.

    :param config: The tune preset (YAML file or a shipped name: ``quick``, ``maritime``).
    :param pgm: The PGM file every trial's PGM-IQN is guided by.
    :param out: Study folder (trial models, ``best.json``).
    :param storage: Optuna storage (``None``: ``sqlite:///OUT/study.db``; a ``.log`` path: a journal file; an RDB URL).
    :param study_name: Study name (``None``: the preset's name).
    :param seed: Study seed (TPE per trial, and every trial's training seed).
    :param n_trials: Most trials this process runs (``None``: until none is left).
    :param total_trials: Trials the study ends with (``None``: the preset's ``n_trials``).
    :param eval_workers: Worker processes of the held-out re-check.
    :param no_recheck: Skip the re-check at the end.
    :param fail_running: Fail (and replace) every RUNNING trial first: only while no other process works on the study.
    :param device: Torch device.
    :param verbose: Verbosity (2: Optuna's own log lines).
    """

    config: str
    pgm: str
    out: str
    storage: str | None = None
    study_name: str | None = None
    seed: int = 0
    n_trials: int | None = None
    total_trials: int | None = None
    eval_workers: int = 1
    no_recheck: bool = False
    fail_running: bool = False
    device: str = "cpu"
    verbose: int = 0


def run_tune(settings: TuneSettings) -> dict[str, Any]:
    """
    Join (or start) the study, run trials until none is left or ``--n-trials`` is reached, then re-check.

    :param settings: What to run (``guider tune`` builds it from its arguments).
    :return: A summary (trials run here, the study's states, ``best`` when the re-check ran).
    """
    preset = load_tune_preset(settings.config)
    total = settings.total_trials if settings.total_trials is not None else preset.n_trials
    if total is None or total < 1:
        raise ValueError(f"give --total-trials >= 1 (or n_trials in the preset), got {total!r}")
    if settings.n_trials is not None and settings.n_trials < 0:
        raise ValueError(f"--n-trials must be >= 0, got {settings.n_trials}")
    if settings.eval_workers < 1:
        raise ValueError(f"--eval-workers must be >= 1, got {settings.eval_workers}")
    pgm = Path(settings.pgm)
    if not pgm.is_file():
        raise ValueError(f"--pgm: no PGM file {settings.pgm!r} (guider distill writes DIR/pgm.pt)")
    default_params(preset, _pgm_config(pgm))  # a wrong PGM file or a default outside its range fails here
    out = Path(settings.out)
    name = settings.study_name or preset.name
    fingerprint = {"preset": preset.fingerprint(), "pgm_digest": file_digest(str(pgm)), "seed": settings.seed, "algo": "iqn"}
    _check_out(out, name, config_hash(fingerprint))

    if settings.verbose < 2:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage, shown = open_storage(settings.storage, out)
    ctx = TuneContext(preset, out, pgm.resolve(), settings.seed, settings.device, settings.verbose)
    curriculum = _curriculum(preset)
    full = timesteps_for(len(curriculum) * preset.stage_steps, preset.n_slots, curriculum)
    print(
        f"[tune] study {name!r} on {shown}: {total} trial(s) of {preset.n_timesteps:,} slot steps each (the whole curriculum "
        f"needs {full:,}), {preset.chunks} x {preset.trials_per_chunk} tuning episodes",
        flush=True,
    )
    study = setup_study(storage, name, ctx, fingerprint, total, fail_stale=settings.fail_running)
    ran: list[dict[str, Any]] = []
    while settings.n_trials is None or len(ran) < settings.n_trials:
        trial = claim_trial(study, storage)
        if trial is None:
            break
        ran.append({"trial": trial.number, "state": run_trial(study, trial, ctx)})
    open_trials = study.get_trials(deepcopy=False, states=(TrialState.WAITING, TrialState.RUNNING))
    states = {s.name.lower(): n for s in TrialState if (n := len(study.get_trials(deepcopy=False, states=(s,))))}
    summary: dict[str, Any] = {"study_name": name, "storage": shown, "ran": ran, "trials": states, "best": None}
    if settings.no_recheck:
        pass
    elif open_trials:
        running = [t for t in open_trials if t.state == TrialState.RUNNING]
        waiting = len(open_trials) - len(running)
        text = f"[tune] {waiting} trial(s) waiting, {len(running)} running"
        if running:
            owners = ", ".join(f"{t.number} ({t.user_attrs.get(WORKER_ATTR, 'no worker recorded')})" for t in running)
            text += (
                f" (trial (worker): {owners}): the process that finishes the study writes {out / 'best.json'}. If a "
                "running trial's process is gone on another machine (this one fails those of gone local processes "
                "by itself), rerun with --fail-running while no other process works on the study"
            )
        else:
            text += f": rerun the command (or with --n-trials N) to run them; the last process writes {out / 'best.json'}"
        print(text, flush=True)
    else:
        result = recheck(study, ctx, settings.eval_workers, config_hash(fingerprint))
        summary["best"] = result["best"]
        summary["best_json"] = str(out / "best.json")
    return summary


def _curriculum(preset: TunePreset) -> Any:
    from guider_envs import paper_curriculum

    return paper_curriculum(currents=preset.env == "maritime", stage_steps=preset.stage_steps)


def _check_out(out: Path, name: str, digest: str) -> None:
    """One study per folder: the trial folders and best.json of two studies would collide."""
    path = out / "tune.json"
    if path.is_file():
        previous = json.loads(path.read_text())
        if previous.get("study_name") != name or previous.get("config_hash") != digest:
            raise ValueError(
                f"{out} holds study {previous.get('study_name')!r} with another configuration (see {path}); use another --out"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    _write_atomic(path, json.dumps({"study_name": name, "config_hash": digest}, indent=2))
