"""The guided policies: the PGM saved with the policy, and the guided zips of older versions, which still load.

``tests/fixtures/old_guided_{iqn,ieqn}.zip`` were saved at commit 259749f, when the PGM lived inside ``IQNPolicy``:
their ``policy_class`` is the plain ``MlpPolicy`` (pickled by reference), their ``policy_kwargs`` hold
``pgm_config`` and their state dicts ``pgm.*``. ``old_guided_expected.npz`` holds what those models did then on 16
observations: the deterministic actions and values at CVaR 1 and 0.5, and the PGM's fine and coarse logits.
``tests/fixtures/make_old_guided_zips.py`` wrote the three files (it needs the code of that commit).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.save_util import load_from_zip_file

from guider_envs import ScenarioConfig
from sb3_guider import IEQN, IQN, MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.guidance import (
    GUIDED_POLICIES,
    GuidedIQNPolicy,
    PGMConfig,
    PGMGuidance,
    PolicyGuidanceModel,
    guide_policy,
    guided_policy_class,
    load_model,
)
from sb3_guider.guidance.policies import GuidedIEQNPolicy, GuidedIQNMultiRobotPolicy
from sb3_guider.ieqn.policies import IEQNPolicy
from sb3_guider.iqn.policies import IQNPolicy, register_argument_owner

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
ALGORITHMS = {"iqn": IQN, "ieqn": IEQN}
GUIDED = {"iqn": GuidedIQNPolicy, "ieqn": GuidedIEQNPolicy}


def small_pgm() -> PolicyGuidanceModel:
    return PolicyGuidanceModel(PGMConfig(d_model=4, n_heads=1, d_ff=4, safety_head=True))


def acting(model, obs: np.ndarray) -> dict[str, np.ndarray]:
    """The deterministic actions and values at CVaR 1 and 0.5, and the PGM's logits (the fixture's keys)."""
    out = {}
    with th.no_grad():
        for alpha in (1.0, 0.5):
            model.policy.set_alpha(alpha)
            out[f"actions_alpha{alpha}"] = model.predict(obs, deterministic=True)[0]
            obs_tensor, _ = model.policy.obs_to_tensor(obs)
            out[f"q_alpha{alpha}"] = model.policy.q_values(obs_tensor, deterministic=True).numpy()
        model.policy.set_alpha(1.0)
        out["pgm_logits"] = th.cat(model.policy.pgm(th.as_tensor(obs)), dim=-1).numpy()
    return out


@pytest.mark.parametrize("name", ["iqn", "ieqn"])
def test_the_fixture_is_a_zip_of_the_old_format(name):
    data, params, _ = load_from_zip_file(FIXTURES / f"old_guided_{name}.zip", device="cpu")
    assert data["policy_class"] in (IQNPolicy, IEQNPolicy) and not issubclass(data["policy_class"], GuidedIQNPolicy)
    assert data["policy_kwargs"]["pgm_config"]["d_model"] == 4
    assert any(key.startswith("pgm.") for key in params["policy"])


@pytest.mark.parametrize("name", ["iqn", "ieqn"])
@pytest.mark.parametrize("loader", ["algorithm.load", "load_model"])
def test_an_old_guided_zip_loads_and_acts_as_it_did(name, loader):
    algorithm = ALGORITHMS[name]
    path = FIXTURES / f"old_guided_{name}.zip"
    model = algorithm.load(path, device="cpu") if loader == "algorithm.load" else load_model(algorithm, path, device="cpu")
    assert type(model.policy) is GUIDED[name]
    assert isinstance(model.policy.pgm, PolicyGuidanceModel) and not model.policy.pgm.training
    assert not any(p.requires_grad for p in model.policy.pgm.parameters())
    expected = np.load(FIXTURES / "old_guided_expected.npz")
    for key, value in acting(model, expected["obs"]).items():
        if key.startswith("actions"):
            np.testing.assert_array_equal(value, expected[f"{name}_{key}"], err_msg=key)
            assert len(set(value.tolist())) > 1  # the fixture's actions differ between observations
        else:
            np.testing.assert_allclose(value, expected[f"{name}_{key}"], rtol=1e-6, atol=1e-6, err_msg=key)
    # load_model names the guided class in the model: saved again, the zip is of this version
    assert (model.policy_class is GUIDED[name]) == (loader == "load_model")


def test_load_model_rewrites_an_old_zip_in_the_new_format(tmp_path):
    model = load_model(IQN, FIXTURES / "old_guided_iqn.zip", device="cpu")
    model.save(tmp_path / "new.zip")
    data, params, _ = load_from_zip_file(tmp_path / "new.zip", device="cpu")
    assert data["policy_class"] is GuidedIQNPolicy and data["policy_kwargs"]["pgm_config"] == model.policy.pgm_config
    assert {k: v for k, v in params["policy"].items() if k.startswith("pgm.")}.keys() == {
        f"pgm.{k}" for k in model.policy.pgm.state_dict()
    }
    expected = np.load(FIXTURES / "old_guided_expected.npz")
    again = acting(IQN.load(tmp_path / "new.zip", device="cpu"), expected["obs"])
    np.testing.assert_array_equal(again["actions_alpha0.5"], expected["iqn_actions_alpha0.5"])


def test_an_old_guided_run_resumes_with_its_pgm():
    model = IQN.load(FIXTURES / "old_guided_iqn.zip", device="cpu")
    pgm = model.policy.pgm
    model.set_env(MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2), n_worlds=1, seed=0))
    guidance = PGMGuidance()  # no PGM given: the one stored in the model
    model.learn(8, callback=guidance, reset_num_timesteps=False)
    assert guidance.pgm is pgm and model.policy_class is GuidedIQNPolicy


def test_without_the_guidance_package_an_old_zip_fails_with_what_to_do():
    """iqn imports nothing of guidance; loading an old guided zip then names the import and the loader to use"""
    child = f"""
