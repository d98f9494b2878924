import numpy as np
import pytest
import torch as th

from sb3_guider.common.risk import ConstantRisk, cvar
from sb3_guider.ieqn import IEQN, IEQNPolicy, ImplicitExpectileNetwork
from sb3_guider.iqn.policies import midpoint_fractions

TINY = dict(net_arch=[16], torso_arch=[16], mapper_arch=[8])


def perturbed_model(**kwargs) -> IEQN:
    """A CartPole IEQN whose mapper is not the identity (random last layer)."""
    th.manual_seed(0)
    model = IEQN("MlpPolicy", "CartPole-v1", policy_kwargs=TINY, seed=0, **kwargs)
    last_layer = model.quantile_net.mapper_head[-1]
    assert isinstance(last_layer, th.nn.Linear)
    with th.no_grad():
        last_layer.weight.normal_(0.0, 0.5)
        last_layer.bias.normal_(0.0, 0.5)
    return model


def observations(n: int = 6) -> np.ndarray:
    return np.random.default_rng(0).normal(size=(n, 4)).astype(np.float32)


def test_mapper_starts_as_the_identity_and_the_target_is_a_copy():
    model = IEQN("MlpPolicy", "CartPole-v1", policy_kwargs=TINY, seed=0)
    net = model.quantile_net
    assert isinstance(net, ImplicitExpectileNetwork) and isinstance(model.policy, IEQNPolicy)
    obs = th.as_tensor(observations())
    taus = th.rand(6, 5)
    mapped = net.mapped_fractions(obs, taus)
    assert mapped.shape == (6, 5, 2)
    assert th.allclose(mapped, taus.unsqueeze(-1).expand(6, 5, 2), atol=1e-6)
    # Imputed quantiles then are the expectiles at the same fractions
    assert th.allclose(net(obs, taus), net.expectiles(obs, taus), atol=1e-6)
    for p1, p2 in zip(net.parameters(), model.quantile_net_target.parameters(), strict=True):
        assert th.equal(p1, p2)
    # One optimizer over θ and φ, none of the target's parameters
    optimized = {id(p) for group in model.policy.optimizer.param_groups for p in group["params"]}
    assert optimized == {id(p) for p in net.parameters()}
    assert {id(p) for p in net.mapper_parameters()} | {id(p) for p in net.expectile_parameters()} == optimized


def test_imputed_quantiles_evaluate_each_action_at_its_own_fraction():
    model = perturbed_model()
    net = model.quantile_net
    obs = th.as_tensor(observations())
    taus = th.rand(6, 7)
    with th.no_grad():
        quantiles = net(obs, taus)  # (6, 7, 2)
        mapped = net.mapped_fractions(obs, taus)  # (6, 7, 2)
        assert not th.allclose(mapped, taus.unsqueeze(-1).expand_as(mapped))
        for action in range(2):
            expected = net.expectiles(obs, mapped[:, :, action])[:, :, action]
            assert th.allclose(quantiles[:, :, action], expected, atol=1e-6)
            actions = th.full((6,), action)
            one = net.action_quantiles_from_embedding(net.state_embedding(obs), taus, actions)
            assert th.allclose(one, expected, atol=1e-6)
        # Shared fractions (1, n_tau) broadcast over the batch
        shared = net(obs, taus[:1])
        assert shared.shape == (6, 7, 2)
        assert th.allclose(shared[0], quantiles[0], atol=1e-6)


@pytest.mark.parametrize("trains_expectiles", [False, True])
def test_gradient_routing_of_the_quantile_loss(trains_expectiles):
    model = perturbed_model(quantile_loss_trains_expectiles=trains_expectiles)
    net = model.quantile_net
    obs = th.as_tensor(observations(16))
    actions = th.randint(0, 2, (16, 1))
    targets = th.randn(16, 8)
    loss_e, loss_q = model.compute_losses(obs, actions, targets)

    def grad_norms(loss, params):
        grads = th.autograd.grad(loss, list(params), retain_graph=True, allow_unused=True)
        return [0.0 if g is None else float(g.norm()) for g in grads]

    theta_from_q = grad_norms(loss_q, net.expectile_parameters())
    phi_from_q = grad_norms(loss_q, net.mapper_parameters())
    assert sum(phi_from_q) > 0
    if trains_expectiles:
        assert sum(theta_from_q) > 0
    else:
        assert sum(theta_from_q) == 0.0
    # The expectile loss never reaches the mapper, and always trains θ
    assert sum(grad_norms(loss_e, net.mapper_parameters())) == 0.0
    assert sum(grad_norms(loss_e, net.expectile_parameters())) > 0
    # The values do not depend on the flag (same seed, same draws)
    other = perturbed_model(quantile_loss_trains_expectiles=not trains_expectiles)
    th.manual_seed(1)
    first = model.compute_losses(obs, actions, targets)
    th.manual_seed(1)
    second = other.compute_losses(obs, actions, targets)
    assert th.allclose(first[0], second[0]) and th.allclose(first[1], second[1])


