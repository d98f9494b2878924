"""Running a protocol: work units, worker processes, the resumable results file and :func:`evaluate`.

The work unit is (method spec, condition, chunk of consecutive trials). A unit builds its own predictor and its
own world, and each trial loads exactly ``generate_scenario(config, physics, seed)``, so a unit's episodes depend
only on the unit: not on the worker that ran it, the worker count or the order units finish in. Every method
therefore sees the identical scenarios.

Resume: each finished unit is appended as one JSON line to ``<out>/results.jsonl`` (and flushed) by the parent
process. A unit's key hashes the method spec with the files its arguments name (a checkpoint, an evolved program) by
content, not path (retrained or re-evolved files are evaluated again; a moved run folder is not), the world, the
condition's parameters and the chunk's seeds; a rerun skips the units whose key is already in the file, so an
interrupted run continues where it stopped, and a run with more methods or seeds reuses the units it shares with an
earlier one. A truncated line (a crash while writing) is dropped from the file by the next ``evaluate`` on it (with
one warning) and its unit runs again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import multiprocessing
import os
import sys
import time
import warnings
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from guider_envs import BatchedWorld, Scenario, ScenarioError
from sb3_guider.evaluation.methods import MethodFactory, MethodSpec, Predictor, as_spec, method_factory
from sb3_guider.evaluation.metrics import EpisodeRecord
from sb3_guider.evaluation.protocol import Condition, Protocol, load_protocol
from sb3_guider.evaluation.results import EvaluationResults

#: Name of the resumable results file under ``out``.
RESULTS_FILE = "results.jsonl"
#: Trials per work unit by default (the resume granularity).
DEFAULT_CHUNK = 25
_KEEP = 4  # action "keep" (0 acceleration, 0 turn) for robots that are not driven
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@dataclass(frozen=True)
class WorkUnit:
    """
    One method instance on a chunk of consecutive trials of one condition.

    :param spec: The method.
    :param world: World name of the protocol.
    :param rewards: Reward preset of the protocol.
    :param condition: The condition.
    :param first_trial: First trial index of the chunk.
    :param last_trial: End (exclusive) of the chunk.
    """

    spec: MethodSpec
    world: str
    rewards: str
    condition: Condition
    first_trial: int
    last_trial: int

    @property
    def key(self) -> str:
        """Stable identifier: what determines the unit's episodes."""
        payload = {
            "method": self.spec.key,  # the spec, with its files by content
            "world": self.world,
            "rewards": self.rewards,
            "condition": self.condition.fingerprint(),
            "seeds": [self.condition.seed_start + self.first_trial, self.condition.seed_start + self.last_trial],
        }
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:24]


def _single_thread() -> int | None:
    # Timings are per single-threaded decision; torch is only touched if the method brought it in. Returns the
    # previous thread count so an in-process run can give the caller's setting back.
    torch = sys.modules.get("torch")
    if torch is None:
        return None
    previous = int(torch.get_num_threads())
    torch.set_num_threads(1)
    return previous


def run_episode(
    world: BatchedWorld,
    method: Predictor,
    seed: int | None = None,
    scenario: Scenario | None = None,
    stateful: bool | None = None,
) -> tuple[float, int]:
    """
    Play one episode in world 0 of ``world`` until no robot is active (the engine stops everyone at its cap).

    :param world: A one-world engine whose ``max_steps`` is the condition's cap.
    :param method: The predictor.
    :param seed: Scenario seed (the world gets exactly ``generate_scenario(config, physics, seed)``).
    :param scenario: A given scenario instead of a seed (scripted tests, replays).
    :param stateful: Whether to call ``method.reset`` and pass all robots' rows; default: the method has ``reset``.
    :return: ``(seconds inside predict, robot decisions made)``; outcomes are left in the world's attributes.
    """
    if stateful is None:
        stateful = callable(getattr(method, "reset", None))
    n_robots = world.n_robots
    if scenario is not None:
        world.load_scenario(0, scenario)
    elif seed is not None:
        world.reset_worlds([0], seeds=[seed])
    else:
        raise ValueError("give a scenario seed or a scenario")
    bind_world = getattr(method, "bind_world", None)
    if callable(bind_world):  # a privileged method (the simulator teacher, an oracle veto) plans with the world itself
        bind_world(world)
    if stateful:
        method.reset(np.ones(n_robots, dtype=bool))  # type: ignore[attr-defined]
    observations = world.observe()[0]
    seconds, decisions, first = 0.0, 0, True
    while world.active[0].any():
        active = world.active[0].copy()
        batch = observations if stateful else observations[active]
        episode_start = np.full(len(batch), first)
        tic = time.perf_counter()
        actions, _ = method.predict(batch, None, episode_start, True)
        seconds += time.perf_counter() - tic
        decisions += len(batch)
        joint = np.full(n_robots, _KEEP, dtype=np.int64)
        actions = np.asarray(actions, dtype=np.int64).reshape(-1)
        joint[active] = actions[active] if stateful else actions
        observations = world.step(joint[None]).observations[0]
        first = False
    return seconds, decisions


