"""The ``guider`` sub-commands: one module per sub-command, argparse and printing only.

Each module exposes ``add_<name>_parser(subparsers)`` (:mod:`sb3_guider.commands.parser` builds the parser from them)
and turns its arguments into a call of the library: the distillation and the training are
:mod:`sb3_guider.experiments.distillation` and :mod:`sb3_guider.experiments.training` (typed settings, callable from
Python), archiving a run :mod:`sb3_guider.experiments.records`, the low-noise search
:mod:`sb3_guider.experiments.risk_search`. Heavy imports (torch, SB3) happen inside the commands, so that
``guider --help`` stays fast.
"""

from __future__ import annotations

from sb3_guider.common.stages import StageLog, check_model_file, config_hash, file_digest

__all__ = ["StageLog", "check_model_file", "config_hash", "file_digest"]
