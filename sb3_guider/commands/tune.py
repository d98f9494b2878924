"""``guider tune``: an Optuna study of PGM-IQN's guidance settings (``P_thres``, ``tau_f``, ``tau_c``, the λ schedule).

A trial samples the parameters of the preset's search space (TPE), trains PGM-IQN with ``--pgm`` for the preset's
budget on the curriculum, then deploys the trained model on the tuning scenarios in chunks. After each chunk it
reports the running objective (default: Eq. 5, ``F = TSR - 2 CR - 0.5 ACT / 60``, maximised) and the pruner may
stop it. When every trial has finished, the ``top_k`` best complete trials (and the defaults trial) are re-scored on
held-out scenarios and ``DIR/best.json`` + ``DIR/best.md`` are written.

Presets (``--config``, ``zoo_configs/tune/*.yml``): ``train_config`` (a ``guider train`` preset, relative to the tune
preset: the IQN hyperparameters of every trial), the run keys ``n_timesteps`` (slot steps per trial), ``n_slots``,
``stage_steps``, ``n_trials`` (the study's total), ``objective``, the deployment ``scenario``, ``chunks``,
``trials_per_chunk``, ``heldout_trials``, ``top_k``, ``sampler`` (TPE options), ``pruner`` and ``search_space``
(``name: {low, high[, log][, step]}`` or ``name: {choices: [...]}``; names are PGMGuidance's arguments or IQN's).
Unknown keys are an error, and so is a search space that does not contain the defaults.

Scaling out: every process that runs the same command on the same ``--storage`` works on the same study. The first
one creates it and enqueues the defaults as trial 0; the total (``--total-trials``, default the preset's
``n_trials``) is issued as WAITING trials (tickets) under a lock, and a process only ever runs a ticket it claimed
atomically (``WAITING -> RUNNING``), so the study ends with exactly the total number of trials, however many
processes share it. ``--n-trials`` caps the trials of one process. Storage: ``sqlite:///DIR/study.db`` by default
(a few processes on one machine), a ``.log``/``.journal`` file path for Optuna's journal file (many processes on one
machine or on a shared file system), or an RDB URL such as ``postgresql://user:pass@host/db`` (many machines).
Trial models are saved under ``DIR/trials/NNNN/``: the process that re-checks needs all of them (a shared ``DIR``,
or copy them and rerun with ``--n-trials 0``). A failed trial is replaced by a new ticket when the command is run
again. A killed process leaves its trial RUNNING: every run of the command first fails the RUNNING trials whose
process (recorded when it claimed them, ``worker``: host and pid) is gone from this machine and enqueues their
parameters again, so a plain rerun finishes the study; the trials of a process on another machine cannot be checked
from here, and ``--fail-running`` (with no other process at work) fails and replaces them.

Seeding: TPE is seeded per trial from ``--seed`` and the trial number, so the same seed gives the same sampled
parameters for a trial whichever process runs it (processes with one seed never propose the same random
parameters twice); every trial trains with ``--seed`` (common random numbers: trials differ only by their
parameters). Tuning and held-out scenarios come from their own seed ranges
(:data:`~sb3_guider.evaluation.seeds.TUNING_SEEDS`, :data:`~sb3_guider.evaluation.seeds.TUNING_HELDOUT_SEEDS`),
disjoint from training, evolution and every test protocol.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import fields
from typing import Any

from sb3_guider.experiments.tuning import TuneSettings, run_tune

__all__ = ["add_tune_parser", "tune_main"]


def add_tune_parser(subparsers: Any) -> argparse.ArgumentParser:
    """
    Register the ``tune`` sub-command.

    :param subparsers: What ``ArgumentParser.add_subparsers()`` returned.
    """
    parser = subparsers.add_parser(
        "tune",
        help="Optuna study of the guidance settings (P_thres, tau_f, tau_c, lambda; TPE, pruning, many processes)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", required=True, help="tune preset YAML, or a shipped one's name (quick, maritime)")
    parser.add_argument("--pgm", required=True, help="the Policy Guidance Model (guider distill's pgm.pt)")
    parser.add_argument("--out", required=True, help="study folder: trials/NNNN/model.zip, best.json, best.md")
    parser.add_argument(
        "--storage",
        default=None,
        help="sqlite:///PATH (default sqlite:///OUT/study.db), a .log/.journal file (journal storage), or an RDB URL "
        "such as postgresql://user:pass@host/db (many machines)",
    )
    parser.add_argument("--study-name", default=None, help="default: the preset's file name")
    parser.add_argument("--seed", type=int, default=0, help="TPE seed (per trial) and training seed of every trial")
    parser.add_argument(
        "--n-trials", type=int, default=None, help="trials this process runs at most (default: until none is left)"
    )
    parser.add_argument(
        "--total-trials",
        type=int,
        default=None,
        help="trials of the whole study, all processes together (default: the preset's n_trials); raising it later adds "
        "trials, lowering it does not withdraw those already issued",
    )
    parser.add_argument("--eval-workers", type=int, default=1, help="worker processes of the held-out re-check")
    parser.add_argument("--no-recheck", action="store_true", help="skip the held-out re-check (best.json)")
    parser.add_argument(
        "--fail-running",
        action="store_true",
        help="first mark the study's RUNNING trials FAIL and issue them again: after a crash, when no other process runs",
    )
    parser.add_argument("--device", default="cpu", help="torch device of the trials")
    parser.add_argument("--verbose", type=int, default=0, help="SB3 verbosity of the trials")
    parser.set_defaults(func=tune_main)
    return parser


def tune_main(args: argparse.Namespace) -> int:
    """
    ``guider tune``: run the study's trials, then print a JSON summary.

    :param args: Parsed arguments.
    :return: Exit status.
    """
    print(json.dumps(run_tune(TuneSettings(**{f.name: getattr(args, f.name) for f in fields(TuneSettings)})), indent=2))
    return 0
