"""A crash-safe label store (SQLite) and the resumable labelling loop.

Labels are keyed by ``(snapshot key, teacher identity)``. Every finished batch is committed before the next one
starts (WAL journal), so a crash or Ctrl-C loses at most the batch in flight, and rerunning
:func:`label_snapshots` skips everything already stored. Snapshots are stored too, so a label file is a
self-contained training set.
"""

from __future__ import annotations

import functools
import json
import sqlite3
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from sb3_guider.guidance.snapshots import Snapshot
from sb3_guider.guidance.teacher import Label, LabelFailure, Teacher

_SCHEMA = """
CREATE TABLE IF NOT EXISTS snapshots (
    key TEXT PRIMARY KEY,
    obs BLOB NOT NULL,
    world TEXT NOT NULL,
    meta TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS labels (
    key TEXT NOT NULL,
    teacher TEXT NOT NULL,
    ok INTEGER NOT NULL,
    action INTEGER,
    confidence REAL,
    coarse_confidence REAL,
    rationale TEXT,
    error TEXT,
    raw TEXT,
    created REAL NOT NULL,
    PRIMARY KEY (key, teacher)
);
"""


@dataclass(frozen=True)
class LabelledSet:
    """
    Stored labels of one teacher as arrays.

    :param obs: ``(n, 39)`` float32 observations.
    :param actions: ``(n,)`` fine actions.
    :param confidences: ``(n,)`` teacher confidences.
    :param coarse_confidences: ``(n,)`` teacher confidences in the lateral class.
    :param keys: Snapshot keys, in the same order.
    """

    obs: np.ndarray
    actions: np.ndarray
    confidences: np.ndarray
    coarse_confidences: np.ndarray
    keys: list[str]

    def __len__(self) -> int:
        return len(self.keys)


class LabelStoreError(ValueError):
    """The label file is not a SQLite database, or a damaged one (the message names the file)."""


_F = TypeVar("_F", bound=Callable[..., Any])


