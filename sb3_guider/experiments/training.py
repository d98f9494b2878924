"""
Training IQN or IEQN on the paper's curriculum, one VecEnv slot per robot, with checkpoints and resume: what
``guider train`` runs; :func:`run_train` with a :class:`TrainSettings` from Python.

How the budget is counted (``timesteps`` are slot steps, ``stage_steps`` joint world steps), what a resume keeps and
why it is not bit-identical, ``run.json`` and the presets: the docstring of :mod:`sb3_guider.commands.train` (the
command's ``--help``).
"""

from __future__ import annotations

import inspect
import json
import math
import os
import pickle
import re
import warnings
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from sb3_guider.common.callbacks import LearningCurveCallback, TrainingProgressCallback
from sb3_guider.common.resources import check_keys, read_yaml_mapping, resolve_config
from sb3_guider.common.stages import file_digest

#: Preset keys that configure the run rather than the algorithm.
RUN_KEYS = ("n_timesteps", "n_slots", "stage_steps")
#: Constructor arguments the command sets itself (a preset may not).
RESERVED_KEYS = ("policy", "env", "replay_buffer_class", "tensorboard_log", "seed", "device", "_init_setup_model")
RUN_DEFAULTS = {"n_slots": 21, "stage_steps": 500_000}
#: Preset keys of the training schedule (absent: the paper's curriculum, the target copied every
#: ``target_update_interval`` transitions). They enter ``run.json`` only when set, so earlier runs resume as before.
SCHEDULE_KEYS = ("curriculum", "target_update_joint_steps")
#: The curricula ``guider train`` runs (``stage_steps`` joint world steps per stage).
TRAIN_CURRICULA = ("paper", "dense")
CHECKPOINT = re.compile(r"rl_model_(\d+)_steps\.zip$")


@dataclass(frozen=True)
class TrainSettings:
    """
    Settings of :func:`run_train`: the options of ``guider train`` (see its ``--help`` for each), as Python values.

    :param out: Run folder (``checkpoints/``, ``final_model.zip``, ``run.json``); a rerun resumes there.
    :param algo: ``"iqn"`` or ``"ieqn"``.
    :param env: ``"maritime"`` or ``"terrestrial"``.
    :param timesteps: Total SB3 timesteps, i.e. slot steps (``None``: the preset's ``n_timesteps``).
    :param config: A YAML preset or a shipped one's name (``quick``, ``iqn_maritime``, ``iqn_terrestrial``).
    :param n_slots: VecEnv slots (``None``: the preset's, else 21).
    :param stage_steps: Joint world steps per curriculum stage (``None``: the preset's, else 0.5 M).
    :param seed: Seed of the algorithm and of the scenarios.
    :param guidance: A PGM file: PGM-IQN (``None``: unguided).
    :param percentile: Uncertainty trigger percentile of the guidance.
    :param guidance_mode: PGMGuidance's mixing form.
    :param guidance_veto: Training-time collision veto threshold (a PGM with a safety head), or ``None``.
    :param guided_exploration: A triggered slot's random action is drawn from the PGM's prior.
    :param tensorboard: TensorBoard log folder.
    :param checkpoint_every: Slot steps between checkpoints.
    :param curve_every: VecEnv steps between rows of ``curve.csv``.
    :param keep_buffers: Newest replay buffers kept beside the checkpoints.
    :param eval_every: Slot steps between evaluations (0: none).
    :param eval_episodes: Episodes per evaluation.
    :param log_interval: Robot episodes between log dumps.
    :param device: Torch device.
    :param threads: Torch threads while training.
    :param learner_process: Updates in a second process.
    :param compile_update: The compiled explicit update.
    :param verbose: SB3 verbosity.
    :param progress: A progress bar on stderr.
    """

    out: str
    algo: str = "iqn"
    env: str = "maritime"
    timesteps: int | None = None
    config: str | None = None
    n_slots: int | None = None
    stage_steps: int | None = None
    seed: int = 0
    guidance: str | None = None
    percentile: float = 90.0
    guidance_mode: str = "sign_safe"
    guidance_veto: float | None = None
    guided_exploration: bool = False
    tensorboard: str | None = None
    checkpoint_every: int = 100_000
    curve_every: int = 500
    keep_buffers: int = 1
    eval_every: int = 0
    eval_episodes: int = 5
    log_interval: int = 200
    device: str = "cpu"
    threads: int = 1
    learner_process: bool = False
    compile_update: bool = False
    verbose: int = 0
    progress: bool = True