def make_world(protocol_world: str, rewards: str, condition: Condition, record_trajectories: bool = False) -> BatchedWorld:
    """
    The one-world engine of a condition.

    :param protocol_world: ``"maritime"`` or ``"terrestrial"``.
    :param rewards: Reward preset.
    :param condition: The condition (its scenario request and step cap).
    :param record_trajectories: Keep the robots' paths (for trajectory plots).
    """
    protocol = Protocol(name="unit", world=protocol_world, conditions=(condition,), rewards=rewards)
    scenario, physics, reward_config = protocol.configs(condition)
    return BatchedWorld(1, scenario, physics, reward_config, max_steps=condition.max_steps, seed=0,
                        record_trajectories=record_trajectories)  # fmt: skip


def episode_record(
    world: BatchedWorld, spec: MethodSpec, condition: str, trial: int, seed: int, seconds: float, decisions: int
) -> EpisodeRecord:
    """
    The record of the episode that just ended in world 0 of ``world``.

    :param world: The engine after :func:`run_episode`.
    :param spec: The method that played it.
    :param condition: Condition name.
    :param trial: Trial index.
    :param seed: Scenario seed.
    :param seconds: Wall time inside ``predict``.
    :param decisions: Robot decisions of those calls.
    """
    reached, collided = world.reached[0], world.collided[0]
    period = world.physics.decision_period
    return EpisodeRecord(
        method=spec.key,
        label=spec.display,
        method_seed=spec.seed,
        condition=condition,
        trial=trial,
        scenario_seed=seed,
        steps=int(world.steps[0]),
        # Arriving and colliding in the same step is a collision, not a success (the engine sets both flags).
        success=tuple(bool(s) for s in reached & ~collided),
        collided=tuple(bool(c) for c in collided),
        timeout=tuple(bool(t) for t in ~(reached | collided)),
        times=tuple(float(n) * period for n in world.episode_lengths[0]),
        energies=tuple(float(e) for e in world.energies[0]),
        path_lengths=tuple(float(p) for p in world.path_lengths[0]),
        mean_return=float(world.episode_returns[0].mean()),
        predict_seconds=seconds,
        decisions=decisions,
    )


def run_unit(unit: WorkUnit, factory: MethodFactory | None = None) -> list[EpisodeRecord]:
    """
    Run a work unit (in a worker or in-process).

    :param unit: The unit.
    :param factory: Factory of ``unit.spec`` (passed by the parent: spawned workers do not see its registrations).
    :return: One record per trial, in trial order.
    """
    method = unit.spec.build(factory)
    previous_threads = _single_thread()
    try:
        return _run_trials(unit, method)
    finally:
        if previous_threads is not None:
            sys.modules["torch"].set_num_threads(previous_threads)


def _run_trials(unit: WorkUnit, method: Predictor) -> list[EpisodeRecord]:
    world = make_world(unit.world, unit.rewards, unit.condition)
    condition = unit.condition
    records = []
    for trial in range(unit.first_trial, unit.last_trial):
        seed = condition.seed_start + trial
        try:
            seconds, decisions = run_episode(world, method, seed=seed)
        except ScenarioError as error:
            raise ScenarioError(f"condition {condition.name!r}, trial {trial} (seed {seed}): {error}") from error
        records.append(episode_record(world, unit.spec, condition.name, trial, seed, seconds, decisions))
    return records


def _unit_worker(unit: WorkUnit, factory: MethodFactory) -> tuple[str, list[dict[str, Any]]]:
    return unit.key, [record.to_dict() for record in run_unit(unit, factory)]


