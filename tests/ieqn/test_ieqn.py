import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.envs import FakeImageEnv, SimpleMultiObsEnv
from stable_baselines3.common.logger import configure

from guider_envs import ScenarioConfig
from sb3_guider import MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.common.risk import ConstantRisk
from sb3_guider.ieqn import IEQN, MultiRobotPolicy

TINY = dict(net_arch=[16], torso_arch=[16], mapper_arch=[8])


class OneStateEnv(gym.Env):
    """One state, one action, every episode lasts one step; the replay buffer is filled directly."""

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Discrete(1)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.ones(1, np.float32), {}

    def step(self, action):
        return np.ones(1, np.float32), 0.0, True, False, {}


def train_on_rewards(rewards: np.ndarray, n_steps: int, lr: float = 3e-3, batch_size: int = 128) -> IEQN:
    """
    γ = 0 and done = 1, so every target sample is the reward: the networks fit the reward law of the one state.
    The N' target samples of a transition are then all equal, so N' = 1 gives the same loss at a lower cost.
    """
    model = IEQN(
        "MlpPolicy",
        OneStateEnv(),
        learning_rate=lambda progress: lr * max(progress, 0.01),
        gamma=0.0,
        n_tau_target=1,
        buffer_size=len(rewards),
        batch_size=batch_size,
        max_grad_norm=None,
        policy_kwargs=dict(net_arch=[32], torso_arch=[32], mapper_arch=[32]),
        seed=0,
    )
    model.set_logger(configure(None, [""]))
    buffer = model.replay_buffer
    assert buffer is not None
    buffer.observations[:] = 1.0
    buffer.next_observations[:] = 1.0
    buffer.actions[:] = 0
    buffer.rewards[:, 0] = rewards
    buffer.dones[:] = 1.0
    buffer.full = True
    chunk = 100
    for i in range(n_steps // chunk):
        model._current_progress_remaining = 1.0 - i / (n_steps // chunk)  # linear learning-rate decay
        model.train(chunk, batch_size)
    return model


def test_mapper_on_a_standard_normal_reward():
    rewards = np.random.default_rng(0).normal(size=20_000).astype(np.float32)
    model = train_on_rewards(rewards, n_steps=3000)
    net = model.quantile_net
    obs = th.ones(1, 1)
    taus = th.tensor([[0.1, 0.25, 0.5, 0.75, 0.9]])
    with th.no_grad():
        mapped = net.mapped_fractions(obs, taus)[0, :, 0].numpy()
        quantiles = net(obs, taus)[0, :, 0].numpy()
        mean = net.mean_values(obs).item()
    print("M", mapped.round(4), "Q", quantiles.round(3), "E(0.5)", round(mean, 4))
    # For N(0, 1) the τ-quantile is the g(τ)-expectile, g(τ) = E[(q_τ − Z)⁺] / (E[(q_τ − Z)⁺] + E[(Z − q_τ)⁺]).
    # A learned quantile that sits at fraction τ ± δ moves M by g'(τ)·δ, with g' = 0.53 at 0.1/0.9, 1.06 at
    # 0.25/0.75 and 1.57 at 0.5; SGD noise of a few-thousand-step run gives δ ≈ 0.02 (plus the expectile net's own
    # error), hence the tolerances 0.02 (tails), 0.04 and 0.05 (centre).
    expected = np.array([0.0344, 0.1533, 0.5, 0.8467, 0.9656])
    tolerance = np.array([0.02, 0.04, 0.05, 0.04, 0.02])
    assert np.all(np.abs(mapped - expected) < tolerance), mapped
    # The 0.5-expectile is the mean (sample mean of 20,000 draws: ±0.007); training noise dominates
    assert abs(mean - rewards.mean()) < 0.05
    # The imputed quantiles are the standard normal quantiles
    np.testing.assert_allclose(quantiles, [-1.2816, -0.6745, 0.0, 0.6745, 1.2816], atol=0.12)
    assert np.isfinite(model.logger.name_to_value["train/expectile_loss"])


def test_imputed_quantiles_do_not_collapse_on_a_bimodal_reward():
    rewards = np.random.default_rng(1).choice([-1.0, 1.0], size=20_000).astype(np.float32)
    model = train_on_rewards(rewards, n_steps=600)
    with th.no_grad():
        quantiles = model.quantile_net(th.ones(1, 1), th.tensor([[0.1, 0.9]]))[0, :, 0].numpy()
    print("Q(0.1), Q(0.9)", quantiles.round(3))
    assert quantiles[1] - quantiles[0] > 1.5
    assert quantiles[0] == pytest.approx(-1.0, abs=0.25) and quantiles[1] == pytest.approx(1.0, abs=0.25)


def test_learn_logs_and_is_deterministic():
    def run():
        model = IEQN(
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
    # The target networks (expectiles and mapper) are a copy after a target update, and are not optimized
    online_ids = {id(p) for g in first.policy.optimizer.param_groups for p in g["params"]}
    assert not online_ids & {id(p) for p in first.quantile_net_target.parameters()}
    first.train(gradient_steps=1, batch_size=16)
    values = first.logger.name_to_value
    for key in ("train/expectile_loss", "train/quantile_loss", "train/loss"):
        assert np.isfinite(values[key])
    assert values["train/loss"] == pytest.approx(values["train/expectile_loss"] + values["train/quantile_loss"])
    assert not hasattr(first, "huber_kappa") and not hasattr(first, "target_mode")


def test_multi_robot_learn_save_and_load(tmp_path):
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=2, seed=0)
    assert venv.num_envs == 6
    model = IEQN(
        "MultiRobotPolicy",
        venv,
        replay_buffer_class=MultiRobotReplayBuffer,
        learning_starts=60,
        batch_size=16,
        train_freq=4,
        target_update_interval=90,
        log_uncertainty=True,
        seed=0,
    )
    assert isinstance(model.policy, MultiRobotPolicy)
    model.learn(300)
    assert model.num_timesteps >= 300 and model._n_updates > 0
    assert 0 < model.replay_buffer.size() <= model.num_timesteps
    assert np.isfinite(model.logger.name_to_value["train/quantile_loss"])

    obs = venv.reset()
    alphas = np.array([1.0, 0.5, 0.2, 1.0, 0.8, 0.05], dtype=np.float32)
    before = model.predict(obs, deterministic=True)[0]
    model.policy.set_alpha(alphas)
    before_cvar = model.predict(obs, deterministic=True)[0]
    model.policy.set_alpha(1.0)
    model.save(tmp_path / "ieqn")
    loaded = IEQN.load(tmp_path / "ieqn", env=venv)
    assert isinstance(loaded.policy, MultiRobotPolicy) and loaded.quantile_loss_trains_expectiles is False
    assert loaded.policy.quantile_net.mapper_arch == [64]
    for p1, p2 in zip(model.policy.state_dict().values(), loaded.policy.state_dict().values(), strict=True):
        assert th.equal(p1, p2)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    loaded.policy.set_alpha(alphas)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before_cvar)
    loaded.policy.set_alpha(1.0)
    loaded.risk_adapter = loaded.policy.risk_adapter = ConstantRisk(0.5)
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps >= 360
    np.testing.assert_allclose(loaded.policy.last_alpha, 0.5)


@pytest.mark.parametrize("policy", ["MultiInputPolicy", "CnnPolicy"])
def test_dict_and_image_policies_run(policy):
    env = SimpleMultiObsEnv(random_start=False) if policy == "MultiInputPolicy" else FakeImageEnv(discrete=True)
    model = IEQN(policy, env, learning_starts=40, batch_size=8, buffer_size=500, train_freq=4, seed=0)
    model.learn(80)
    obs = model.env.reset()
    assert model.predict(obs, deterministic=True)[0].shape == (1,)
    model.policy.set_alpha(0.5)
    assert model.predict(obs, deterministic=True)[0].shape == (1,)
    assert model.policy.uncertainty(obs).shape == (1,)
