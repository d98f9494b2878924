import numpy as np
import pytest
import torch as th

from sb3_guider.guidance import (
    BRANCH_COARSE,
    BRANCH_FINE,
    BRANCH_NONE,
    COARSE_GROUPS,
    NumpyPGM,
    PGMConfig,
    PolicyGuidanceModel,
    TrainConfig,
    coarse_broadcast,
    dual_confidence_gate,
    plot_reliability,
    time_inference,
    train_pgm,
    validate_pgm,
)

SMALL = PGMConfig(d_model=32, n_heads=2, d_ff=64)


def test_gate_branches_and_broadcast():
    p_fine = th.tensor(
        [
            [0.9, 0.1, 0, 0, 0, 0, 0, 0, 0],  # fine accepted
            [0.3, 0.1, 0.0, 0.3, 0.0, 0.0, 0.2, 0.1, 0.0],  # fine rejected, coarse (Right 0.8) accepted
            [0.2, 0.2, 0.1, 0.1, 0.1, 0.1, 0.1, 0.05, 0.05],  # nothing accepted
        ]
    )
    p_coarse = th.tensor([[0.1, 0.8, 0.1], [0.8, 0.2, 0.0], [0.4, 0.35, 0.25]])
    prior, branch = dual_confidence_gate(p_fine, p_coarse, tau_fine=0.9, tau_coarse=0.8)  # >= on both thresholds
    assert branch.tolist() == [BRANCH_FINE, BRANCH_COARSE, BRANCH_NONE]
    assert th.equal(prior[0], p_fine[0])
    expected = th.zeros(9)
    for c, group in enumerate(COARSE_GROUPS):
        expected[list(group)] = p_coarse[1, c] / len(group)
    assert th.allclose(prior[1], expected)
    assert th.allclose(prior[1, [0, 3, 6]], th.full((3,), 0.8 / 3))
    assert prior[1].sum().item() == pytest.approx(1.0)
    assert th.equal(prior[2], th.zeros(9))
    # Eq. 3 alone, and numpy input
    assert th.allclose(coarse_broadcast(p_coarse)[:, [2, 5, 8]].sum(-1), p_coarse[:, 2])
    _, branch = dual_confidence_gate(p_fine.numpy(), p_coarse.numpy(), 0.95, 0.95)
    assert branch.tolist() == [BRANCH_NONE] * 3


