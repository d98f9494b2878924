"""``GuiderEvalCallback``: the harness's metrics (TSR, ISR, CR, ACT...) on fixed validation scenarios during training.

::

    model = IQN("MultiRobotPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, tensorboard_log="runs")
    model.learn(1_000_000, callback=[PGMGuidance("pgm.pt"), GuiderEvalCallback(eval_freq=5_000)])

Every ``eval_freq`` VecEnv steps the current model plays ``n_eval_episodes`` episodes through the harness's own
episode runner (:func:`~sb3_guider.evaluation.runner.run_episode`, :func:`~sb3_guider.evaluation.runner.episode_record`,
:func:`~sb3_guider.evaluation.metrics.condition_metrics`), acting as ``guider evaluate`` makes it act: deterministic
(midpoint CVaR fractions, no exploration), unguided, with a private copy of the model's own risk adapter, all robots'
rows in robot order. Nothing the training uses is touched: the training worlds, the random generators, the adapter's
per-slot state and the guidance hook are left as they were, so a run with the callback trains exactly as one without.

Scenarios: trial ``i`` uses seed ``VALIDATION_BLOCK + 1000 * robots + i`` (:mod:`sb3_guider.evaluation.seeds`:
disjoint from training, evolution and every test protocol), so every evaluation of one scenario kind sees the
identical episodes. The kind follows the training VecEnv's current curriculum stage, or is fixed by ``scenario``.

Logged (then ``logger.dump(num_timesteps)``): ``eval/tsr``, ``eval/isr``, ``eval/cr``, ``eval/act`` (NaN when no
robot arrived), ``eval/timeout_rate``, ``eval/ec``, ``eval/path``, ``eval/mean_return``, ``eval/time_ms`` (per robot
decision), ``eval/fitness`` (Eq. 5, ``F = TSR - 2 CR - 0.5 ACT / 60``, ACT taken as the cap's duration when nobody
arrived), ``eval/best_fitness``, ``eval/robots``, ``time/eval_seconds``, and the figure ``eval/trajectory`` (the
trajectories of the first episode; TensorBoard only).

Cost: one evaluation is at most ``n_eval_episodes * max_steps`` steps of one world, each a batched ``predict`` of
``robots`` rows, plus one render. Measured on one core of this (busy) 2-core machine with Lin's network: about 1 ms
per step at 3 to 7 robots, so with the defaults (5 episodes, 360-step cap) at most ~1.8 s (3 robots) to ~2.3 s
(7 robots) when every episode runs to the cap, plus ~0.3 s for the figure; a model that finishes earlier costs less.
IQN trains at ~100-150 VecEnv steps/s with 21 slots here, so the default ``eval_freq=10_000`` adds ~2-3 % to a run.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import json
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Figure

from guider_envs import BatchedWorld, PhysicsConfig, RewardConfig, ScenarioConfig, ScenarioError, generate_scenario
from guider_envs.config import resolve_world
from guider_envs.world import N_ACTIONS
from sb3_guider.common.callbacks import format_csv_value, read_csv_rows, restart_csv
from sb3_guider.common.vec_env import MultiRobotVecEnv
from sb3_guider.evaluation.methods import MethodSpec, RiskAdaptedModel
from sb3_guider.evaluation.metrics import EpisodeRecord, condition_metrics, paper_fitness
from sb3_guider.evaluation.runner import episode_record, run_episode
from sb3_guider.evaluation.seeds import CONDITION_BLOCK, VALIDATION_BLOCK, condition_seeds

#: Harness metric -> logger key (the harness calls the timeout share ``timeout``).
LOGGED_METRICS: dict[str, str] = {
    "tsr": "eval/tsr",
    "isr": "eval/isr",
    "cr": "eval/cr",
    "act": "eval/act",
    "timeout": "eval/timeout_rate",
    "ec": "eval/ec",
    "path": "eval/path",
    "time_ms": "eval/time_ms",
}
#: Logger key of the trajectory figure.
FIGURE_KEY = "eval/trajectory"
BEST_MODEL = "best_model.zip"
BEST_INFO = "best_model.json"
#: Columns of the evaluation CSV (``log_path``), in order: one row per evaluation.
EVAL_COLUMNS = (
    "num_timesteps",  # SB3 timesteps (slot steps)
    "joint_steps",  # joint world steps of the training VecEnv (the curriculum clock, Fig. 4's x axis)
    "stage",  # curriculum stage index (0 without a curriculum)
    "robots",
    "episodes",
    "mean_return",  # mean over episodes of the robots' mean episode reward (Fig. 4's "mean evaluation reward")
    "tsr",
    "isr",
    "cr",
    "act",  # empty when no robot arrived
    "timeout",
    "fitness",
)
#: Outputs that cannot show a figure (SB3 raises on them otherwise).
_FIGURE_EXCLUDE = ("stdout", "log", "json", "csv")


def _check_positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


class _TrainingModelPredictor(RiskAdaptedModel):
    """The harness's RL predictor (:class:`RiskAdaptedModel`), plus the training's observation normalisation."""

    def __init__(self, model: Any, risk_adapter: Any, vec_normalize: Any) -> None:
        super().__init__(model, risk_adapter)
        self.vec_normalize = vec_normalize

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Deterministic actions for every row (observations normalised as in training, if they were)."""
        if self.vec_normalize is not None:
            observation = self.vec_normalize.normalize_obs(observation)
        return super().predict(observation, state, episode_start, deterministic)