def _named_errors(method: _F) -> _F:
    """SQLite's corruption errors (``file is not a database``, ``disk image is malformed``) as a LabelStoreError."""

    @functools.wraps(method)
    def wrapper(self: LabelStore, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except sqlite3.DatabaseError as error:
            if isinstance(error, sqlite3.OperationalError):  # locked, read-only...: not the file's content
                raise
            raise self._damaged(error) from error

    return wrapper  # type: ignore[return-value]


class LabelStore:
    """
    Labels of any number of teachers in one SQLite file.

    :param path: The database file (created with its folder if missing).
    :raises LabelStoreError: the file exists but is not a SQLite database (also raised by the methods that find a
        damaged one).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path)
        try:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")  # with WAL: durable across process crashes
            self._db.executescript(_SCHEMA)
            self._db.commit()
        except sqlite3.DatabaseError as error:
            self._db.close()
            if isinstance(error, sqlite3.OperationalError):
                raise
            raise self._damaged(error) from error

    def _damaged(self, error: sqlite3.DatabaseError) -> LabelStoreError:
        return LabelStoreError(
            f"{self.path} is not a readable label store (SQLite: {error}); move it aside to label again, or restore it"
        )

    def close(self) -> None:
        """Close the database."""
        self._db.close()

    def __enter__(self) -> LabelStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @_named_errors
    def done_keys(self, teacher: str, include_failures: bool = True) -> set[str]:
        """Snapshot keys that already have a result from ``teacher`` (labels, and failures unless excluded)."""
        query = "SELECT key FROM labels WHERE teacher = ?" + ("" if include_failures else " AND ok = 1")
        return {row[0] for row in self._db.execute(query, (teacher,))}

    @_named_errors
    def put(self, teacher: str, snapshots: Sequence[Snapshot], results: Sequence[Label | LabelFailure]) -> None:
        """Store one batch of results (and their snapshots) in a single transaction."""
        if len(snapshots) != len(results):
            raise ValueError(f"{len(results)} results for {len(snapshots)} snapshots")
        now = time.time()
        with self._db:  # one transaction: the batch is stored entirely or not at all
            self._db.executemany(
                "INSERT OR IGNORE INTO snapshots VALUES (?, ?, ?, ?)",
                [(s.key, np.asarray(s.obs, "<f4").tobytes(), s.world, json.dumps(s.meta)) for s in snapshots],
            )
            rows: list[tuple[Any, ...]] = []
            for s, r in zip(snapshots, results, strict=True):
                if isinstance(r, Label):
                    coarse = float(r.confidence if r.coarse_confidence is None else r.coarse_confidence)
                    rows.append((s.key, teacher, 1, int(r.action), float(r.confidence), coarse, r.rationale, None, None, now))
                elif isinstance(r, LabelFailure):
                    rows.append((s.key, teacher, 0, None, None, None, None, r.error, r.raw, now))
                else:
                    raise TypeError(f"a teacher returned {type(r).__name__}, expected Label or LabelFailure")
            self._db.executemany("INSERT OR REPLACE INTO labels VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)

    @_named_errors
    def counts(self, teacher: str) -> dict[str, int]:
        """``{"labels": ..., "failures": ...}`` of one teacher."""
        rows = dict(self._db.execute("SELECT ok, COUNT(*) FROM labels WHERE teacher = ? GROUP BY ok", (teacher,)).fetchall())
        return {"labels": int(rows.get(1, 0)), "failures": int(rows.get(0, 0))}

    @_named_errors
    def teachers(self) -> list[str]:
        """Identities of the teachers with results in this file."""
        return [row[0] for row in self._db.execute("SELECT DISTINCT teacher FROM labels ORDER BY teacher")]

    def failures(self, teacher: str) -> Iterator[tuple[str, str, str]]:
        """``(key, error, raw)`` of every failure of ``teacher``."""
        try:
            yield from self._db.execute("SELECT key, error, raw FROM labels WHERE teacher = ? AND ok = 0", (teacher,))
        except sqlite3.DatabaseError as error:
            if isinstance(error, sqlite3.OperationalError):
                raise
            raise self._damaged(error) from error

    @_named_errors
    def rationale(self, key: str, teacher: str) -> str | None:
        """The stored rationale of one label (``None`` if absent or failed)."""
        row = self._db.execute(
            "SELECT rationale FROM labels WHERE key = ? AND teacher = ? AND ok = 1", (key, teacher)
        ).fetchone()
        return None if row is None else str(row[0])

    @_named_errors
    def load(self, teacher: str) -> LabelledSet:
        """All successful labels of ``teacher``, ordered by snapshot key (a stable order for splits)."""
        rows = self._db.execute(
            "SELECT l.key, s.obs, l.action, l.confidence, l.coarse_confidence FROM labels l JOIN snapshots s ON s.key = l.key "
            "WHERE l.teacher = ? AND l.ok = 1 ORDER BY l.key",
            (teacher,),
        ).fetchall()
        obs = np.stack([np.frombuffer(r[1], "<f4") for r in rows]) if rows else np.zeros((0, 39), np.float32)
        return LabelledSet(
            obs.astype(np.float32),
            np.array([r[2] for r in rows], dtype=np.int64),
            np.array([r[3] for r in rows], dtype=np.float32),
            np.array([r[4] for r in rows], dtype=np.float32),
            [r[0] for r in rows],
        )


def label_snapshots(
    teacher: Teacher,
    snapshots: Sequence[Snapshot],
    store: LabelStore | str | Path,
    batch_size: int = 64,
    retry_failures: bool = False,
    progress: bool = True,
) -> dict[str, int]:
    """
    Label every snapshot that ``store`` does not yet hold for ``teacher``; resumable.

    :param teacher: The knowledge source.
    :param snapshots: Snapshots to label (duplicates by key are labelled once).
    :param store: A :class:`LabelStore` or the path of its file.
    :param batch_size: Snapshots per ``teacher.label`` call (and per committed transaction).
    :param retry_failures: Ask again for snapshots whose earlier result was a failure.
    :param progress: Show a tqdm bar (rate, labels, failures).
    :return: ``{"labelled": new labels, "failed": new failures, "skipped": already stored}``.
    """
    own = not isinstance(store, LabelStore)
    db = LabelStore(store) if not isinstance(store, LabelStore) else store
    try:
        identity = teacher.identity
        done = db.done_keys(identity, include_failures=not retry_failures)
        todo: dict[str, Snapshot] = {}
        for s in snapshots:
            key = s.key
            if key not in done and key not in todo:
                todo[key] = s
        pending = list(todo.values())
        stats = {"labelled": 0, "failed": 0, "skipped": len({s.key for s in snapshots}) - len(pending)}
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(pending), desc=f"labelling [{identity}]", unit="snap", dynamic_ncols=True)
        try:
            for start in range(0, len(pending), batch_size):
                batch = pending[start : start + batch_size]
                results = teacher.label(batch)
                if len(results) != len(batch):
                    raise RuntimeError(f"teacher {identity} returned {len(results)} results for {len(batch)} snapshots")
                db.put(identity, batch, results)
                n_fail = sum(isinstance(r, LabelFailure) for r in results)
                stats["failed"] += n_fail
                stats["labelled"] += len(batch) - n_fail
                if bar is not None:
                    bar.update(len(batch))
                    bar.set_postfix(labels=stats["labelled"], failures=stats["failed"])
        finally:
            if bar is not None:
                bar.close()
        return stats
    finally:
        if own:
            db.close()
