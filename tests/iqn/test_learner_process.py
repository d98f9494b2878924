"""IQN / IEQN with ``learner_process=True``: the gradient updates in a second process."""

import io

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import CheckpointCallback

from sb3_guider import MultiRobotReplayBuffer
from sb3_guider.ieqn import IEQN
from sb3_guider.iqn import IQN
from sb3_guider.iqn.fast.learner_process import _FlatParameters, _put, _rows_since, _take, storage_arrays
from tests.cartpole import assert_learns_cartpole

TINY = dict(torso_arch=[16], net_arch=[16])
SHORT = dict(learning_starts=200, train_freq=4, target_update_interval=100, policy_kwargs=TINY, seed=3, device="cpu")


class FailingIQN(IQN):
    """Fails in the learner process (where updates run locally), not in the main process (where they are handed over)."""

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        if not self.learner_process:  # the learner's replica (the main process hands its rounds over)
            raise ValueError("boom in the learner")
        super().train(gradient_steps, batch_size)


def _add(buffer: MultiRobotReplayBuffer, start: int, n_slots: int) -> None:
    obs = np.arange(start, start + n_slots, dtype=np.float32).reshape(n_slots, 1).repeat(2, axis=1)
    infos = [{"active": True} for _ in range(n_slots)]
    buffer.add(obs, obs + 0.5, np.zeros((n_slots, 1)), obs[:, 0], np.zeros(n_slots), infos)


def test_buffer_rows_reach_a_replica_across_the_wrap():
    space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    main, replica = (MultiRobotReplayBuffer(10, space, spaces.Discrete(3), device="cpu") for _ in range(2))
    assert set(storage_arrays(main)) == {"observations", "next_observations", "actions", "rewards", "dones", "timeouts"}
    synced = (main.pos, main.full)
    for start in (0, 4, 8, 12):  # 4 rows each: the buffer wraps during the third add
        _add(main, start, 4)
        rows = _rows_since(main, *synced)
        assert len(rows) == 4
        _put(storage_arrays(replica), rows, _take(storage_arrays(main), rows))
        synced = (main.pos, main.full)
    assert main.full
    for name, array in storage_arrays(main).items():
        assert np.array_equal(array, storage_arrays(replica)[name]), name
    # The newest rows overwrote the oldest: positions 0-5 hold transitions 10-15
    assert main.observations[:6, 0, 0].tolist() == [10, 11, 12, 13, 14, 15]


def test_flat_parameters_train_like_the_per_tensor_optimizer_and_give_its_state_back():
    model = IQN("MlpPolicy", "CartPole-v1", **{**SHORT, "learning_starts": 100})
    model.learn(300)  # a filled buffer and Adam moments: the replica resumes them
    saved = io.BytesIO()
    model.save(saved)
    replica = IQN.load(io.BytesIO(saved.getvalue()), device="cpu")
    replica.replay_buffer, replica._logger = model.replay_buffer, model.logger
    assert _FlatParameters.applies(replica)
    flat = _FlatParameters(replica)
    parameters = list(replica.quantile_net.parameters())
    assert parameters[0].data_ptr() == flat.flat.data_ptr() and parameters[0].grad.data_ptr() == flat.flat.grad.data_ptr()
    for trained in (model, replica):  # the same batches and fractions
        np.random.seed(5)  # noqa: NPY002 - SB3 samples with the global generator
        th.manual_seed(5)
        trained.train(gradient_steps=20, batch_size=32)
    for ours, reference in zip(parameters, model.quantile_net.parameters(), strict=True):
        assert th.allclose(ours, reference, atol=1e-6)
    state, reference = flat.optimizer_state_dict(), model.policy.optimizer.state_dict()
    assert state["param_groups"] == reference["param_groups"]
    assert state["state"].keys() == reference["state"].keys()
    for index, moments in reference["state"].items():
        assert th.equal(state["state"][index]["step"], moments["step"])
        for key in ("exp_avg", "exp_avg_sq"):
            assert th.allclose(state["state"][index][key], moments[key], atol=1e-7)
    # Another optimizer (or a second parameter group) keeps the per-tensor path
    other = IQN("MlpPolicy", "CartPole-v1", policy_kwargs={**TINY, "optimizer_class": th.optim.SGD}, device="cpu")
    assert not _FlatParameters.applies(other)


