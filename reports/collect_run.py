"""Copy the small artifacts of a ``guider reproduce`` run into ``reports/`` (what gets committed).

Kept: the report and figures, evaluation tables and CSVs, learning curves, run configurations, PGM files and their
validation, evolved functions with their comparisons and lineage, and with ``--models`` the final checkpoints.
Left out: training checkpoints and replay buffers, TensorBoard logs, snapshots and label stores, stale folders,
``results.jsonl``/``results.json`` (regenerable, see reports/.gitignore).

    python reports/collect_run.py RUN_DIR reports/NAME [--models]
"""

import os
import shutil
import sys
from pathlib import Path

KEPT = {".md", ".json", ".png", ".csv", ".py", ".jsonl"}
SKIPPED_DIRS = {"checkpoints", "tensorboard"}

if __name__ == "__main__":
    source, target = Path(sys.argv[1]), Path(sys.argv[2])
    models = "--models" in sys.argv[3:]
    copied = 0
    # os.walk with followlinks: a run may link training folders made elsewhere (pathlib's rglob does not follow them)
    files = sorted(Path(root) / name for root, _, names in os.walk(source, followlinks=True) for name in names)
    for path in files:
        relative = path.relative_to(source)
        if not path.is_file() or SKIPPED_DIRS & set(relative.parts) or any(".stale-" in p for p in relative.parts):
            continue
        keep = path.suffix in KEPT or path.name == "pgm.pt" or (models and path.name == "final_model.zip")
        if keep and path.name not in {"results.jsonl", "results.json"}:
            (target / relative).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, target / relative)
            copied += 1
    size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file())
    print(f"{copied} files, {size / 1e6:.1f} MB in {target}")
