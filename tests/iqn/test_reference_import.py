"""The reference code's pretrained IQN (``network_params.pth``) converted into an IQN zip gives its quantiles."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch as th
from torch import nn

from guider_envs import BatchedWorld, ScenarioConfig, resolve_world
from sb3_guider import IQN, MultiRobotVecEnv
from sb3_guider.cli import main
from sb3_guider.evaluation.methods import make_ada_iqn, make_art_iqn, make_iqn
from sb3_guider.iqn.reference import REFERENCE_KEY_MAP, convert_reference_iqn, load_reference_iqn

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO.parent / "shared" / "reference" / "lin_pretrained_iqn_seed9" / "network_params.pth"
#: The reference README's tolerance: max |Δq| ≈ 5e-4 at |q| ≈ 325 in float32 (the cosine frequencies π·i are
#: computed differently), i.e. a relative 1.5e-6 of the largest quantile; 1e-5 relative (with 1e-5 absolute for
#: small random networks) leaves room for other observations and fractions.
SHIPPED_MAX_ERROR = 5e-4
RELATIVE_ERROR = 1e-5


def _max_error(got: th.Tensor, expected: th.Tensor) -> tuple[float, float]:
    """(max |Δq|, the bound for these quantiles)"""
    return float((got - expected).abs().max()), RELATIVE_ERROR * (float(expected.abs().max()) + 1.0)


class ReferenceIQNPolicy(nn.Module):
    """reference_lin_stack.md §3.1 with the reference's layer names, its frequencies ``π·i`` computed in float64."""

    def __init__(self) -> None:
        super().__init__()
        self.self_encoder = nn.Sequential(nn.Linear(4, 32), nn.ReLU())
        self.static_encoder = nn.Sequential(nn.Linear(15, 120), nn.ReLU())
        self.dynamic_encoder = nn.Sequential(nn.Linear(20, 160), nn.ReLU())
        self.cos_embedding = nn.Linear(64, 312)
        self.hidden_layer = nn.Linear(312, 156)
        self.hidden_layer_2 = nn.Linear(156, 156)
        self.output_layer = nn.Linear(156, 9)
        self.pis = th.FloatTensor([np.pi * i for i in range(64)]).view(1, 1, 64)  # not a buffer: not in the state dict

    def forward(self, x: th.Tensor, taus: th.Tensor) -> th.Tensor:
        """:param x: ``(B, 39)``, :param taus: ``(B, n_tau)`` -> quantiles ``(B, n_tau, 9)``."""
        batch_size, n_tau = taus.shape
        features = th.cat(
            [self.self_encoder(x[:, :4]), self.static_encoder(x[:, 4:19]), self.dynamic_encoder(x[:, 19:])], dim=1
        )
        cos = th.cos(taus.unsqueeze(-1) * self.pis).view(batch_size * n_tau, 64)
        tau_features = th.relu(self.cos_embedding(cos)).view(batch_size, n_tau, 312)
        hidden = (features.unsqueeze(1) * tau_features).view(batch_size * n_tau, 312)
        hidden = th.relu(self.hidden_layer_2(th.relu(self.hidden_layer(hidden))))
        return self.output_layer(hidden).view(batch_size, n_tau, 9)


@pytest.fixture(scope="module")
def observations() -> th.Tensor:
    """Real Maritime observations of 2 x 7 robots after 12 random decisions (some near obstacles and each other)."""
    scenario, physics, rewards = resolve_world("maritime", ScenarioConfig(n_robots=7, n_obstacles=6, n_vortices=6))
    world = BatchedWorld(2, scenario, physics, rewards, seed=4)
    world.reset()
    rng = np.random.default_rng(0)
    for _ in range(12):
        world.step(rng.integers(9, size=(2, 7)))
    return th.as_tensor(world.observe().reshape(-1, 39))


@pytest.fixture(scope="module")
def env() -> MultiRobotVecEnv:
    return MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=1), n_slots=3, seed=0)


@pytest.fixture(scope="module")
def random_reference(tmp_path_factory) -> tuple[ReferenceIQNPolicy, Path]:
    th.manual_seed(3)
    network = ReferenceIQNPolicy()
    path = tmp_path_factory.mktemp("reference") / "network_params.pth"
    th.save(network.state_dict(), path)
    return network, path


def _fractions(batch_size: int) -> list[th.Tensor]:
    grid = (th.arange(32, dtype=th.float32) + 0.5) / 32
    return [
        grid.expand(batch_size, 32),  # the midpoint grid of deterministic acting
        0.25 * grid.expand(batch_size, 32),  # CVaR_0.25
        th.rand(batch_size, 8, generator=th.Generator().manual_seed(1)),  # training draws
        th.tensor([[0.0, 1.0]]).expand(batch_size, 2),  # the ends
    ]


def test_key_map_covers_the_reference_network():
    names = {name.rsplit(".", 1)[0] for name in ReferenceIQNPolicy().state_dict()}
    assert names == set(REFERENCE_KEY_MAP)


def test_converted_model_gives_the_reference_quantiles(random_reference, env, observations):
    network, path = random_reference
    model = load_reference_iqn(path, env)
    for taus in _fractions(len(observations)):
        with th.no_grad():
            expected = network(observations, taus)
            for net in (model.quantile_net, model.quantile_net_target):
                error, bound = _max_error(net(observations, taus), expected)
                assert error <= bound
    assert model.reference_source["file"] == "network_params.pth"


