"""``guider reproduce``: the whole GUIDER pipeline as resumable stages, ending in a report beside the paper's numbers.

Stages, per environment (``--env maritime|terrestrial|both``), each made of work units that are ordinary ``guider``
sub-commands (``--dry-run`` prints them, so any unit can also be run by hand):

1. ``distill``: snapshots -> PlannerTeacher labels -> Policy Guidance Model -> validation (``guider distill``);
2. ``train``: IQN, PGM-IQN (IQN + the PGM's guidance) and IEQN on the curriculum, one unit per algorithm and seed
   (``guider train``, with checkpoints, learning curves and TensorBoard logs);
3. ``evolve``: the risk-function search on one fixed PGM-IQN checkpoint (``guider evolve``), then the evolved
   function against Ada-IQN's rule and constant α on the same fitness scenarios (Table-2 style summary);
4. ``evaluate``: every method of Table 3 and the ablations (GUIDER w/o RA, GUIDER-Ada, GUIDER-ART) on the
   preset's protocol (``guider evaluate``; RL rows mean ± SD over the seeds);
5. ``report``: ``OUT/report.md`` (+ ``report.json``, figures): Table 3 of the run with the paper's beside it, the
   Fig. 4 learning curves, Fig. 5/7 plots, the PGM validation numbers, the evolved functions, the command and the
   versions.

Resuming: ``OUT/stages.json`` records every unit with the hash of its command and of its input files (training config,
protocol, PGM, checkpoints, evolved function), paths inside ``OUT`` relative to it and the configs by content, so a
run folder moved elsewhere or resumed from another checkout keeps its finished units. A rerun skips finished units
whose hash is unchanged; a unit that was interrupted resumes from its own checkpoints (training checkpoints, the
evolution's per-generation log, the evaluation's ``results.jsonl``); a unit whose configuration changed is rerun after
its old folder is moved aside to ``<folder>.stale-<n>`` (nothing is deleted); a changed evaluation starts from the old
one's finished units (each keyed by its method, the content of its checkpoint and program, condition and seeds), so
evaluating more seeds plays only the new ones, and a changed ``safety`` distillation starts from the old one's files
(its own stage log keeps the rounds whose settings still hold: a second DAgger round collects only round 1). A long
``paper`` run goes in pieces: ``--stages train --seeds 0 1``, then ``--seeds 2 3 4``, then ``--stages evolve evaluate
report``. ``--jobs N`` runs up to N training units at once, each in its own process (output in ``OUT/logs/``).

Presets (``--preset``): ``quick`` (minutes on a laptop; what ``make demo`` runs), ``paper`` (the paper's settings:
3 x 0.5 M joint world steps, 5 seeds, 100 trials per condition, a 10 x 10 evolution; hours), or the path of a YAML
file of the same form (``zoo_configs/reproduce/*.yml``). Relative paths inside a preset are relative to its file.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import multiprocessing
import shlex
import shutil
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from sb3_guider.common.stages import StageLog
from sb3_guider.experiments.reproduction import (
    ENVS,
    STAGES,
    Unit,
    load_reproduce_preset,
    plan,
    versions,
)

#: Runs one ``guider`` sub-command (its argv, without ``guider``) in this process and returns its exit status: how the
#: runner plays a unit. The parser, which knows every sub-command, hands it in (:func:`add_reproduce_parser`), so this
#: module imports nothing of the parser that imports it. Units run side by side send it to spawned processes: it must
#: be a module-level function (pickled by name).
Dispatch = Callable[[list[str]], int]


def add_reproduce_parser(subparsers: Any, dispatch: Dispatch) -> argparse.ArgumentParser:
    """
    Register the ``reproduce`` sub-command.

    :param subparsers: What ``ArgumentParser.add_subparsers()`` returned.
    :param dispatch: Runs one ``guider`` sub-command in this process (:data:`Dispatch`); the units are played with it.
    """
    parser = subparsers.add_parser(
        "reproduce",
        help="the whole GUIDER pipeline as resumable stages, with a report (quick or paper preset)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--env", "--world", dest="env", choices=[*ENVS, "both"], default="both", help="the world(s)")
    parser.add_argument("--preset", default="quick", help="quick, paper, or a preset YAML file")
    parser.add_argument("--out", default=None, help="output folder (default results/<preset>); a rerun resumes there")
    parser.add_argument("--stages", nargs="+", choices=STAGES, default=None, help="run only these stages (default all)")
    parser.add_argument("--seeds", nargs="+", type=int, default=None, help="training seeds to run (a subset of the preset's)")
    parser.add_argument("--workers", type=int, default=None, help="worker processes of evolution and evaluation")
    parser.add_argument(
        "--trials",
        type=int,
        default=None,
        help="evaluate this many trials per condition instead of the preset's (a shorter table on the first trials of "
        "each condition: a later full evaluation plays only the rest)",
    )
    parser.add_argument(
        "--learner-process",
        action="store_true",
        help="train with the gradient updates in a second process (guider train --learner-process; not part of the "
        "units' hashes)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="training units run side by side, each in its own process on one thread (output in OUT/logs/); "
        "the other stages run one unit at a time",
    )
    parser.add_argument("--dry-run", action="store_true", help="print the plan (units, status, commands) and exit")
    parser.set_defaults(func=reproduce_main, dispatch=dispatch)
    return parser


# ---------------------------------------------------------------------- presets


def _status(unit: Unit, log: StageLog) -> tuple[str, str | None]:
    """``(status, digest)`` of a unit; the digest (which reads every input file) is ``None`` when it cannot be taken."""
    if unit.always:
        return "run (always)", unit.digest()
    missing = unit.missing_inputs()
    if missing:
        return f"waits for {missing[0]}", None
    digest = unit.digest()
    if log.finished(unit.key, digest) and all(p.exists() for p in unit.outputs):
        return "done", digest
    previous = log.entries.get(unit.key, {}).get("hash")
    if previous == digest:
        return "resume", digest
    if previous is not None:
        return "rerun (configuration changed)", digest
    return "run", digest


def _move_aside(folder: Path) -> Path:
    n = 1
    while (target := folder.with_name(f"{folder.name}.stale-{n}")).exists():
        n += 1
    folder.rename(target)
    return target


def _offer_finished_units(stale: Path, folder: Path) -> bool:
    """Start a changed evaluation from the old one's ``results.jsonl``; whether there was one."""
    from sb3_guider.evaluation.runner import RESULTS_FILE

    if not (stale / RESULTS_FILE).is_file():
        return False
    # Units are keyed by everything that determines their episodes (checkpoint contents included), so the ones this
    # evaluation shares with the old one (e.g. the seeds evaluated before) are not played again.
    folder.mkdir(parents=True)
    shutil.copyfile(stale / RESULTS_FILE, folder / RESULTS_FILE)
    return True


