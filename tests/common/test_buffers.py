import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer

from sb3_guider import MultiRobotDictReplayBuffer, MultiRobotReplayBuffer
from sb3_guider.common.buffers import MultiRobotNStepReplayBuffer, sample_batches

OBS = spaces.Box(-np.inf, np.inf, (3,), np.float32)
ACT = spaces.Discrete(9)


def add_step(buffer, step: int, active: list[bool], truncated: list[bool] | None = None):
    n = len(active)
    obs = np.array([[step, slot, 0] for slot in range(n)], dtype=np.float32)
    next_obs = obs + np.array([0, 0, 1], dtype=np.float32)
    infos = [{"active": a, "TimeLimit.truncated": (truncated or [False] * n)[i]} for i, a in enumerate(active)]
    buffer.add(obs, next_obs, np.arange(n), np.full(n, float(step)), np.zeros(n), infos)


def test_only_active_slots_are_stored_in_order():
    buffer = MultiRobotReplayBuffer(100, OBS, ACT, device="cpu", n_envs=4)
    add_step(buffer, 0, [True, False, True, False])
    add_step(buffer, 1, [False, False, False, False])
    add_step(buffer, 2, [True, True, True, True], truncated=[False, True, False, False])
    assert buffer.pos == 6 and not buffer.full and buffer.size() == 6
    np.testing.assert_array_equal(buffer.observations[:6, 0, :2], [[0, 0], [0, 2], [2, 0], [2, 1], [2, 2], [2, 3]])
    np.testing.assert_array_equal(buffer.actions[:6, 0, 0], [0, 2, 0, 1, 2, 3])
    np.testing.assert_array_equal(buffer.timeouts[:6, 0], [0, 0, 0, 1, 0, 0])


def test_wraps_around_and_samples_only_stored_transitions():
    buffer = MultiRobotReplayBuffer(10, OBS, ACT, device="cpu", n_envs=4)
    for step in range(6):
        add_step(buffer, step, [True, step % 2 == 0, True, False])  # 3 or 2 rows per step, 15 in all
    assert buffer.full and buffer.pos == 5
    stored_steps = set(buffer.observations[:, 0, 0].astype(int).tolist())
    assert stored_steps == {2, 3, 4, 5}  # the oldest were overwritten
    np.random.seed(0)  # noqa: NPY002  (SB3 buffers sample from the legacy global generator)
    batch = buffer.sample(256)
    assert isinstance(batch.observations, th.Tensor) and batch.observations.shape == (256, 3)
    slots = batch.observations[:, 1].numpy().astype(int)
    assert 3 not in slots  # the never-active slot is never sampled
    np.testing.assert_array_equal(batch.next_observations[:, 2].numpy(), np.ones(256))
    np.testing.assert_array_equal(batch.rewards[:, 0].numpy(), batch.observations[:, 0].numpy())


def test_samples_equal_sb3s_and_draw_the_same_indices():
    buffer = MultiRobotReplayBuffer(40, OBS, ACT, device="cpu", n_envs=4)
    for step in range(6):
        add_step(buffer, step, [True, True, step % 2 == 0, True], truncated=[step == 3, False, False, False])
    buffer.dones[: buffer.pos, 0] = np.arange(buffer.pos) % 3 == 2  # every third row ends an episode
    assert buffer.timeouts[11, 0] and buffer.dones[11, 0]  # (one of them by the time limit)
    np.random.seed(1)  # noqa: NPY002  (SB3 buffers sample from the legacy global generator)
    ours = buffer.sample(16)
    after_ours = np.random.rand()  # noqa: NPY002
    np.random.seed(1)  # noqa: NPY002
    batch_inds = np.random.randint(0, buffer.pos, size=16)  # noqa: NPY002  (what ReplayBuffer.sample draws)
    sb3 = ReplayBuffer._get_samples(buffer, batch_inds)
    assert after_ours == np.random.rand()  # noqa: NPY002  (the same draws from the generator)
    for name, tensor in ours._asdict().items():
        expected = getattr(sb3, name)
        if expected is None:
            assert tensor is None, name
            continue
        assert tensor.dtype == expected.dtype and tensor.is_contiguous(), name
        th.testing.assert_close(tensor, expected, rtol=0, atol=0, msg=name)
    assert ours.dones.shape == (16, 1) and ours.dones.sum() > 0
    assert 11 in batch_inds  # the time-limit ending is sampled, and not a termination in either


def test_slot_count_comes_from_each_step():
    buffer = MultiRobotReplayBuffer(50, OBS, ACT, device="cpu", n_envs=4)
    add_step(buffer, 0, [True] * 4)
    add_step(buffer, 1, [True] * 7)  # e.g. loaded onto a VecEnv with more slots
    assert buffer.pos == 11


