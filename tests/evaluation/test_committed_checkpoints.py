"""The committed paper-preset checkpoints still play the committed episodes, row for row.

``reports/paper/`` holds the final models, the evolved risk functions and the evaluation of ``guider reproduce
--preset paper`` (``<world>/eval/episodes.csv``: 42,000 episodes per world, at commit ``2e44f07``). Each slice here is
played as that evaluation played it: the method specs are the ``--method-json`` arguments of the reproduce plan's
evaluate unit with the run folder ``reports/paper`` (labels, training seeds, checkpoint and program files), the
protocol is the preset's, loaded with its trials, and the episodes go through :func:`sb3_guider.evaluation.evaluate`
and :func:`sb3_guider.evaluation.write_tables`; only the slice of conditions and trials is smaller. Every column of
``episodes.csv`` but the timing (``time_ms``) must come out identical.

GUIDER is the PGM-guided IQN (Phase 1) acting with the evolved risk function (Phase 2); ART-IQN is stateful (its
forecaster keeps per-robot state across steps). ``robots=12`` is the most crowded condition.

The episodes run in a child process with Intel MKL's conditional numerical reproducibility mode
``MKL_CBWR=COMPATIBLE`` (read when MKL starts, hence the child). The committed rows were played on Intel Xeon CPUs;
on an AMD EPYC with AVX-512, MKL's default kernels round the network's float32 sums differently (action values differ
by ~3e-5), which turns exact ties of the argmax into other actions: Terrestrial ART-IQN seed 0, ``robots=12``, trials
0 and 8 took another action for one robot (energy 110 instead of 112 in trial 0). In the ``COMPATIBLE`` mode every
row reproduces there, as it does at the code of ``2e44f07``.
"""

from __future__ import annotations

import csv
import gzip
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_guider.evaluation import MethodSpec
from sb3_guider.experiments.reproduction import load_reproduce_preset, plan

PAPER = Path(__file__).resolve().parents[2] / "reports" / "paper"
#: (label, training seed) of the methods replayed on each world.
METHODS = (("GUIDER", 0), ("ART-IQN", 0))
#: Condition -> trials replayed (the condition's first ones).
SLICE = {"robots=3": 3, "robots=12": 1}
#: Columns that depend on the machine's speed, not on the episode.
TIMING = {"time_ms"}

# The child: the evaluation of ``guider evaluate`` (load_protocol with the unit's trials, MethodSpec from each
# --method-json, evaluate, then the tables) on the slice.
CHILD = """
import dataclasses, json, sys
from sb3_guider.evaluation import MethodSpec, evaluate, load_protocol, write_tables
request = json.loads(open(sys.argv[1]).read())
protocol = load_protocol(request["protocol"], trials=request["trials"])
conditions = tuple(dataclasses.replace(protocol.condition(name), trials=n) for name, n in request["slice"].items())
results = evaluate([MethodSpec(**spec) for spec in request["methods"]], dataclasses.replace(protocol, conditions=conditions),
                   workers=1, chunk_size=request["chunk_size"], progress=False)
write_tables(results, request["out"])
"""


def _evaluate_unit(world: str) -> list[str]:
    """The argv of the paper run's ``<world>/evaluate`` unit, with the run folder ``reports/paper``."""
    preset, _ = load_reproduce_preset("paper")
    units = plan(preset, PAPER, [world], preset["seeds"], None)
    return next(unit.argv for unit in units if unit.key == f"{world}/evaluate")


def _flag(argv: list[str], name: str, default: str | None = None) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else default


def _committed_keys(world: str) -> bytes:
    """The committed evaluation's finished units (``results.jsonl``), as bytes."""
    parts = sorted((PAPER / world / "eval" / "results.jsonl.parts").glob("*.jsonl.gz"))
    return b"".join(gzip.open(part).read() for part in parts)


@pytest.mark.parametrize("world", ["maritime", "terrestrial"])
def test_the_committed_checkpoints_replay_the_committed_episodes(world, tmp_path):
    argv = _evaluate_unit(world)
    specs = [json.loads(argv[i + 1]) for i, arg in enumerate(argv) if arg == "--method-json"]
    chosen = [spec for spec in specs if (spec["label"], spec.get("seed")) in METHODS]
    assert len(chosen) == len(METHODS)
    assert any("program" in spec["kwargs"] for spec in chosen)  # an evolved risk function
    # the committed files are the ones evaluated: a spec's key hashes its checkpoint and program by content
    committed = _committed_keys(world)
    for spec in chosen:
        key = MethodSpec(**spec).key
        assert f'"method": "{key}"'.encode() in committed, f"{spec['label']} seed {spec['seed']}: {key} not evaluated"

    request = {
        "protocol": _flag(argv, "--protocol"),
        "trials": int(_flag(argv, "--trials")),
        "chunk_size": int(_flag(argv, "--chunk-size", "25")),
        "methods": chosen,
        "slice": SLICE,
        "out": str(tmp_path / "eval"),
    }
    (tmp_path / "request.json").write_text(json.dumps(request))
    threads = dict.fromkeys(("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"), "1")
    env = {**os.environ, **threads, "MKL_CBWR": "COMPATIBLE"}
    child = subprocess.run(
        [sys.executable, "-c", CHILD, str(tmp_path / "request.json")], env=env, capture_output=True, text=True, timeout=300
    )
    assert child.returncode == 0, child.stderr

    with open(tmp_path / "eval" / "episodes.csv", newline="") as handle:
        played = list(csv.DictReader(handle))
    assert len(played) == len(METHODS) * sum(SLICE.values())
    with open(PAPER / world / "eval" / "episodes.csv", newline="") as handle:
        rows = {(r["label"], r["method_seed"], r["condition"], r["trial"]): r for r in csv.DictReader(handle)}
    for row in played:
        want = rows[(row["label"], row["method_seed"], row["condition"], row["trial"])]
        assert set(row) == set(want)
        differ = {
            column: (row[column], want[column]) for column in row if column not in TIMING and row[column] != want[column]
        }
        assert not differ, (
            f"{world} {row['label']} seed {row['method_seed']} {row['condition']} trial {row['trial']}: {differ}"
        )
