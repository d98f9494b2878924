"""Replay buffers that never store the transitions of inactive slots.

With one VecEnv slot per robot, a robot that finished early keeps its slot (zero observation, ``info["active"] =
False``) until its world resets; in busy curricula a third of all slot steps are such placeholders. These buffers
drop them at ``add()`` time and store the real transitions contiguously, so sampling is uniform over real robot
transitions, memory is not spent on placeholders, and a buffer can be loaded onto a VecEnv with any number of slots.

They are drop-in ``replay_buffer_class`` values for any SB3 off-policy algorithm::

    QRDQN("MlpPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer)

``buffer_size`` counts stored (real) transitions, as SB3's counts transitions over all envs.

:class:`MultiRobotNStepReplayBuffer` (and :class:`MultiRobotNStepDictReplayBuffer`) store n-step transitions built
per slot at ``add()`` time, since the flat layout loses each slot's time order that SB3's
:class:`~stable_baselines3.common.buffers.NStepReplayBuffer` looks ahead along. ``IQN(..., n_steps=3)`` (and IEQN)
picks them in place of the 1-step classes, see :func:`multi_robot_n_step_buffer`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize


def _active_mask(infos: list[dict[str, Any]]) -> np.ndarray:
    return np.fromiter((info.get("active", True) for info in infos), dtype=bool, count=len(infos))


def _timeout_mask(infos: list[dict[str, Any]]) -> np.ndarray:
    return np.fromiter((info.get("TimeLimit.truncated", False) for info in infos), dtype=bool, count=len(infos))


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
        if isinstance(buffer_size, bool) or not isinstance(buffer_size, (int, np.integer)) or buffer_size < 1:
            raise ValueError(f"buffer_size must be a positive integer (transitions kept), got {buffer_size!r}")
        # Rows are stored in one column (n_envs=1), so SB3's sampling and _get_samples work unchanged (the 1-step
        # Box buffer's _get_samples only skips SB3's column draw and a copy). The slot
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
            self.timeouts[rows, 0] = _timeout_mask(infos)[keep]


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

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """
        SB3's ``ReplayBuffer._get_samples`` for rows that all live in column 0: no column is drawn per sample (SB3's
        ``randint(0, 1)`` draws nothing from the generator either, so a seed gives the same batches), and torch takes
        over the freshly indexed arrays instead of copying them again (``th.tensor``): 13 instead of 33 us for a
        batch of 32 here, once per gradient step.
        """
        observations = self._normalize_obs(self.observations[batch_inds, 0, :], env)
        next_observations = self._normalize_obs(self.next_observations[batch_inds, 0, :], env)
        dones = (self.dones[batch_inds, 0] * (1 - self.timeouts[batch_inds, 0])).reshape(-1, 1)
        rewards = self._normalize_reward(self.rewards[batch_inds, 0].reshape(-1, 1), env)
        data = (observations, self.actions[batch_inds, 0, :], next_observations, dones, rewards)
        return ReplayBufferSamples(*(th.from_numpy(np.ascontiguousarray(array)).to(self.device) for array in data))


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


class _NStepAddMixin(_MaskedAddMixin):
    """
    Shared by both n-step buffers: a queue of each slot's pending steps (observation, action, reward; at most
    ``n_steps``), from which ``add()`` writes flat n-step transitions (see :class:`MultiRobotNStepReplayBuffer`).
    """

    observations: Any
    next_observations: Any

    def __init__(self, *args: Any, n_steps: int = 3, gamma: float = 0.99, **kwargs: Any) -> None:
        if not isinstance(n_steps, (int, np.integer)) or isinstance(n_steps, bool) or n_steps < 1:
            raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {gamma!r}")
        super().__init__(*args, **kwargs)
        self.n_steps = int(n_steps)
        self.gamma = float(gamma)
        # Discount of each stored transition's bootstrap term: gamma ** (number of rewards summed into it)
        self.discounts = np.zeros((self.buffer_size, 1), dtype=np.float32)
        # Per-slot queues, allocated at the first add() (the slot count comes from each add(), as in the 1-step buffers)
        self._pending_len = np.zeros(0, dtype=np.int64)  # (n_slots,) pending steps per slot
        self._pending_obs: dict[str, np.ndarray] = {}  # (n_slots, n_steps, *obs_shape), oldest first
        self._pending_actions = np.zeros((0, self.n_steps, self.action_dim), dtype=self.actions.dtype)
        self._pending_rewards = np.zeros((0, self.n_steps))  # (n_slots, n_steps), float64
        self._last_next_obs: dict[str, np.ndarray] = {}  # (n_slots, *obs_shape): next obs of the newest pending step

    @property
    def pending_steps(self) -> np.ndarray:
        """Number of steps waiting in each slot's queue (not yet written as transitions)."""
        return self._pending_len.copy()

    def _obs_storage(self, next_obs: bool = False) -> dict[str, np.ndarray]:
        """The observation storage as ``{key: (buffer_size, 1, *shape)}`` (key ``""`` for non-Dict spaces)."""
        store = self.next_observations if next_obs else self.observations
        return store if isinstance(store, dict) else {"": store}

    def _per_slot(self, obs: np.ndarray | dict[str, np.ndarray], n_slots: int) -> dict[str, np.ndarray]:
        """``obs`` as ``{key: (n_slots, *shape)}`` arrays of the storage dtypes."""
        out = {}
        for key, store in self._obs_storage().items():
            value = obs[key] if isinstance(obs, dict) else obs
            out[key] = np.asarray(value).reshape(n_slots, *store.shape[2:]).astype(store.dtype, copy=False)
        return out

    def _allocate_pending(self, n_slots: int) -> None:
        self._pending_len = np.zeros(n_slots, dtype=np.int64)
        self._pending_obs = {
            key: np.zeros((n_slots, self.n_steps, *store.shape[2:]), dtype=store.dtype)
            for key, store in self._obs_storage().items()
        }
        self._last_next_obs = {
            key: np.zeros((n_slots, *store.shape[2:]), dtype=store.dtype) for key, store in self._obs_storage().items()
        }
        self._pending_actions = np.zeros((n_slots, self.n_steps, self.action_dim), dtype=self.actions.dtype)
        self._pending_rewards = np.zeros((n_slots, self.n_steps))

    def _continues(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Per slot: is ``obs`` the next observation of the slot's newest pending step (NaN equal to NaN)?"""
        same = np.ones(len(self._pending_len), dtype=bool)
        for key, value in obs.items():
            last = self._last_next_obs[key]
            equal = value == last
            if np.issubdtype(value.dtype, np.floating):
                equal |= np.isnan(value) & np.isnan(last)
            same &= equal.reshape(len(same), -1).all(axis=1)
        return same

    def add(
        self,
        obs: np.ndarray | dict[str, np.ndarray],
        next_obs: np.ndarray | dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        n_slots = len(infos)
        if len(self._pending_len) != n_slots:
            self.flush()  # first add(), or a VecEnv with another number of slots
            self._allocate_pending(n_slots)
        obs_, next_obs_ = self._per_slot(obs, n_slots), self._per_slot(next_obs, n_slots)
        keep = _active_mask(infos)
        # Pending steps also end without a done when their slot goes inactive or its observation does not continue them
        # (the VecEnv was reset by a new learn(), the buffer was loaded): write them bootstrapped from their last next obs.
        broken = np.flatnonzero((self._pending_len > 0) & ~(keep & self._continues(obs_)))
        if len(broken):
            self._write_pending(
                broken, self._pending_len[broken], np.zeros(len(broken), dtype=bool), np.zeros(len(broken), dtype=bool)
            )
        slots = np.flatnonzero(keep)
        if len(slots) == 0:
            return
        # Push the active slots' steps
        index = self._pending_len[slots]
        for key, value in obs_.items():
            self._pending_obs[key][slots, index] = value[slots]
            self._last_next_obs[key][slots] = next_obs_[key][slots]
        self._pending_actions[slots, index] = np.asarray(action).reshape(n_slots, self.action_dim)[slots]
        self._pending_rewards[slots, index] = np.asarray(reward, dtype=np.float64).reshape(n_slots)[slots]
        self._pending_len[slots] += 1
        dones = np.asarray(done).reshape(n_slots)[slots].astype(bool)
        timeouts = _timeout_mask(infos)[slots] if self.handle_timeout_termination else np.zeros(len(slots), dtype=bool)
        ended = dones | timeouts
        # An ended episode writes all its pending steps, a full queue its oldest one
        ready = ended | (self._pending_len[slots] == self.n_steps)
        if ready.any():
            n_write = np.where(ended, self._pending_len[slots], 1)[ready]
            self._write_pending(slots[ready], n_write, dones[ready], timeouts[ready])

    def flush(self) -> None:
        """Write every slot's pending steps as transitions that bootstrap from the slot's last next observation."""
        slots = np.flatnonzero(self._pending_len > 0)
        if len(slots):
            no = np.zeros(len(slots), dtype=bool)
            self._write_pending(slots, self._pending_len[slots], no, no)

    def _write_pending(self, slots: np.ndarray, n_write: np.ndarray, dones: np.ndarray, timeouts: np.ndarray) -> None:
        """
        Write the ``n_write`` oldest pending steps of each of ``slots`` (slot by slot, oldest first) and drop them from
        the queues. Each transition sums the rewards from its step to the slot's newest pending step and bootstraps
        from that step's next observation, with that step's ``done`` and timeout flags.
        """
        lengths = self._pending_len[slots]  # (n,)
        steps = np.arange(self.n_steps)
        lag = steps[None, :] - steps[:, None]  # (n_steps, n_steps): k - i
        weights = np.where(lag >= 0, self.gamma ** np.maximum(lag, 0), 0.0)  # (i, k): gamma^(k - i) for k >= i
        rewards = np.where(steps[None, :] < lengths[:, None], self._pending_rewards[slots], 0.0)  # (n, n_steps)
        returns = rewards @ weights.T  # (n, n_steps): R[s, i] = sum_{i <= k < length_s} gamma^(k - i) r[s, k]
        which, step = np.nonzero(steps[None, :] < n_write[:, None])  # row-major: slot by slot, oldest first
        rows = self._write_rows(len(which))
        source = slots[which]
        for key, store in self._obs_storage().items():
            store[rows, 0] = self._pending_obs[key][source, step]
        for key, store in self._obs_storage(next_obs=True).items():
            store[rows, 0] = self._last_next_obs[key][source]
        self.actions[rows, 0] = self._pending_actions[source, step]
        self.rewards[rows, 0] = returns[which, step]
        self.dones[rows, 0] = dones[which]
        if self.handle_timeout_termination:
            self.timeouts[rows, 0] = timeouts[which]
        self.discounts[rows, 0] = self.gamma ** (lengths[which] - step)
        # Shift each queue left by its n_write (entries past the new length are stale, never read)
        shifted = np.minimum(steps[None, :] + n_write[:, None], self.n_steps - 1)  # (n, n_steps)
        for pending in self._pending_obs.values():
            pending[slots] = pending[slots[:, None], shifted]
        self._pending_actions[slots] = self._pending_actions[slots[:, None], shifted]
        self._pending_rewards[slots] = self._pending_rewards[slots[:, None], shifted]
        self._pending_len[slots] = lengths - n_write


class MultiRobotNStepReplayBuffer(_NStepAddMixin, MultiRobotReplayBuffer):
    """
    A :class:`MultiRobotReplayBuffer` that stores n-step transitions, built per slot at ``add()`` time.

    SB3's :class:`~stable_baselines3.common.buffers.NStepReplayBuffer` computes n-step returns at sampling time by
    looking ahead along a column of its ``[pos, env]`` storage; the flat storage of the multi-robot buffers interleaves
    the slots, so the look-ahead would mix robots. Here every slot keeps a queue of its last (at most ``n_steps``)
    pending steps; each ``add()`` pushes the active slots' steps, then:

    - a slot whose queue holds ``n_steps`` steps writes the oldest, step ``t``, as one transition:
      ``(obs_t, a_t, R = sum_{k<n} gamma^k r_{t+k}, next_obs = obs_{t+n}, done = 0, discount = gamma^n)``;
    - a slot whose episode ends (``done``, or ``TimeLimit.truncated`` with ``handle_timeout_termination``) writes all its
      pending steps, each with the rewards up to the end (``k`` of them) and ``discount = gamma^k``, bootstrapping
      from the next observation SB3 stores for the last step, i.e. ``info["terminal_observation"]``. A termination
      gives ``done = 1`` (no bootstrap); a ``TimeLimit.truncated`` ending is stored with its timeout flag, so it
      samples with ``done = 0`` and bootstraps from the terminal observation with ``gamma^k``, as SB3's n-step buffer
      (with ``handle_timeout_termination=False`` it samples as a termination, as there);
    - pending steps of a slot that goes inactive without a done, or whose next observation does not continue them
      (the VecEnv was reset: a new ``learn()``, a loaded buffer, another env), are written as if truncated there:
      ``done = 0``, bootstrapping from their last next observation. With ``MultiRobotVecEnv`` this only happens on
      such resets: its slots always end with a done before going inactive;
    - on a slot-count change (a loaded buffer on a VecEnv of another size) all pending steps are written that way.

    With :class:`~sb3_guider.common.vec_env.MultiRobotVecEnv`, a curriculum stage change ends every robot under way
    with ``done=True`` and ``TimeLimit.truncated=True``, so all queues are flushed as truncations (bootstrapped) before
    the worlds are rebuilt; no n-step transition spans two stages or two robots. Inactive and padding slots are never
    written.

    Samples carry ``discounts`` (``(batch_size, 1)``) like SB3's ``NStepReplayBuffer``, which DQN, QR-DQN and
    :class:`~sb3_guider.IQN` / :class:`~sb3_guider.IEQN` use in place of ``gamma``; ``rewards`` are the n-step returns
    (a VecNormalize reward scaling applies to the return; its clipping too, unlike SB3's which clips each reward).
    With ``n_steps=1`` the stored transitions are exactly those of :class:`MultiRobotReplayBuffer`, with ``discounts
    = gamma``. Each step is written once all of its ``n_steps`` rewards (or its episode's end) are known, so up to
    ``n_steps - 1`` steps per slot are pending at any time; they are pickled with the buffer
    (``save_replay_buffer``), continue after ``load_replay_buffer`` when the next observation continues them, and are
    written bootstrapped otherwise (see above); :meth:`flush` writes them now.

    ``IQN(..., replay_buffer_class=MultiRobotReplayBuffer, n_steps=3)`` builds this buffer, with the model's ``n_steps``
    and ``gamma`` (see :func:`multi_robot_n_step_buffer`); it can also be given directly, with
    ``replay_buffer_kwargs={"n_steps": 3, "gamma": 0.99}`` as SB3's.

    :param buffer_size: Maximum number of stored transitions (all slots together).
    :param observation_space: Observation space
    :param action_space: Action space
    :param device: PyTorch device
    :param n_envs: Number of slots of the VecEnv that feeds it
    :param optimize_memory_usage: Not supported (next observations of different slots interleave)
    :param handle_timeout_termination: Bootstrap through ``TimeLimit.truncated`` endings
    :param n_steps: Number of steps to accumulate rewards for n-step returns
    :param gamma: Discount factor for future rewards
    """

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        samples = super()._get_samples(batch_inds, env)
        return samples._replace(discounts=self.to_torch(self.discounts[batch_inds]))


class MultiRobotNStepDictReplayBuffer(_NStepAddMixin, MultiRobotDictReplayBuffer):
    """The :class:`MultiRobotNStepReplayBuffer` counterpart for ``Dict`` observation spaces."""

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> DictReplayBufferSamples:  # type: ignore[override]
        samples = super()._get_samples(batch_inds, env)
        return samples._replace(discounts=self.to_torch(self.discounts[batch_inds]))


_N_STEP_COUNTERPARTS: dict[type[ReplayBuffer], type[ReplayBuffer]] = {
    MultiRobotReplayBuffer: MultiRobotNStepReplayBuffer,
    MultiRobotDictReplayBuffer: MultiRobotNStepDictReplayBuffer,
}


def is_multi_robot_n_step(replay_buffer_class: type[ReplayBuffer] | None) -> bool:
    """Whether ``replay_buffer_class`` is one of the multi-robot n-step buffers (or a subclass)."""
    return replay_buffer_class is not None and issubclass(replay_buffer_class, _NStepAddMixin)


def multi_robot_n_step_buffer(
    replay_buffer_class: type[ReplayBuffer] | None, replay_buffer_kwargs: dict[str, Any], n_steps: int, gamma: float
) -> tuple[type[ReplayBuffer] | None, dict[str, Any]]:
    """
    The replay buffer class and kwargs to build for an off-policy algorithm with ``n_steps``.

    SB3 sets up n-step returns itself only when no ``replay_buffer_class`` is given (it builds its ``NStepReplayBuffer``
    with the algorithm's ``n_steps`` and ``gamma``, and otherwise warns that ``n_steps`` is ignored). This does the same
    for the multi-robot buffers: with ``n_steps > 1``, ``MultiRobotReplayBuffer`` and ``MultiRobotDictReplayBuffer``
    become their n-step counterparts, and the n-step buffers get ``n_steps`` (when > 1) and ``gamma`` from the algorithm
    unless ``replay_buffer_kwargs`` sets them. Other classes (and ``None``) come back unchanged.

    :param replay_buffer_class: The algorithm's ``replay_buffer_class``
    :param replay_buffer_kwargs: The algorithm's ``replay_buffer_kwargs`` (not modified)
    :param n_steps: The algorithm's ``n_steps``
    :param gamma: The algorithm's discount factor
    :return: The class and a new kwargs dict
    """
    if n_steps > 1 and replay_buffer_class in _N_STEP_COUNTERPARTS:
        replay_buffer_class = _N_STEP_COUNTERPARTS[replay_buffer_class]
    if not is_multi_robot_n_step(replay_buffer_class):
        return replay_buffer_class, replay_buffer_kwargs
    kwargs = dict(replay_buffer_kwargs)
    if n_steps > 1 and kwargs.setdefault("n_steps", n_steps) != n_steps:
        raise ValueError(f"n_steps={n_steps} disagrees with replay_buffer_kwargs['n_steps']={kwargs['n_steps']}")
    kwargs.setdefault("gamma", gamma)
    return replay_buffer_class, kwargs


def sample_batches(
    buffer: ReplayBuffer, batch_size: int, n_batches: int, env: VecNormalize | None = None
) -> ReplayBufferSamples:
    """
    The ``n_batches`` batches that ``n_batches`` calls of ``buffer.sample(batch_size, env)`` in a row would return,
    stacked along the first dimension (batch ``k`` in rows ``k * batch_size`` to ``(k + 1) * batch_size``).

    Where ``buffer`` samples uniformly with SB3's ``ReplayBuffer.sample`` and its ``_get_samples`` draws nothing more
    from the generator (SB3's own, and n-step, buffers with one env; the multi-robot buffers), the indices of all
    the batches are drawn in one ``randint`` (numpy's legacy generator gives the same numbers in one draw as in
    several) and gathered at once; other buffers are sampled ``n_batches`` times and the batches concatenated.

    :param buffer: A replay buffer of ``Box`` observations
    :param batch_size: The size of each batch
    :param n_batches: How many batches
    :param env: Passed to the sampling, to normalize the observations and rewards
    """
    if n_batches < 1:
        raise ValueError(f"n_batches must be at least 1, got {n_batches}")
    if isinstance(buffer, DictReplayBuffer):
        raise TypeError(f"sample_batches takes a buffer of Box observations, not a {type(buffer).__name__}")
    if type(buffer).sample is ReplayBuffer.sample and (
        type(buffer)._get_samples in (MultiRobotReplayBuffer._get_samples, MultiRobotNStepReplayBuffer._get_samples)
        or (type(buffer)._get_samples in (ReplayBuffer._get_samples, NStepReplayBuffer._get_samples) and buffer.n_envs == 1)
    ):
        return buffer.sample(n_batches * batch_size, env=env)
    batches = [buffer.sample(batch_size, env=env) for _ in range(n_batches)]
    if len(batches) == 1:
        return batches[0]
    first = batches[0]
    fields = [name for name in first._fields if getattr(first, name) is not None]  # (discounts: None without n-step)
    return first._replace(**{name: th.cat([getattr(batch, name) for batch in batches]) for name in fields})
