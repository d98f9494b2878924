"""Whether Optuna's own mechanisms end a study shared by several processes with exactly its total of trials.

``guider tune`` hands trials out as tickets (WAITING trials claimed under a lock, see
:mod:`sb3_guider.experiments.tuning`). This script measures the alternatives on the storages ``guider tune`` uses
(SQLite RDB, its default; Optuna's journal file): ``--processes`` processes start together on one fresh study, each
running trials whose objective sleeps a random time of up to ``--sleep`` seconds, and every repetition counts what
the study ended with. Variants:

- ``max_trials_complete``: ``study.optimize(..., callbacks=[MaxTrialsCallback(n)])`` (its default states, COMPLETE);
- ``max_trials_not_failed``: the same with ``states=(COMPLETE, PRUNED, RUNNING, WAITING)``: a running trial of another
  process counts too (what the tickets count);
- ``ask_enqueued``: the study starts with ``n`` enqueued (WAITING) trials, as the tickets and
  ``RetryHeartbeatStaleTrialCallback`` leave them, and every process takes them with ``study.ask()`` (Optuna's own
  ``WAITING -> RUNNING`` pop, without the tickets' lock) until ``ask`` creates a new trial instead.

Counted per repetition: ``overshoot`` (trials run beyond ``n``), ``lost`` (fewer than ``n`` run), ``duplicated``
(one trial number run by two processes) and ``extra_created`` (``ask_enqueued``: trials ``ask`` created although
every ticket had been taken: the overshoot of a queue without the lock). It also prints whether each storage
implements Optuna's heartbeat (``RetryHeartbeatStaleTrialCallback`` needs it to retry a killed process's trial).

Usage: ``python benchmarks/optuna_max_trials.py [--repeats 30] [--trials 8] [--processes 2] [--sleep 0.05]
[--storages sqlite journal] [--variants ...] [--out FILE]``; prints JSON.
"""

from __future__ import annotations

import argparse
import datetime
import json
import multiprocessing
import platform
import random
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import optuna
from optuna.study import MaxTrialsCallback
from optuna.trial import TrialState

VARIANTS = ("max_trials_complete", "max_trials_not_failed", "ask_enqueued")
STORAGES = ("sqlite", "journal")
STUDY = "race"


def open_storage(kind: str, folder: Path) -> optuna.storages.BaseStorage:
    """The storage ``guider tune`` opens for ``kind`` (the same engine options for SQLite)."""
    if kind == "sqlite":
        url = f"sqlite:///{folder / 'study.db'}"
        return optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": 60}})
    from optuna.storages.journal import JournalFileBackend

    return optuna.storages.JournalStorage(JournalFileBackend(str(folder / "study.log")))


def worker(kind: str, folder: str, variant: str, n: int, sleep: float, start_at: float, log: str) -> None:
    """One process of the study: run trials as ``variant`` says, writing ``number`` of each trial it runs to ``log``."""
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    rng = random.Random()
    study = optuna.load_study(study_name=STUDY, storage=open_storage(kind, Path(folder)))
    ran: list[int] = []
    extra: list[int] = []

    def objective(trial: optuna.Trial) -> float:
        ran.append(trial.number)
        time.sleep(rng.uniform(0.0, sleep))
        return trial.suggest_float("x", 0.0, 1.0)

    time.sleep(max(0.0, start_at - time.time()))  # every process starts at once
    if variant == "ask_enqueued":
        while True:
            trial = study.ask()
            if "ticket" not in trial.user_attrs:  # no WAITING trial was left: ask created one
                extra.append(trial.number)
                study.tell(trial, state=TrialState.FAIL)
                break
            try:
                study.tell(trial, objective(trial))
            except (optuna.exceptions.UpdateFinishedTrialError, ValueError):
                pass  # another process popped the same trial and finished it first ("Cannot tell a COMPLETE trial")
    else:
        states: tuple[TrialState, ...] = (TrialState.COMPLETE,)
        if variant == "max_trials_not_failed":
            states = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING, TrialState.WAITING)
        study.optimize(objective, callbacks=[MaxTrialsCallback(n, states=states)])
    Path(log).write_text(json.dumps({"ran": ran, "extra": extra}))


def repetition(kind: str, variant: str, n: int, processes: int, sleep: float) -> dict[str, int]:
    """One fresh study run by ``processes`` processes; what it ended with."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        study = optuna.create_study(study_name=STUDY, storage=open_storage(kind, folder))
        if variant == "ask_enqueued":
            for _ in range(n):
                study.enqueue_trial({}, user_attrs={"ticket": True})
        context = multiprocessing.get_context("spawn")
        start_at = time.time() + 3.0  # after every spawned process has imported optuna
        logs = [str(folder / f"w{i}.json") for i in range(processes)]
        jobs = [context.Process(target=worker, args=(kind, str(folder), variant, n, sleep, start_at, log)) for log in logs]
        for job in jobs:
            job.start()
        for job in jobs:
            job.join()
        if any(job.exitcode != 0 for job in jobs):
            raise RuntimeError(f"a worker failed ({kind}, {variant})")
        runs: Counter[int] = Counter()
        extra = 0
        for log in logs:
            data = json.loads(Path(log).read_text())
            runs.update(data["ran"])
            extra += len(data["extra"])
        ran = sum(runs.values())
        return {
            "ran": ran,
            "overshoot": max(0, len(runs) - n),
            "lost": max(0, n - len(runs)),
            "duplicated": sum(count - 1 for count in runs.values()),
            "extra_created": extra,
        }


def has_heartbeat(kind: str) -> bool:
    """Whether the storage implements Optuna's heartbeat (``record_heartbeat``), which stale-trial retries need."""
    with tempfile.TemporaryDirectory() as tmp:
        return callable(getattr(open_storage(kind, Path(tmp)), "record_heartbeat", None))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--trials", type=int, default=8, help="the study's total n")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--sleep", type=float, default=0.05, help="most seconds an objective sleeps")
    parser.add_argument("--storages", nargs="+", choices=STORAGES, default=list(STORAGES))
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args()
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    results: dict[str, Any] = {}
    for kind in args.storages:
        for variant in args.variants:
            print(f"[optuna_max_trials] {kind}/{variant}: {args.repeats} repetitions ...", file=sys.stderr, flush=True)
            reps = [repetition(kind, variant, args.trials, args.processes, args.sleep) for _ in range(args.repeats)]
            results[f"{kind}/{variant}"] = {
                "repetitions": len(reps),
                **{
                    f"{key}_runs": sum(1 for r in reps if r[key])  # repetitions where it happened
                    for key in ("overshoot", "lost", "duplicated", "extra_created")
                },
                **{f"{key}_total": sum(r[key] for r in reps) for key in ("overshoot", "lost", "duplicated", "extra_created")},
                "max_trials_run": max(r["ran"] for r in reps),
            }
    report = {
        "benchmark": "optuna_max_trials",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "optuna": optuna.__version__,
        "python": platform.python_version(),
        "settings": {"trials": args.trials, "processes": args.processes, "sleep_s": args.sleep, "repeats": args.repeats},
        "heartbeat": {kind: has_heartbeat(kind) for kind in args.storages},
        "results": results,
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
