import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib.common.utils import quantile_huber_loss as contrib_quantile_huber_loss

from sb3_guider.iqn import IQNPolicy
from sb3_guider.iqn.utils import quantile_huber_loss


def test_hand_computed_values():
    # algorithms.md §1: δ = [-2, 0.5], τ = 0.25 -> 0.75 * 1.5 = 1.125 and 0.25 * 0.125 = 0.03125
    current = th.zeros(1, 1)
    target = th.tensor([[-2.0, 0.5]])
    taus = th.tensor([[0.25]])
    # Sum over the (single) prediction, mean over the two targets
    assert quantile_huber_loss(current, target, taus).item() == pytest.approx((1.125 + 0.03125) / 2)
    # Two predictions: summed (not averaged) over the online fractions
    current2 = th.zeros(1, 2)
    taus2 = th.tensor([[0.25, 0.75]])
    # τ = 0.75: 0.25 * 1.5 = 0.375 and 0.75 * 0.125 = 0.09375
    expected = (1.125 + 0.03125) / 2 + (0.375 + 0.09375) / 2
    assert quantile_huber_loss(current2, target, taus2).item() == pytest.approx(expected)


def test_kappa_and_per_sample_reduction():
    current = th.zeros(2, 1)
    target = th.tensor([[-2.0], [3.0]])
    taus = th.tensor([[0.25], [0.25]])
    # κ = 2: δ = -2 is quadratic: 0.75 * 0.5 * 4 / 2 = 0.75; δ = 3 is linear: 0.25 * 2 * (3 - 1) / 2 = 0.5
    per_sample = quantile_huber_loss(current, target, taus, kappa=2.0, reduction="none")
    assert per_sample.tolist() == pytest.approx([0.75, 0.5])
    assert quantile_huber_loss(current, target, taus, kappa=2.0).item() == pytest.approx(0.625)


def test_matches_sb3_contrib_with_explicit_fractions():
    th.manual_seed(0)
    current = th.randn(5, 8)
    target = th.randn(5, 8) * 2
    taus = th.rand(5, 8)
    ours = quantile_huber_loss(current, target, taus)
    contrib = contrib_quantile_huber_loss(current, target, cum_prob=taus.unsqueeze(-1), sum_over_quantiles=True)
    assert ours.item() == pytest.approx(contrib.item(), rel=1e-6)


def test_gradient_flows_to_predictions_only():
    current = th.zeros(1, 1, requires_grad=True)
    target = th.tensor([[1.0]], requires_grad=True)
    quantile_huber_loss(current, target.detach(), th.tensor([[0.3]])).backward()
    # δ = 1 > 0, weight τ = 0.3, dH/dθ = -δ = -1
    assert current.grad.item() == pytest.approx(-0.3)


@pytest.mark.parametrize(
    ("kwargs", "match"), [({"kappa": 0.0}, "kappa"), ({"reduction": "sum"}, "reduction"), ({"taus": th.rand(1, 3)}, "shape")]
)
def test_bad_input(kwargs, match):
    args = {"current_quantiles": th.zeros(1, 2), "target_quantiles": th.zeros(1, 2), "taus": th.rand(1, 2)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        quantile_huber_loss(**args)


def test_network_and_loss_recover_quantiles_of_a_bimodal_reward():
    # algorithms.md §1 learning sanity: one state, one action, γ = 0, rewards from a fixed bimodal sample
    th.manual_seed(0)
    rewards = th.cat([th.randn(300) * 0.1 - 1.0, th.randn(700) * 0.1 + 2.0])
    policy = IQNPolicy(
        spaces.Box(-1, 1, (1,), dtype=np.float32), spaces.Discrete(1), lambda _: 2e-2, net_arch=[32], torso_arch=[32]
    )
    obs = th.ones(64, 1)
    for _ in range(500):
        taus = th.rand(64, 8)
        current = policy.quantile_net(obs, taus).squeeze(-1)  # (batch_size, n_tau)
        target = rewards[th.randint(len(rewards), (64, 8))]  # (batch_size, n_target_tau)
        loss = quantile_huber_loss(current, target, taus, kappa=0.05)
        policy.optimizer.zero_grad()
        loss.backward()
        policy.optimizer.step()
    with th.no_grad():
        estimate = policy.quantile_net(th.ones(1, 1), th.tensor([[0.1, 0.5, 0.9]]))[0, :, 0]
    empirical = th.quantile(rewards, th.tensor([0.1, 0.5, 0.9]))
    assert th.allclose(estimate, empirical, atol=0.2), (estimate, empirical)