def test_converted_model_equals_the_replica_with_the_same_frequencies(random_reference, env, observations):
    # the benchmarks' replica computes π·i as this package does: the same numbers up to float32 rounding
    network, path = random_reference
    model = load_reference_iqn(path, env)
    same = ReferenceIQNPolicy()
    same.load_state_dict(network.state_dict())
    same.pis = math.pi * th.arange(64, dtype=th.float32).view(1, 1, 64)
    taus = _fractions(len(observations))[0]
    with th.no_grad():
        np.testing.assert_allclose(
            model.quantile_net(observations, taus).numpy(), same(observations, taus).numpy(), rtol=1e-5, atol=1e-5
        )


def test_zip_round_trips_and_plays_as_the_evaluation_methods(random_reference, env, observations, tmp_path):
    _, path = random_reference
    out = convert_reference_iqn(path, tmp_path / "ref_iqn")  # ".zip" appended
    assert out == tmp_path / "ref_iqn.zip" and out.is_file()
    model = load_reference_iqn(path, env)
    loaded = IQN.load(out, device="cpu")
    obs = observations.numpy()
    expected, _ = model.predict(obs, deterministic=True)
    actions, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(actions, expected)
    assert loaded.reference_source == model.reference_source
    for factory in (make_iqn, make_ada_iqn, make_art_iqn):
        method = factory(str(out))
        method.reset(np.ones(len(obs), dtype=bool))
        acted, _ = method.predict(obs)
        assert acted.shape == (len(obs),) and ((acted >= 0) & (acted < 9)).all()
    np.testing.assert_array_equal(make_iqn(str(out)).predict(obs)[0], expected)


@pytest.mark.skipif(not SHIPPED.is_file(), reason=f"the shipped reference network is not at {SHIPPED}")
def test_shipped_network_converts(tmp_path, env, observations):
    out = convert_reference_iqn(SHIPPED, tmp_path / "seed9.zip")
    loaded = IQN.load(out, device="cpu")
    reference = ReferenceIQNPolicy()
    reference.load_state_dict(th.load(SHIPPED, map_location="cpu", weights_only=True), strict=True)
    assert sum(p.numel() for p in loaded.quantile_net.parameters()) == 100_453
    for taus in _fractions(len(observations)):
        with th.no_grad():
            expected = reference(observations, taus)
            error, _ = _max_error(loaded.quantile_net(observations, taus), expected)
        assert error <= SHIPPED_MAX_ERROR, (error, float(expected.abs().max()))
    obs = observations.numpy()
    direct = load_reference_iqn(SHIPPED, env)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], direct.predict(obs, deterministic=True)[0])


def test_wrong_files_give_a_clear_error(random_reference, tmp_path, env):
    network, path = random_reference
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(ValueError, match=r"truncated\.pth: not a readable torch file \(truncated, damaged"):
        load_reference_iqn(truncated, env)
    text = tmp_path / "notes.pth"
    text.write_text("not a network")
    with pytest.raises(ValueError, match=r"notes\.pth: not a readable torch file"):
        load_reference_iqn(text, env)
    with pytest.raises(ValueError, match=r"absent\.pth: no such file"):
        load_reference_iqn(tmp_path / "absent.pth", env)

    state = network.state_dict()
    renamed = {("hidden.weight" if k == "hidden_layer.weight" else k): v for k, v in state.items()}
    other = tmp_path / "other.pth"
    th.save(renamed, other)
    with pytest.raises(
        ValueError, match=r"other\.pth: .*missing keys \['hidden_layer\.weight'\].*unexpected keys \['hidden\.weight'\]"
    ):
        load_reference_iqn(other, env)
    resized = dict(state, **{"output_layer.weight": th.zeros(5, 156), "output_layer.bias": th.zeros(5)})
    small = tmp_path / "small.pth"
    th.save(resized, small)
    with pytest.raises(ValueError, match=r"small\.pth: shapes differ.*head\.4\.weight \(5, 156\) vs \(9, 156\)"):
        load_reference_iqn(small, env)
    pickled = tmp_path / "module.pth"
    th.save(network, pickled)  # a whole module: weights_only refuses to unpickle it
    with pytest.raises(ValueError, match=r"module\.pth: holds objects .*weights_only=True.*ReferenceIQNPolicy"):
        load_reference_iqn(pickled, env)
    with pytest.raises(ValueError, match="architecture is fixed"):
        load_reference_iqn(path, env, policy_kwargs={"net_arch": [64]})


def test_cli_import_reference(random_reference, tmp_path, capsys):
    _, path = random_reference
    out = tmp_path / "cli" / "ref_iqn.zip"
    assert main(["import-reference", str(path), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["out"] == str(out) and summary["parameters"] == 100_453 and out.is_file()
    IQN.load(out, device="cpu")
    assert main(["import-reference", str(path), "--out", str(out)]) == 2  # exists
    assert "exists (--force overwrites it)" in capsys.readouterr().err
    assert main(["import-reference", str(path), "--out", str(out), "--force"]) == 0
    capsys.readouterr()
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"\x00" * 64)
    assert main(["import-reference", str(bad), "--out", str(tmp_path / "x.zip")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("guider import-reference: error:") and "bad.pth" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x.zip").exists()
    assert main(["import-reference", str(tmp_path / "none.pth"), "--out", str(tmp_path / "y.zip")]) == 2
    assert "none.pth: no such file" in capsys.readouterr().err
