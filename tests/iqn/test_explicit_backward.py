import copy
import shutil

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.envs import SimpleMultiObsEnv
from stable_baselines3.common.logger import Logger
from torch import nn

from sb3_guider import MultiRobotReplayBuffer
from sb3_guider.ieqn import IEQN
from sb3_guider.iqn import IQN
from sb3_guider.iqn.explicit_backward import (
    ExplicitBackward,
    _loss_and_gradients,
    _quantiles,
    explicit_backward_for,
)
from sb3_guider.iqn.utils import quantile_huber_loss
from tests.iqn.test_iqn import _one_thread, multi_robot_venv  # noqa: F401  (_one_thread: an autouse fixture)


def _cartpole_model(**policy_kwargs):
    return IQN("MlpPolicy", "CartPole-v1", policy_kwargs=policy_kwargs, seed=0, device="cpu")


def _multi_robot_model(**kwargs):
    return IQN(
        "MultiRobotPolicy",
        multi_robot_venv(),
        replay_buffer_class=MultiRobotReplayBuffer,
        buffer_size=1000,
        seed=0,
        device="cpu",
        **kwargs,
    )


def _fill(model, n_steps=60):
    """Random transitions into the replay buffer."""
    env = model.get_env()
    obs = env.reset()
    rng = np.random.default_rng(0)
    for _ in range(n_steps):
        actions = rng.integers(model.action_space.n, size=env.num_envs)
        new_obs, rewards, dones, infos = env.step(actions)
        model.replay_buffer.add(obs, new_obs, actions, rewards, dones, infos)
        obs = new_obs
    return model


def _autograd_loss_and_gradients(net, obs, actions, taus, target, kappa):
    for parameter in net.parameters():
        parameter.grad = None
    n_tau = taus.shape[1]
    current = net(obs, taus).gather(2, actions.long().view(-1, 1, 1).expand(-1, n_tau, 1)).squeeze(2)
    loss = quantile_huber_loss(current, target, taus, kappa=kappa)
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in net.parameters()]


@pytest.mark.parametrize(
    ("make", "kappa"),
    [
        (lambda: _multi_robot_model(), 1.0),  # Lin et al.'s network: three encoders, no torso, head [156, 156]
        (lambda: _cartpole_model(), 1.0),  # FlattenExtractor, torso [64], head [64]
        (lambda: _cartpole_model(torso_arch=[32, 16], net_arch=[24, 24, 12]), 0.5),  # deeper, another κ
        (lambda: _cartpole_model(torso_arch=[], net_arch=[]), 2.0),  # ψ(s) is the observation, head one Linear
    ],
)
def test_loss_and_gradients_equal_autograd(make, kappa):
    model = _fill(make())
    net = model.quantile_net
    passes = explicit_backward_for(net)
    assert isinstance(passes, ExplicitBackward)
    data = model.replay_buffer.sample(16)
    gen = th.Generator().manual_seed(1)
    taus = th.rand(16, 8, generator=gen)
    # Targets spread over a few κ around the current quantiles, so both Huber branches and both weights occur
    with th.no_grad():
        scale = net(data.observations, taus).abs().mean()
    target = scale * 3 * th.randn(16, 5, generator=gen)

    expected_loss, expected_grads = _autograd_loss_and_gradients(net, data.observations, data.actions, taus, target, kappa)
    for parameter in net.parameters():  # stale values the explicit pass must overwrite, not add to
        parameter.grad = th.full_like(parameter, 7.0)
    loss = passes.loss_and_gradients(data.observations, data.actions, taus, target, kappa)

    th.testing.assert_close(loss, expected_loss, rtol=1e-6, atol=1e-7)
    for (name, parameter), expected in zip(net.named_parameters(), expected_grads, strict=True):
        th.testing.assert_close(parameter.grad, expected, rtol=1e-5, atol=1e-7, msg=name)
    assert any(grad.abs().sum() > 0 for grad in expected_grads[:2])  # the first layer does receive a gradient


def test_quantiles_equal_the_network_forward():
    model = _fill(_multi_robot_model())
    passes = explicit_backward_for(model.quantile_net)
    data = model.replay_buffer.sample(8)
    taus = th.rand(8, 5)
    with th.no_grad():
        th.testing.assert_close(passes.quantiles(data.observations, taus), model.quantile_net(data.observations, taus))
        shared = th.rand(1, 3)  # one row of fractions for the whole batch
        th.testing.assert_close(passes.quantiles(data.observations, shared), model.quantile_net(data.observations, shared))
    with pytest.raises(ValueError, match="taus must have shape"):
        passes.quantiles(data.observations, th.rand(3, 5))