def test_target_samples_use_the_mean_greedy_action_and_the_target_mapper():
    model = perturbed_model(gamma=0.9)
    target = model.quantile_net_target
    target.load_state_dict(model.quantile_net.state_dict())
    next_obs = th.as_tensor(observations(32))
    rewards = th.randn(32, 1)
    dones = th.zeros(32, 1)
    dones[::2] = 1.0
    th.manual_seed(3)
    samples = model.target_quantiles(next_obs, rewards, dones, 0.9)
    assert samples.shape == (32, 8) and not samples.requires_grad
    th.manual_seed(3)
    taus = th.rand(32, 8)  # the same draws
    with th.no_grad():
        a_star = target.mean_values(next_obs).argmax(dim=1)
        quantiles = target(next_obs, taus).gather(2, a_star.view(-1, 1, 1).expand(32, 8, 1)).squeeze(2)
    assert th.allclose(samples, rewards + 0.9 * (1 - dones) * quantiles, atol=1e-6)
    assert th.allclose(samples[::2], rewards[::2].expand(16, 8))


def test_risk_neutral_acting_is_mean_greedy_and_cvar_uses_imputed_quantiles():
    model = perturbed_model()
    policy = model.policy
    obs = observations(6)
    obs_t = th.as_tensor(obs)
    with th.no_grad():
        means = model.quantile_net.mean_values(obs_t)
        assert th.allclose(policy.q_values(obs_t), means)
        np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], means.argmax(1).numpy())
        np.testing.assert_array_equal(policy.predict(obs, deterministic=False)[0], means.argmax(1).numpy())

        alphas = np.array([0.1, 0.3, 1.0, 0.5, 1.0, 0.05], dtype=np.float32)
        values = policy.q_values(obs_t, deterministic=True, alpha=alphas)
        grid = midpoint_fractions(6, policy.n_tau_act)
        cvar_values = model.quantile_net(obs_t, th.as_tensor(alphas).unsqueeze(1) * grid).mean(dim=1)
        expected = th.where(th.as_tensor(alphas).unsqueeze(1) >= 1, means, cvar_values)
        assert th.allclose(values, expected, atol=1e-6)

        policy.set_alpha(alphas)
        np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], expected.argmax(1).numpy())
        policy.set_alpha(1.0)

        # A risk adapter sets the per-slot level through the same hook
        policy.risk_adapter = ConstantRisk(0.25)
        actions = policy.predict(obs, deterministic=True)[0]
        np.testing.assert_allclose(policy.last_alpha, 0.25)
        expected = model.quantile_net(obs_t, 0.25 * grid).mean(dim=1).argmax(1)
        np.testing.assert_array_equal(actions, expected.numpy())
        policy.risk_adapter = None

        # A distortion replaces CVaR even at alpha = 1
        policy.risk_distortion = cvar(0.2)
        expected = model.quantile_net(obs_t, 0.2 * grid).mean(dim=1)
        assert th.allclose(policy.q_values(obs_t, deterministic=True), expected, atol=1e-6)
        policy.risk_distortion = None

        # Risk adapters that read quantiles see the imputed ones
        quantiles = policy.risk_neutral_quantiles(obs)
        assert th.allclose(quantiles, model.quantile_net(obs_t, grid), atol=1e-6)
        assert policy.uncertainty(obs).shape == (6,)
        assert policy.quantiles_at(obs, np.array([0.1, 0.9])).shape == (6, 2, 2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"quantile_loss_weight": -1.0}, "quantile_loss_weight"),
        ({"quantile_loss_weight": float("nan")}, "quantile_loss_weight"),
        ({"quantile_loss_weight": "1"}, "quantile_loss_weight"),
        ({"quantile_loss_trains_expectiles": "yes"}, "quantile_loss_trains_expectiles"),
        ({"policy_kwargs": {"mapper_arch": [0]}}, "mapper_arch"),
        ({"policy_kwargs": {"mapper_arch": 16}}, "mapper_arch"),
        ({"n_tau_train": 0}, "n_tau_train"),
        ({"train_freq": 0}, "train_freq"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        IEQN("MlpPolicy", "CartPole-v1", **kwargs)


def test_bad_fractions_raise():
    model = IEQN("MlpPolicy", "CartPole-v1", policy_kwargs=TINY, seed=0)
    obs = th.as_tensor(observations(4))
    with pytest.raises(ValueError, match="taus"):
        model.quantile_net(obs, th.rand(3, 5))
    with pytest.raises(ValueError, match="taus"):
        model.quantile_net.mapped_fractions(obs, th.rand(4))