def _offer_finished_rounds(stale: Path, folder: Path) -> bool:
    """Start a changed privileged distillation from the old one's files; whether there were any."""
    if not (stale / "stages.json").is_file():
        return False
    # guider distill --teacher simulator keys each collection and training round by what determines it (a second
    # DAgger round or more epochs leave round 0's labels valid), so it reuses what still holds and redoes the rest.
    shutil.copytree(stale, folder, ignore=shutil.ignore_patterns("*.lock"))
    return True


def _begin(unit: Unit, log: StageLog, prefix: str) -> str | None:
    """
    Everything before a unit's work: skip it when finished, move a changed one's old results aside, record the start.

    :return: The unit's digest, or ``None`` when it is finished (skipped).
    :raises ValueError: When an input is missing (an earlier stage has not run).
    """
    status, digest = _status(unit, log)
    if status == "done":
        print(f"{prefix}: done, skipped", flush=True)
        return None
    if digest is None:
        raise ValueError(f"{unit.key} {status}: run the stages before it first (see --dry-run)")
    previous = log.entries.get(unit.key, {}).get("hash")
    if previous is not None and previous != digest and unit.folder is not None and unit.folder.exists():
        stale = _move_aside(unit.folder)
        print(f"{prefix}: configuration changed, old results moved to {stale}", flush=True)
        if unit.stage == "evaluate" and _offer_finished_units(stale, unit.folder):
            print(f"{prefix}: the old evaluation's finished units are offered for reuse", flush=True)
        if unit.stage == "safety" and _offer_finished_rounds(stale, unit.folder):
            print(f"{prefix}: the old distillation's finished rounds are offered for reuse", flush=True)
    print(f"{prefix}: {status} ...", flush=True)
    if unit.argv is not None:
        print(f"  $ guider {shlex.join(unit.argv + unit.run_flags)}", flush=True)
    log.begin(unit.key, digest)
    return digest


