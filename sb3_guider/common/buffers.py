"""Replay buffers that never store the transitions of inactive slots.

With one VecEnv slot per robot, a robot that finished early keeps its slot (zero observation, ``info["active"] =
False``) until its world resets; in busy curricula a third of all slot steps are such placeholders. These buffers
drop them at ``add()`` time and store the real transitions contiguously, so sampling is uniform over real robot
transitions, memory is not spent on placeholders, and a buffer can be loaded onto a VecEnv with any number of slots.

They are drop-in ``replay_buffer_class`` values for any SB3 off-policy algorithm::

    QRDQN("MlpPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer)

``buffer_size`` counts stored (real) transitions, as SB3's counts transitions over all envs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer


def _active_mask(infos: list[dict[str, Any]]) -> np.ndarray:
    return np.fromiter((info.get("active", True) for info in infos), dtype=bool, count=len(infos))


class _MaskedAddMixin:
    """
    Shared by both buffers: one storage column, and ``add()`` keeps only the rows of active slots (written at
    consecutive positions, wrapping).
    """

    buffer_size: int
    pos: int
    full: bool
    handle_timeout_termination: bool
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    timeouts: np.ndarray
    action_dim: int

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: Any = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError(f"{type(self).__name__} does not support optimize_memory_usage=True")
        # Rows are stored in one column (n_envs=1), so SB3's sampling and _get_samples work unchanged. The slot
        # count is read from each add() call, so a loaded buffer works with a VecEnv of any size.
        super().__init__(  # type: ignore[call-arg]
            buffer_size,
            observation_space,
            action_space,
            device,
            n_envs=1,
            handle_timeout_termination=handle_timeout_termination,
        )

    def _write_rows(self, n_rows: int) -> np.ndarray:
        """Reserve ``n_rows`` positions and return their indices; advance ``pos`` and ``full``."""
        if n_rows > self.buffer_size:
            raise ValueError(f"one step brings {n_rows} transitions, more than buffer_size={self.buffer_size}")
        rows = (self.pos + np.arange(n_rows)) % self.buffer_size
        end = self.pos + n_rows
        if end >= self.buffer_size:
            self.full = True
        self.pos = end % self.buffer_size
        return rows

    def _add_common(
        self, rows: np.ndarray, keep: np.ndarray, action: np.ndarray, reward: np.ndarray, done: np.ndarray, infos: list
    ) -> None:
        self.actions[rows, 0] = np.asarray(action).reshape(len(infos), self.action_dim)[keep]
        self.rewards[rows, 0] = np.asarray(reward)[keep]
        self.dones[rows, 0] = np.asarray(done)[keep]
        if self.handle_timeout_termination:
            timeouts = np.fromiter((info.get("TimeLimit.truncated", False) for info in infos), dtype=bool, count=len(infos))
            self.timeouts[rows, 0] = timeouts[keep]


class MultiRobotReplayBuffer(_MaskedAddMixin, ReplayBuffer):
    """
    A :class:`~stable_baselines3.common.buffers.ReplayBuffer` that stores only the transitions of active slots.

    :param buffer_size: Maximum number of stored transitions (all slots together).
    :param observation_space: Observation space
    :param action_space: Action space
    :param device: PyTorch device
    :param n_envs: Number of slots of the VecEnv that feeds it
    :param optimize_memory_usage: Not supported (next observations of different slots interleave)
    :param handle_timeout_termination: Bootstrap through ``TimeLimit.truncated`` endings
    """

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        keep = _active_mask(infos)
        n_rows = int(keep.sum())
        if n_rows == 0:
            return
        rows = self._write_rows(n_rows)
        obs = np.asarray(obs).reshape(len(infos), *self.obs_shape)
        next_obs = np.asarray(next_obs).reshape(len(infos), *self.obs_shape)
        self.observations[rows, 0] = obs[keep]
        self.next_observations[rows, 0] = next_obs[keep]
        self._add_common(rows, keep, action, reward, done, infos)


class MultiRobotDictReplayBuffer(_MaskedAddMixin, DictReplayBuffer):
    """The :class:`MultiRobotReplayBuffer` counterpart for ``Dict`` observation spaces."""

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        keep = _active_mask(infos)
        n_rows = int(keep.sum())
        if n_rows == 0:
            return
        rows = self._write_rows(n_rows)
        for key, shape in self.obs_shape.items():
            self.observations[key][rows, 0] = np.asarray(obs[key]).reshape(len(infos), *shape)[keep]
            self.next_observations[key][rows, 0] = np.asarray(next_obs[key]).reshape(len(infos), *shape)[keep]
        self._add_common(rows, keep, action, reward, done, infos)