def work_units(specs: Sequence[MethodSpec], protocol: Protocol, chunk_size: int = DEFAULT_CHUNK) -> list[WorkUnit]:
    """
    All units of a run, in (method, condition, chunk) order.

    :param specs: The methods.
    :param protocol: The protocol.
    :param chunk_size: Trials per unit.
    """
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    return [
        WorkUnit(spec, protocol.world, protocol.rewards, condition, start, min(start + chunk_size, condition.trials))
        for spec in specs
        for condition in protocol.conditions
        for start in range(0, condition.trials, chunk_size)
    ]


def read_results(path: str | os.PathLike[str], repair: bool = False) -> dict[str, list[EpisodeRecord]]:
    """
    The finished units of a results file, by key (a later line with the same key wins).

    :param path: ``<out>/results.jsonl``; a missing file gives ``{}``.
    :param repair: Drop the lines that are not JSON (a write cut short by a crash) from the file, atomically, with one
        warning; the next read is then silent. (``evaluate`` does this before it appends; readers only warn.)
    """
    path = Path(path)
    done: dict[str, list[EpisodeRecord]] = {}
    if not path.exists():
        return done
    lines = path.read_text().splitlines(keepends=True)
    cut: list[int] = []  # indices of lines cut short
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except json.JSONDecodeError as error:
            cut.append(number - 1)
            if not repair:
                warnings.warn(f"{path}:{number}: ignoring an unreadable line (interrupted write?): {error}", stacklevel=2)
            continue
        try:
            done[entry["key"]] = [EpisodeRecord.from_dict(e) for e in entry["episodes"]]
        except (KeyError, TypeError) as error:
            warnings.warn(f"{path}:{number}: ignoring a line that is not a unit's results: {error!r}", stacklevel=2)
    if repair and cut:
        kept = [line if line.endswith("\n") else line + "\n" for i, line in enumerate(lines) if i not in set(cut)]
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text("".join(kept))
        os.replace(tmp, path)  # atomic: the old file or the new one, never half of one
        numbers = ", ".join(str(i + 1) for i in cut)
        warnings.warn(
            f"{path}: dropped {len(cut)} line(s) cut short by an interrupted write (line {numbers}); their units run again",
            stacklevel=2,
        )
    return done


def _append(handle: Any, key: str, unit: WorkUnit, episodes: list[dict[str, Any]]) -> None:
    entry = {
        "key": key,
        "method": unit.spec.to_dict(),
        "condition": unit.condition.name,
        "trials": [unit.first_trial, unit.last_trial],
        "episodes": episodes,
    }
    handle.write(json.dumps(entry) + "\n")
    handle.flush()
    os.fsync(handle.fileno())


@contextlib.contextmanager
def _explain_broken_pool(workers: int) -> Iterator[None]:
    try:
        yield
    except BrokenProcessPool as error:
        raise RuntimeError(
            f"evaluate(workers={workers}): a worker process died (its error, if any, is printed above). Spawned "
            "workers re-import the main module: a script without the main guard, or one that cannot be re-imported "
            "(fed on stdin), kills them; so do a kill or running out of memory. The units finished so far are kept "
            f"in results.jsonl when `out` is given. Fix: {_WORKERS_FIX}"
        ) from error


@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    # Spawned workers inherit the environment at start-up, before numpy or torch load their thread pools.
    saved = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
    os.environ.update(dict.fromkeys(_THREAD_VARIABLES, "1"))
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _unimportable_main() -> str | None:
    """Why a spawned worker could not re-import the main module (a script fed on stdin), or ``None``."""
    main = sys.modules.get("__main__")
    if main is None or getattr(getattr(main, "__spec__", None), "name", None) is not None:
        return None  # ``python -m``: re-imported by name
    path = getattr(main, "__file__", None)
    if path is None or os.path.isfile(path):
        return None  # an interactive session or ``python -c`` (nothing to re-import), or a script file
    return (
        f"the main module is {path!r}, not a file (a script fed on stdin, `python - < script.py`), and spawned "
        "worker processes must re-import the main module, which such a script cannot provide"
    )


_WORKERS_FIX = (
    'run the script from a file, with its code under `if __name__ == "__main__":` (as for any spawned process), '
    "or use workers=1"
)


