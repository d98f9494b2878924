"""A label file that is not (or no longer) a SQLite database is named in one sentence, not a sqlite3 traceback."""

import numpy as np
import pytest

from sb3_guider.guidance import LabelStore, Snapshot
from sb3_guider.guidance.store import LabelStoreError
from sb3_guider.guidance.teacher import Label


def test_a_text_file_is_not_a_label_store(tmp_path):
    path = tmp_path / "labels.sqlite"
    path.write_text("these are my notes\n" * 50)
    message = r"labels\.sqlite is not a readable label store \(SQLite: file is not a database"
    with pytest.raises(LabelStoreError, match=message):
        LabelStore(path)
    assert issubclass(LabelStoreError, ValueError)  # the guider commands report it as a usage error (exit 2)


def test_a_damaged_store_is_named(tmp_path):
    path = tmp_path / "labels.sqlite"
    rng = np.random.default_rng(0)
    snapshots = [Snapshot(rng.normal(size=39).astype(np.float32)) for _ in range(400)]
    with LabelStore(path) as store:
        store.put("t", snapshots, [Label(action=1, confidence=0.9, rationale="x" * 200) for _ in snapshots])
    raw = bytearray(path.read_bytes())
    assert len(raw) > 8 * 4096  # several pages: damage the b-tree pages, keep the header
    raw[4096 * 2 : 4096 * 6] = b"\xff" * (4096 * 4)
    path.write_bytes(bytes(raw))
    with pytest.raises(LabelStoreError, match=r"labels\.sqlite is not a readable label store \(SQLite: .*malformed"):
        with LabelStore(path) as store:
            store.load("t")
