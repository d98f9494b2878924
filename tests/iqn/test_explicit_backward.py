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
from sb3_guider.iqn.fast import updates as updates_module
from sb3_guider.iqn.fast.explicit_backward import (
    AdamState,
    ExplicitBackward,
    UpdateSettings,
    _clip_and_adam,
    _loss_and_gradients,
    _quantiles,
    _update,
    adam_state_for,
    explicit_backward_for,
)
from sb3_guider.iqn.fast.learner_process import _FlatParameters
from sb3_guider.iqn.networks import midpoint_fractions
from sb3_guider.iqn.policies import LayerWatch
from sb3_guider.iqn.utils import quantile_huber_loss
from tests.iqn.test_iqn import multi_robot_venv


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


def test_risk_neutral_quantiles_are_the_network_forwards_bit_for_bit():
    """The policy's U(s) pass goes through the explicit forward; a risk rule's levels must not move by rounding."""
    model = _fill(_multi_robot_model())
    observations = model.replay_buffer.sample(8).observations
    assert model.policy._explicit_forward() is not None
    with th.no_grad():
        expected = model.quantile_net(observations, midpoint_fractions(8, model.policy.n_tau_act, model.device))
    assert th.equal(model.policy.risk_neutral_quantiles(observations), expected)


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


@pytest.mark.parametrize("max_grad_norm", [None, 0.05])  # 0.05: the random gradients below are clipped
def test_clip_and_adam_equals_clip_grad_norm_and_adam(max_grad_norm):
    reference = _multi_robot_model(learning_rate=1e-2)
    model = copy.deepcopy(reference)
    passes = explicit_backward_for(model.quantile_net)
    assert isinstance(passes, ExplicitBackward)
    gen = th.Generator().manual_seed(0)
    for _ in range(3):
        gradients = [th.randn(p.shape, generator=gen) for p in reference.quantile_net.parameters()]
        for parameter, grad in zip(reference.quantile_net.parameters(), gradients, strict=True):
            parameter.grad = grad.clone()
        if max_grad_norm is not None:
            th.nn.utils.clip_grad_norm_(list(reference.quantile_net.parameters()), max_grad_norm)
        reference.policy.optimizer.step()

        adam = adam_state_for(model.policy.optimizer, passes.parameters)
        assert isinstance(adam, AdamState)
        grads = dict(zip([id(p) for p in model.quantile_net.parameters()], gradients, strict=True))
        layer_grads = [(grads[id(layer.weight)], grads[id(layer.bias)]) for layer in passes.layers]
        with th.no_grad():
            _clip_and_adam(passes.weights(), layer_grads, adam, adam.step_scalars()[0], max_grad_norm)
        adam.count_step()

    for (name, expected), parameter in zip(
        reference.quantile_net.named_parameters(), model.quantile_net.parameters(), strict=True
    ):
        th.testing.assert_close(parameter, expected, rtol=1e-6, atol=1e-7, msg=name)
        expected_state = reference.policy.optimizer.state[expected]
        state = model.policy.optimizer.state[parameter]
        assert state["step"] == expected_state["step"] == 3
        assert state["step"].dtype == expected_state["step"].dtype and state["step"].device == expected_state["step"].device
        for key in ("exp_avg", "exp_avg_sq"):
            th.testing.assert_close(state[key], expected_state[key], rtol=1e-6, atol=1e-9, msg=f"{name} {key}")


def test_the_step_counts_are_one_tensor_that_adam_and_a_loaded_state_keep_counting():
    model = _multi_robot_model()
    parameters = explicit_backward_for(model.quantile_net).parameters
    optimizer = model.policy.optimizer
    adam = adam_state_for(optimizer, parameters)
    assert isinstance(adam, AdamState)
    assert all(optimizer.state[p]["step"]._base is adam.steps for p in parameters)
    adam.count_step()
    assert [float(optimizer.state[p]["step"]) for p in parameters] == [1.0] * len(parameters)
    for parameter in parameters:  # th.optim.Adam's own step adds to the views
        parameter.grad = th.ones_like(parameter)
    optimizer.step()
    assert adam.steps.tolist() == [2.0] * len(parameters)

    restored = th.optim.Adam(model.quantile_net.parameters())
    restored.load_state_dict(copy.deepcopy(optimizer.state_dict()))
    again = adam_state_for(restored, parameters)
    assert isinstance(again, AdamState) and again.steps is not adam.steps
    again.count_step()
    assert [float(restored.state[p]["step"]) for p in parameters] == [3.0] * len(parameters)
    assert adam.steps.tolist() == [2.0] * len(parameters)  # the first optimizer's counts are its own


