import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import FakeImageEnv, SimpleMultiObsEnv
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

from guider_envs import ScenarioConfig
from sb3_guider import MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.common.risk import ConstantRisk
from sb3_guider.iqn import IQN, MultiRobotPolicy
from tests.iqn.test_policies import StubQuantiles

TINY = dict(net_arch=[16], torso_arch=[16])


def multi_robot_venv(n_slots=3, seed=0, **kwargs):
    scenario = ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=1)
    return MultiRobotVecEnv(scenario=scenario, n_slots=n_slots, seed=seed, **kwargs)


def test_target_modes_on_a_constructed_batch():
    model = IQN("MlpPolicy", "CartPole-v1", policy_kwargs=TINY, gamma=0.9, seed=0)
    # Z'(s', τ)[0] = 4τ - 3 (mean -1), Z'(s', τ)[1] = 0.5: the mean-greedy action is 1, but the per-τ max picks
    # action 0 wherever 4τ - 3 > 0.5, i.e. τ > 0.875
    stub = StubQuantiles([-3.0, 0.5], [4.0, 0.0])
    model.quantile_net_target = stub
    batch_size = 64
    rewards = th.ones(batch_size, 1)
    dones = th.zeros(batch_size, 1)
    dones[::2] = 1.0
    next_obs = th.zeros(batch_size, 4)

    model.target_mode = "greedy"
    greedy = model.target_quantiles(next_obs, rewards, dones, 0.9)
    assert greedy.shape == (batch_size, 8)
    assert stub.last_taus.shape == (batch_size, 8 + 32)  # N' value fractions + K fractions to pick a*
    expected_greedy = 1.0 + 0.9 * (1 - dones) * 0.5
    assert th.allclose(greedy, expected_greedy.expand(batch_size, 8))

    model.target_mode = "per_tau_max"
    per_tau = model.target_quantiles(next_obs, rewards, dones, 0.9)
    taus = stub.last_taus
    assert taus.shape == (batch_size, 8)
    expected_per_tau = 1.0 + 0.9 * (1 - dones) * th.maximum(4 * taus - 3, th.full_like(taus, 0.5))
    assert th.allclose(per_tau, expected_per_tau)
    # They differ exactly where a bootstrapped target fraction exceeds 0.875
    differs = (taus > 0.875) & (dones == 0)
    assert differs.any()
    assert th.equal(~th.isclose(per_tau, greedy), differs)
    assert th.all(per_tau >= greedy - 1e-6)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"target_mode": "max"}, "target_mode"),
        ({"n_tau_train": 0}, "n_tau_train"),
        ({"n_tau_target": -2}, "n_tau_target"),
        ({"n_tau_act": 0}, "n_tau_act"),
        ({"huber_kappa": 0.0}, "huber_kappa"),
        ({"train_freq": 0}, "train_freq"),
        ({"risk_adapter": object()}, "risk_adapter"),
        ({"n_tau_act": 16, "policy_kwargs": {"n_tau_act": 8}}, "n_tau_act"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        IQN("MlpPolicy", "CartPole-v1", **kwargs)


def test_per_slot_exploration():
    model = IQN("MlpPolicy", "CartPole-v1", policy_kwargs=TINY, seed=0)
    obs = np.zeros((400, 4), dtype=np.float32)  # identical observations: one greedy action
    greedy = model.predict(obs, deterministic=True)[0]
    assert len(set(greedy.tolist())) == 1
    model.exploration_rate = 0.5
    actions = model.predict(obs, deterministic=False)[0]
    # One coin per slot: about half explore, and half of those pick the greedy action by chance
    share_greedy = np.mean(actions == greedy[0])
    assert 0.65 < share_greedy < 0.85
    # Deterministic predictions never explore
    assert np.array_equal(model.predict(obs, deterministic=True)[0], greedy)
    # Unbatched observations still work
    assert model.predict(obs[0], deterministic=False)[0].shape == ()


def test_train_freq_counts_transitions():
    venv = make_vec_env("CartPole-v1", n_envs=6, seed=0)
    model = IQN("MlpPolicy", venv, policy_kwargs=TINY, train_freq=4, gradient_steps=1)
    # 6 transitions per call, one gradient step per 4 transitions: train every call, 2 (= round(1.5)) steps
    assert model.train_freq == TrainFreq(1, TrainFrequencyUnit.STEP) and model.gradient_steps == 2
    model = IQN("MlpPolicy", venv, policy_kwargs=TINY, train_freq=(24, "transition"), gradient_steps=3)
    assert model.train_freq == TrainFreq(4, TrainFrequencyUnit.STEP) and model.gradient_steps == 3
    model = IQN("MlpPolicy", venv, policy_kwargs=TINY, train_freq=(2, "step"), gradient_steps=1)
    assert model.train_freq == TrainFreq(2, TrainFrequencyUnit.STEP) and model.gradient_steps == 1


def test_learn_logs_and_is_deterministic():
    def run():
        model = IQN(
            "MlpPolicy",
            "CartPole-v1",
            policy_kwargs=TINY,
            learning_starts=100,
            train_freq=2,
            target_update_interval=50,
            seed=3,
        )
        model.learn(400)
        return model

    first, second = run(), run()
    assert first._n_updates > 0
    for p1, p2 in zip(first.policy.parameters(), second.policy.parameters(), strict=True):
        assert th.equal(p1, p2)
    obs = np.random.default_rng(0).normal(size=(20, 4)).astype(np.float32)
    np.testing.assert_array_equal(first.predict(obs, deterministic=True)[0], second.predict(obs, deterministic=True)[0])
    # The target network is a copy after an update, and is not optimized
    online_ids = {id(p) for g in first.policy.optimizer.param_groups for p in g["params"]}
    assert not online_ids & {id(p) for p in first.quantile_net_target.parameters()}
    first.train(gradient_steps=1, batch_size=16)
    assert np.isfinite(first.logger.name_to_value["train/quantile_loss"])


def test_multi_robot_learn_save_and_load_other_slot_count(tmp_path):
    venv = multi_robot_venv(n_slots=3)
    model = IQN(
        "MultiRobotPolicy",
        venv,
        replay_buffer_class=MultiRobotReplayBuffer,
        learning_starts=60,
        batch_size=16,
        train_freq=4,
        target_update_interval=90,
        risk_adapter=ConstantRisk(0.5),
        log_uncertainty=True,
        seed=0,
    )
    assert isinstance(model.policy, MultiRobotPolicy)
    model.learn(300)
    assert model.num_timesteps >= 300 and model._n_updates > 0
    assert 0 < model.replay_buffer.size() <= model.num_timesteps
    np.testing.assert_allclose(model.policy.last_alpha, 0.5)

    obs = venv.reset()
    before = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "iqn")
    bigger = multi_robot_venv(n_slots=6, seed=1)
    loaded = IQN.load(tmp_path / "iqn", env=bigger)
    assert loaded.n_envs == 6 and loaded.train_freq.frequency == 1 and loaded.gradient_steps == 2
    assert isinstance(loaded.risk_adapter, ConstantRisk) and loaded.policy.risk_adapter is loaded.risk_adapter
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps >= 360


