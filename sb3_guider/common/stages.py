"""
Run bookkeeping shared by the pipelines: configuration hashes, file digests, model-file checks and ``stages.json``.

A stage (or work unit) is finished when ``stages.json`` holds it with the hash of the configuration it ran with; a
rerun skips it, a changed configuration or input file (hashed by content) runs it again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any


def config_hash(config: dict[str, Any]) -> str:
    """
    Short, stable hash of a JSON-serialisable configuration (sorted keys, so dict order does not matter).

    :param config: The configuration.
    :return: The first 16 hex digits of its SHA-1.
    """
    text = json.dumps(config, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def check_model_file(path: str | os.PathLike[str], option: str) -> str:
    """
    Refuse, in one sentence, a model file that is not there (SB3's ``load`` would raise ``FileNotFoundError`` on
    ``PATH.zip`` from deep inside) or is not a saved model (a zip archive).

    :param path: The path as given (SB3 also accepts it without its ``.zip``).
    :param option: What names it, for the message (``--checkpoint``).
    :return: The path of the file that exists.
    :raises ValueError: no such file, or not a zip archive.
    """
    import zipfile

    text = os.fspath(path)
    found = next((p for p in (text, f"{text}.zip") if os.path.isfile(p)), None)
    if found is None:
        raise ValueError(f"{option} {text}: no such file (a model saved by SB3's save(), e.g. final_model.zip)")
    if not zipfile.is_zipfile(found):
        raise ValueError(f"{option} {found}: not a saved model (SB3 saves a .zip archive)")
    return found


def file_digest(path: str, chunk: int = 1 << 20) -> str:
    """
    SHA-1 of a file's bytes (so that a replaced checkpoint of the same name counts as a changed config).

    :param path: The file.
    :param chunk: Read size.
    :return: The hex digest.
    """
    digest = hashlib.sha1()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


class StageLog:
    """
    ``stages.json``: finished stages (or work units) with the hash of their configuration.

    :param path: The file (created on the first :meth:`mark`).
    :param order: Stages in pipeline order: :meth:`start` of one forgets it and every later one. ``None``: units are
        independent and :meth:`start` forgets only the unit itself.

    Several processes may share one file (pieces of a run started side by side): each change is merged into the file
    as it is on disk, under a lock where the platform has ``fcntl``, so no process drops another's entries.
    """

    def __init__(self, path: Path, order: Sequence[str] | None = None) -> None:
        self.path, self.order = path, list(order) if order is not None else None

    @property
    def entries(self) -> dict[str, Any]:
        """The entries as they are on disk now (another process may have added some)."""
        return json.loads(self.path.read_text()) if self.path.exists() else {}

    def finished(self, stage: str, digest: str) -> bool:
        """Whether ``stage`` finished with this configuration hash."""
        entry = self.entries.get(stage, {})
        return entry.get("hash") == digest and "finished" in entry

    def begin(self, stage: str, digest: str) -> None:
        """Record that ``stage`` started with this hash (not finished: a rerun with the same hash resumes it)."""
        self._write({stage: {"hash": digest, "started": time.time()}})

    def start(self, stage: str) -> None:
        """Forget ``stage`` (and every later stage of ``order``): a crash mid-stage must not leave them marked finished."""
        names = [stage] if self.order is None else self.order[self.order.index(stage) :]
        self._write(dict.fromkeys(names))

    def mark(self, stage: str, digest: str, config: dict[str, Any], seconds: float, info: dict[str, Any]) -> None:
        """Record a finished stage."""
        entry = {"hash": digest, "config": config, "seconds": round(seconds, 3), "finished": time.time(), **info}
        self._write({stage: entry})

    def _write(self, changes: dict[str, Any]) -> None:
        """Apply ``changes`` (``None`` forgets a stage) to the file as it is now."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with _locked(self.path.with_suffix(".json.lock")):
            entries = self.entries
            for stage, entry in changes.items():
                if entry is None:
                    entries.pop(stage, None)
                else:
                    entries[stage] = entry
            tmp = self.path.with_suffix(f".json.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(entries, indent=2, default=str))
            os.replace(tmp, self.path)  # atomic: a crash leaves the old or the new file, never half of one


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive lock on ``path`` across processes (``fcntl.flock``; without ``fcntl``, e.g. on Windows, none)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