def algorithm_class(algo: str) -> type[Any]:
    """``IQN`` or ``IEQN``."""
    if algo == "iqn":
        from sb3_guider.iqn import IQN

        return IQN
    if algo == "ieqn":
        from sb3_guider.ieqn import IEQN

        return IEQN
    raise ValueError(f"unknown algorithm {algo!r}; choose iqn or ieqn")


def _check_value(key: str, value: Any, default: Any) -> Any:
    """Type-check a preset value against the constructor default (numbers must be numbers, not strings)."""
    number = isinstance(default, (int, float)) and not isinstance(default, bool)
    if isinstance(default, bool) and not isinstance(value, bool):
        raise ValueError(f"preset key {key!r} must be true or false, got {value!r}")
    if number and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise ValueError(f"preset key {key!r} must be a number, got {value!r} (YAML needs '1.0e-4', not '1e-4')")
    if key == "train_freq" and isinstance(value, list):
        return tuple(value)  # YAML has no tuples: [4, "transition"]
    return value


def load_preset(path: str | os.PathLike[str] | None, algo: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    Read and check a YAML preset.

    :param path: The file, or the name of a shipped preset (``quick``); ``None``: no preset.
    :param algo: ``"iqn"`` or ``"ieqn"`` (the valid keys are its constructor's arguments).
    :return: ``(run settings, hyperparameters)``.
    """
    if path is None:
        return {}, {}
    file = resolve_config(os.fspath(path), "train", "--config")  # a path, or a shipped name (quick, iqn_maritime)
    data = read_yaml_mapping(file, f"--config {file}")
    parameters = inspect.signature(algorithm_class(algo).__init__).parameters
    allowed = (set(parameters) - {"self", *RESERVED_KEYS}) | set(RUN_KEYS) | set(SCHEDULE_KEYS)
    check_keys(f"--config {file} ({algo})", data, allowed)
    run = {k: data[k] for k in (*RUN_KEYS, *SCHEDULE_KEYS) if k in data}
    for key, value in run.items():
        if key == "curriculum":
            if value not in TRAIN_CURRICULA:
                raise ValueError(f"--config {file}: curriculum must be one of {', '.join(TRAIN_CURRICULA)}, got {value!r}")
        elif isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"--config {file}: {key} must be a positive integer, got {value!r}")
    hyper = {k: _check_value(k, v, parameters[k].default) for k, v in data.items() if k not in (*RUN_KEYS, *SCHEDULE_KEYS)}
    for key, low in POSITIVE_KEYS.items():
        value = hyper.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low):
            kind = "a positive integer" if low == 1 else f"an integer >= {low}"
            raise ValueError(f"--config {file}: {key} must be {kind}, got {value!r}")
    return run, hyper


#: Constructor arguments that SB3 would accept and then misuse (a negative buffer_size becomes a 1-row buffer).
POSITIVE_KEYS = {"buffer_size": 1, "batch_size": 1, "target_update_interval": 1, "learning_starts": 0}


# ---------------------------------------------------------------------- step counting


def joint_steps_after(timesteps: int, n_slots: int, curriculum: Any) -> int:
    """
    Joint world steps after ``timesteps`` slot steps (``ceil(timesteps / n_slots)`` VecEnv steps) from the start.

    :param timesteps: SB3 timesteps (slot steps).
    :param n_slots: VecEnv slots.
    :param curriculum: The :class:`~guider_envs.Curriculum`.
    """
    calls = math.ceil(timesteps / n_slots)
    joint = 0
    while calls > 0:
        stage = curriculum.stage_index(joint)
        worlds = n_slots // curriculum.stages[stage].scenario.n_robots
        nxt = curriculum.stages[stage + 1].start_step if stage + 1 < len(curriculum) else math.inf
        take = calls if nxt == math.inf else min(calls, math.ceil((nxt - joint) / worlds))
        joint += take * worlds
        calls -= take
    return joint


def timesteps_for(joint_steps: int, n_slots: int, curriculum: Any) -> int:
    """
    Slot steps needed to reach ``joint_steps`` joint world steps (the inverse of :func:`joint_steps_after`).

    :param joint_steps: Target joint world steps.
    :param n_slots: VecEnv slots.
    :param curriculum: The :class:`~guider_envs.Curriculum`.
    """
    joint, calls = 0, 0
    while joint < joint_steps:
        stage = curriculum.stage_index(joint)
        worlds = n_slots // curriculum.stages[stage].scenario.n_robots
        nxt = curriculum.stages[stage + 1].start_step if stage + 1 < len(curriculum) else math.inf
        take = math.ceil((min(nxt, joint_steps) - joint) / worlds)
        joint += take * worlds
        calls += take
    return calls * n_slots


# ---------------------------------------------------------------------- checkpoints


class CurriculumClockCallback(BaseCallback):
    """
    Write the curriculum clock next to each checkpoint of a ``CheckpointCallback`` with the same ``save_freq``.

    Put it *after* the ``CheckpointCallback`` in the list: the JSON is then written after the model and the buffer,
    and its presence marks the checkpoint complete. With ``curve`` (put it after that callback too) the JSON also
    holds the learning curve's accumulated state, so a resumed run counts the episodes an uninterrupted one counts.

    :param venv: The training :class:`~sb3_guider.MultiRobotVecEnv`.
    :param save_freq: Calls between checkpoints (the ``CheckpointCallback``'s).
    :param save_path: The checkpoint folder.
    :param keep_buffers: Replay buffers kept (the newest ones; ``0`` keeps all). A full buffer is ~300 MB and there
        is one per checkpoint, so older ones are deleted; their model zips stay (for evaluation, not for resuming).
    :param curve: The run's :class:`~sb3_guider.common.callbacks.LearningCurveCallback`, whose state goes into the
        JSON (``"curve"``).
    """

    def __init__(
        self,
        venv: Any,
        save_freq: int,
        save_path: str | Path,
        keep_buffers: int = 1,
        curve: LearningCurveCallback | None = None,
    ) -> None:
        super().__init__()
        self.venv, self.save_freq, self.save_path, self.keep_buffers = venv, save_freq, Path(save_path), keep_buffers
        self.curve = curve

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            extra = {"curve": self.curve.state_dict()} if self.curve is not None else {}
            path = self.save_path / f"rl_model_clock_{self.num_timesteps}_steps.json"
            write_clock(path, self.num_timesteps, self.venv, extra)
            if self.keep_buffers > 0:
                buffers = sorted(self.save_path.glob("rl_model_replay_buffer_*_steps.pkl"), key=_steps_of, reverse=True)
                for old in buffers[self.keep_buffers :]:
                    old.unlink(missing_ok=True)
        return True


def _steps_of(path: Path) -> int:
    match = re.search(r"_(\d+)_steps\.", path.name)
    return int(match.group(1)) if match else -1


def write_clock(path: Path, num_timesteps: int, venv: Any, extra: dict[str, Any] | None = None) -> None:
    """Atomically write ``{"num_timesteps", "joint_steps", **extra}`` to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"num_timesteps": int(num_timesteps), "joint_steps": int(venv.joint_steps), **(extra or {})}))
    os.replace(tmp, path)


