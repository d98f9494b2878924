"""
One-off, kept for the record: re-key a ``guider reproduce`` run folder made before commit ``d26e96e`` to its hashes.

Before, a unit's hash took the absolute paths in its command and left the training config's content out, and an
evaluation's method and unit keys took the paths of its checkpoints. This recomputes the old hashes of every unit of
the paper preset and rewrites ``stages.json`` entries that match them with the new ones, then re-keys every
``results.jsonl`` line (and the method key of its episodes) whose key the old formula reproduces; a line that matches
neither formula stops it. Run with the new code, with nothing else writing the folder; ``DRY=1`` only prints. The same
steps, before a clean-up of the code, ran as ``/work/runs/migrate_keys.py`` on ``/work/runs/paper``: all 14 stored
hashes and all 720 ``results.jsonl`` lines matched the old formula; this copy, run afterwards, finds nothing to do.

    python reports/paper/migrate_keys.py [RUN_DIR]
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any

from sb3_guider.commands import StageLog, config_hash, file_digest
from sb3_guider.commands.reproduce import ENVS, Unit, load_reproduce_preset, plan
from sb3_guider.evaluation.methods import MethodSpec, file_fingerprints
from sb3_guider.evaluation.protocol import load_protocol
from sb3_guider.evaluation.runner import RESULTS_FILE, WorkUnit, work_units

PRESET = Path(__file__).resolve().parents[2] / "zoo_configs" / "reproduce" / "paper.yml"


def legacy_digest(unit: Unit) -> str:
    """A unit's hash before ``d26e96e``: its argv as is, the input files (without the config / protocol) by path."""
    inputs = unit.inputs[1:] if unit.stage in ("train", "evaluate") else unit.inputs
    return config_hash({"argv": unit.argv, "inputs": {str(p): file_digest(str(p)) for p in inputs}})


def legacy_spec_key(spec: MethodSpec) -> str:
    """A method key before ``d26e96e``: the spec with its file paths."""
    return hashlib.sha256(json.dumps(spec.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def legacy_unit_key(unit: WorkUnit) -> str:
    """An evaluation unit's key before ``d26e96e``: the spec with its paths, plus the files' contents."""
    payload: dict[str, Any] = {
        "method": unit.spec.to_dict(),
        "files": file_fingerprints(unit.spec),
        "world": unit.world,
        "rewards": unit.rewards,
        "condition": unit.condition.fingerprint(),
        "seeds": [unit.condition.seed_start + unit.first_trial, unit.condition.seed_start + unit.last_trial],
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:24]


def rekey_stages(out: Path, preset: dict[str, Any], dry: bool) -> None:
    """Give every ``stages.json`` entry whose hash is a unit's old one that unit's new hash."""
    log = StageLog(out / "stages.json")
    entries, changes = log.entries, {}
    for seeds in ([0, 1], [0, 1, 2], [0, 1, 2, 3, 4]):  # the seed sets evaluations were run with
        for unit in plan(preset, out, list(ENVS), seeds, None):
            entry = entries.get(unit.key)
            if not entry or unit.always or unit.missing_inputs() or unit.key in changes:
                continue
            if entry.get("hash") == legacy_digest(unit):
                changes[unit.key] = {**entry, "hash": unit.digest()}
                print(f"stages.json: {unit.key} {entry['hash']} -> {changes[unit.key]['hash']}")
    if changes and not dry:
        shutil.copyfile(out / "stages.json", out / "stages.json.before-rekey")
        log._write(changes)


def rekey_results(out: Path, preset: dict[str, Any], dry: bool) -> None:
    """Re-key every evaluation's ``results.jsonl`` (unit keys and the episodes' method keys)."""
    for env in ENVS:
        results = out / env / "eval" / RESULTS_FILE
        if not results.is_file():
            continue
        argv = next(u for u in plan(preset, out, [env], [0, 1, 2, 3, 4], None) if u.stage == "evaluate").argv
        assert argv is not None
        trials = int(argv[argv.index("--trials") + 1]) if "--trials" in argv else None
        chunk = int(argv[argv.index("--chunk-size") + 1]) if "--chunk-size" in argv else 25
        protocol = load_protocol(argv[argv.index("--protocol") + 1], trials=trials)
        records = [json.loads(line) for line in results.read_text().splitlines()]
        specs = {json.dumps(r["method"], sort_keys=True): MethodSpec(**r["method"]) for r in records}
        new_unit_keys = {legacy_unit_key(u): u.key for u in work_units(list(specs.values()), protocol, chunk)}
        new_method_keys = {legacy_spec_key(s): s.key for s in specs.values()}
        changed = 0
        for record in records:
            if record["key"] in new_unit_keys:
                record["key"] = new_unit_keys[record["key"]]
                for episode in record["episodes"]:
                    episode["method"] = new_method_keys[episode["method"]]
                changed += 1
            elif record["key"] not in new_unit_keys.values():
                raise SystemExit(f"{results}: a line matches neither formula: {record['key']} {record['method']}")
        print(f"{results}: {changed} of {len(records)} lines re-keyed")
        if changed and not dry:
            shutil.copyfile(results, results.with_suffix(".jsonl.before-rekey"))
            tmp = results.with_suffix(".jsonl.tmp")
            tmp.write_text("".join(json.dumps(record) + "\n" for record in records))
            tmp.replace(results)


if __name__ == "__main__":
    run_dir = Path(sys.argv[1] if len(sys.argv) > 1 else "/work/runs/paper")
    paper, _ = load_reproduce_preset(str(PRESET))
    dry_run = bool(os.environ.get("DRY"))
    rekey_stages(run_dir, paper, dry_run)
    rekey_results(run_dir, paper, dry_run)
