import numpy as np
import pytest
import torch as th

from sb3_guider.ieqn import expectile_loss, pinball_loss


def sample_expectile(samples: np.ndarray, tau: float) -> float:
    """Bisection on the first-order condition τ Σ (z − e)⁺ = (1 − τ) Σ (e − z)⁺ (decreasing in e)."""
    low, high = float(samples.min()), float(samples.max())
    for _ in range(200):
        mid = 0.5 * (low + high)
        gap = tau * np.maximum(samples - mid, 0).sum() - (1 - tau) * np.maximum(mid - samples, 0).sum()
        low, high = (mid, high) if gap > 0 else (low, mid)
    return 0.5 * (low + high)


def minimise(loss_fn, samples: np.ndarray, tau: float, steps: int, lr: float, decay: bool) -> float:
    """Gradient descent on one free scalar against fixed target samples."""
    targets = th.as_tensor(samples, dtype=th.float64).unsqueeze(0)  # (1, n)
    taus = th.full((1, 1), tau, dtype=th.float64)
    value = th.zeros(1, 1, dtype=th.float64, requires_grad=True)
    for step in range(steps):
        loss = loss_fn(value, targets, taus)
        (grad,) = th.autograd.grad(loss, value)
        step_size = lr * (1 - step / steps) if decay else lr
        with th.no_grad():
            value -= step_size * grad
    return float(value.item())


def test_hand_computed_values():
    predictions = th.zeros(1, 1)
    targets = th.tensor([[2.0, -1.0]])
    taus = th.tensor([[0.25]])
    # u = (2, -1): weights (0.25, 0.75); mean over the two targets
    assert expectile_loss(predictions, targets, taus).item() == pytest.approx((0.25 * 4 + 0.75 * 1) / 2)
    assert pinball_loss(predictions, targets, taus).item() == pytest.approx((0.25 * 2 + 0.75 * 1) / 2)


def test_sum_over_predictions_mean_over_targets_and_batch():
    gen = th.Generator().manual_seed(0)
    predictions = th.randn(5, 3, generator=gen)
    targets = th.randn(5, 4, generator=gen)
    taus = th.rand(5, 3, generator=gen)
    for loss_fn, power in ((expectile_loss, 2), (pinball_loss, 1)):
        per_sample = loss_fn(predictions, targets, taus, reduction="none")
        assert per_sample.shape == (5,)
        expected = th.zeros(5)
        for b in range(5):
            for i in range(3):
                for j in range(4):
                    u = targets[b, j] - predictions[b, i]
                    expected[b] += abs(taus[b, i] - float(u < 0)) * abs(u) ** power / 4
        assert th.allclose(per_sample, expected, atol=1e-6)
        assert loss_fn(predictions, targets, taus).item() == pytest.approx(expected.mean().item(), abs=1e-6)


@pytest.mark.parametrize("tau", [0.5, 0.9])
def test_expectile_loss_minimiser_is_the_sample_expectile(tau):
    samples = np.random.default_rng(0).gamma(2.0, 1.0, size=200)  # skewed: mean and median differ
    found = minimise(expectile_loss, samples, tau, steps=600, lr=0.4, decay=False)
    assert found == pytest.approx(sample_expectile(samples, tau), abs=1e-6)
    if tau == 0.5:
        assert found == pytest.approx(samples.mean(), abs=1e-6)


@pytest.mark.parametrize("tau", [0.1, 0.25, 0.9])
def test_pinball_loss_minimiser_is_the_empirical_quantile(tau):
    samples = np.random.default_rng(1).normal(size=101)
    quantile = np.quantile(samples, tau, method="inverted_cdf")  # the unique minimiser (τ·101 is not an integer)
    found = minimise(pinball_loss, samples, tau, steps=4000, lr=0.05, decay=True)
    gaps = np.abs(np.sort(samples) - quantile)
    nearest_other = np.partition(gaps, 1)[1]  # distance to the closest other sample
    assert abs(found - quantile) < min(1e-2, nearest_other / 2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"reduction": "sum"}, "reduction"),
        ({"taus": th.rand(2, 4)}, "taus"),
        ({"targets": th.rand(3, 4)}, "batch sizes"),
        ({"predictions": th.rand(2, 3, 1), "taus": th.rand(2, 3, 1)}, "shape"),
    ],
)
@pytest.mark.parametrize("loss_fn", [expectile_loss, pinball_loss])
def test_bad_input(loss_fn, kwargs, match):
    args = {"predictions": th.rand(2, 3), "targets": th.rand(2, 4), "taus": th.rand(2, 3)} | kwargs
    with pytest.raises(ValueError, match=match):
        loss_fn(**args)