def _run_command(dispatch: Dispatch, argv: list[str], log_file: str | None = None) -> int:
    """Run one ``guider`` sub-command in this process (output to ``log_file`` when given); its exit status."""
    with contextlib.ExitStack() as stack:
        if log_file is not None:
            handle = stack.enter_context(open(log_file, "a"))
            stack.enter_context(contextlib.redirect_stdout(handle))
            stack.enter_context(contextlib.redirect_stderr(handle))
        try:
            return int(dispatch(argv))
        except BaseException:
            if log_file is not None:
                traceback.print_exc()  # into the log; the caller gets the exception
            raise


#: Sub-commands that draw a progress bar on stderr unless given ``--no-progress``.
PROGRESS_COMMANDS = ("train", "distill", "evaluate")


def _with_progress(argv: list[str]) -> list[str]:
    """
    A unit run alone shows its own progress bar on stderr (under the ``[reproduce i/n]`` line): its ``--no-progress``,
    part of the unit's hash since the first presets, is dropped at run time (it changes no result).
    """
    return [arg for arg in argv if arg != "--no-progress"] if argv and argv[0] in PROGRESS_COMMANDS else argv


def run_unit(unit: Unit, log: StageLog, index: int, total: int, dispatch: Dispatch) -> str:
    """
    Run one unit unless it is finished; return what happened (``"skipped"``, ``"ran"``).

    :param dispatch: Runs the unit's ``guider`` sub-command in this process (:data:`Dispatch`).
    :raises ValueError: When an input is missing (an earlier stage has not run) or the sub-command fails.
    """
    prefix = f"[reproduce {index}/{total}] {unit.key}"
    digest = _begin(unit, log, prefix)
    if digest is None:
        return "skipped"
    start = time.perf_counter()
    info: dict[str, Any] = {}
    if unit.argv is not None:
        code = _run_command(dispatch, _with_progress(unit.argv) + unit.run_flags)
        if code != 0:
            raise ValueError(f"{unit.key}: `guider {unit.argv[0]}` exited with status {code}")
    if unit.action is not None:
        info = unit.action() or {}
    _finish(unit, log, digest, start, prefix, info)
    return "ran"


def _finish(unit: Unit, log: StageLog, digest: str, start: float, prefix: str, info: dict[str, Any]) -> None:
    """Record a unit as finished (with its wall time since ``start``)."""
    seconds = time.perf_counter() - start
    log.mark(unit.key, digest, {"argv": unit.argv}, seconds, info)
    print(f"{prefix}: finished in {seconds:.1f} s", flush=True)


def run_units_side_by_side(
    units: Sequence[Unit], log: StageLog, first: int, total: int, jobs: int, logs: Path, dispatch: Dispatch
) -> list[str]:
    """
    Run independent command units (training runs) in up to ``jobs`` spawned processes at once, each with its output
    in ``logs/<key>.log``; what happened to each (``"skipped"``, ``"ran"``), in order. Every run is seeded and
    single-threaded, so it computes what it would alone.

    :param units: Units with a command and no in-process action.
    :param first: Index of the first unit in the plan (for the progress lines).
    :param dispatch: Runs a ``guider`` sub-command (:data:`Dispatch`), in each spawned process: a module-level function.
    :raises ValueError: When a command fails (after the ones already running have finished; the rest do not start).
    """
    outcomes = ["skipped"] * len(units)
    logs.mkdir(parents=True, exist_ok=True)
    context = multiprocessing.get_context("spawn")
    failures: list[str] = []
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        running: dict[Future[int], tuple[int, str, float, Path]] = {}
        pending = list(enumerate(units))
        while pending or running:
            while pending and len(running) < jobs and not failures:
                position, unit = pending.pop(0)
                prefix = f"[reproduce {first + position}/{total}] {unit.key}"
                digest = _begin(unit, log, prefix)
                if digest is None:
                    continue
                argv = [*(unit.argv or []), *unit.run_flags]
                if argv and argv[0] in PROGRESS_COMMANDS and "--no-progress" not in argv:
                    argv.append("--no-progress")  # a bar redrawn in a log file is noise
                output = logs / f"{unit.key.replace('/', '_')}.log"
                print(f"{prefix}: running, output in {output}", flush=True)
                print(f"  $ guider {shlex.join(argv)}", flush=True)
                future = pool.submit(_run_command, dispatch, argv, str(output))
                running[future] = (position, digest, time.perf_counter(), output)
            if not running:
                break
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                position, digest, start, output = running.pop(future)
                unit = units[position]
                prefix = f"[reproduce {first + position}/{total}] {unit.key}"
                try:
                    code = future.result()
                except Exception as error:  # the command raised: its traceback is in the log
                    failures.append(f"{unit.key}: {type(error).__name__}: {error} (traceback in {output})")
                    continue
                if code != 0:
                    failures.append(f"{unit.key}: the command exited with status {code} (see {output})")
                    continue
                _finish(unit, log, digest, start, prefix, {})
                outcomes[position] = "ran"
    if failures:
        raise ValueError("; ".join(failures))
    return outcomes