import sys
from sb3_guider import IEQN, IQN
assert not any(m.startswith("sb3_guider.guidance") for m in sys.modules), "iqn or ieqn imported sb3_guider.guidance"
try:
    IQN.load({str(FIXTURES / "old_guided_iqn.zip")!r}, device="cpu")
except TypeError as error:
    print(error)
else:
    raise SystemExit("loaded without the guided policies")
"""
    result = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "IQNPolicy does not take 'pgm_config'" in result.stdout
    assert "import sb3_guider.guidance" in result.stdout and "sb3_guider.guidance.load_model(IQN, path)" in result.stdout


@pytest.mark.parametrize(("algorithm", "policy"), [(IQN, "MultiRobotPolicy"), (IEQN, "MlpPolicy")])
def test_a_new_guided_model_names_the_guided_class_and_keeps_its_pgm(tmp_path, algorithm, policy):
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=1, seed=0)
    model = algorithm(policy, venv, replay_buffer_class=MultiRobotReplayBuffer, learning_starts=0, seed=0)
    unguided = type(model.policy)
    pgm = small_pgm()
    model.learn(9, callback=PGMGuidance(pgm))
    assert type(model.policy) is GUIDED_POLICIES[unguided] and model.policy_class is type(model.policy)
    assert model.policy.pgm is pgm and model.policy_kwargs["pgm_config"] == model.policy.pgm_config
    model.save(tmp_path / "m.zip")
    data, _, _ = load_from_zip_file(tmp_path / "m.zip", device="cpu")
    assert data["policy_class"] is GUIDED_POLICIES[unguided]
    loaded = algorithm.load(tmp_path / "m.zip", device="cpu")
    assert type(loaded.policy) is GUIDED_POLICIES[unguided]
    for key, value in pgm.state_dict().items():
        assert th.equal(loaded.policy.pgm.state_dict()[key], value), key
    obs = venv.reset()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


def test_guiding_a_policy_changes_its_class_in_place_and_nothing_else():
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=1, seed=0)
    model = IQN("MultiRobotPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, seed=0)
    policy, obs = model.policy, venv.reset()
    before = model.predict(obs, deterministic=True)[0]
    parameters, optimizer = {id(p) for p in policy.parameters()}, policy.optimizer
    pgm, rng = small_pgm(), th.random.get_rng_state()
    guided = guide_policy(policy, pgm)
    assert guided is policy and type(guided) is GuidedIQNMultiRobotPolicy and guided.pgm is pgm
    assert th.equal(th.random.get_rng_state(), rng)  # no random number drawn: training goes on as it would
    assert {id(p) for p in guided.parameters()} == parameters | {id(p) for p in pgm.parameters()}
    assert guided.optimizer is optimizer and model.policy is guided
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], before)  # the PGM does not act by itself
    other = small_pgm()
    assert guide_policy(guided, other) is guided and guided.pgm is other  # a guided policy gets the new PGM


def test_guided_policy_classes():
    assert guided_policy_class(IQNPolicy) is GuidedIQNPolicy and guided_policy_class(GuidedIEQNPolicy) is GuidedIEQNPolicy
    assert all(issubclass(guided, unguided) for unguided, guided in GUIDED_POLICIES.items())
    assert len(set(GUIDED_POLICIES.values())) == len(GUIDED_POLICIES) == 8

    class OwnPolicy(IQNPolicy):
        pass

    with pytest.raises(TypeError, match=r"no guided policy for .*OwnPolicy .*define class GuidedPolicy\(GuidedIQNPolicy"):
        guided_policy_class(OwnPolicy)
    space = spaces.Box(-1, 1, (3,), dtype=np.float32)
    with pytest.raises(TypeError, match=r"OwnPolicy does not take 'pgm_config' and no registered subclass of it does"):
        OwnPolicy(space, spaces.Discrete(2), lambda _: 1e-3, pgm_config=None)


def test_a_policy_saved_alone_by_an_older_version_loads(tmp_path):
    """policy.save() of a plain policy then wrote pgm_config=None among its constructor arguments"""
    space, actions = spaces.Box(-1, 1, (3,), dtype=np.float32), spaces.Discrete(2)
    policy = IQNPolicy(space, actions, lambda _: 1e-3, net_arch=[4], torso_arch=[4])
    data = {**policy._get_constructor_parameters(), "pgm_config": None}
    th.save({"state_dict": policy.state_dict(), "data": data}, tmp_path / "policy.pt")
    loaded = IQNPolicy.load(tmp_path / "policy.pt", device="cpu")
    assert isinstance(loaded, GuidedIQNPolicy) and loaded.pgm is None
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], policy.predict(obs, deterministic=True)[0])


def test_register_argument_owner_checks_its_arguments():
    with pytest.raises(ValueError, match=r"'gpm_config' is not a moved argument \(pgm_config\)"):
        register_argument_owner(IQNPolicy, "gpm_config", GuidedIQNPolicy)
    with pytest.raises(TypeError, match="GuidedIQNPolicy must be a subclass of IEQNPolicy"):
        register_argument_owner(IEQNPolicy, "pgm_config", GuidedIQNPolicy)
