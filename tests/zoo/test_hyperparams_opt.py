"""The Optuna samplers and the converter of IQN/IEQN for the zoo's --optimize / --trial-id (in-process)."""

import optuna
import pytest

from sb3_guider import IEQN, IQN
from sb3_guider.zoo.hyperparams_opt import (
    HYPERPARAMS_CONVERTER,
    HYPERPARAMS_SAMPLER,
    MAPPER_ARCHS,
    NET_ARCHS,
    base_policy_kwargs,
    convert_iqn_params,
    merge_policy_kwargs,
)

optuna.logging.set_verbosity(optuna.logging.WARNING)


def sample(algo, seed=0, base=None):
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed))
    trial = study.ask()
    with base_policy_kwargs(base):
        params = HYPERPARAMS_SAMPLER[algo](trial, 0, 3, {"using_her_replay_buffer": False, "her_kwargs": {}})
    study.tell(trial, 0.0)
    return params, study.trials[0]


@pytest.mark.parametrize(("algo", "cls"), [("iqn", IQN), ("ieqn", IEQN)])
def test_sampled_params_build_the_algorithm_and_merge_policy_kwargs(algo, cls):
    base = {"torso_arch": [32], "n_cos": 16, "net_arch": [8]}
    params, trial = sample(algo, base=base)
    policy_kwargs = params["policy_kwargs"]
    assert policy_kwargs["torso_arch"] == [32] and policy_kwargs["n_cos"] == 16  # kept from the config
    assert policy_kwargs["net_arch"] == NET_ARCHS[trial.params["net_arch"]]  # the sampled key wins
    assert base == {"torso_arch": [32], "n_cos": 16, "net_arch": [8]}  # the config's dict is not modified
    assert params["gamma"] == pytest.approx(1 - trial.params["one_minus_gamma"]) == trial.user_attrs["gamma"]
    assert params["batch_size"] == 2 ** trial.params["batch_size_pow"] == trial.user_attrs["batch_size"]
    assert params["gradient_steps"] == 1 and params["train_freq"] in (1, 4, 8, 16, 32, 64)
    if algo == "ieqn":
        assert policy_kwargs["mapper_arch"] == MAPPER_ARCHS[trial.params["mapper_arch"]]
        assert "target_mode" not in params and params["quantile_loss_weight"] > 0
    else:
        assert params["target_mode"] in ("per_tau_max", "greedy")
    model = cls("MlpPolicy", "CartPole-v1", buffer_size=100, **params)  # every key is a constructor argument
    assert model.policy.n_cos == 16 and model.policy.torso_arch == [32]
    assert model.gamma == params["gamma"] and model.n_tau_train == params["n_tau_train"]


def test_without_a_config_policy_kwargs_hold_the_sampled_keys_only():
    params, _ = sample("ieqn", seed=1)
    assert set(params["policy_kwargs"]) == {"net_arch", "mapper_arch"}


def test_converter_reproduces_the_sampled_params_from_the_stored_trial():
    for algo in ("iqn", "ieqn"):
        params, trial = sample(algo, seed=2, base={"n_cos": 16})
        converted = HYPERPARAMS_CONVERTER[algo](trial.params)
        # the trial stores only what was suggested; the sampler's fixed gradient_steps and the merge come on top
        assert {**converted, "gradient_steps": 1, "policy_kwargs": {"n_cos": 16, **converted["policy_kwargs"]}} == params


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="unknown net_arch 'huge'; choose from"):
        convert_iqn_params({"net_arch": "huge"})
    with pytest.raises(TypeError, match="policy_kwargs must be a dict to merge into, got str"):
        merge_policy_kwargs("dict(net_arch=[64])", {"net_arch": [8]})
    assert merge_policy_kwargs(None, None) == {}
