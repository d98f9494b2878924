"""The collision veto and the PGM's safety head."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from guider_envs import ScenarioConfig
from sb3_guider import IQN, MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.evaluation.methods import method_factory
from sb3_guider.evaluation.runner import make_world, run_episode
from sb3_guider.guidance.pgm import (
    NumpyPGM,
    PGMConfig,
    PolicyGuidanceModel,
    TrainConfig,
    train_pgm,
    validate_safety,
)
from sb3_guider.guidance.veto import PGMSafetyRisk, SafetyVeto

from ..evaluation.helpers import tiny_protocol


class FixedRisk:
    def __init__(self, probability):
        self.probability = np.asarray(probability, dtype=float)

    def collision_probability(self, observation):
        return self.probability[: len(observation)]


def test_veto_takes_the_best_safe_action_and_keeps_the_least_risky_when_none_is_safe():
    risk = np.zeros((3, 9))
    risk[0, 2] = 0.9  # the agent's favourite is vetoed -> its second best
    risk[1] = 0.95
    risk[1, 5] = 0.7  # nothing is safe -> the least risky
    veto = SafetyVeto(FixedRisk(risk), threshold=0.5)
    q = th.zeros(3, 9)
    q[:, 2], q[:, 4] = 3.0, 2.0
    actions = veto(th.zeros(3, 39), q).argmax(dim=1).tolist()
    assert actions == [4, 5, 2]
    assert veto.override_rate == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="threshold"):
        SafetyVeto(FixedRisk(risk), threshold=1.0)


def test_veto_penalty_trades_value_for_risk_under_the_threshold():
    # state 0: the favourite (3.0) carries p = 0.4, under the threshold; the runner-up (2.5) is safe; the range is 3
    risk = np.zeros((2, 9))
    risk[:, 2], risk[:, 6] = 0.4, 0.9
    q = th.zeros(2, 9)
    q[:, 2], q[:, 4], q[:, 6] = 3.0, 2.5, 9.0  # action 6 is vetoed whatever its value
    chosen = {}
    for penalty in (0.0, 0.3, 1.0):
        veto = SafetyVeto(FixedRisk(risk), threshold=0.5, penalty=penalty)
        values = veto(th.zeros(2, 39), q)
        assert th.isinf(values[:, 6]).all() and values[0, 4] == 2.5  # a safe action keeps its value
        chosen[penalty] = values.argmax(dim=1).tolist()
    # 3 - 0.3 * 3 * 0.4 = 2.64 still beats 2.5; 3 - 1.0 * 3 * 0.4 = 1.8 does not
    assert chosen == {0.0: [2, 2], 0.3: [2, 2], 1.0: [4, 4]}
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="penalty"):
            SafetyVeto(FixedRisk(risk), penalty=bad)


def _synthetic(n: int, seed: int):
    """Observations with one obstacle ahead at a random range; accelerating or going straight within 3 m dooms."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, 39), dtype=np.float32)
    obs[:, 0], obs[:, 1] = rng.uniform(5, 30, n), rng.uniform(-10, 10, n)
    obs[:, 2] = rng.uniform(0, 2, n)
    obs[:, 4] = rng.uniform(1.5, 10, n)  # nearest obstacle x (ahead)
    obs[:, 5] = rng.uniform(-0.5, 0.5, n)
    obs[:, 6] = 1.0
    close = obs[:, 4] < 3.0
    doomed = np.zeros((n, 9), dtype=np.float32)
    doomed[close] = np.isin(np.arange(9), (4, 6, 7, 8)).astype(np.float32)
    actions = np.where(close, 0, 7)
    return obs, actions, doomed


