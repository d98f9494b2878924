"""The benchmarks' stand-in for Lin et al.'s update computes what IQN computes: same network, same loss."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th

from guider_envs import ScenarioConfig
from sb3_guider import MultiRobotVecEnv
from sb3_guider.iqn import IQN
from sb3_guider.iqn.utils import quantile_huber_loss

BENCHMARK = Path(__file__).resolve().parents[2] / "benchmarks" / "reference_update.py"


@pytest.fixture(scope="module")
def reference():  # the benchmark module, imported from its file (benchmarks/ is not a package)
    spec = importlib.util.spec_from_file_location("reference_update", BENCHMARK)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["reference_update"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def agent(reference):
    return reference.maritime_agent(n_transitions=300, seed=3)


def _iqn_with_weights_of(network: th.nn.Module) -> IQN:
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=1), n_slots=3, seed=0)
    model = IQN("MultiRobotPolicy", venv, n_tau_train=8, n_tau_target=8, device="cpu", seed=0)
    ours = model.quantile_net.state_dict()
    theirs = list(network.state_dict().items())
    theirs = [(name, value) for name, value in theirs if name != "pis"]
    assert [tuple(v.shape) for v in ours.values()] == [tuple(v.shape) for _, v in theirs]
    model.quantile_net.load_state_dict(dict(zip(ours, (value for _, value in theirs), strict=True)))
    return model


def test_replay_holds_real_transitions(agent):
    assert len(agent.memory) == 300
    state, action, reward, next_state, done = agent.memory[0]
    assert len(state) == 39 and len(next_state) == 39 and 0 <= action < 9
    assert isinstance(reward, float) and isinstance(done, bool)
    states, actions, rewards, _, dones = agent.sample(32)
    assert states.shape == (32, 39) and states.dtype == th.float32
    assert actions.shape == (32, 1) and actions.dtype == th.int64
    assert rewards.shape == dones.shape == (32, 1)
    assert states.abs().sum() > 0  # real observations, not zeros


def test_same_network_as_multi_robot_policy(agent):
    model = _iqn_with_weights_of(agent.local)
    states = agent.sample(16)[0]
    th.manual_seed(5)
    quantiles, taus = agent.local(states)  # (16, 8, 9), (16, 8, 1)
    with th.no_grad():
        ours = model.quantile_net(states, taus.squeeze(-1))  # (16, 8, 9)
    np.testing.assert_allclose(quantiles.detach().numpy(), ours.numpy(), rtol=1e-5, atol=1e-6)


def test_same_loss_as_iqn_per_tau_max_target(agent):
    model = _iqn_with_weights_of(agent.local)  # online and target hold the same weights in both
    batch = agent.sample(32)
    states, actions, rewards, next_states, dones = batch
    th.manual_seed(11)
    loss = agent.loss(*batch).detach()
    th.manual_seed(11)  # the same fractions: the target's draw first, then the online network's
    target_taus, taus = th.rand(32, 8), th.rand(32, 8)
    with th.no_grad():
        next_quantiles = model.quantile_net(next_states, target_taus)  # (32, 8, 9)
        targets = rewards + agent.gamma * (1.0 - dones) * next_quantiles.max(dim=2).values  # (32, 8)
        current = model.quantile_net(states, taus).gather(2, actions.view(32, 1, 1).expand(32, 8, 1)).squeeze(-1)
    expected = quantile_huber_loss(current, targets, taus, kappa=1.0)
    assert float(loss) == pytest.approx(float(expected), rel=1e-5)
    assert float(loss) > 0


def test_update_moves_the_online_network_only(agent):
    before = [p.detach().clone() for p in agent.local.parameters()]
    target_before = [p.detach().clone() for p in agent.target.parameters()]
    loss = agent.train(32)
    assert np.isfinite(loss)
    assert any(not th.equal(a, b) for a, b in zip(before, agent.local.parameters(), strict=True))
    assert all(th.equal(a, b) for a, b in zip(target_before, agent.target.parameters(), strict=True))


def test_refuses_observations_of_another_size(reference):
    with pytest.raises(ValueError, match=r"\(n, 39\)"):
        reference.ReferenceAgent(np.zeros((4, 10)), np.zeros(4), np.zeros(4), np.zeros((4, 10)), np.zeros(4))