def complete_checkpoints(folder: Path) -> Iterator[tuple[Path, Path, dict[str, Any]]]:
    """
    The complete checkpoints in ``folder``, newest first: model, replay buffer and clock JSON all present.

    :return: ``(model zip, buffer pkl, clock)`` of each.
    """
    if not folder.is_dir():
        return
    found = sorted(((int(m.group(1)), p) for p in folder.iterdir() if (m := CHECKPOINT.search(p.name))), reverse=True)
    for steps, model in found:
        buffer = folder / f"rl_model_replay_buffer_{steps}_steps.pkl"
        clock = folder / f"rl_model_clock_{steps}_steps.json"
        if buffer.is_file() and clock.is_file():
            yield model, buffer, json.loads(clock.read_text())


def newest_checkpoint(folder: Path) -> tuple[Path, Path, dict[str, Any]] | None:
    """
    The newest complete checkpoint in ``folder``: model, replay buffer and clock JSON all present.

    :return: ``(model zip, buffer pkl, clock)`` or ``None``.
    """
    return next(complete_checkpoints(folder), None)


#: What loading a damaged (truncated) checkpoint zip or buffer pickle raises (SB3 turns a bad zip into a ValueError).
DAMAGED_FILE_ERRORS = (zipfile.BadZipFile, EOFError, pickle.UnpicklingError, OSError, RuntimeError, ValueError)