@pytest.mark.parametrize(
    ("optimizer_class", "optimizer_kwargs", "reason"),
    [
        (th.optim.SGD, {}, "the optimizer is SGD, not Adam"),
        (th.optim.Adam, {"weight_decay": 1e-4}, "sets weight_decay"),
        (th.optim.Adam, {"amsgrad": True}, "sets amsgrad"),
    ],
)
def test_the_whole_update_compiles_only_for_plain_adam(optimizer_class, optimizer_kwargs, reason):
    policy_kwargs = dict(optimizer_class=optimizer_class, optimizer_kwargs=optimizer_kwargs)
    model = _multi_robot_model(compile_update=True, policy_kwargs=policy_kwargs)
    passes = model._explicit_passes()
    assert passes is not None
    assert reason in adam_state_for(model.policy.optimizer, passes[0].parameters)
    assert model._compiled_update_state(passes) is None  # the compiled passes, then optimizer.step()
    assert _FlatParameters.applies(model) == (optimizer_class is th.optim.Adam)


def test_a_learner_process_keeps_the_per_parameter_layout_for_the_compiled_update():
    assert not _FlatParameters.applies(_multi_robot_model(compile_update=True))  # it clips and steps Adam itself
    assert _FlatParameters.applies(_multi_robot_model(compile_update=False))


def test_adam_state_for_refuses_what_adam_would_not_do_alike():
    model = _multi_robot_model()
    parameters = explicit_backward_for(model.quantile_net).parameters
    optimizer = model.policy.optimizer
    adam = adam_state_for(optimizer, parameters)
    assert isinstance(adam, AdamState)  # a fresh optimizer: the state Adam's first step creates
    assert all(float(step) == 0 for step in adam.steps)
    assert all(not exp_avg.any() for pair in adam.exp_avgs for exp_avg in pair)
    optimizer.state[parameters[0]]["step"] += 1
    assert adam_state_for(optimizer, parameters) == "the optimizer's parameters have taken different numbers of steps"
    optimizer.add_param_group({"params": [th.nn.Parameter(th.zeros(2))]})
    assert adam_state_for(optimizer, parameters) == "the optimizer has more than one parameter group"
    assert adam_state_for(th.optim.Adam(parameters[:2]), parameters) == (
        "the optimizer's parameters are not the online network's"
    )


@pytest.mark.skipif(not _has_c_compiler(), reason="torch.compile needs a C++ compiler")
@pytest.mark.parametrize(("target_mode", "n_steps"), [("per_tau_max", 1), ("greedy", 3)])
def test_the_compiled_update_trains_like_the_eager_one(target_mode, n_steps):
    """The same seed, the same parameters and optimizer state, the whole step compiled or not."""
    models = []
    for compile_update in (True, False):
        model = _fill(
            _multi_robot_model(compile_update=compile_update, target_mode=target_mode, n_steps=n_steps, learning_rate=1e-3)
        )
        model.set_logger(Logger(folder=None, output_formats=[]))
        th.manual_seed(3)
        model.train(gradient_steps=15, batch_size=16)
        models.append(model)
    compiled, eager = models
    passes = compiled._explicit_passes()
    assert compiled._compiled_update_state(passes) is not None
    assert passes[0]._passes["update"] is not _update  # compiled, no fallback to eager
    th.testing.assert_close(
        compiled.logger.name_to_value["train/loss"], eager.logger.name_to_value["train/loss"], rtol=1e-5, atol=0
    )
    for (name, a), b in zip(compiled.quantile_net.named_parameters(), eager.quantile_net.parameters(), strict=True):
        th.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=name)
        state, expected_state = compiled.policy.optimizer.state[a], eager.policy.optimizer.state[b]
        assert state["step"] == expected_state["step"] == 15
        th.testing.assert_close(state["exp_avg"], expected_state["exp_avg"], rtol=1e-4, atol=1e-7, msg=name)


@pytest.mark.skipif(not _has_c_compiler(), reason="torch.compile needs a C++ compiler")
def test_a_round_drawn_in_parts_trains_like_one_drawn_at_once(monkeypatch):
    """The compiled round's batches and fractions are drawn ``_ROWS_PER_DRAW`` rows at a time: 15 steps in 4 parts."""
    models = []
    for rows_per_draw in (4 * 16, updates_module._ROWS_PER_DRAW):
        monkeypatch.setattr(updates_module, "_ROWS_PER_DRAW", rows_per_draw)
        model = _fill(_multi_robot_model(compile_update=True, target_mode="greedy", n_tau_act=4, learning_rate=1e-3))
        model.set_logger(Logger(folder=None, output_formats=[]))
        th.manual_seed(3)
        model.train(gradient_steps=15, batch_size=16)
        models.append(model)
    assert models[0].logger.name_to_value["train/loss"] == models[1].logger.name_to_value["train/loss"]
    for a, b in zip(models[0].quantile_net.parameters(), models[1].quantile_net.parameters(), strict=True):
        assert th.equal(a, b)
    steps = models[0]._compiled_update_state(models[0]._explicit_passes()).steps
    assert steps.tolist() == [15.0] * len(steps)


