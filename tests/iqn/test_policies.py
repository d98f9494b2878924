import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_guider.common.risk import ConstantRisk, wang
from sb3_guider.iqn import IQNPolicy, MultiRobotPolicy
from sb3_guider.iqn.policies import MultiRobotExtractor, midpoint_fractions, quantile_uncertainty


def lr_schedule(_progress):
    return 1e-3


class StubQuantiles(nn.Module):
    """
    Z(s, τ)[a] = offsets[a] + slopes[a] * τ, independent of s; records the fractions it was asked for. Fractions of
    shape (1, n_tau) are shared by every row, as the quantile networks broadcast them.
    """

    def __init__(self, offsets, slopes):
        super().__init__()
        self.offsets = th.tensor(offsets, dtype=th.float32)
        self.slopes = th.tensor(slopes, dtype=th.float32)
        self.last_taus = None

    def forward(self, obs, taus):
        self.last_taus = taus
        quantiles = self.offsets + self.slopes * taus.unsqueeze(-1)  # (batch_size or 1, n_tau, n_actions)
        return quantiles.expand(obs.shape[0], -1, -1)

    def set_training_mode(self, mode):
        pass


def make_policy(n_actions=2, obs_dim=1, **kwargs):
    obs_space = spaces.Box(-10, 10, (obs_dim,), dtype=np.float32)
    return IQNPolicy(obs_space, spaces.Discrete(n_actions), lr_schedule, **kwargs)


def cvar_switch_policy(**kwargs):
    # algorithms.md §1: action 0 returns 1.0 for every τ, action 1 returns 4τ - 0.5 (uniform on [-0.5, 3.5]):
    # CVaR_α(action 1) = -0.5 + 2α > 1 iff α > 0.75
    policy = make_policy(**kwargs)
    policy.quantile_net = StubQuantiles([1.0, -0.5], [0.0, 4.0])
    return policy


@pytest.mark.parametrize(("alpha", "expected"), [(1.0, 1), (0.8, 1), (0.76, 1), (0.74, 0), (0.5, 0), (0.1, 0)])
def test_cvar_acting_switches_at_three_quarters(alpha, expected):
    policy = cvar_switch_policy(alpha=alpha)
    actions, _ = policy.predict(np.zeros((3, 1), dtype=np.float32), deterministic=True)
    assert actions.tolist() == [expected] * 3
    # The acting fractions are the midpoint grid scaled by α
    np.testing.assert_allclose(policy.quantile_net.last_taus[0].numpy(), alpha * (np.arange(32) + 0.5) / 32, rtol=1e-6)


def test_stochastic_acting_samples_fractions_below_alpha():
    policy = cvar_switch_policy(alpha=0.3)
    actions, _ = policy.predict(np.zeros((16, 1), dtype=np.float32), deterministic=False)
    taus = policy.quantile_net.last_taus
    assert taus.shape == (16, 32) and th.all(taus <= 0.3) and th.all(taus >= 0)
    assert len(th.unique(taus)) > 32  # fresh draws per sample
    assert actions.tolist() == [0] * 16


def test_per_slot_alpha_gives_different_actions():
    policy = cvar_switch_policy()
    policy.set_alpha(np.array([0.5, 1.0, 0.7, 0.9]))
    actions, _ = policy.predict(np.zeros((4, 1), dtype=np.float32), deterministic=True)
    assert actions.tolist() == [0, 1, 0, 1]
    np.testing.assert_allclose(policy.last_alpha, [0.5, 1.0, 0.7, 0.9])
    policy.set_alpha(th.tensor([0.2, 0.95]))
    assert policy.predict(np.zeros((2, 1), dtype=np.float32), deterministic=True)[0].tolist() == [0, 1]
    with pytest.raises(ValueError, match="2 CVaR levels for a batch of 3"):
        policy.predict(np.zeros((3, 1), dtype=np.float32), deterministic=True)


@pytest.mark.parametrize("bad", [0.0, -0.5, 1.01, np.array([0.5, 0.0]), np.array([1.5])])
def test_bad_alpha_raises(bad):
    policy = make_policy()
    with pytest.raises(ValueError, match="alpha"):
        policy.set_alpha(bad)
    with pytest.raises(ValueError, match="alpha"):
        make_policy(alpha=bad)


@pytest.mark.parametrize(("name", "value"), [("n_tau_act", 0), ("n_cos", -1), ("n_tau_act", 2.5)])
def test_bad_counts_raise(name, value):
    with pytest.raises(ValueError, match=name):
        make_policy(**{name: value})