@pytest.mark.parametrize("target_mode", ["per_tau_max", "greedy"])
def test_training_matches_autograd_training(target_mode):
    """The same seed gives the same parameters after a few updates, explicit backward or autograd."""
    models = []
    for explicit in (True, False):
        model = _fill(_multi_robot_model(explicit_backward=explicit, target_mode=target_mode, max_grad_norm=0.5))
        model.set_logger(Logger(folder=None, output_formats=[]))
        th.manual_seed(3)
        model.train(gradient_steps=20, batch_size=32)
        models.append(model)
    explicit_model, autograd_model = models
    assert explicit_model._explicit_passes() is not None
    assert autograd_model._explicit_passes() is None
    for (name, a), b in zip(
        explicit_model.quantile_net.named_parameters(), autograd_model.quantile_net.parameters(), strict=True
    ):
        th.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)
    fresh = _multi_robot_model()
    moved = [
        not th.equal(a, b)
        for a, b in zip(explicit_model.quantile_net.parameters(), fresh.quantile_net.parameters(), strict=True)
    ]
    assert all(moved)  # every parameter was trained


def test_the_cache_follows_a_new_network():
    model = _multi_robot_model()
    first = model._explicit_passes()
    assert first is not None
    assert model._explicit_passes() is first  # cached
    model.quantile_net_target = copy.deepcopy(model.quantile_net_target)
    second = model._explicit_passes()
    assert second is not None and second[1].net is model.quantile_net_target
    # A layer replaced inside the network: train() notices at its next round (it checks the parameters once a round)
    model.quantile_net.head[0] = nn.Linear(312, 156, bias=False)
    assert model._explicit_passes() is second  # per step: no check
    _fill(model).set_logger(Logger(folder=None, output_formats=[]))
    model.train(gradient_steps=1, batch_size=8)
    assert model._explicit_passes() is None  # the new layer has no bias: autograd trains it
    assert model.quantile_net.head[0].weight.grad is not None


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (lambda: _cartpole_model(activation_fn=nn.Tanh), "not Linear followed by ReLU"),
        (lambda: IEQN("MlpPolicy", "CartPole-v1", seed=0, device="cpu"), "is not an ImplicitQuantileNetwork"),
        (lambda: IQN("MultiInputPolicy", SimpleMultiObsEnv(), seed=0, device="cpu"), "neither MultiRobotExtractor"),
    ],
)
def test_networks_it_does_not_cover_train_through_autograd(make, reason):
    model = make()
    verdict = explicit_backward_for(model.quantile_net)
    assert isinstance(verdict, str)
    assert reason in verdict
    if isinstance(model, IQN) and not isinstance(model, IEQN):
        assert model._explicit_passes() is None
        before = [p.detach().clone() for p in model.quantile_net.parameters()]
        model.learning_starts = 100
        model.learn(300)  # the autograd path trains it
        assert model._n_updates > 0
        assert all(not th.equal(a, b) for a, b in zip(before, model.quantile_net.parameters(), strict=True))


def test_a_layer_without_bias_is_not_covered():
    model = _cartpole_model()
    model.quantile_net.head[0] = nn.Linear(64, 64, bias=False)
    assert explicit_backward_for(model.quantile_net) == "a Linear layer has no bias"
    model = _cartpole_model()
    model.quantile_net.head[0].weight.requires_grad_(False)
    assert "does not require a gradient" in explicit_backward_for(model.quantile_net)


def _has_c_compiler():
    return any(shutil.which(name) for name in ("cc", "gcc", "clang"))


@pytest.mark.skipif(not _has_c_compiler(), reason="torch.compile needs a C++ compiler")
def test_compiled_passes_equal_the_eager_ones():
    model = _fill(_multi_robot_model())
    eager = explicit_backward_for(model.quantile_net)
    compiled = explicit_backward_for(model.quantile_net, compile=True)
    data = model.replay_buffer.sample(16)
    taus = th.rand(16, 8)
    target = 3 * th.randn(16, 8)
    expected_loss = eager.loss_and_gradients(data.observations, data.actions, taus, target, 1.0)
    expected = [p.grad.clone() for p in model.quantile_net.parameters()]
    loss = compiled.loss_and_gradients(data.observations, data.actions, taus, target, 1.0)
    quantiles = compiled.quantiles(data.observations, taus)
    assert compiled._passes["loss"] is not _loss_and_gradients  # compiled, no fallback to eager
    assert compiled._passes["quantiles"] is not _quantiles
    th.testing.assert_close(loss, expected_loss, rtol=1e-5, atol=1e-6)
    for parameter, grad in zip(model.quantile_net.parameters(), expected, strict=True):
        th.testing.assert_close(parameter.grad, grad, rtol=1e-4, atol=1e-6)
    th.testing.assert_close(quantiles, eager.quantiles(data.observations, taus), rtol=1e-5, atol=1e-5)


def test_a_pass_that_fails_to_compile_warns_and_runs_eagerly(monkeypatch):
    def broken_compile(function, **kwargs):
        def fails(*args):
            raise RuntimeError("no C++ compiler found")

        return fails

    monkeypatch.setattr(th, "compile", broken_compile)
    model = _fill(_multi_robot_model(compile_update=True))
    model.set_logger(Logger(folder=None, output_formats=[]))
    before = [p.detach().clone() for p in model.quantile_net.parameters()]
    with pytest.warns(UserWarning, match="torch.compile of the IQN update failed.*no C.. compiler found"):
        model.train(gradient_steps=2, batch_size=8)
    assert all(not th.equal(a, b) for a, b in zip(before, model.quantile_net.parameters(), strict=True))