def test_the_fractions_of_a_round_are_drawn_as_one_step_at_a_time():
    model = _multi_robot_model(target_mode="greedy", n_tau_train=3, n_tau_target=5, n_tau_act=4)
    th.manual_seed(0)
    expected = [(model._target_fractions(6), th.rand(6, 3)) for _ in range(4)]
    th.manual_seed(0)
    target_taus, taus = model._step_fractions(4, 6)
    assert target_taus.shape == (24, 9) and taus.shape == (24, 3)
    assert th.equal(target_taus, th.cat([target for target, _ in expected]))
    assert th.equal(taus, th.cat([online for _, online in expected]))
    after = th.rand(1)
    th.manual_seed(0)
    th.rand(4 * 6 * (9 + 3))
    assert th.equal(after, th.rand(1))  # nothing more was drawn


def test_the_update_refuses_rows_that_do_not_split_into_its_steps():
    model = _fill(_multi_robot_model())
    passes = explicit_backward_for(model.quantile_net), explicit_backward_for(model.quantile_net_target)
    adam = adam_state_for(model.policy.optimizer, passes[0].parameters)
    data = model.replay_buffer.sample(10)
    settings = UpdateSettings(1.0, model.n_tau_target, model.target_mode, 0.5)
    with pytest.raises(ValueError, match="10 rows do not split into n_steps=3 equal batches"):
        passes[0].update(
            data.observations, data.actions, th.rand(10, 8), passes[1], data.next_observations, th.rand(10, 8),
            data.rewards, data.dones, 0.99, settings, adam, n_steps=3,
        )  # fmt: skip
    assert adam.steps.tolist() == [0.0] * len(adam.steps)  # nothing was counted


def test_a_layer_watch_notices_a_replaced_layer_or_parameter_and_nothing_else():
    net = _multi_robot_model().quantile_net
    watch = LayerWatch((net,))
    assert not watch.changed()
    nn.Linear(3, 3)  # registers parameters elsewhere: the ids are listed again, and are the same
    net.head[0].weight.data.mul_(2.0)  # (in place: the same objects)
    assert not watch.changed()
    net.head[2] = nn.Linear(156, 156)
    assert watch.changed()
    assert not watch.changed()  # (compared with the last call)
    net.head[2].bias = nn.Parameter(th.zeros(156))
    assert watch.changed()


def test_acting_goes_through_the_explicit_forward_and_follows_a_replaced_layer():
    model = _multi_robot_model()
    policy = model.policy
    obs, _ = policy.obs_to_tensor(model.get_env().reset())
    taus = policy.acting_taus(obs.shape[0])  # (n_slots, n_tau_act): one row per sample
    shared_taus = policy.acting_taus(obs.shape[0], deterministic=True)  # (1, n_tau_act): one row for every sample
    assert shared_taus.shape == (1, policy.n_tau_act)
    with th.no_grad():
        th.testing.assert_close(policy._acting_values(obs, taus), policy.quantile_net(obs, taus).mean(dim=1))
        expected = policy.quantile_net(obs, shared_taus).mean(dim=1)
        th.testing.assert_close(policy._acting_values(obs, shared_taus), expected)
        assert not th.equal(expected[0], expected[1])  # (different observations, different values)
    first = policy._explicit_forward()
    assert isinstance(first, ExplicitBackward)
    assert policy._explicit_forward() is first  # cached
    with th.no_grad():  # (one row of fractions goes through the explicit forward too)
        assert th.equal(policy._acting_values(obs, shared_taus), first.mean_quantiles(obs, shared_taus))
    policy.quantile_net.head[2] = nn.Linear(156, 156)  # a new layer: new passes that read it
    second = policy._explicit_forward()
    assert second is not first and policy.quantile_net.head[2] in second.layers
    with th.no_grad():
        th.testing.assert_close(policy._acting_values(obs, taus), policy.quantile_net(obs, taus).mean(dim=1))
    policy.quantile_net.head[2] = nn.Tanh()  # a network it does not cover: the module acts
    assert policy._explicit_forward() is None
    with th.no_grad():
        expected = policy.quantile_net(obs, taus).mean(dim=1)
        th.testing.assert_close(policy._acting_values(obs, taus), expected, rtol=0, atol=0)
        with pytest.raises(ValueError, match="taus must have shape"):
            first.mean_quantiles(obs, th.cat([taus, taus[:1]]))  # one row too many
