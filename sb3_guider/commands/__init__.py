"""Sub-commands of the ``guider`` command line that drive whole pipelines.

``guider distill`` (:mod:`sb3_guider.commands.distill`): collect snapshots, label them, train and validate the
Policy Guidance Model, as resumable stages. ``guider train`` (:mod:`sb3_guider.commands.train`): train IQN or IEQN
on the curriculum with checkpoints, optional PGM guidance and resume.

Each module exposes ``add_<name>_parser(subparsers)``; heavy imports (torch, SB3) happen inside the command, so that
``guider --help`` stays fast.
"""

from __future__ import annotations

import hashlib
import json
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