def test_rejects_bad_settings():
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        MultiRobotReplayBuffer(10, OBS, ACT, optimize_memory_usage=True, handle_timeout_termination=False)
    buffer = MultiRobotReplayBuffer(3, OBS, ACT, device="cpu", n_envs=4)
    with pytest.raises(ValueError, match="buffer_size"):
        add_step(buffer, 0, [True] * 4)


def test_dict_variant():
    space = spaces.Dict({"ego": spaces.Box(-1, 1, (2,), np.float32), "flag": spaces.Box(0, 1, (1,), np.float32)})
    buffer = MultiRobotDictReplayBuffer(20, space, ACT, device="cpu", n_envs=3)
    obs = {"ego": np.arange(6, dtype=np.float32).reshape(3, 2), "flag": np.ones((3, 1), dtype=np.float32)}
    infos = [{"active": True}, {"active": False}, {"active": True}]
    buffer.add(obs, obs, np.array([1, 2, 3]), np.zeros(3), np.zeros(3), infos)
    assert buffer.pos == 2
    np.testing.assert_array_equal(buffer.observations["ego"][:2, 0], [[0, 1], [4, 5]])
    np.testing.assert_array_equal(buffer.actions[:2, 0, 0], [1, 3])
    assert buffer.sample(4).observations["ego"].shape == (4, 2)


def _sb3_buffer(buffer_class, n_envs, **kwargs):
    buffer = buffer_class(100, OBS, ACT, device="cpu", n_envs=n_envs, **kwargs)
    rng = np.random.default_rng(0)
    for step in range(30):
        obs = rng.normal(size=(n_envs, 3)).astype(np.float32)
        infos = [{"TimeLimit.truncated": step % 7 == 6}] * n_envs
        buffer.add(obs, obs + 1, rng.integers(9, size=n_envs), rng.normal(size=n_envs), np.full(n_envs, step % 5 == 4), infos)
    return buffer


def _multi_robot_buffer(buffer_class, **kwargs):
    buffer = buffer_class(100, OBS, ACT, device="cpu", n_envs=4, **kwargs)
    for step in range(12):
        add_step(buffer, step, [True, step % 2 == 0, True, True], truncated=[step == 5, False, False, False])
    return buffer


@pytest.mark.parametrize(
    ("make", "n_draws"),
    [
        (lambda: _multi_robot_buffer(MultiRobotReplayBuffer), 1),
        (lambda: _multi_robot_buffer(MultiRobotNStepReplayBuffer, n_steps=3), 1),
        (lambda: _sb3_buffer(ReplayBuffer, 1), 1),
        (lambda: _sb3_buffer(NStepReplayBuffer, 1, n_steps=3), 1),
        (lambda: _sb3_buffer(ReplayBuffer, 2), 5),  # (it draws an env per sample: sampled batch by batch)
    ],
)
def test_sample_batches_returns_what_as_many_samples_would(make, n_draws):
    buffer = make()
    np.random.seed(2)  # noqa: NPY002  (SB3 buffers sample from the legacy global generator)
    expected = [buffer.sample(8) for _ in range(5)]
    after = np.random.rand()  # noqa: NPY002
    draws = []
    sample = buffer.sample
    buffer.sample = lambda batch_size, env=None: draws.append(batch_size) or sample(batch_size, env)
    np.random.seed(2)  # noqa: NPY002
    stacked = sample_batches(buffer, 8, 5)
    assert after == np.random.rand()  # noqa: NPY002  (the same draws from the generator)
    assert draws == ([40] if n_draws == 1 else [8] * 5)
    for name, tensor in stacked._asdict().items():
        parts = [getattr(batch, name) for batch in expected]
        if parts[0] is None:
            assert tensor is None, name
            continue
        th.testing.assert_close(tensor, th.cat(parts), rtol=0, atol=0, msg=name)
    assert stacked.observations.shape == (40, 3)


def test_sample_batches_refuses_what_it_cannot_stack():
    with pytest.raises(ValueError, match="n_batches must be at least 1, got 0"):
        sample_batches(_multi_robot_buffer(MultiRobotReplayBuffer), 8, 0)
    dict_space = spaces.Dict({"a": OBS})
    buffer = MultiRobotDictReplayBuffer(10, dict_space, ACT, device="cpu", n_envs=1)
    with pytest.raises(TypeError, match="a buffer of Box observations, not a MultiRobotDictReplayBuffer"):
        sample_batches(buffer, 8, 2)
