"""The argument parser of the ``guider`` command: every sub-command's module registers its own sub-parser."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from sb3_guider.commands.collect import add_collect_parser
from sb3_guider.commands.demo import add_demo_parser
from sb3_guider.commands.distill import add_distill_parser
from sb3_guider.commands.evaluate import add_evaluate_parser
from sb3_guider.commands.evolve import add_evolve_parser
from sb3_guider.commands.import_reference import add_import_reference_parser
from sb3_guider.commands.reproduce import add_reproduce_parser
from sb3_guider.commands.restore import add_restore_parser
from sb3_guider.commands.risk_search import add_risk_search_parser
from sb3_guider.commands.train import add_train_parser
from sb3_guider.commands.tune import add_tune_parser

#: The ``guider --help`` text.
DESCRIPTION = """GUIDER for Stable-Baselines3: knowledge-guided distributional RL for safe multi-robot navigation.

Phase 1: ``guider distill`` (a teacher's labels -> the Policy Guidance Model) and ``guider train`` (IQN/IEQN on the
curriculum, optionally PGM-guided). Phase 2: ``guider evolve`` (the paper's GA) or ``guider risk-search`` (the
low-noise search). ``guider evaluate`` plays methods on a protocol; ``guider reproduce`` runs the whole pipeline as
resumable units with a report; ``guider collect`` / ``guider restore`` archive a run in reports/ and bring it back;
``guider tune`` runs Optuna studies; ``guider import-reference`` converts the reference code's pretrained IQN;
``guider demo`` renders one scripted episode."""


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The commands' docstrings as written, and every option's default after its help."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``guider`` command."""
    from sb3_guider.version import __version__

    parser = argparse.ArgumentParser(prog="guider", description=DESCRIPTION, formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"guider (sb3-guider) {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    add_demo_parser(sub)
    add_evaluate_parser(sub)
    add_evolve_parser(sub)
    add_distill_parser(sub)
    add_train_parser(sub)
    add_tune_parser(sub)
    add_reproduce_parser(sub, dispatch)
    add_import_reference_parser(sub)
    add_collect_parser(sub)
    add_restore_parser(sub)
    add_risk_search_parser(sub)
    for command in sub.choices.values():  # one look for every sub-command's --help, wherever it is defined
        command.formatter_class = HelpFormatter
    return parser


def dispatch(argv: Sequence[str]) -> int:
    """
    Run one ``guider`` sub-command in this process: ``guider reproduce`` plays its units with it.

    :param argv: The sub-command and its arguments (without ``guider``).
    :return: The sub-command's exit status (its exceptions propagate).
    """
    args = build_parser().parse_args(argv)
    return int(args.func(args))