def load_newest_checkpoint(
    folder: Path, load_model: Callable[[Path], Any], load_buffer: Callable[[Any, Path], None]
) -> tuple[Any, Path, dict[str, Any]] | None:
    """
    Load the newest complete checkpoint that loads: a damaged one (a zip or a buffer cut short by a crash or a full
    disk, although its clock JSON was written) is skipped with a warning naming the bad file, for the one before it.

    :param load_model: ``load_model(model zip)`` -> the model.
    :param load_buffer: ``load_buffer(model, buffer pkl)`` loads the replay buffer into the model.
    :return: ``(model, model zip, clock)`` or ``None`` when there is no complete checkpoint.
    :raises ValueError: When there are complete checkpoints and none of them loads (the run does not start over).
    """
    damaged = []
    for model_path, buffer_path, clock in complete_checkpoints(folder):
        path = model_path
        try:
            model = load_model(model_path)
            path = buffer_path
            load_buffer(model, buffer_path)
            return model, model_path, clock
        except DAMAGED_FILE_ERRORS as error:
            reason = f"{type(error).__name__}: {error}"
            damaged.append(f"{path.name} ({reason})")
            warnings.warn(
                f"checkpoint file {path} cannot be loaded ({reason}): it is damaged (cut short?); trying the "
                "previous complete checkpoint",
                stacklevel=2,
            )
    if damaged:
        raise ValueError(
            f"no checkpoint in {folder} can be loaded: {'; '.join(damaged)}. The older checkpoints have no replay "
            "buffer unless --keep-buffers kept it; to start the run over, move the folder away"
        )
    return None


# ---------------------------------------------------------------------- the command


def _guidance(settings: TrainSettings) -> dict[str, Any] | None:
    """The ``--guidance`` PGM file (path, digest) and the PGMGuidance options that differ from the defaults."""
    options = {
        "mode": settings.guidance_mode,
        "veto_threshold": settings.guidance_veto,
        "guided_exploration": settings.guided_exploration,
    }
    defaults = {"mode": "sign_safe", "veto_threshold": None, "guided_exploration": False}
    # only what differs from the defaults, so that the run.json of earlier guided runs stays what it was
    changed = {k: v for k, v in options.items() if v != defaults[k]}
    if settings.guidance is None:
        if changed:
            raise ValueError("--guidance-mode, --guidance-veto and --guided-exploration need --guidance PGM")
        return None
    from sb3_guider.guidance import PolicyGuidanceModel

    if not Path(settings.guidance).is_file():
        raise ValueError(f"--guidance: no PGM file {settings.guidance!r} (guider distill writes DIR/pgm.pt)")
    pgm = PolicyGuidanceModel.load(settings.guidance)  # a wrong file fails here, not after the env is built
    if settings.guidance_veto is not None and not 0.0 < settings.guidance_veto < 1.0:
        raise ValueError(f"--guidance-veto must be in (0, 1), got {settings.guidance_veto}")
    if settings.guidance_veto is not None and pgm.safety_head is None:
        raise ValueError(
            f"--guidance-veto: {settings.guidance} has no safety head (guider distill --teacher simulator makes one)"
        )
    guidance: dict[str, Any] = {"path": str(Path(settings.guidance).resolve()), "digest": file_digest(settings.guidance)}
    if changed:
        guidance["options"] = changed
    return guidance


