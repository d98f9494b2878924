"""Sub-commands of the ``guider`` command line that drive whole pipelines.

``guider distill`` (:mod:`sb3_guider.commands.distill`): collect snapshots, label them, train and validate the
Policy Guidance Model, as resumable stages. ``guider train`` (:mod:`sb3_guider.commands.train`): train IQN or IEQN
on the curriculum with checkpoints, optional PGM guidance and resume. ``guider tune``
(:mod:`sb3_guider.commands.tune`): Optuna studies of the guidance settings. ``guider reproduce``
(:mod:`sb3_guider.commands.reproduce`): the whole pipeline as resumable units, with a report.

Each module exposes ``add_<name>_parser(subparsers)``; heavy imports (torch, SB3) happen inside the command, so that
``guider --help`` stays fast.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Sequence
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
    """

    def __init__(self, path: Path, order: Sequence[str] | None = None) -> None:
        self.path, self.order = path, list(order) if order is not None else None
        self.entries: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}

    def finished(self, stage: str, digest: str) -> bool:
        """Whether ``stage`` finished with this configuration hash."""
        entry = self.entries.get(stage, {})
        return entry.get("hash") == digest and "finished" in entry

    def begin(self, stage: str, digest: str) -> None:
        """Record that ``stage`` started with this hash (not finished: a rerun with the same hash resumes it)."""
        self.entries[stage] = {"hash": digest, "started": time.time()}
        self._write()

    def start(self, stage: str) -> None:
        """Forget ``stage`` (and every later stage of ``order``): a crash mid-stage must not leave them marked finished."""
        names = [stage] if self.order is None else self.order[self.order.index(stage) :]
        for name in names:
            self.entries.pop(name, None)
        self._write()

    def mark(self, stage: str, digest: str, config: dict[str, Any], seconds: float, info: dict[str, Any]) -> None:
        """Record a finished stage."""
        self.entries[stage] = {"hash": digest, "config": config, "seconds": round(seconds, 3), "finished": time.time(), **info}
        self._write()

    def _write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.entries, indent=2, default=str))
        os.replace(tmp, self.path)  # atomic: a crash leaves the old or the new file, never half of one