def run_units(
    units: Sequence[WorkUnit],
    workers: int = 1,
    results_path: str | os.PathLike[str] | None = None,
    progress: bool = True,
    already_done: int = 0,
) -> dict[str, list[EpisodeRecord]]:
    """
    Run units, in-process (``workers=1``) or in spawned worker processes, appending each to ``results_path``.

    :param units: Units to run.
    :param workers: Processes.
    :param results_path: JSON-lines file to append finished units to (``None``: keep in memory only).
    :param progress: Show a tqdm bar.
    :param already_done: Units finished before (the bar starts there).
    :return: The finished units' records by key.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    factories = {unit.spec.name: method_factory(unit.spec.name) for unit in units}
    finished: dict[str, list[EpisodeRecord]] = {}
    handle = None
    if results_path is not None:
        path = Path(results_path)
        # A crash mid-write leaves a line without its newline: end it, so the next entry starts on its own line.
        broken = path.exists() and path.stat().st_size > 0 and not path.read_bytes().endswith(b"\n")
        handle = path.open("a")  # closed in the finally below
        if broken:
            handle.write("\n")
    bar = tqdm(total=len(units) + already_done, initial=already_done, disable=not progress, desc="evaluate", unit="unit")
    try:

        def record(unit: WorkUnit, key: str, episodes: list[dict[str, Any]]) -> None:
            if handle is not None:
                _append(handle, key, unit, episodes)
            finished[key] = [EpisodeRecord.from_dict(e) for e in episodes]
            bar.set_postfix_str(f"{unit.spec.display} {unit.condition.name}", refresh=False)
            bar.update()

        if workers == 1 or len(units) <= 1:
            with _single_threaded_children():
                for unit in units:
                    record(unit, *_unit_worker(unit, factories[unit.spec.name]))
        else:
            reason = _unimportable_main()
            if reason is not None:
                raise RuntimeError(f"evaluate(workers={workers}) cannot start its workers: {reason}. Fix: {_WORKERS_FIX}")
            context = multiprocessing.get_context("spawn")
            with (
                _single_threaded_children(),
                _explain_broken_pool(workers),
                ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool,
            ):
                pending: dict[Future[tuple[str, list[dict[str, Any]]]], WorkUnit] = {
                    pool.submit(_unit_worker, unit, factories[unit.spec.name]): unit for unit in units
                }
                try:
                    while pending:
                        done, _ = wait(pending, return_when=FIRST_COMPLETED)
                        for future in done:
                            record(pending.pop(future), *future.result())
                except BaseException:
                    for future in pending:
                        future.cancel()
                    raise
    finally:
        bar.close()
        if handle is not None:
            handle.close()
    return finished


def evaluate(
    methods: Sequence[str | MethodSpec],
    protocol: Protocol | str | os.PathLike[str],
    workers: int = 1,
    out: str | os.PathLike[str] | None = None,
    chunk_size: int = DEFAULT_CHUNK,
    progress: bool = True,
    max_units: int | None = None,
) -> EvaluationResults:
    """
    Evaluate methods on a protocol.

    :param methods: Registry names (``"iapf"``) or :class:`MethodSpec` objects; give one spec per training seed
        with a common ``label`` to get mean ± SD across seeds.
    :param protocol: A :class:`Protocol` or the path of a protocol file (validated before any episode runs).
    :param workers: Worker processes (results do not depend on it).
    :param out: Directory for the resumable ``results.jsonl``; units already there are not run again.
        ``None`` keeps everything in memory.
    :param chunk_size: Trials per work unit (the resume granularity). Changing it between a run and its resume
        makes the units differ, so they run again.
    :param progress: Show a progress bar.
    :param max_units: Run at most this many of the missing units, then stop (an interruption on purpose; the
        result is then incomplete). ``None`` runs all.
    :return: The episodes, sorted canonically, with metrics and summaries.
    """
    if not isinstance(protocol, Protocol):
        protocol = load_protocol(protocol)
    specs = [as_spec(m) for m in methods]
    if not specs:
        raise ValueError("no methods to evaluate")
    keys = [s.key for s in specs]
    if len(set(keys)) != len(keys):
        raise ValueError("the same method spec is given twice; give specs of one label different seeds or kwargs")
    for spec in specs:
        method_factory(spec.name)  # unknown names fail now, not in a worker
    units = work_units(specs, protocol, chunk_size)
    results_path = None
    done: dict[str, list[EpisodeRecord]] = {}
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        results_path = Path(out) / RESULTS_FILE
        done = read_results(results_path, repair=True)
    wanted = {unit.key for unit in units}
    missing = [unit for unit in units if unit.key not in done]
    to_run = missing if max_units is None else missing[: max(max_units, 0)]
    done.update(run_units(to_run, workers, results_path, progress, already_done=len(units) - len(missing)))
    episodes = [record for key in wanted if key in done for record in done[key]]
    return EvaluationResults.build(protocol, specs, episodes, complete=wanted <= set(done))