def _resolve(settings: TrainSettings) -> dict[str, Any]:
    """Preset + flags -> the run configuration, every check before anything is built."""
    run, hyper = load_preset(settings.config, settings.algo)
    sizes = {**RUN_DEFAULTS, **run}
    for key, given in (
        ("n_timesteps", settings.timesteps),
        ("n_slots", settings.n_slots),
        ("stage_steps", settings.stage_steps),
    ):
        if given is not None:
            sizes[key] = given
    if "n_timesteps" not in sizes:
        raise ValueError("give --timesteps (or n_timesteps in the --config preset)")
    for key in ("n_timesteps", "n_slots", "stage_steps"):
        if sizes[key] < 1:
            raise ValueError(f"{key} must be >= 1, got {sizes[key]}")
    if settings.keep_buffers < 0:
        raise ValueError(f"--keep-buffers must be >= 0, got {settings.keep_buffers}")
    if settings.checkpoint_every < 1:
        raise ValueError(f"--checkpoint-every must be >= 1, got {settings.checkpoint_every}")
    if settings.curve_every < 1:
        raise ValueError(f"--curve-every must be >= 1, got {settings.curve_every}")
    for flag, value, low in (
        ("--eval-every", settings.eval_every, 0),
        ("--eval-episodes", settings.eval_episodes, 1),
        ("--log-interval", settings.log_interval, 1),
        ("--threads", settings.threads, 1),
    ):
        if value < low:
            raise ValueError(f"{flag} must be >= {low}, got {value}")
    if not 0.0 < settings.percentile < 100.0:
        raise ValueError(f"--percentile must be in (0, 100), got {settings.percentile}")
    guidance = _guidance(settings)
    schedule = {k: run[k] for k in SCHEDULE_KEYS if k in run and run[k] != "paper"}
    return {
        **schedule,
        "algo": settings.algo,
        "env": settings.env,
        "seed": settings.seed,
        "n_slots": sizes["n_slots"],
        "stage_steps": sizes["stage_steps"],
        "n_timesteps": sizes["n_timesteps"],
        "hyperparameters": {k: list(v) if isinstance(v, tuple) else v for k, v in hyper.items()},
        "guidance": guidance,
        "percentile": settings.percentile if guidance else None,
    }


def _check_run_file(out: Path, config: dict[str, Any]) -> None:
    """Refuse to resume a checkpointed run with a different configuration (only ``n_timesteps`` may change)."""
    path = out / "run.json"
    # only a run with a checkpoint to resume is protected: before that, a changed command simply starts afresh
    if path.exists() and newest_checkpoint(out / "checkpoints") is not None:
        previous = json.loads(path.read_text())
        changed = sorted(k for k in config if k != "n_timesteps" and previous.get(k) != config[k])
        if changed:
            raise ValueError(
                f"{out} holds a run with a different {', '.join(changed)} (see {path}); use another --out or the same settings"
            )
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(config, indent=2))


def curriculum_vec_env(env: str, n_slots: int, stage_steps: int, seed: int, curriculum: str = "paper") -> Any:
    """
    A :class:`~sb3_guider.MultiRobotVecEnv` on a curriculum with ``stage_steps`` per stage: the paper's (Table 1)
    or ``"dense"`` (:func:`~guider_envs.dense_curriculum`, a fourth stage at the test's densest conditions).
    """
    from guider_envs import named_curriculum
    from sb3_guider import MultiRobotVecEnv

    stages = named_curriculum(curriculum, currents=env == "maritime", stage_steps=stage_steps)
    return MultiRobotVecEnv(env, curriculum=stages, n_slots=n_slots, seed=seed)