class RecordingAdapter:
    """α = the first observation entry; records resets."""

    needs_quantiles = True

    def __init__(self):
        self.resets = []
        self.quantile_shapes = []

    def reset(self, slot_mask):
        self.resets.append(np.asarray(slot_mask).copy())

    def alpha(self, observations, quantiles=None):
        self.quantile_shapes.append(tuple(quantiles.shape))
        return observations[:, 0]


def test_risk_adapter_sets_per_slot_alpha_and_is_reset():
    policy = cvar_switch_policy()
    adapter = RecordingAdapter()
    policy.risk_adapter = adapter
    obs = np.array([[0.5], [1.0], [0.9]], dtype=np.float32)
    actions, _ = policy.predict(obs, episode_start=np.array([True, False, True]), deterministic=True)
    assert actions.tolist() == [0, 1, 1]
    assert adapter.resets[0].tolist() == [True, False, True]
    assert adapter.quantile_shapes == [(3, 32, 2)]
    np.testing.assert_allclose(policy.last_alpha, [0.5, 1.0, 0.9])
    # The adapter overrides α only for that call
    assert policy.alpha == 1.0
    # Bad levels from an adapter are caught
    with pytest.raises(ValueError, match="alpha"):
        policy.predict(np.array([[0.0]], dtype=np.float32))
    policy.risk_adapter = ConstantRisk(0.6)
    assert policy.predict(obs, deterministic=True)[0].tolist() == [0, 0, 0]


def test_risk_distortion_replaces_cvar():
    policy = cvar_switch_policy(risk_distortion=wang(1.0))  # risk-seeking: more weight on high fractions
    policy.set_alpha(0.5)  # ignored when a distortion is set
    assert policy.predict(np.zeros((1, 1), dtype=np.float32), deterministic=True)[0].tolist() == [1]
    expected = wang(1.0)(midpoint_fractions(1, 32))
    assert th.allclose(policy.quantile_net.last_taus, expected)


def test_alpha_one_equals_mean_greedy_on_the_grid():
    th.manual_seed(0)
    policy = make_policy(n_actions=5, obs_dim=3)
    obs = th.randn(64, 3)
    with th.no_grad():
        ours = policy._predict(obs, deterministic=True)
        mean_greedy = policy.quantile_net._predict(obs)
    assert th.equal(ours, mean_greedy)
    # Deterministic acting is reproducible
    np_obs = obs.numpy()
    assert np.array_equal(policy.predict(np_obs, deterministic=True)[0], policy.predict(np_obs, deterministic=True)[0])


def test_uncertainty_of_a_linear_quantile_function():
    policy = make_policy(n_actions=3)
    # Z(τ)[a] = slope_a * τ: top-3 fractions of the 32-grid average 30.5/32, bottom-3 average 1.5/32
    policy.quantile_net = StubQuantiles([0.0, 5.0, -1.0], [1.0, 3.0, 2.0])
    u = policy.uncertainty(np.zeros((2, 1), dtype=np.float32))
    assert isinstance(u, np.ndarray) and u.shape == (2,)  # numpy, like SB3's public methods
    np.testing.assert_allclose(u, [3.0 * 29.0 / 32.0] * 2, rtol=1e-6)
    assert th.equal(policy._uncertainty_tensor(np.zeros((2, 1), dtype=np.float32)), th.as_tensor(u))
    # Unsorted fractions are sorted (with their quantiles) first
    taus = th.rand(4, 40)
    quantiles = 2.0 * taus.unsqueeze(-1).expand(4, 40, 2).clone()  # (batch_size, n_tau, n_actions)
    sorted_taus = taus.sort(dim=1).values
    expected = 2.0 * (sorted_taus[:, -4:].mean(1) - sorted_taus[:, :4].mean(1))
    assert th.allclose(quantile_uncertainty(quantiles, taus), expected)
    with pytest.raises(ValueError, match="no quantile"):
        quantile_uncertainty(th.zeros(1, 5, 2))


