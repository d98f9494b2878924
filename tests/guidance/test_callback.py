"""PGM-IQN wiring: guided collection, logging, unguided prediction, save/load of the PGM with the model."""

import csv

import numpy as np
import torch as th
from stable_baselines3.common.logger import configure

from guider_envs import ScenarioConfig
from sb3_guider import IQN, MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.guidance import PGMConfig, PolicyGuidanceModel
from sb3_guider.guidance.callback import PGMGuidance


def constant_pgm(action: int) -> PolicyGuidanceModel:
    """A PGM that recommends ``action`` with near-certainty whatever it sees."""
    pgm = PolicyGuidanceModel(PGMConfig())
    with th.no_grad():
        for head, favourite in ((pgm.fine_head, action), (pgm.coarse_head, action % 3)):
            head.weight.zero_()
            head.bias.fill_(-10.0)
            head.bias[favourite] = 10.0
    return pgm


def make_model(seed: int = 0) -> IQN:
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2), n_worlds=2, seed=seed)
    return IQN(
        "MlpPolicy",
        venv,
        replay_buffer_class=MultiRobotReplayBuffer,
        learning_starts=0,
        exploration_initial_eps=0.0,
        exploration_final_eps=0.0,
        train_freq=10_000,
        policy_kwargs={"net_arch": [32], "torso_arch": [32]},
        seed=seed,
    )


def stored_actions(model: IQN) -> np.ndarray:
    return model.replay_buffer.actions[: model.replay_buffer.pos, 0, 0].astype(int)


def test_guidance_steers_collection_and_is_logged(tmp_path):
    unguided = make_model()
    unguided.learn(600)
    counts = np.bincount(stored_actions(unguided), minlength=9)
    target = int(np.argmin(counts))  # an action the unguided policy (almost) never picks

    guided = make_model()
    guided.set_logger(configure(str(tmp_path), ["csv"]))
    guidance = PGMGuidance(constant_pgm(target), percentile=0.0, min_history=1, lam_start=1.0, lam_end=1.0)
    guided.learn(600, callback=guidance, log_interval=1)
    share = float(np.mean(stored_actions(guided) == target))
    assert counts[target] / counts.sum() < 0.2 and share > 0.4  # triggered slots follow the prior
    with open(tmp_path / "progress.csv") as f:
        rows = [row for row in csv.DictReader(f) if row.get("guidance/trigger_rate")]
    assert rows, "no guidance/ keys were logged"
    assert 0.0 < float(rows[-1]["guidance/trigger_rate"]) <= 1.0 and float(rows[-1]["guidance/fine_share"]) == 1.0
    assert float(rows[-1]["guidance/lambda"]) == 1.0
    assert guided.policy.q_value_hook is None  # outside collection the policy acts unguided


def test_pgm_is_saved_and_loaded_with_the_model(tmp_path):
    model = make_model()
    model.learn(60, callback=PGMGuidance(constant_pgm(4)))
    model.save(tmp_path / "pgm_iqn.zip")
    loaded = IQN.load(tmp_path / "pgm_iqn.zip")
    assert isinstance(loaded.policy.pgm, PolicyGuidanceModel)
    for a, b in zip(model.policy.pgm.state_dict().values(), loaded.policy.pgm.state_dict().values(), strict=True):
        assert th.equal(a, b)
    assert not any(p.requires_grad for p in loaded.policy.pgm.parameters())
    obs = model.get_env().reset()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    resumed = PGMGuidance()  # resume a guided run with the PGM stored in the model
    loaded.set_env(model.get_env())
    loaded.learn(30, callback=resumed, reset_num_timesteps=False)
    assert resumed.pgm is loaded.policy.pgm


def test_every_iqn_family_policy_alias_round_trips_a_pgm(tmp_path):
    from sb3_guider import IEQN

    for algo, policy in ((IQN, "MultiRobotPolicy"), (IEQN, "MultiRobotPolicy"), (IEQN, "MlpPolicy")):
        venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=1, seed=0)
        model = algo(policy, venv, replay_buffer_class=MultiRobotReplayBuffer, learning_starts=0, seed=0)
        model.learn(9, callback=PGMGuidance(constant_pgm(2)))
        model.save(tmp_path / "m.zip")
        assert isinstance(algo.load(tmp_path / "m.zip").policy.pgm, PolicyGuidanceModel), (algo.__name__, policy)


def test_a_pgm_file_is_read_when_the_callback_is_made(tmp_path):
    """the README's quick start without pgm.pt: the error comes at PGMGuidance(...), before any model is built"""
    import pytest

    with pytest.raises(FileNotFoundError, match=r"missing\.pt: no such PGM file \(guider distill writes one"):
        PGMGuidance(tmp_path / "missing.pt")
    (tmp_path / "notes.pt").write_text("hello\n")
    with pytest.raises(ValueError, match=r"notes\.pt is not a PGM file"):
        PGMGuidance(tmp_path / "notes.pt")
    path = constant_pgm(4).save(tmp_path / "pgm.pt")
    assert isinstance(PGMGuidance(path)._pgm_source, PolicyGuidanceModel)


def test_a_guided_run_has_its_own_tensorboard_name(tmp_path):
    model = make_model()
    model.tensorboard_log = str(tmp_path)
    model.learn(40, callback=[PGMGuidance(constant_pgm(4))])
    plain = make_model()
    plain.tensorboard_log = str(tmp_path)
    plain.learn(40)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["IQN_1", "PGM-IQN_1"]