class JointStepTargetUpdate(BaseCallback):
    """
    Copy the target network every ``joint_steps`` joint world steps, the reference code's unit, instead of every
    ``target_update_interval`` transitions: IQN copies every ``target_update_interval // n_envs`` VecEnv steps and a
    VecEnv step advances one joint step per world, so the interval is set to ``joint_steps * n_envs // n_worlds``
    whenever the curriculum repacks the worlds (7 / 4 / 3 worlds of 3 / 5 / 7 robots on 21 slots: every
    1,429 / 2,500 / 3,333 updates at one update per VecEnv step, against 476 for 10,000 transitions).

    :param venv: The training :class:`~sb3_guider.MultiRobotVecEnv`.
    :param joint_steps: Joint world steps between copies (the reference: 10,000).
    """

    def __init__(self, venv: Any, joint_steps: int) -> None:
        super().__init__()
        self.venv, self.joint_steps = venv, joint_steps

    def _set_interval(self) -> None:
        model: Any = self.model  # an IQN or IEQN
        model.target_update_interval = max(self.joint_steps * self.venv.num_envs // self.venv.n_worlds, 1)

    def _on_training_start(self) -> None:
        self._set_interval()

    def _on_step(self) -> bool:
        self._set_interval()  # before IQN._on_step reads it; the worlds are repacked at a stage change
        return True


def build_model(
    algo: str,
    venv: Any,
    hyperparameters: dict[str, Any],
    seed: int,
    device: str = "cpu",
    verbose: int = 0,
    tensorboard_log: str | None = None,
) -> Any:
    """
    A fresh IQN/IEQN with Lin et al.'s network and the masked replay buffer on a multi-robot VecEnv.

    :param algo: ``"iqn"`` or ``"ieqn"``.
    :param venv: The training :class:`~sb3_guider.MultiRobotVecEnv`.
    :param hyperparameters: Constructor arguments (a preset's; a YAML list ``train_freq`` becomes a tuple).
    :param seed: Seed of the algorithm.
    :param device: Torch device.
    :param verbose: Verbosity.
    :param tensorboard_log: TensorBoard folder, or ``None``.
    """
    from sb3_guider import MultiRobotReplayBuffer

    return algorithm_class(algo)(
        "MultiRobotPolicy",
        venv,
        replay_buffer_class=MultiRobotReplayBuffer,
        tensorboard_log=tensorboard_log,
        seed=seed,
        device=device,
        verbose=verbose,
        **{k: tuple(v) if k == "train_freq" and isinstance(v, list) else v for k, v in hyperparameters.items()},
    )


def run_train(settings: TrainSettings) -> dict[str, Any]:
    """
    Build (or resume) and train the model with ``settings.threads`` torch threads; save ``DIR/final_model.zip``.

    :param settings: What to train (``guider train`` builds it from its arguments).
    :return: A summary (``num_timesteps``, ``joint_steps``, ``resumed_from``...).
    """
    import torch as th

    config = _resolve(settings)
    previous_threads = th.get_num_threads()
    th.set_num_threads(settings.threads)
    try:
        return _run_resolved(settings, config)
    finally:
        th.set_num_threads(previous_threads)  # in-process callers (guider reproduce) keep their own setting


def _run_resolved(settings: TrainSettings, config: dict[str, Any]) -> dict[str, Any]:
    out = Path(settings.out)
    _check_run_file(out, config)

    n_slots, total = config["n_slots"], config["n_timesteps"]
    final, final_clock = out / "final_model.zip", out / "final_model_clock.json"
    if final.is_file() and final_clock.is_file() and json.loads(final_clock.read_text())["num_timesteps"] >= total:
        # a finished run: resuming from its newest checkpoint would retrain the steps after it and replace the model
        clock = json.loads(final_clock.read_text())
        print(f"[train] {out} already finished at {clock['num_timesteps']:,} >= {total:,} timesteps; nothing to do")
        return {
            "out": str(out),
            "final_model": str(final),
            "num_timesteps": int(clock["num_timesteps"]),
            "joint_steps": int(clock["joint_steps"]),
            "resumed_from": None,
            "finished_before": True,
        }
    venv = curriculum_vec_env(settings.env, n_slots, config["stage_steps"], settings.seed, config.get("curriculum", "paper"))
    curriculum = venv.curriculum
    checkpoints = out / "checkpoints"

    def load_model(path: Path) -> Any:
        return algorithm_class(settings.algo).load(
            path, env=venv, device=settings.device, tensorboard_log=settings.tensorboard
        )

    latest = load_newest_checkpoint(checkpoints, load_model, lambda model, path: model.load_replay_buffer(path))
    resumed_from = None
    curve_state = None  # the learning curve's counts at the checkpoint (absent in checkpoints of older versions)
    if latest is not None:
        model, model_path, clock = latest
        curve_state = clock.get("curve")
        venv.joint_steps = clock["joint_steps"]  # before the reset in learn(): the worlds are built at this stage
        resumed_from = str(model_path)
        print(f"[train] resuming from {model_path} ({model.num_timesteps} timesteps, {venv.joint_steps} joint world steps)")
    else:
        model = build_model(
            settings.algo,
            venv,
            config["hyperparameters"],
            settings.seed,
            settings.device,
            settings.verbose,
            tensorboard_log=settings.tensorboard,
        )
    model.learner_process = settings.learner_process  # how to run, not what: not part of run.json
    model.compile_update = settings.compile_update
    full = timesteps_for(len(curriculum) * config["stage_steps"], n_slots, curriculum)
    print(
        f"[train] {settings.algo} on {settings.env}: {total:,} timesteps (slot steps, {n_slots} per VecEnv step) = about "
        f"{joint_steps_after(total, n_slots, curriculum):,} joint world steps; the whole curriculum "
        f"({len(curriculum)} x {config['stage_steps']:,} joint world steps) needs {full:,} timesteps"
    )
    remaining = total - model.num_timesteps
    if remaining > 0:
        model.learn(
            remaining,
            callback=_callbacks(settings, config, venv, checkpoints, curve_state),
            reset_num_timesteps=resumed_from is None,
            tb_log_name=tb_log_name(settings.algo, config["guidance"] is not None),
            log_interval=settings.log_interval,
        )
    else:
        print(f"[train] already at {model.num_timesteps:,} >= {total:,} timesteps; nothing to learn")
    model.save(final)
    write_clock(final_clock, model.num_timesteps, venv)
    return {
        "out": str(out),
        "final_model": str(final),
        "num_timesteps": int(model.num_timesteps),
        "joint_steps": int(venv.joint_steps),
        "stage": int(curriculum.stage_index(venv.joint_steps)),
        "resumed_from": resumed_from,
        "replay_buffer_size": int(model.replay_buffer.size()) if model.replay_buffer is not None else 0,
    }


def tb_log_name(algo: str, guided: bool) -> str:
    """TensorBoard run name: ``IQN``, ``IEQN``, or ``PGM-IQN`` for a guided run (so it is told apart from plain IQN)."""
    return f"PGM-{algo.upper()}" if guided else algo.upper()


def _callbacks(
    settings: TrainSettings,
    config: dict[str, Any],
    venv: Any,
    checkpoints: Path,
    curve_state: dict[str, Any] | None = None,
) -> list[BaseCallback]:
    from stable_baselines3.common.callbacks import CheckpointCallback

    # CheckpointCallback counts calls (VecEnv steps): convert the slot-step period
    save_freq = max(settings.checkpoint_every // config["n_slots"], 1)
    curve = LearningCurveCallback(Path(settings.out) / "curve.csv", settings.curve_every, resume_state=curve_state)
    callbacks: list[BaseCallback] = [
        CheckpointCallback(save_freq, str(checkpoints), save_replay_buffer=True, verbose=settings.verbose),
        curve,  # before the clock, which saves its state: with this step's episodes, as an uninterrupted run has them
        CurriculumClockCallback(venv, save_freq, checkpoints, settings.keep_buffers, curve),  # its JSON marks it complete
        # last: the bar, and the final log dump (TensorBoard scalars even for a run shorter than --log-interval)
        TrainingProgressCallback(bar=not not settings.progress, desc=f"train {Path(settings.out).name}"),
    ]
    if "target_update_joint_steps" in config:
        callbacks.insert(0, JointStepTargetUpdate(venv, config["target_update_joint_steps"]))
    if config["guidance"] is not None:
        from sb3_guider.guidance import PGMGuidance

        options = config["guidance"].get("options", {})
        callbacks.append(
            PGMGuidance(config["guidance"]["path"], percentile=settings.percentile, verbose=settings.verbose, **options)
        )
    if settings.eval_every > 0:  # evaluations do not change training (tested), so they stay out of run.json
        from sb3_guider.evaluation import GuiderEvalCallback

        callbacks.append(
            GuiderEvalCallback(
                eval_freq=max(settings.eval_every // config["n_slots"], 1),  # slot steps -> VecEnv steps
                n_eval_episodes=settings.eval_episodes,
                log_path=Path(settings.out) / "evaluations.csv",
                best_model_save_path=Path(settings.out) / "best",
                verbose=settings.verbose,
            )
        )
    return callbacks