class ResetRecorder:
    needs_quantiles = False

    def __init__(self):
        self.resets = []

    def reset(self, slot_mask):
        self.resets.append(np.asarray(slot_mask, dtype=bool).copy())

    def alpha(self, observations, quantiles=None):
        return np.linspace(0.2, 1.0, len(observations))


def test_risk_adapter_is_reset_on_episode_starts_during_collection():
    venv = multi_robot_venv(n_slots=3, max_steps=10)
    adapter = ResetRecorder()
    model = IQN("MultiRobotPolicy", venv, learning_starts=0, train_freq=3, gradient_steps=0, risk_adapter=adapter, seed=0)
    model.learn(3 * 40)
    assert len(adapter.resets) == 40
    assert adapter.resets[0].all()  # every slot starts an episode at the first step
    assert not np.any(adapter.resets[1])  # no robot of a fresh world finishes after one 0.5 s step
    assert adapter.resets[10].all()  # the step cap (10) ends every episode, the world resets
    np.testing.assert_allclose(model.policy.last_alpha, [0.2, 0.6, 1.0])


@pytest.mark.parametrize("policy", ["MultiInputPolicy", "CnnPolicy"])
def test_dict_and_image_policies_run(policy):
    env = SimpleMultiObsEnv(random_start=False) if policy == "MultiInputPolicy" else FakeImageEnv(discrete=True)
    model = IQN(policy, env, learning_starts=40, batch_size=8, buffer_size=500, train_freq=4, seed=0)
    model.learn(80)
    obs = model.env.reset()
    assert model.predict(obs, deterministic=True)[0].shape == (1,)
    assert model.policy.uncertainty(obs).shape == (1,)


def test_the_optimizer_kwargs_a_user_passes_are_used_as_they_are():
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2), n_worlds=2, seed=0)
    default = IQN("MultiRobotPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, seed=0)
    assert default.policy.optimizer.defaults["fused"] is True  # the documented default for Adam
    given = IQN("MultiRobotPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, seed=0,
                policy_kwargs={"optimizer_kwargs": {"eps": 1e-5}})  # fmt: skip
    assert given.policy.optimizer.defaults["eps"] == 1e-5 and not given.policy.optimizer.defaults["fused"]


def test_importing_the_package_installs_no_process_wide_torch_hooks():
    import subprocess
    import sys

    code = (
        "import torch.nn.modules.module as m; before = (len(m._global_module_registration_hooks), "
        "len(m._global_parameter_registration_hooks)); import sb3_guider, sb3_guider.guidance, sb3_guider.evaluation; "
        "after = (len(m._global_module_registration_hooks), len(m._global_parameter_registration_hooks)); "
        "assert before == after, (before, after)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
