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

from sb3_guider.common.stages import StageLog, check_model_file, config_hash, file_digest

__all__ = ["StageLog", "check_model_file", "config_hash", "file_digest"]