def test_iqn_learns_cartpole_with_a_learner_process():
    # The evaluation that stops training sees the parameters acting uses, one round (32 updates) older than the final
    # model, and IQN on CartPole can lose a lot in 32 updates: the final model must beat random play by far (~20)
    assert_learns_cartpole(IQN, threshold=400, algo_kwargs={"learner_process": True}, final_threshold=100)


def _adam_steps(model: IQN) -> set[int]:
    return {int(state["step"]) for state in model.policy.optimizer.state.values()}


def test_same_seed_same_result_and_the_whole_state_comes_back():
    models = []
    for _ in range(2):
        model = IQN("MlpPolicy", "CartPole-v1", learner_process=True, **SHORT)
        initial = [p.detach().clone() for p in model.quantile_net.parameters()]
        model.learn(1200)
        assert model._learner is None  # stopped with learn()
        models.append(model)
    first, second = models
    for a, b in zip(first.policy.state_dict().values(), second.policy.state_dict().values(), strict=True):
        assert th.equal(a, b)
    assert not all(th.equal(a, b) for a, b in zip(initial, first.quantile_net.parameters(), strict=True))
    # One update per 4 transitions after the warm-up, all of them counted, and the optimizer state of each came back
    assert first._n_updates == (1200 - 200) // 4
    assert _adam_steps(first) == {first._n_updates}
    # The target network was updated by the learner (every 100 transitions), not left at its initial state
    assert th.equal(first.quantile_net_target.head[0].weight, first.quantile_net.head[0].weight) is False
    assert not th.equal(first.quantile_net_target.head[0].weight, initial[-4])

    # A second learn() call starts a new learner from where the first stopped
    first.learn(400, reset_num_timesteps=False)
    assert first._n_updates == (1600 - 200) // 4 and _adam_steps(first) == {first._n_updates}


def test_a_checkpoint_mid_learn_holds_the_learners_state(tmp_path):
    model = IQN("MlpPolicy", "CartPole-v1", learner_process=True, **SHORT)
    model.learn(1000, callback=CheckpointCallback(save_freq=600, save_path=str(tmp_path), name_prefix="iqn"))
    checkpoint = IQN.load(tmp_path / "iqn_600_steps.zip", device="cpu")
    # At 600 transitions 100 rounds were sent, the last one possibly still running: 99 or 100 updates, all synced
    assert checkpoint._n_updates in (99, 100)
    assert _adam_steps(checkpoint) == {checkpoint._n_updates}
    assert checkpoint.learner_process


def test_ieqn_with_a_learner_process():
    model = IEQN("MlpPolicy", "CartPole-v1", learner_process=True, **SHORT)
    model.learn(800)
    assert model._n_updates == (800 - 200) // 4
    assert _adam_steps(model) == {model._n_updates}


def test_a_failure_in_the_learner_is_raised_in_learn():
    model = FailingIQN("MlpPolicy", "CartPole-v1", learner_process=True, **SHORT)
    with pytest.raises(RuntimeError, match="boom in the learner"):
        model.learn(600)
    assert model._learner is None


NO_MAIN_GUARD = """
from sb3_guider.iqn import IQN

# A network of ~1 MB: its pickle is far over a pipe's 64 KiB, which once blocked the start for ever
model = IQN("MlpPolicy", "CartPole-v1", learning_starts=50, train_freq=4, learner_process=True,
            policy_kwargs=dict(torso_arch=[512], net_arch=[512]), seed=0, device="cpu")
model.learn(100)
print("LEARNED")
"""


def test_a_script_without_the_main_guard_fails_at_once_with_the_fix(tmp_path):
    import subprocess
    import sys

    script = tmp_path / "no_guard.py"
    script.write_text(NO_MAIN_GUARD)
    try:
        # The limit is far under the learner's 300 s start timeout: a failure has to come from the child's death
        result = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=200)
    except subprocess.TimeoutExpired as error:
        pytest.fail(f"the parent still waited after 200 s: {error.stderr!r}")
    assert result.returncode != 0 and "LEARNED" not in result.stdout
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("RuntimeError: the learner process exited (exit code 1) before it started")
    assert 'if __name__ == "__main__":' in last
    assert "bootstrapping phase" in result.stderr  # Python's own error, from the child
