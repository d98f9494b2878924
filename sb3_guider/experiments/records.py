"""
Run records: the small artifacts of a ``guider reproduce`` run folder as a committable report folder, and back.

:func:`collect_run` copies what is worth keeping of a run folder (``RUN``) into a report folder (``reports/NAME``):
the report and its figures, evaluation tables and CSVs, learning curves, run configurations, PGM files and their
validation, evolved functions with their comparisons and lineage, each evaluation's finished units and, with
``models=True``, the final checkpoints. Each ``results.jsonl`` (an evaluation's finished units, see
:mod:`sb3_guider.evaluation.runner`) travels as gzipped parts of :data:`PART_LINES` lines in ``results.jsonl.parts/``:
the file only grows, so its earlier parts keep their bytes and git stores only the new ones. Left out: training
checkpoints and replay buffers, TensorBoard logs, snapshots and label stores, folders moved aside as stale
(``*.stale-N``), and ``results.json`` (regenerable from the units).

:func:`restore_run` is the inverse: it puts a report folder back into a run folder (the parts joined into
``results.jsonl`` again), so that ``guider reproduce --out RUN`` finds those units done on any machine (a unit's hash
takes the paths inside the run folder relative to it and the configuration files by content) and an evaluation of
more seeds plays only the new ones. It never overwrites: a file of the run folder with other contents is a conflict,
and then nothing is copied.

``guider collect RUN REPORT_DIR [--models]`` and ``guider restore REPORT_DIR RUN`` run them.
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
from pathlib import Path

#: Suffixes of the files :func:`collect_run` keeps.
KEPT_SUFFIXES = frozenset({".md", ".json", ".png", ".csv", ".py", ".jsonl"})
#: Folders of a run folder that are never collected (training checkpoints and replay buffers, TensorBoard logs).
SKIPPED_DIRS = frozenset({"checkpoints", "tensorboard"})
#: Files collected although their suffix is not kept: the Policy Guidance Models.
KEPT_NAMES = frozenset({"pgm.pt"})
#: The final checkpoint of a training run (collected with ``models=True``).
MODEL_NAME = "final_model.zip"
#: Files left out although their suffix is kept (regenerable).
LEFT_OUT_NAMES = frozenset({"results.json"})
#: An evaluation's finished units (:data:`sb3_guider.evaluation.RESULTS_FILE`), collected as parts.
RESULTS_NAME = "results.jsonl"
#: The run's stages log (merged, not replaced, by a layered restore).
STAGES_NAME = "stages.json"
#: Suffix of the folder that holds a file's gzipped parts (``results.jsonl.parts/0000.jsonl.gz``, ...).
PARTS_SUFFIX = ".parts"
#: Lines per gzipped part.
PART_LINES = 200
#: Suffixes of the collected files whose machine paths are made portable (commands, reports, stage logs).
PORTABLE_SUFFIXES = frozenset({".md", ".json"})
#: What the run folder's absolute path becomes in them (the reports' commands read ``--out RUN``).
RUN_PLACEHOLDER = "RUN"


class RestoreConflict(FileExistsError):
    """
    Files of the run folder that exist with other contents than the report's (:func:`restore_run` copied nothing).

    :param message: The message.
    :param conflicts: The run folder's files that differ, in path order.
    """

    def __init__(self, message: str, conflicts: list[str]) -> None:
        super().__init__(message)
        self.conflicts = conflicts


#: Files at the top of a report folder that are notes about the run, not part of it (not restored).
NOTE_NAMES = frozenset({"README.md"})


def pack_parts(path: str | os.PathLike[str], folder: str | os.PathLike[str], part_lines: int = PART_LINES) -> int:
    """
    Write a text file as gzipped parts of ``part_lines`` lines (``0000.jsonl.gz``, ``0001.jsonl.gz``, ...).

    The parts are written with ``mtime=0``, so the same lines give the same bytes: as the file grows, its earlier
    parts stay as they were. Parts beyond the last one (left by a longer file) are deleted.

    :param path: The file (``results.jsonl``).
    :param folder: The parts folder (``results.jsonl.parts``), created if needed.
    :param part_lines: Lines per part.
    :return: The number of parts.
    :raises ValueError: ``part_lines`` is not a positive integer.
    """
    if isinstance(part_lines, bool) or not isinstance(part_lines, int) or part_lines < 1:
        raise ValueError(f"part_lines must be a positive integer, got {part_lines!r}")
    folder = Path(folder)
    lines = Path(path).read_bytes().splitlines(keepends=True)
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for number, start in enumerate(range(0, len(lines), part_lines)):
        names.append(f"{number:04d}.jsonl.gz")
        with gzip.GzipFile(folder / names[-1], "wb", mtime=0) as packed:
            packed.write(b"".join(lines[start : start + part_lines]))
    for old in folder.glob("*.jsonl.gz"):
        if old.name not in names:  # the file was rewritten shorter
            old.unlink()
    return len(names)


def unpack_parts(folder: str | os.PathLike[str]) -> bytes:
    """
    The contents of a file packed by :func:`pack_parts`: its parts unpacked and joined in order.

    :param folder: The parts folder (``results.jsonl.parts``).
    :return: The file's bytes.
    """
    contents = []
    for part in sorted(Path(folder).glob("*.jsonl.gz")):
        with gzip.open(part, "rb") as packed:
            contents.append(packed.read())
    return b"".join(contents)


def _skipped(relative: Path) -> bool:
    """Whether the file at ``relative`` lies in a folder :func:`collect_run` never looks into."""
    return bool(SKIPPED_DIRS & set(relative.parts)) or any(".stale-" in part for part in relative.parts)


def _kept(relative: Path, models: bool) -> bool:
    """Whether :func:`collect_run` copies the file at ``relative`` as it is."""
    if relative.name in LEFT_OUT_NAMES:
        return False
    return relative.suffix in KEPT_SUFFIXES or relative.name in KEPT_NAMES or (models and relative.name == MODEL_NAME)


def _run_root(folder: Path) -> Path:
    """The run folder that holds ``folder``: the nearest folder, ``folder`` itself first, with a stages log."""
    for candidate in (folder, *folder.parents):
        if (candidate / STAGES_NAME).is_file():
            return candidate
    return folder


def portable_text(text: str, run: Path, package_root: Path | None = None) -> str:
    """
    ``text`` with this machine's paths taken out: the run folder's absolute path becomes :data:`RUN_PLACEHOLDER`
    and the folder that holds the ``sb3_guider`` package (the repository, for a development install) is dropped, so
    ``/home/me/sb3_guider/sb3_guider/configs/eval/maritime.yml`` reads ``sb3_guider/configs/eval/maritime.yml``.

    :param text: A command, report or log.
    :param run: The run folder (resolved).
    :param package_root: The folder above the package (default: this installation's).
    """
    if package_root is None:
        package_root = Path(__file__).resolve().parents[2]
    return text.replace(str(run), RUN_PLACEHOLDER).replace(str(package_root) + os.sep, "")


def collect_run(
    run: str | os.PathLike[str], report: str | os.PathLike[str], models: bool = False, part_lines: int = PART_LINES
) -> int:
    """
    Copy the small artifacts of the run folder ``run`` into the report folder ``report``.

    Kept: files ending in one of :data:`KEPT_SUFFIXES` (but ``results.json``), ``pgm.pt``, with ``models`` each
    ``final_model.zip``; each ``results.jsonl`` as gzipped parts in ``results.jsonl.parts/`` (:func:`pack_parts`).
    Skipped: anything under :data:`SKIPPED_DIRS` or a ``*.stale-N`` folder. In the ``.md`` and ``.json`` files the
    machine's paths are made portable (:func:`portable_text`: the run folder, whose stages log marks it, reads ``RUN``);
    the results parts keep theirs, since their units are matched by content. Files already in ``report`` are
    overwritten; nothing there is deleted but the surplus parts of a results file. Symbolic links to folders are
    followed (a run may link training folders made elsewhere).

    :param run: The run folder (``guider reproduce --out RUN``) or a folder inside it (``RUN/maritime/eval``).
    :param report: The report folder (``reports/NAME``), created if needed.
    :param models: Also copy the final checkpoints (``final_model.zip``).
    :param part_lines: Lines per gzipped part of a results file.
    :return: The number of files written (each part counts).
    :raises NotADirectoryError: ``run`` is not a folder.
    """
    source, target = Path(run), Path(report)
    if not source.is_dir():
        raise NotADirectoryError(f"{source}: no such folder")
    root = _run_root(source.resolve())
    written = 0
    # os.walk with followlinks: pathlib's rglob does not follow links to folders
    files = sorted(Path(root) / name for root, _, names in os.walk(source, followlinks=True) for name in names)
    for path in files:
        relative = path.relative_to(source)
        if not path.is_file() or _skipped(relative):
            continue
        if path.name == RESULTS_NAME:
            written += pack_parts(path, target / f"{relative}{PARTS_SUFFIX}", part_lines)
        elif _kept(relative, models):
            (target / relative).parent.mkdir(parents=True, exist_ok=True)
            if relative.suffix in PORTABLE_SUFFIXES:
                (target / relative).write_text(portable_text(path.read_text(), root))
            else:
                shutil.copyfile(path, target / relative)
            written += 1
    return written


def _restore_plan(source: Path, target: Path) -> list[tuple[Path, Path]]:
    """(report file or parts folder, run file) for everything :func:`restore_run` puts back, in path order."""
    plan: list[tuple[Path, Path]] = []
    for path in sorted(source.rglob("*")):
        relative = path.relative_to(source)
        if path.is_dir() != (path.suffix == PARTS_SUFFIX) or any(parent.suffix == PARTS_SUFFIX for parent in relative.parents):
            continue  # plain folders (their files come one by one), the files of a parts folder (read with it)
        if len(relative.parts) == 1 and (path.name in NOTE_NAMES or path.suffix == ".py"):
            continue  # the report folder's own notes and scripts
        plan.append((path, target / (relative.with_suffix("") if path.suffix == PARTS_SUFFIX else relative)))
    return plan


def _contents(path: Path) -> bytes:
    """A report file's bytes; for a parts folder, the file it packs."""
    return unpack_parts(path) if path.is_dir() else path.read_bytes()


def restore_run(report: str | os.PathLike[str], run: str | os.PathLike[str], over: bool = False) -> int:
    """
    Put the report folder ``report`` (written by :func:`collect_run`) back into the run folder ``run``.

    Every file is copied to the same place under ``run`` and each ``*.parts`` folder becomes the file it packs
    (``results.jsonl``); the report folder's own notes and scripts at its top (``README.md``, ``*.py``) are not.
    A file that is already there with the same contents is left alone.

    :param report: The report folder (``reports/NAME``).
    :param run: The run folder, created if needed.
    :param over: ``report`` records a run that went on from the one ``run`` holds (``reports/guider`` over
        ``reports/paper``): its files replace the run's, but nothing finished is dropped: each ``results.jsonl`` gets
        the report's units it lacks appended, and ``stages.json`` keeps its entries, the report's added or replacing.
    :return: The number of files written (0: everything was already there).
    :raises NotADirectoryError: ``report`` is not a folder.
    :raises RestoreConflict: A :class:`FileExistsError` naming every file of ``run`` that exists with other contents
        (nothing is copied then); never with ``over``.
    """
    source, target = Path(report), Path(run)
    if not source.is_dir():
        raise NotADirectoryError(f"{source}: no such folder")
    wanted = [(destination, _contents(path)) for path, destination in _restore_plan(source, target)]
    existing = {d: d.read_bytes() for d, _ in wanted if d.is_file()}
    conflicts = [str(d) for d, contents in wanted if d in existing and existing[d] != contents]
    if conflicts and not over:
        raise RestoreConflict(f"files of {target} differ from {source}, nothing copied: {conflicts}", conflicts)
    written = 0
    for destination, contents in wanted:
        if destination in existing:
            if existing[destination] != contents:
                contents = _layered(destination, existing[destination], contents)
            if existing[destination] == contents:
                continue  # the same contents (or laid over before)
        destination.parent.mkdir(parents=True, exist_ok=True)
        destination.write_bytes(contents)
        written += 1
    return written


def _layered(path: Path, existing: bytes, contents: bytes) -> bytes:
    """What the run's file ``path`` (now ``existing``) becomes under a report that went on from it (see
    :func:`restore_run`'s ``over``)."""
    if path.name == RESULTS_NAME:  # finished units: the run's, then those only the report has
        have = set(existing.splitlines())
        return existing + b"".join(line + b"\n" for line in contents.splitlines() if line not in have)
    if path.name == STAGES_NAME:
        return json.dumps({**json.loads(existing), **json.loads(contents)}, indent=2).encode()
    return contents


def restorable_files(report: str | os.PathLike[str]) -> list[Path]:
    """
    What :func:`restore_run` would put back from ``report``, relative to the run folder (a parts folder as the file
    it packs): empty for a folder that holds no record of a run.

    :param report: The report folder.
    """
    source = Path(report)
    return [destination.relative_to(source) for _, destination in _restore_plan(source, source)]


def run_folder_marks(folder: str | os.PathLike[str]) -> list[Path]:
    """
    What marks ``folder`` as a run folder rather than a report folder: the files and folders that :func:`collect_run`
    never writes (a ``results.jsonl``, ``checkpoints/``, ``tensorboard/``), relative to it, in path order.

    :param folder: A folder.
    """
    root = Path(folder)
    marks = []
    for parent, folders, files in os.walk(root):
        marks += [Path(parent, name).relative_to(root) for name in folders if name in SKIPPED_DIRS]
        marks += [Path(parent, name).relative_to(root) for name in files if name == RESULTS_NAME]
        folders[:] = [name for name in folders if name not in SKIPPED_DIRS]  # not into checkpoints or logs
    return sorted(marks)