class GuiderEvalCallback(BaseCallback):
    """
    Evaluate the model on fixed validation scenarios every ``eval_freq`` VecEnv steps and log the paper's metrics.

    Works with IQN, IEQN and any SB3 model with ``predict`` (discrete actions) trained on a
    :class:`~sb3_guider.MultiRobotVecEnv` (possibly wrapped). See the module docstring for what is logged and costs.

    :param eval_freq: VecEnv steps (calls to ``env.step()``, ``n_slots`` SB3 timesteps each) between evaluations,
        as SB3's ``EvalCallback`` counts. From ``guider train``'s slot steps: ``max(slot_steps // n_slots, 1)``.
    :param n_eval_episodes: Episodes per evaluation (at most 1,000, the seed sub-block of a robot count).
    :param scenario: A fixed scenario kind to evaluate on; ``None`` (default): the training VecEnv's current one (its
        curriculum stage), so the evaluation follows the curriculum.
    :param max_steps: Step cap of an evaluation episode (360, the evaluation protocols' cap).
    :param world: ``"maritime"`` or ``"terrestrial"`` physics and paper rewards; ``None`` (default): the training
        VecEnv's physics and rewards. Needed when the training env is not a ``MultiRobotVecEnv`` (then ``scenario``
        is needed too).
    :param render: Log a figure of the first episode's trajectories (``eval/trajectory``, TensorBoard only).
    :param log_path: CSV file that gets one row per evaluation (:data:`EVAL_COLUMNS`); ``None``: no file. On a resumed
        run, rows after the model's ``num_timesteps`` (written after the checkpoint resumed from) are dropped.
    :param best_model_save_path: Folder for ``best_model.zip`` (the model of highest Eq.-5 fitness so far) and
        ``best_model.json`` (its metrics); ``None``: do not save. The best is kept per scenario kind: when the
        curriculum moves on, the next evaluation starts a new best (fitness is not comparable across kinds). A
        resumed run (``num_timesteps > 0`` at the start) continues from the ``best_model.json`` it finds.
    :param verbose: Verbosity level: 0 no output, 1 one line per evaluation
    """

    def __init__(
        self,
        eval_freq: int = 10_000,
        n_eval_episodes: int = 5,
        scenario: ScenarioConfig | None = None,
        max_steps: int = 360,
        world: str | None = None,
        render: bool = True,
        log_path: str | os.PathLike[str] | None = None,
        best_model_save_path: str | os.PathLike[str] | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.eval_freq = _check_positive_int("eval_freq", eval_freq)
        self.n_eval_episodes = _check_positive_int("n_eval_episodes", n_eval_episodes)
        if self.n_eval_episodes > CONDITION_BLOCK:
            raise ValueError(f"n_eval_episodes must be at most {CONDITION_BLOCK} (one seed sub-block), got {n_eval_episodes}")
        self.max_steps = _check_positive_int("max_steps", max_steps)
        if scenario is not None and not isinstance(scenario, ScenarioConfig):
            raise ValueError(f"scenario must be a ScenarioConfig or None, got {type(scenario).__name__}")
        if world is not None:
            resolve_world(world)  # an unknown world name fails here, naming the valid ones
        self.scenario = scenario
        self.world = world
        self.render = bool(render)
        self.log_path = None if log_path is None else Path(log_path)
        self.best_model_save_path = None if best_model_save_path is None else Path(best_model_save_path)
        self.best_fitness = -math.inf
        self._best_scenario: str | None = None  # repr of the scenario kind the best belongs to
        self.last_metrics: dict[str, float] = {}
        self.last_records: list[EpisodeRecord] = []
        self.last_frame: np.ndarray | None = None
        self._physics: PhysicsConfig | None = None
        self._rewards: RewardConfig | None = None
        self._venv: MultiRobotVecEnv | None = None

    # ------------------------------------------------------------------ set-up

    def _init_callback(self) -> None:
        base = self.training_env.unwrapped
        self._venv = base if isinstance(base, MultiRobotVecEnv) else None
        if self.world is not None:
            _, self._physics, self._rewards = resolve_world(self.world)
        elif self._venv is not None:
            self._physics, self._rewards = self._venv.physics, self._venv.rewards
        else:
            raise ValueError(
                f"the training env is {type(base).__name__}, not a MultiRobotVecEnv to take the worlds from; "
                "pass world='maritime' or 'terrestrial' and a scenario"
            )
        if self._venv is None and self.scenario is None:
            raise ValueError(f"the training env is {type(base).__name__}, not a MultiRobotVecEnv: pass a fixed scenario")
        if getattr(self.model.action_space, "n", None) != N_ACTIONS:
            raise ValueError(f"the model must have {N_ACTIONS} discrete actions, got {self.model.action_space}")
        self._check_scenario(self.current_scenario())
        if self.log_path is not None:
            restart_csv(self.log_path, EVAL_COLUMNS, "evaluation", self.model.num_timesteps)
        if self.best_model_save_path is not None:
            self.best_model_save_path.mkdir(parents=True, exist_ok=True)
            self._restore_best()

    def _check_scenario(self, scenario: ScenarioConfig) -> None:
        """Fail at the start of training, not at the first evaluation, when the scenario cannot be built."""
        assert self._physics is not None
        if scenario.n_vortices > 0 and not self._physics.currents:
            raise ValueError(f"scenario asks for {scenario.n_vortices} vortices in a world without currents; use 0")
        seed = self._seeds(scenario)[0]
        try:
            generate_scenario(scenario, self._physics, seed)
        except ScenarioError as error:
            raise ValueError(f"the evaluation scenario cannot be built (seed {seed}): {error}") from error

    def _append_log(self, scenario: ScenarioConfig, metrics: dict[str, float]) -> None:
        assert self.log_path is not None
        venv = self._venv
        joint = int(venv.joint_steps) if venv is not None else self.num_timesteps
        stage = venv.curriculum.stage_index(joint) if venv is not None and venv.curriculum is not None else 0
        values = {"num_timesteps": self.num_timesteps, "joint_steps": joint, "stage": stage, "robots": scenario.n_robots}
        values.update({column: metrics[column] for column in EVAL_COLUMNS[4:]})
        with self.log_path.open("a", newline="") as file:
            csv.writer(file).writerow([format_csv_value(values[column]) for column in EVAL_COLUMNS])

    def _restore_best(self) -> None:
        assert self.best_model_save_path is not None
        info = self.best_model_save_path / BEST_INFO
        # Only a resumed run inherits a best: a fresh run in the same folder starts over.
        if self.model.num_timesteps == 0 or not info.is_file():
            return
        saved = json.loads(info.read_text())
        if saved.get("num_timesteps", math.inf) <= self.model.num_timesteps:
            self.best_fitness = float(saved["fitness"])
            self._best_scenario = saved["scenario_key"]

    # ------------------------------------------------------------------ evaluation

    def current_scenario(self) -> ScenarioConfig:
        """The scenario kind the next evaluation uses (the fixed one, else the training VecEnv's current one)."""
        if self.scenario is not None:
            return self.scenario
        assert self._venv is not None, "call init_callback(model) first"
        venv = self._venv
        if venv.curriculum is not None:
            return venv.curriculum.scenario_at(venv.joint_steps)
        return venv.world.scenario_config

    def _seeds(self, scenario: ScenarioConfig) -> range:
        return condition_seeds(VALIDATION_BLOCK, scenario.n_robots, self.n_eval_episodes)

    @contextlib.contextmanager
    def _acting(self) -> Iterator[_TrainingModelPredictor]:
        """The model as the harness drives it; the policy's training-time acting state is restored afterwards."""
        policy: Any = self.model.policy  # IQN-family attributes, absent from other SB3 policies
        missing = object()
        saved = {name: getattr(policy, name, missing) for name in ("risk_adapter", "q_value_hook", "last_alpha")}
        # A private adapter: the training one holds per-slot state sized to the VecEnv (ART-IQN reallocates it
        # for another batch size), and a fresh copy per evaluation keeps evaluations identical.
        adapter = saved["risk_adapter"]
        adapter = None if adapter is missing or adapter is None else copy.deepcopy(adapter)
        if saved["q_value_hook"] is not missing:
            policy.q_value_hook = None  # evaluate the policy itself, not the guidance (PGMGuidance sets the hook)
        try:
            yield _TrainingModelPredictor(self.model, adapter, self.model.get_vec_normalize_env())
        finally:
            for name, value in saved.items():
                if value is missing:
                    if hasattr(policy, name):
                        delattr(policy, name)
                else:
                    setattr(policy, name, value)

    def evaluate(self) -> dict[str, float]:
        """
        Run one evaluation now (no logging, no saving).

        :return: The harness metrics of the episodes pooled (``tsr``, ``isr``, ``cr``, ``act``, ``timeout``, ``ec``,
            ``path``, ``time_ms``, ``episodes``, ``robots``), plus ``mean_return`` and ``fitness`` (Eq. 5). The
            records are kept in :attr:`last_records` and the first episode's frame in :attr:`last_frame`.
        """
        from guider_envs.rendering import render_world

        if self._physics is None:
            raise RuntimeError("call init_callback(model) first (learn() does it)")
        scenario = self.current_scenario()
        world = BatchedWorld(1, scenario, self._physics, self._rewards, max_steps=self.max_steps, seed=0,
                             record_trajectories=self.render)  # fmt: skip
        spec = MethodSpec("training", label=type(self.model).__name__)
        records, frame = [], None
        with self._acting() as predictor:
            for trial, seed in enumerate(self._seeds(scenario)):
                try:
                    seconds, decisions = run_episode(world, predictor, seed=seed)
                except ScenarioError as error:
                    raise ScenarioError(f"evaluation trial {trial} (seed {seed}): {error}") from error
                records.append(episode_record(world, spec, "validation", trial, seed, seconds, decisions))
                if trial == 0 and self.render:
                    frame = render_world(world, 0, size_inches=4.0, dpi=100)  # (400, 400, 3) uint8
        metrics = condition_metrics(records)
        metrics["mean_return"] = float(np.mean([r.mean_return for r in records]))
        # Eq. 5 needs an ACT when no robot arrived: the cap's duration, the worst case (as the evolution's fitness)
        cap_seconds = self.max_steps * self._physics.decision_period
        metrics["fitness"] = float(paper_fitness(metrics["tsr"], metrics["cr"], metrics["act"], cap_seconds))
        self.last_records, self.last_frame, self.last_metrics = records, frame, metrics
        return metrics

    # ------------------------------------------------------------------ callback hooks

    def _on_step(self) -> bool:
        if self.n_calls % self.eval_freq == 0:
            self._evaluate_and_log()
        return True

    def _evaluate_and_log(self) -> None:
        tic = time.perf_counter()
        scenario = self.current_scenario()
        metrics = self.evaluate()
        for metric, key in LOGGED_METRICS.items():
            self.logger.record(key, metrics[metric])
        self.logger.record("eval/mean_return", metrics["mean_return"])
        self.logger.record("eval/fitness", metrics["fitness"])
        self.logger.record("eval/robots", scenario.n_robots)
        if self.log_path is not None:
            self._append_log(scenario, metrics)
        if repr(scenario) != self._best_scenario:
            self.best_fitness, self._best_scenario = -math.inf, repr(scenario)  # a new kind of scenario: a new best
        if metrics["fitness"] > self.best_fitness:
            self.best_fitness = metrics["fitness"]
            self._save_best(scenario, metrics)
        self.logger.record("eval/best_fitness", self.best_fitness)
        if self.last_frame is not None:
            figure = Figure(self._figure(self.last_frame, metrics), close=True)
            self.logger.record(FIGURE_KEY, figure, exclude=_FIGURE_EXCLUDE)
        self.logger.record("time/eval_seconds", time.perf_counter() - tic)
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        if self.verbose >= 1:
            print(
                f"Eval num_timesteps={self.num_timesteps}, {scenario.n_robots} robots, {self.n_eval_episodes} episodes: "
                f"TSR={metrics['tsr']:.2%} ISR={metrics['isr']:.2%} CR={metrics['cr']:.2%} ACT={metrics['act']:.2f}s "
                f"F={metrics['fitness']:.3f}"
            )
        self.logger.dump(self.num_timesteps)

    def _figure(self, frame: np.ndarray, metrics: dict[str, float]) -> Any:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure as MplFigure

        record = self.last_records[0]
        fig = MplFigure(figsize=(4.0, 4.4), dpi=100, layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.subplots()
        ax.imshow(frame)
        ax.set_axis_off()
        ax.set_title(
            f"step {self.num_timesteps}, seed {record.scenario_seed}: {sum(record.success)}/{record.robots} reached, "
            f"{sum(record.collided)} collided\n(over {self.n_eval_episodes} episode{'s' * (self.n_eval_episodes > 1)}: "
            f"TSR {metrics['tsr']:.0%}, CR {metrics['cr']:.0%})",
            fontsize=8,
        )
        return fig

    def _save_best(self, scenario: ScenarioConfig, metrics: dict[str, float]) -> None:
        if self.best_model_save_path is None:
            return
        self.model.save(self.best_model_save_path / BEST_MODEL)
        info = {
            "num_timesteps": int(self.num_timesteps),
            "fitness": metrics["fitness"],
            "metrics": {k: (v if math.isfinite(v) else None) for k, v in metrics.items()},
            "scenario": {k: v for k, v in dataclasses.asdict(scenario).items() if k != "spawn"},
            "scenario_key": repr(scenario),
            "seeds": [self._seeds(scenario).start, self._seeds(scenario).stop],
        }
        if self._venv is not None:
            info["joint_steps"] = int(self._venv.joint_steps)
        # Written after the model: the JSON marks the zip as complete
        (self.best_model_save_path / BEST_INFO).write_text(json.dumps(info, indent=2))
        if self.verbose >= 1:
            print(f"New best model (F={metrics['fitness']:.3f}) saved to {self.best_model_save_path / BEST_MODEL}")


def read_evaluations(path: str | os.PathLike[str]) -> list[dict[str, float]]:
    """
    Read an evaluation CSV written by :class:`GuiderEvalCallback` (``log_path``).

    :param path: The file.
    :return: One dict per evaluation (an empty ``act`` reads as NaN).
    :raises ValueError: When the header is not the expected one.
    """
    return read_csv_rows(path, EVAL_COLUMNS, "evaluation")
