"""Put a committed ``guider reproduce`` result back into a run folder, so that the run goes on from it on any machine
(the inverse of ``collect_run.py``).

Copied back: ``stages.json``, the PGMs and their validation, the evolved functions, each training run's final model and
learning curve, the evaluation tables and each evaluation's finished units (``results.jsonl.parts/*.jsonl.gz`` ->
``results.jsonl``).
Unit hashes are portable (paths inside the run folder count relative to it, configs by content), so ``guider reproduce
--dry-run --out RUN_DIR`` then shows those units as done, a new training seed trains only itself, and an evaluation of
more seeds plays only the new ones. The report folder's own notes and scripts at its top (``README.md``, ``*.py``) are
not copied.

Nothing is lost: a file that already exists in the run folder with other contents is a conflict, and when there is one
nothing is copied at all.

    python reports/restore_run.py reports/NAME RUN_DIR
"""

import gzip
import shutil
import sys
from pathlib import Path

PARTS = ".parts"


def _contents(path: Path) -> bytes:
    """A file's bytes; for a ``*.parts`` folder, its gzipped parts unpacked and joined in order."""
    if path.is_dir():
        parts = []
        for part in sorted(path.glob("*.jsonl.gz")):
            with gzip.open(part, "rb") as packed:
                parts.append(packed.read())
        return b"".join(parts)
    return path.read_bytes()


def restore(source: Path, target: Path) -> int:
    """
    Copy the report folder ``source`` into the run folder ``target``; the number of files written.

    :raises FileExistsError: Naming every file of ``target`` that exists with other contents (nothing is copied then).
    """
    plan: list[tuple[Path, Path]] = []
    for path in sorted(source.rglob("*")):
        relative = path.relative_to(source)
        if path.is_dir() != (path.suffix == PARTS) or any(parent.suffix == PARTS for parent in relative.parents):
            continue  # plain folders (their files come one by one), the files of a parts folder (read with it)
        if len(relative.parts) == 1 and (path.name == "README.md" or path.suffix == ".py"):
            continue
        plan.append((path, target / (relative.with_suffix("") if path.suffix == PARTS else relative)))
    conflicts = [str(d) for p, d in plan if d.is_file() and d.read_bytes() != _contents(p)]
    if conflicts:
        raise FileExistsError(f"files of {target} differ from {source}, nothing copied: {conflicts}")
    written = 0
    for path, destination in plan:
        if destination.is_file():
            continue  # the same contents
        destination.parent.mkdir(parents=True, exist_ok=True)
        if path.is_dir():
            destination.write_bytes(_contents(path))
        else:
            shutil.copyfile(path, destination)
        written += 1
    return written


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    try:
        print(f"{restore(Path(sys.argv[1]), Path(sys.argv[2]))} files written into {sys.argv[2]}")
    except FileExistsError as error:
        sys.exit(f"restore_run.py: {error}")
