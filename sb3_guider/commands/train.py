"""``guider train``: IQN or IEQN on the paper's curriculum, one VecEnv slot per robot, with checkpoints and resume.

Counting: ``--timesteps`` and ``--checkpoint-every`` are SB3 timesteps, i.e. **slot steps** (each VecEnv step adds
``--n-slots`` of them, padding and finished-robot slots included). The curriculum (``--stage-steps``) counts
**joint world steps** (each VecEnv step adds the number of worlds, ``n_slots // robots``). The command prints the
conversion; with 21 slots the paper's 3 x 0.5 M joint world steps are 7,625,000 slot steps.

Resume: every checkpoint (``DIR/checkpoints/rl_model_<N>_steps.zip``, SB3's ``CheckpointCallback`` with the replay
buffer) gets a ``rl_model_clock_<N>_steps.json`` holding the curriculum clock ``venv.joint_steps``, written last, so
a checkpoint counts as complete only with its JSON and its buffer (only the newest ``--keep-buffers`` buffers are
kept: ~300 MB each at the reference buffer size). Rerunning the same command (a larger ``--timesteps`` to go on)
loads the newest complete checkpoint and its buffer, restores the clock and continues with
``learn(remaining, reset_num_timesteps=False)``. The clock JSON also holds the learning curve's state (its
cumulative counts and the episodes since its last row), so ``curve.csv`` goes on with the counts of an
uninterrupted run, its rows at the same steps. A newest checkpoint that does not load (cut short) is skipped, with a
warning, for the one before it.

What a resume keeps: the online and target networks, Adam's moments, the update count, ``num_timesteps`` (and with
it the epsilon and learning-rate schedules, given the same ``--timesteps``), the replay buffer and the curriculum
clock. A resumed run is nevertheless **not bit-identical** to an uninterrupted one (measured: 2,100 slot steps of the
tests' tiny preset resumed at 840 ended 7e-3 apart at most, after 95 updates instead of 96; the issue saw 4e-2 on a
longer run), because of what an SB3 checkpoint does not hold:

1. the checkpoint's own VecEnv step: ``CheckpointCallback`` saves from ``callback.on_step()``, after
   ``num_timesteps`` counted the step and before SB3 stores its transitions, so those ``n_slots`` transitions are
   in neither the saved buffer nor the resumed run, nor is the update round that follows the step (when the step
   ends a ``train_freq`` cycle: 95 updates instead of 96 above);
2. the random streams: loading calls ``set_random_seed(seed)`` (SB3's ``_setup_model``), which restarts Python's,
   numpy's and torch's generators, the action space's and the VecEnv's from the run's seed, so the resumed run draws
   the epsilon-greedy choices, replay batches and quantile fractions of the run's start again instead of going on;
3. the worlds: the episodes in flight are not saved; the worlds are rebuilt at the restored stage from the seed's
   scenario stream, and the n-step queues pending at the checkpoint are written as truncated (the VecEnv was reset);
4. ``--learner-process``: the learner's generators are seeded from the seed and ``num_timesteps`` at each start;
5. ``--guidance``: PGMGuidance's per-slot windows of recent uncertainties (its percentile trigger) start empty.

Making it bit-identical would need the whole world state, every generator and the callbacks' state in the
checkpoint, and a checkpoint taken after the step's transitions are stored (not SB3's ``CheckpointCallback``).

``DIR/run.json`` records the run's configuration, and resuming with a different one is refused.

Presets (``--config``, ``zoo_configs/train/*.yml``): a flat YAML mapping of the algorithm's constructor arguments,
plus the run keys ``n_timesteps``, ``n_slots`` and ``stage_steps`` (command-line flags override them) and two
schedule keys: ``curriculum`` (``paper``, the default, or ``dense``: a fourth stage at the test's densest conditions,
10 robots / 6 obstacles / 6 vortices; give ``stage_steps: 375000`` to keep the paper's 1.5 M joint world steps) and
``target_update_joint_steps`` (copy the target network every N joint world steps, the reference code's unit, instead
of every ``target_update_interval`` transitions). Unknown keys are an error before anything is built.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import fields
from typing import Any

from sb3_guider.experiments.training import TrainSettings, run_train

__all__ = ["add_train_parser", "settings_from_args", "train_main"]


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """
    Register the ``train`` sub-command.

    :param subparsers: What ``ArgumentParser.add_subparsers()`` returned.
    """
    parser = subparsers.add_parser(
        "train",
        help="train IQN/IEQN on the curriculum (checkpoints, optional PGM guidance, resume)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--algo", choices=["iqn", "ieqn"], default="iqn", help="the algorithm")
    parser.add_argument(
        "--env", "--world", dest="env", choices=["maritime", "terrestrial"], default="maritime", help="the world"
    )
    parser.add_argument(
        "--timesteps",
        type=int,
        default=None,
        help="total SB3 timesteps = SLOT steps (n_slots per VecEnv step), not joint world steps; default: the preset's "
        "n_timesteps. Rerun with a larger value to continue a run",
    )
    parser.add_argument("--out", required=True, help="run folder (checkpoints/, final_model.zip, run.json)")
    parser.add_argument(
        "--config", default=None, help="YAML preset, or a shipped one's name (quick, iqn_maritime, iqn_terrestrial)"
    )
    parser.add_argument("--n-slots", type=int, default=None, help="VecEnv slots (default 21, a multiple of 3, 5 and 7)")
    parser.add_argument("--stage-steps", type=int, default=None, help="joint world steps per curriculum stage (default 0.5 M)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the algorithm and of the scenarios")
    parser.add_argument("--guidance", default=None, help="a PGM file (guider distill's pgm.pt): PGM-IQN exploration")
    parser.add_argument("--percentile", type=float, default=90.0, help="uncertainty trigger percentile of the guidance")
    parser.add_argument(
        "--guidance-mode", choices=["sign_safe", "literal", "additive"], default="sign_safe",
        help="how the PGM's prior reshapes the acting values (PGMGuidance's mode; additive lets a recommended action "
        "with the lowest Q win)",
    )  # fmt: skip
    parser.add_argument(
        "--guidance-veto", type=float, default=None, metavar="THRESHOLD",
        help="training-time collision veto from the PGM's safety head (guider distill --teacher simulator): an action "
        "whose predicted collision probability exceeds THRESHOLD is replaced by the best one under it; the executed "
        "action is what enters the replay buffer",
    )  # fmt: skip
    parser.add_argument(
        "--guided-exploration", action="store_true",
        help="a triggered slot's epsilon-random action is drawn from the PGM's prior instead of uniformly",
    )  # fmt: skip
    parser.add_argument("--tensorboard", default=None, help="tensorboard log folder")
    parser.add_argument("--checkpoint-every", type=int, default=100_000, help="slot steps between checkpoints")
    parser.add_argument(
        "--curve-every", type=int, default=500, help="VecEnv steps between rows of the learning curve DIR/curve.csv"
    )
    parser.add_argument(
        "--keep-buffers", type=int, default=1, help="replay buffers kept with the newest checkpoints (0: all; ~300 MB each)"
    )
    parser.add_argument(
        "--eval-every",
        type=int,
        default=0,
        help="slot steps between evaluations on validation scenarios "
        "(TensorBoard eval/*, DIR/evaluations.csv, DIR/best/); 0: none",
    )
    parser.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation")
    parser.add_argument("--log-interval", type=int, default=200, help="robot episodes between log dumps (SB3's log_interval)")
    parser.add_argument("--device", default="cpu", help="torch device")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default 1: this network's products are small; on a 2-core machine two threads were "
        "15 %% faster when idle and 3x slower when another job ran). Results are reproducible for a fixed value",
    )
    parser.add_argument(
        "--learner-process",
        action="store_true",
        help="run the gradient updates in a second process, overlapped with acting and the simulator (uses two cores; "
        "acting then uses parameters one update round old); each process uses --threads torch threads",
    )
    parser.add_argument(
        "--compile-update",
        action="store_true",
        help="IQN: compile the whole gradient step (targets, loss and gradient, clipping, Adam) with torch.compile "
        "(needs a C++ compiler; ~4 s of compiling per process, 23 s with an empty compile cache, then faster updates; the "
        "same results up to float rounding)",
    )
    parser.add_argument("--verbose", type=int, default=0, help="SB3 verbosity (1: SB3's log tables on stdout)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (on stderr: slot steps, stage, success)")
    parser.set_defaults(func=train_main)
    return parser


# ---------------------------------------------------------------------- presets


def settings_from_args(args: argparse.Namespace) -> TrainSettings:
    """The :class:`~sb3_guider.experiments.training.TrainSettings` of parsed ``guider train`` arguments."""
    names = {f.name for f in fields(TrainSettings)} - {"progress"}
    return TrainSettings(**{name: getattr(args, name) for name in names}, progress=not args.no_progress)


def train_main(args: argparse.Namespace) -> int:
    """
    ``guider train``: train or resume, then print a JSON summary.

    :param args: Parsed arguments.
    :return: Exit status.
    """
    print(json.dumps(run_train(settings_from_args(args)), indent=2))
    return 0