def test_safety_head_learns_collision_labels_and_numpy_matches_torch(tmp_path):
    obs, actions, doomed = _synthetic(3000, 0)
    config = PGMConfig(safety_head=True)
    model = train_pgm(obs, actions, config=config, train=TrainConfig(epochs=15), doomed=doomed).model
    val_obs, _, val_doomed = _synthetic(600, 1)
    report = validate_safety(model, val_obs, val_doomed)
    assert report["auc"] > 0.95 and report["brier"] < 0.05
    assert report["recall"] > 0.8 and report["precision"] > 0.8
    np.testing.assert_allclose(
        NumpyPGM(model).collision_probability(val_obs[:12]), model.collision_probability(val_obs[:12]).numpy(), atol=1e-5
    )
    path = model.save(tmp_path / "pgm.pt")
    reloaded = PGMSafetyRisk(str(path)).collision_probability(val_obs[:5])
    np.testing.assert_allclose(reloaded, model.collision_probability(val_obs[:5]).numpy(), atol=1e-5)


def test_a_pgm_without_safety_head_loads_but_cannot_veto(tmp_path):
    path = PolicyGuidanceModel(PGMConfig()).save(tmp_path / "old.pt")
    data = th.load(path, weights_only=True)
    data["config"].pop("safety_head")  # a file written before the safety head existed
    th.save(data, path)
    model = PolicyGuidanceModel.load(path)
    assert model.safety_head is None
    with pytest.raises(ValueError, match="no safety head"):
        PGMSafetyRisk(str(path))
    with pytest.raises(ValueError, match="safety head"):
        train_pgm(np.zeros((4, 39)), np.zeros(4, dtype=int), doomed=np.zeros((4, 9)))


def test_few_training_steps_do_not_break_the_schedule():
    obs, actions, doomed = _synthetic(40, 2)
    result = train_pgm(obs, actions, config=PGMConfig(safety_head=True), train=TrainConfig(epochs=3), doomed=doomed)
    assert len(result.losses) == 3 and np.isfinite(result.losses).all()


def test_simulator_veto_never_keeps_a_doomed_action_when_a_safe_one_exists(tmp_path):
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2), n_worlds=2, seed=0)
    model = IQN("MultiRobotPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, learning_starts=100, seed=0)
    model.learn(200)
    model.save(tmp_path / "iqn.zip")
    method = method_factory("iqn")(checkpoint=str(tmp_path / "iqn.zip"), veto="simulator")
    condition = tiny_protocol().conditions[1]
    world = make_world("maritime", "paper", condition)
    taken: list[tuple[np.ndarray, np.ndarray]] = []
    predict = method.predict

    def recording_predict(observation, state=None, episode_start=None, deterministic=True):
        actions, state = predict(observation, state, episode_start, deterministic)
        taken.append((method.veto.last_probability.copy(), np.asarray(actions)))
        return actions, state

    method.predict = recording_predict
    run_episode(world, method, seed=condition.seed_start)
    assert taken
    for probability, actions in taken:
        chosen = probability[np.arange(len(actions)), actions]
        has_safe = (probability <= 0.5).any(axis=1)
        assert np.all(chosen[has_safe] <= 0.5)


def test_veto_numpy_path_equals_the_torch_path():
    # CPU values without gradient are vetoed in numpy (for speed); values with a gradient go through torch
    rng = np.random.default_rng(0)
    for threshold in (0.3, 0.5):
        risk = np.round(rng.random((40, 9)), 1)
        risk[:5] = 0.9  # nothing safe: the least risky stay
        q = th.as_tensor(np.round(rng.normal(size=(40, 9)), 1), dtype=th.float32)  # ties
        fast, slow = SafetyVeto(FixedRisk(risk), threshold), SafetyVeto(FixedRisk(risk), threshold)
        vetoed = fast(th.zeros(40, 39), q)
        reference = slow(th.zeros(40, 39), q.clone().requires_grad_(True)).detach()
        assert vetoed.dtype == th.float32 and th.equal(vetoed, reference)
        assert th.equal(vetoed.argmax(dim=1), reference.argmax(dim=1))
        assert (fast.decisions, fast.overrides) == (slow.decisions, slow.overrides) and fast.overrides > 0
        np.testing.assert_array_equal(fast.last_probability, slow.last_probability)
