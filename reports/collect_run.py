"""Copy the small artifacts of a ``guider reproduce`` run into ``reports/`` (what gets committed).

Kept: the report and figures, evaluation tables and CSVs, learning curves, run configurations, PGM files and their
validation, evolved functions with their comparisons and lineage, each evaluation's finished units (``results.jsonl``
as gzipped parts of ``PART_LINES`` lines in ``results.jsonl.parts/``, so that a later evaluation of more seeds on
another machine plays only the new ones, see ``restore_run.py``: the file only grows, so earlier parts keep their bytes
and git stores only the new ones), and with ``--models`` the final checkpoints.
Left out: training checkpoints and replay buffers, TensorBoard logs, snapshots and label stores, stale folders,
``results.json`` (regenerable, see reports/.gitignore).

    python reports/collect_run.py RUN_DIR reports/NAME [--models]
"""

import gzip
import os
import shutil
import sys
from pathlib import Path

KEPT = {".md", ".json", ".png", ".csv", ".py", ".jsonl"}
SKIPPED_DIRS = {"checkpoints", "tensorboard"}
RESULTS = "results.jsonl"
PARTS = ".parts"
PART_LINES = 200


def _pack(path: Path, folder: Path) -> int:
    """Write ``path`` as gzipped parts of ``PART_LINES`` lines into ``folder``; the number of parts."""
    lines = path.read_bytes().splitlines(keepends=True)
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for number, start in enumerate(range(0, len(lines), PART_LINES)):
        names.append(f"{number:04d}.jsonl.gz")
        # mtime=0: the same lines give the same bytes, so an unchanged part leaves git nothing to commit
        with gzip.GzipFile(folder / names[-1], "wb", mtime=0) as packed:
            packed.write(b"".join(lines[start : start + PART_LINES]))
    for old in folder.glob("*.jsonl.gz"):
        if old.name not in names:  # the file was rewritten shorter
            old.unlink()
    return len(names)


def collect(source: Path, target: Path, models: bool = False) -> int:
    """Copy the kept files of the run folder ``source`` into ``target``; the number of files written."""
    copied = 0
    # os.walk with followlinks: a run may link training folders made elsewhere (pathlib's rglob does not follow them)
    files = sorted(Path(root) / name for root, _, names in os.walk(source, followlinks=True) for name in names)
    for path in files:
        relative = path.relative_to(source)
        if not path.is_file() or SKIPPED_DIRS & set(relative.parts) or any(".stale-" in p for p in relative.parts):
            continue
        if path.name == RESULTS:
            copied += _pack(path, target / f"{relative}{PARTS}")
            continue
        keep = path.suffix in KEPT or path.name == "pgm.pt" or (models and path.name == "final_model.zip")
        if keep and path.name != "results.json":
            (target / relative).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, target / relative)
            copied += 1
    return copied


if __name__ == "__main__":
    source, target = Path(sys.argv[1]), Path(sys.argv[2])
    copied = collect(source, target, models="--models" in sys.argv[3:])
    size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file())
    print(f"{copied} files, {size / 1e6:.1f} MB in {target}")