def _runs_side_by_side(unit: Unit) -> bool:
    # Training units only: independent of each other, and each one command with no in-process action.
    return unit.stage == "train" and unit.argv is not None and unit.action is None


def reproduce_main(args: argparse.Namespace) -> int:
    """
    ``guider reproduce``: plan, then run (or print) the units.

    :param args: Parsed arguments.
    :return: Exit status.
    """
    preset, preset_path = load_reproduce_preset(args.preset)
    envs = list(ENVS) if args.env == "both" else [args.env]
    seeds = args.seeds if args.seeds is not None else preset["seeds"]
    unknown = sorted(set(seeds) - set(preset["seeds"]))
    if unknown:
        raise ValueError(f"--seeds {unknown} are not seeds of preset {preset_path.name} ({preset['seeds']})")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    out = Path(args.out or Path("results") / str(preset.get("name", preset_path.stem)))
    units = plan(preset, out, envs, seeds, args.workers, learner_process=args.learner_process, trials=args.trials)
    stages = set(args.stages or STAGES)
    selected = [u for u in units if u.stage in stages]
    log = StageLog(out / "stages.json")
    if args.dry_run:
        print(f"plan: preset {preset_path} -> {out} ({len(selected)} of {len(units)} units)")
        for unit in selected:
            print(f"- {unit.key}: {_status(unit, log)[0]}")
            if unit.argv is not None:
                print(f"    guider {shlex.join(unit.argv + unit.run_flags)}")
        return 0
    dispatch = getattr(args, "dispatch", None)
    if dispatch is None:  # a Namespace made by hand: only the guider parser knows the sub-commands the units run
        raise ValueError("guider reproduce needs args.dispatch (set by sb3_guider.commands.parser.build_parser)")
    out.mkdir(parents=True, exist_ok=True)
    # every invocation is kept: a run made in pieces (--stages, --seeds) lists all the commands that made it
    history = out / "command.json"
    runs = json.loads(history.read_text()).get("runs", []) if history.is_file() else []
    runs.append(
        {
            "argv": getattr(args, "argv", None) or ["guider", "reproduce"],
            "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "preset": str(preset_path),
            "preset_content": preset,
            "git_commit": versions().get("git_commit"),
        }
    )
    history.write_text(json.dumps({"runs": runs}, indent=2))
    start = time.perf_counter()
    outcomes: list[tuple[str, str]] = []
    index = 0
    while index < len(selected):
        batch = list(itertools.takewhile(_runs_side_by_side, selected[index:])) if args.jobs > 1 else []
        if len(batch) > 1:
            done = run_units_side_by_side(batch, log, index + 1, len(selected), args.jobs, out / "logs", dispatch)
            outcomes += [(unit.key, what) for unit, what in zip(batch, done, strict=True)]
            index += len(batch)
        else:
            outcomes.append((selected[index].key, run_unit(selected[index], log, index + 1, len(selected), dispatch)))
            index += 1
    ran = sum(1 for _, what in outcomes if what == "ran")
    print(
        json.dumps(
            {"out": str(out), "ran": ran, "skipped": len(outcomes) - ran, "seconds": round(time.perf_counter() - start, 1)}
        )
    )
    return 0


# ---------------------------------------------------------------------- the report