def _rule(n, seed):
    """Synthetic teacher: turn towards the goal side unless an obstacle sits on that side; throttle by distance."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, 39), dtype=np.float32)
    obs[:, 0:2] = rng.uniform(-30, 30, (n, 2))
    obs[:, 2:4] = rng.uniform(0, 2, (n, 2))
    has_obstacle = rng.random(n) < 0.5
    obs[has_obstacle, 4:7] = np.c_[
        rng.uniform(2, 8, has_obstacle.sum()), rng.uniform(-5, 5, has_obstacle.sum()), np.ones(has_obstacle.sum())
    ]
    lateral = np.where(obs[:, 1] > 0, 2, 0)
    lateral = np.where(has_obstacle & (np.sign(obs[:, 5]) == np.sign(obs[:, 1])), 2 - lateral, lateral)
    throttle = np.where(np.hypot(obs[:, 0], obs[:, 1]) > 20, 2, 1)
    return obs, 3 * throttle + lateral


def test_learns_a_synthetic_rule(tmp_path):
    obs, actions = _rule(3000, 0)
    result = train_pgm(obs, actions, np.ones(len(actions)), config=SMALL, train=TrainConfig(epochs=12, batch_size=128))
    assert result.losses[-1] < result.losses[0] / 4
    test_obs, test_actions = _rule(1000, 1)
    report = validate_pgm(result.model, test_obs, test_actions, tau_fine=0.0, tau_coarse=0.0)
    assert report["fine_coverage"] == 1.0 and report["rejection_rate"] == 0.0
    assert report["overall_fine_accuracy"] > 0.9
    assert report["overall_coarse_accuracy"] > 0.93
    gated = validate_pgm(result.model, test_obs, test_actions, tau_fine=0.9, tau_coarse=0.9)
    covered = gated["fine_coverage"] + gated["coarse_coverage"] + gated["rejection_rate"]
    assert covered == pytest.approx(1.0)
    assert gated["fine_accuracy"] >= report["overall_fine_accuracy"]
    assert sum(gated["reliability_fine"]["counts"]) == 1000
    assert plot_reliability(gated, tmp_path / "rel.png").stat().st_size > 0


def test_confidence_weighting_ignores_unconfident_labels():
    obs, actions = _rule(1500, 2)
    noisy = actions.copy()
    rng = np.random.default_rng(0)
    flip = rng.random(len(actions)) < 0.4
    noisy[flip] = rng.integers(0, 9, flip.sum())
    conf = np.where(flip, 0.0, 1.0)  # the teacher knows which labels are guesses
    config = PGMConfig(d_model=32, n_heads=2, d_ff=64, min_weight=0.0)
    model = train_pgm(obs, noisy, conf, config=config, train=TrainConfig(epochs=10, batch_size=128)).model
    test_obs, test_actions = _rule(800, 3)
    assert validate_pgm(model, test_obs, test_actions, 0.0, 0.0)["overall_fine_accuracy"] > 0.85


def test_save_load_equal(tmp_path):
    th.manual_seed(0)
    model = PolicyGuidanceModel(PGMConfig(d_model=32, n_heads=2, d_ff=64, tau_fine=0.7, n_layers=3)).eval()
    path = model.save(tmp_path / "pgm.pt")
    loaded = PolicyGuidanceModel.load(path)
    assert loaded.config == model.config
    obs = th.randn(16, 39)
    obs[:, 30:] = 0.0  # padded robot slots
    for a, b in zip(model.probabilities(obs), loaded.probabilities(obs), strict=True):
        assert th.equal(a, b)
    assert th.equal(model.guidance(obs)[0], loaded.guidance(obs)[0])
    th.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a PGM"):
        PolicyGuidanceModel.load(tmp_path / "other.pt")


def test_padding_is_masked():
    th.manual_seed(0)
    model = PolicyGuidanceModel(SMALL).eval()
    obs = th.zeros(2, 39)
    obs[:, 0:4] = th.tensor([10.0, 3.0, 1.0, 0.0])
    obs[:, 4:7] = th.tensor([4.0, 1.0, 1.0])
    obs[1, 10:12] = 1e-4  # obstacle slot 2: x, y below the padding threshold, so it is padding
    obs[1, 12] = 5.0  # and its radius must not matter
    fine, coarse = model.probabilities(obs)
    assert th.allclose(fine[0], fine[1], atol=1e-6) and th.allclose(coarse[0], coarse[1], atol=1e-6)
    assert th.isfinite(fine).all()


def test_numpy_path_matches_torch():
    th.manual_seed(1)
    model = PolicyGuidanceModel(PGMConfig(d_model=32, n_heads=4, d_ff=48, n_layers=3)).eval()
    rng = np.random.default_rng(0)
    obs = rng.normal(scale=5.0, size=(20, 39)).astype(np.float32)
    obs[:10, 25:] = 0.0  # some padded slots
    fast = NumpyPGM(model)
    for a, b in zip(model.probabilities(obs), fast.probabilities(obs), strict=True):
        np.testing.assert_allclose(a.numpy(), b, atol=1e-5)
    p_t, br_t = model.guidance(obs, 0.2, 0.5)
    p_n, br_n = fast.guidance(obs, 0.2, 0.5)
    np.testing.assert_allclose(p_t.numpy(), p_n, atol=1e-5)
    assert (br_t.numpy() == br_n).all()
    times = time_inference(fast, (1, 12), repeats=5)
    assert set(times) == {1, 12} and all(t > 0 for t in times.values())


@pytest.mark.parametrize("content", [b"hello\n", b"", b"PK\x03\x04garbage", b"\x80\x02garbage"])
def test_a_file_that_is_not_a_pgm_is_named(tmp_path, content):
    path = tmp_path / "labels.txt"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=r"labels\.txt is not a PGM file"):
        PolicyGuidanceModel.load(path)
    with pytest.raises(FileNotFoundError, match=r"nope\.pt: no such PGM file"):
        PolicyGuidanceModel.load(tmp_path / "nope.pt")
