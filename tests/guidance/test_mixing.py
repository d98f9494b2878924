import numpy as np
import pytest
import torch as th

from sb3_guider.guidance.mixing import UncertaintyTrigger, linear_lambda, mix_q


def test_rolling_percentile_matches_numpy():
    rng = np.random.default_rng(0)
    trigger = UncertaintyTrigger(n_slots=2, window=100, percentile=90.0, min_history=10)
    history = [[], []]
    for _ in range(250):
        u = rng.exponential(size=2)
        fire = trigger.update(u)
        for s in range(2):
            past = history[s][-100:]
            expected = len(past) >= 10 and u[s] > np.percentile(past, 90)
            assert fire[s] == expected
            history[s].append(u[s])
    assert np.allclose(trigger.thresholds(), [np.percentile(h[-100:], 90) for h in history])


@pytest.mark.parametrize("percentile", [0.0, 80.0, 85.0, 90.0, 95.0, 100.0])
def test_vectorised_thresholds_equal_nanpercentile_on_partly_filled_windows(percentile):
    rng = np.random.default_rng(int(percentile))
    trigger = UncertaintyTrigger(n_slots=21, window=100, percentile=percentile, min_history=10)
    for _ in range(250):  # slots fill at different rates, windows wrap around
        slots = rng.choice(21, size=rng.integers(1, 22), replace=False)
        trigger.update(rng.random(len(slots)), slots)
        filled = np.minimum(trigger.counts, 100)
        expected = np.full(21, np.inf)
        ready = filled >= 10
        if ready.any():
            expected[ready] = np.nanpercentile(trigger.values[ready], percentile, axis=1)
        np.testing.assert_allclose(trigger.thresholds(), expected)


def test_trigger_only_above_threshold_and_per_slot():
    trigger = UncertaintyTrigger(n_slots=3, window=5, percentile=90.0, min_history=5)
    for _ in range(5):
        assert not trigger.update(np.ones(3)).any()  # warming up
    assert not trigger.update(np.ones(3)).any()  # equal to the threshold is not "exceeds"
    assert trigger.update(np.array([1.5, 1.0, 0.5])).tolist() == [True, False, False]
    # only some slots report (inactive robots): the others keep their windows
    assert trigger.update(np.array([9.0]), slots=[2]).tolist() == [True]
    assert trigger.counts.tolist() == [7, 7, 8]
    trigger.reset([0])
    assert np.isinf(trigger.thresholds()[0]) and np.isfinite(trigger.thresholds()[1])
    with pytest.raises(ValueError, match="slots"):
        trigger.update(np.ones(2))


def test_lambda_schedule():
    lam = linear_lambda(1.0, 0.1)
    assert lam(1.0) == 1.0 and lam(0.0) == pytest.approx(0.1) and lam(0.5) == pytest.approx(0.55)
    early = linear_lambda(1.0, 0.1, end_fraction=0.5)
    assert early(0.5) == pytest.approx(0.1) and early(0.2) == pytest.approx(0.1) and early(0.75) == pytest.approx(0.55)


def test_sign_safe_keeps_prior_ordering_for_negative_q_literal_inverts_it():
    prior = th.full((1, 9), 0.05)
    prior[0, 4] = 0.6
    for offset in (-50.0, -5.0):
        q = offset + th.linspace(0.0, -0.8, 9)[None]  # all negative, action 0 best by a little
        literal = mix_q(q, prior, 1.0, mode="literal")
        safe = mix_q(q, prior, 1.0)
        assert safe.argmax().item() == 4  # the recommended action wins
        assert literal.argmin().item() == 4  # the literal form makes it the worst
    # equal negative Q: the literal form prefers the least-recommended action
    q = th.full((1, 9), -3.0)
    prior = th.tensor([[0.3, 0.2, 0.1, 0.1, 0.1, 0.1, 0.05, 0.03, 0.02]])
    assert mix_q(q, prior, 0.5, mode="literal").argmax().item() == 8
    # for positive Q both forms agree with the prior's ordering
    q = th.full((1, 9), 3.0) + th.linspace(0.0, 0.01, 9)[None]
    assert mix_q(q, prior, 1.0, mode="literal").argmax().item() == 0


def test_sign_safe_is_shift_equivariant_and_unguided_rows_untouched():
    rng = np.random.default_rng(1)
    q = th.as_tensor(rng.normal(size=(4, 9)), dtype=th.float32)
    prior = th.as_tensor(rng.dirichlet(np.ones(9), size=4), dtype=th.float32)
    prior[3] = 0.0  # gate rejected
    lam = th.tensor([1.0, 0.5, 0.0, 1.0])  # slot 2: trigger did not fire
    out = mix_q(q, prior, lam)
    assert th.allclose(mix_q(q - 100.0, prior, lam), out - 100.0, atol=1e-4)
    assert th.equal(out[2], q[2]) and th.equal(out[3], q[3])
    assert th.allclose(out[0], (q[0] - q[0].min()) * prior[0] + q[0].min())
    assert th.allclose(mix_q(q, prior, lam, mode="literal")[1], q[1] * (0.5 + 0.5 * prior[1]))
    with pytest.raises(ValueError, match="mode"):
        mix_q(q, prior, 1.0, mode="other")
