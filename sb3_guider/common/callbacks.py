"""Training callbacks shared by the commands: the learning curve of a multi-robot run (GUIDER Fig. 4 and 6) and
the progress of a long run (a bar on stderr, and the log dump at its end)."""

from __future__ import annotations

import csv
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

#: Columns of the learning-curve CSV, in order.
CURVE_COLUMNS = (
    "num_timesteps",  # SB3 timesteps (slot steps)
    "joint_steps",  # joint world steps (the curriculum clock, Fig. 4's x axis)
    "stage",
    "episodes",  # robot episodes finished so far (cumulative)
    "successes",  # of which reached their goal (cumulative, Fig. 4's "cumulative successes")
    "collisions",  # of which collided (cumulative)
    "mean_reward",  # mean episode reward of the robot episodes finished since the previous row
    "success_rate",  # their success share
    "collision_rate",  # their collision share
)


class LearningCurveCallback(BaseCallback):
    """
    Append a row of robot-episode statistics to a CSV file every ``log_every`` VecEnv steps.

    One row holds the cumulative counts of finished robot episodes (each slot of a
    :class:`~sb3_guider.MultiRobotVecEnv` is one robot) and the mean reward, success and collision shares of the
    episodes finished since the previous row, against both step counters. This is the data of the paper's training
    curves (Fig. 4: mean reward and cumulative successes over the curriculum; Fig. 6: the same per ``P_thres``).

    Rows fall on multiples of ``log_every`` VecEnv steps of the whole run (``num_timesteps // n_envs``), so a resumed
    run writes its rows where an uninterrupted one would.

    Resuming: when the file exists at the start of training, rows after the model's ``num_timesteps`` (written after
    the checkpoint being resumed from) are dropped. With ``resume_state`` (what :meth:`state_dict` gave at that
    checkpoint: the cumulative counts and the episodes finished since the last row) the counts go on exactly as in
    an uninterrupted run; without it (an older checkpoint) they go on from the last row kept, and the episodes
    between that row and the checkpoint are not counted.

    :param path: The CSV file.
    :param log_every: VecEnv steps between rows.
    :param resume_state: :meth:`state_dict` of the run being resumed, taken at the checkpoint it resumes from.
    """

    def __init__(
        self, path: str | os.PathLike[str], log_every: int = 1000, resume_state: dict[str, Any] | None = None
    ) -> None:
        super().__init__()
        if log_every < 1:
            raise ValueError(f"log_every must be >= 1, got {log_every}")
        self.path, self.log_every = Path(path), log_every
        self.resume_state = resume_state
        self._totals = {"episodes": 0, "successes": 0, "collisions": 0}
        self._window: list[tuple[float, bool, bool]] = []  # (reward, success, collided) since the last row

    def state_dict(self) -> dict[str, Any]:
        """The accumulated state (JSON-able), to be saved with a checkpoint taken after this step's :meth:`on_step`."""
        return {
            "num_timesteps": int(self.num_timesteps),
            "totals": dict(self._totals),
            "window": [[reward, success, collided] for reward, success, collided in self._window],
        }

    def _on_training_start(self) -> None:
        kept = restart_csv(self.path, CURVE_COLUMNS, "learning-curve", self.num_timesteps)
        state = self.resume_state
        if state is not None and self.num_timesteps > 0:
            if int(state["num_timesteps"]) != self.num_timesteps:
                raise ValueError(
                    f"the learning-curve state is of timestep {state['num_timesteps']}, the model is at {self.num_timesteps}"
                )
            self._totals = {key: int(state["totals"][key]) for key in self._totals}
            self._window = [(float(r), bool(s), bool(c)) for r, s, c in state["window"]]
        elif kept:
            self._totals = {key: int(kept[-1][key]) for key in self._totals}

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
            if done and "episode" in info:
                self._window.append((float(info["episode"]["r"]), bool(info.get("is_success")), bool(info.get("collided"))))
        if (self.num_timesteps // self.training_env.num_envs) % self.log_every == 0:
            self._write_row()
        return True

    def _on_training_end(self) -> None:
        if self._window:
            self._write_row()

    def _write_row(self) -> None:
        window = np.array(self._window, dtype=np.float64).reshape(-1, 3)  # (episodes, [reward, success, collided])
        self._totals["episodes"] += len(window)
        self._totals["successes"] += int(window[:, 1].sum())
        self._totals["collisions"] += int(window[:, 2].sum())
        venv = self.training_env
        joint = int(getattr(venv, "joint_steps", self.num_timesteps))
        curriculum = getattr(venv, "curriculum", None)
        stage = curriculum.stage_index(joint) if curriculum is not None else 0
        means = window.mean(axis=0) if len(window) else np.full(3, np.nan)
        row = [self.num_timesteps, joint, stage, *self._totals.values(), *means]
        with self.path.open("a", newline="") as file:
            csv.writer(file).writerow([format_csv_value(value) for value in row])
        self._window.clear()


class TrainingProgressCallback(BaseCallback):
    """
    What a long ``learn()`` shows: a tqdm bar of SB3 timesteps (slot steps) on stderr, with the curriculum stage
    and the success share of the recent robot episodes (SB3's ``progress_bar=True`` needs rich and shows neither),
    and, at the end, one more log dump, so that a run shorter than ``log_interval`` robot episodes still writes its
    TensorBoard scalars (SB3 dumps only every ``log_interval`` episodes).

    :param bar: Show the bar (``False``: only the final dump).
    :param desc: The bar's label.
    :param refresh: VecEnv steps between updates of the bar's stage and success share.
    """

    def __init__(self, bar: bool = True, desc: str = "train", refresh: int = 200) -> None:
        super().__init__()
        self.show_bar, self.desc, self.refresh = bar, desc, refresh
        self.bar: Any = None
        self._outcomes: list[bool] = []

    def _on_training_start(self) -> None:
        if self.show_bar:
            from tqdm import tqdm

            total = int(self.locals["total_timesteps"]) - int(self.model.num_timesteps)  # as SB3's ProgressBarCallback
            self.bar = tqdm(total=total, desc=self.desc, unit="step", unit_scale=True, file=sys.stderr, dynamic_ncols=True)

    def _on_step(self) -> bool:
        if self.bar is None:
            return True
        for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
            if done and "episode" in info:
                self._outcomes.append(bool(info.get("is_success")))
        self.bar.update(self.training_env.num_envs)
        if self.n_calls % self.refresh == 0:
            venv = self.training_env
            curriculum = getattr(venv, "curriculum", None)
            postfix = {}
            if curriculum is not None:
                postfix["stage"] = f"{curriculum.stage_index(int(getattr(venv, 'joint_steps', 0))) + 1}/{len(curriculum)}"
            if self._outcomes:
                postfix["success"] = f"{np.mean(self._outcomes[-500:]):.0%}"
                del self._outcomes[:-500]
            self.bar.set_postfix(postfix, refresh=False)
        return True

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        dump = getattr(self.model, "dump_logs", None)
        if dump is not None and self.model.ep_info_buffer is not None:
            dump()


def format_csv_value(value: Any) -> str:
    """A CSV cell of a curve or evaluation row: integers as they are, floats to 6 digits, NaN/inf as empty."""
    if isinstance(value, (float, np.floating)):
        return "" if not np.isfinite(value) else f"{float(value):.6g}"
    return str(int(value))


def read_curve(path: str | os.PathLike[str]) -> list[dict[str, float]]:
    """
    Read a learning-curve CSV written by :class:`LearningCurveCallback`.

    :param path: The file.
    :return: One dict per row (empty rates read as NaN).
    :raises ValueError: When the header is not the expected one.
    """
    return read_csv_rows(path, CURVE_COLUMNS, "learning-curve")


def restart_csv(
    path: str | os.PathLike[str], columns: tuple[str, ...], kind: str, num_timesteps: int
) -> list[dict[str, float]]:
    """
    (Re)write a CSV's header at the start of training, keeping the rows up to ``num_timesteps`` (those of the run
    being resumed; a fresh run, ``num_timesteps == 0``, keeps none).

    :return: The rows kept.
    """
    path = Path(path)
    rows = read_csv_rows(path, columns, kind) if path.is_file() and num_timesteps > 0 else []
    kept = [row for row in rows if row["num_timesteps"] <= num_timesteps]
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(columns)
        writer.writerows([format_csv_value(row[column]) for column in columns] for row in kept)
    return kept


def read_csv_rows(path: str | os.PathLike[str], columns: tuple[str, ...], kind: str) -> list[dict[str, float]]:
    """
    Read a CSV of numbers with the header ``columns`` (empty cells read as NaN).

    :param path: The file.
    :param columns: The expected header.
    :param kind: What the file is, for the error message ("learning-curve", "evaluation").
    :return: One dict per row.
    :raises ValueError: When the header is not ``columns``.
    """
    with Path(path).open(newline="") as file:
        reader = csv.reader(file)
        header = next(reader, None)
        if header is None or tuple(header) != columns:
            raise ValueError(
                f"{path}: not {'an' if kind[0] in 'aeiou' else 'a'} {kind} file (header {header!r}, expected {list(columns)})"
            )
        rows = [dict(zip(columns, row, strict=True)) for row in reader]
    return [{key: float(value) if value else float("nan") for key, value in row.items()} for row in rows]