def test_cosine_embedding_and_shapes():
    policy = make_policy(n_actions=9, obs_dim=4)
    net = policy.quantile_net
    cos = th.cos(th.tensor([[0.0, 0.3, 0.9]]).unsqueeze(-1) * net.cos_frequencies)  # (1, 3, 64)
    assert cos.shape == (1, 3, 64)
    assert th.allclose(cos[0, 0], th.ones(64))  # τ = 0: every feature is 1
    assert th.allclose(cos[0, :, 0], th.ones(3))  # feature 0 is 1 for any τ
    assert net(th.zeros(5, 4), th.rand(5, 7)).shape == (5, 7, 9)
    assert net(th.zeros(5, 4), th.rand(1, 7)).shape == (5, 7, 9)  # shared fractions
    with pytest.raises(ValueError, match="taus must have shape"):
        net(th.zeros(5, 4), th.rand(3, 7))


def test_multi_robot_policy_matches_lin_network():
    obs_space = spaces.Box(-np.inf, np.inf, (39,), dtype=np.float32)
    policy = MultiRobotPolicy(obs_space, spaces.Discrete(9), lr_schedule)
    net = policy.quantile_net
    assert sum(p.numel() for p in net.parameters()) == 100_453
    assert isinstance(net.features_extractor, MultiRobotExtractor) and net.features_dim == 312
    assert net.tau_embedding[0].in_features == 64 and net.tau_embedding[0].out_features == 312
    assert [m.out_features for m in net.head if isinstance(m, nn.Linear)] == [156, 156, 9]
    assert net(th.zeros(2, 39), th.rand(2, 8)).shape == (2, 8, 9)
    # The optimizer holds the online network only
    assert sum(p.numel() for g in policy.optimizer.param_groups for p in g["params"]) == 100_453
    with pytest.raises(ValueError, match="expects"):
        MultiRobotPolicy(spaces.Box(-1, 1, (10,)), spaces.Discrete(9), lr_schedule)


def test_policy_save_load_roundtrip(tmp_path):
    policy = make_policy(n_actions=4, obs_dim=3, alpha=np.array([0.3, 0.6]), net_arch=[16], torso_arch=[8])
    obs = np.random.default_rng(0).normal(size=(2, 3)).astype(np.float32)
    before = policy.predict(obs, deterministic=True)[0]
    policy.save(tmp_path / "policy.pt")
    loaded = IQNPolicy.load(tmp_path / "policy.pt")
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    np.testing.assert_allclose(loaded.alpha, [0.3, 0.6])
    assert loaded.net_arch == [16] and loaded.torso_arch == [8]


def test_deterministic_acting_shares_one_fraction_row_and_matches_the_per_row_values():
    policy = make_policy(n_actions=3, obs_dim=4, alpha=0.6)
    obs = th.randn(5, 4)
    taus = policy.acting_taus(5, deterministic=True)
    assert taus.shape == (1, 32)  # one row, broadcast by the network
    with th.no_grad():
        shared = policy.q_values(obs, deterministic=True)
        per_row = policy.quantile_net(obs, taus.expand(5, -1)).mean(dim=1)
    th.testing.assert_close(shared, per_row)
    # one level given per sample, the same for all (a constant risk function): one row, the same values exactly
    equal = np.full(5, 0.5, dtype=np.float32)
    assert policy.acting_taus(5, deterministic=True, alpha=equal).shape == (1, 32)
    with th.no_grad():
        one_row = policy.q_values(obs, deterministic=True, alpha=equal)
        taus = policy._alpha_tensor(5, equal) * midpoint_fractions(5, 32)
        assert th.equal(one_row, policy._acting_values(obs, taus))  # the per-row pass
    # different levels and random fractions keep one row per sample
    assert policy.acting_taus(5, deterministic=True, alpha=np.array([0.5, 0.5, 0.4, 0.5, 0.5])).shape == (5, 32)
    assert policy.acting_taus(5, deterministic=False).shape == (5, 32)


def test_training_mode_reaches_every_module_of_the_quantile_network_and_respects_train_overrides():
    policy = make_policy(n_actions=3, obs_dim=4, net_arch=[8], torso_arch=[8])
    policy.set_training_mode(True)
    assert all(module.training for module in policy.quantile_net.modules())
    policy.set_training_mode(False)
    assert not any(module.training for module in policy.quantile_net.modules())
    assert not any(module.training for module in policy.quantile_net_target.modules())

    class KeepsDropoutOn(nn.Dropout):
        def train(self, mode=True):  # a module with its own train(): must be called
            return super().train(True)

    policy.quantile_net.head.append(KeepsDropoutOn(0.5))
    policy.set_training_mode(True)
    policy.set_training_mode(False)
    assert policy.quantile_net.head[-1].training and not policy.quantile_net.head[0].training
