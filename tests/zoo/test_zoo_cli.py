"""``python -m sb3_guider.zoo``: rl-zoo3 run for a few hundred steps in subprocesses, as rl-zoo tests itself.

rl_zoo3 is never imported in the test process: its import patches gymnasium's TimeLimit for everyone.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import optuna
import pytest
import torch as th

from guider_envs import ScenarioConfig
from sb3_guider import IEQN, IQN, MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.guidance import PGMConfig, PolicyGuidanceModel, TrainConfig, train_pgm
from sb3_guider.zoo import main
from sb3_guider.zoo.hyperparams_opt import NET_ARCHS

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "zoo_configs" / "zoo"
MARITIME = "guider/Maritime-v0"
# Small, fast runs: few slots, short episodes (so episodes end and evaluations are quick), learning after 60 steps
TINY = ["learning_starts:60", "buffer_size:2000", "target_update_interval:100"]


@pytest.fixture(autouse=True)
def _zoo_stays_out_of_this_process():
    yield
    assert "rl_zoo3" not in sys.modules, "a test imported rl_zoo3 (e.g. by unpickling a zoo schedule from a model)"


def load(cls, path):
    """Load a zoo-trained model without unpickling the zoo's schedule objects (which would import rl_zoo3)."""
    return cls.load(path, custom_objects={"learning_rate": 0.0, "lr_schedule": lambda _: 0.0})


def zoo(*args, cwd, expect=0):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    command = [sys.executable, "-m", "sb3_guider.zoo", *map(str, args)]
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=240)
    assert result.returncode == expect, f"{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def run_folder(log_folder, algo, env_id, run=1):
    name = env_id.replace("/", "-")
    return Path(log_folder) / algo / f"{name}_{run}", name


def assert_predicts_on_a_world(model, n_robots=3):
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=n_robots), seed=0)
    actions, _ = model.predict(venv.reset(), deterministic=True)
    assert actions.shape == (n_robots,) and ((actions >= 0) & (actions < 9)).all()


@pytest.fixture(scope="module")
def maritime_run(tmp_path_factory):
    """IQN on Maritime with the shipped config: 7 slots, the paper curriculum on short stages, evaluations."""
    folder = tmp_path_factory.mktemp("zoo_iqn")
    result = zoo(
        "train", "--algo", "iqn", "--env", MARITIME, "--conf-file", CONFIGS / "iqn.yml", "-n", 280, "--seed", 1,
        "--eval-freq", 140, "--eval-episodes", 2, "-f", folder, "--log-interval", 1000,
        "--env-kwargs", "curriculum:'paper'", "stage_steps:20", "max_steps:30", "-params", "n_envs:7", *TINY,
        cwd=folder,
    )  # fmt: skip
    return folder, result.stdout


def test_iqn_trains_on_maritime_as_one_multi_robot_vec_env(maritime_run):
    folder, stdout = maritime_run
    train_env = "[sb3_guider.zoo] train env: MultiRobotVecEnv with 7 slots = 2 world(s) x 3 robots + 1 padding, Curriculum("
    assert train_env in stdout
    # the evaluation env never runs the curriculum and holds whole worlds only (evaluate_policy would wait forever)
    assert "[sb3_guider.zoo] eval env: MultiRobotVecEnv with 3 slots = 1 world(s) x 3 robots\n" in stdout
    # --eval-freq counts slot steps, as n_envs counts slots
    assert "Eval num_timesteps=140" in stdout and "Eval num_timesteps=280" in stdout
    run, name = run_folder(folder, "iqn", MARITIME)
    model = load(IQN, run / f"{name}.zip")
    assert model.replay_buffer_class is MultiRobotReplayBuffer  # the masked buffer is the default for guider envs
    assert model.policy_class.__name__ == "MultiRobotPolicy" and model.n_envs == 7 and model.num_timesteps >= 280
    assert model._n_updates > 0  # it learnt, past learning_starts
    assert_predicts_on_a_world(model)
    assert (run / "best_model.zip").is_file() and not list(run.glob("*.monitor.csv"))
    assert "stage_steps: 20" in (run / name / "config.yml").read_text()


def test_enjoy_runs_the_trained_agent(maritime_run):
    folder, _ = maritime_run
    result = zoo("enjoy", "--algo", "iqn", "--env", MARITIME, "-f", folder, "-n", 40, "--n-envs", 3, "--no-render", cwd=folder)
    assert "guider-Maritime-v0_1/guider-Maritime-v0.zip" in result.stdout
    assert "[sb3_guider.zoo] test env: MultiRobotVecEnv with 3 slots = 1 world(s) x 3 robots" in result.stdout
    assert "[sb3_guider.zoo] enjoy: " in result.stdout  # our statistics: rl-zoo prints its own for one env only


def test_ieqn_trains_on_maritime(tmp_path):
    zoo(
        "train", "--algo", "ieqn", "--env", MARITIME, "--conf-file", CONFIGS / "ieqn.yml", "-n", 240, "--eval-freq", -1,
        "-f", tmp_path, "--env-kwargs", "max_steps:30", "-params", "n_envs:3", *TINY,
        # a string is eval()ed in rl_zoo3.exp_manager's namespace, where the glue puts the buffer's name
        "replay_buffer_class:'MultiRobotReplayBuffer'", cwd=tmp_path,
    )  # fmt: skip
    run, name = run_folder(tmp_path, "ieqn", MARITIME)
    model = load(IEQN, run / f"{name}.zip")
    assert model.quantile_loss_weight == 1.0 and model._n_updates > 0 and model.replay_buffer_class is MultiRobotReplayBuffer
    assert_predicts_on_a_world(model)


def test_iqn_trains_on_cartpole_as_an_ordinary_gym_env(tmp_path):
    result = zoo(
        "train", "--algo", "iqn", "--env", "CartPole-v1", "--conf-file", CONFIGS / "iqn.yml", "-n", 300,
        "--eval-freq", 150, "--eval-episodes", 1, "-f", tmp_path, "-params", "learning_starts:100", "gradient_steps:4",
        cwd=tmp_path,
    )  # fmt: skip
    assert "[sb3_guider.zoo]" not in result.stdout  # DummyVecEnv + Monitor, the zoo's own path
    run, name = run_folder(tmp_path, "iqn", "CartPole-v1")
    assert (run / "0.monitor.csv").is_file()
    model = load(IQN, run / f"{name}.zip")
    assert model.policy.net_arch == [64] and model.policy.torso_arch == [64] and model._n_updates > 0
    action, _ = model.predict(np.zeros(4, dtype=np.float32), deterministic=True)
    assert action.shape == () and action in (0, 1)


def test_optimize_merges_policy_kwargs_and_trial_id_0_is_applied(tmp_path):
    storage, study_name = tmp_path / "study.log", "iqn-maritime"
    study_args = ["--storage", storage, "--study-name", study_name]
    result = zoo(
        "train", "--algo", "iqn", "--env", MARITIME, "--conf-file", CONFIGS / "iqn.yml", "-n", 240, "-f", tmp_path,
        "-optimize", "--n-trials", 2, "--n-evaluations", 2, "--eval-episodes", 1, "--no-optim-plots",
        "--optimization-log-path", tmp_path / "trials", *study_args, "--env-kwargs", "max_steps:20",
        "-params", "n_envs:3", "policy_kwargs:dict(torso_arch=[32],n_cos=16)", *TINY, "--verbose", 0, cwd=tmp_path,
    )  # fmt: skip
    study = optuna.load_study(
        study_name=study_name, storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage)))
    )
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.COMPLETE] * 2
    assert all(np.isfinite(t.value) for t in study.trials)  # evaluations ran (n_envs counts slots)
    assert "report" in result.stdout  # the zoo's end-of-study report (or our note when pandas is missing)
    best = load(IQN, tmp_path / "trials" / "trial_0" / "best_model.zip")
    trial = study.trials[0].params
    assert best.policy_kwargs["torso_arch"] == [32] and best.policy_kwargs["n_cos"] == 16  # kept from the config
    assert best.policy_kwargs["net_arch"] == NET_ARCHS[trial["net_arch"]]  # the sampled key

    # --trial-id 0 (rl-zoo3 alone ignores it: 0 is falsy) retrains with trial 0's params, merged the same way
    zoo(
        "train", "--algo", "iqn", "--env", MARITIME, "--conf-file", CONFIGS / "iqn.yml", "-n", 30, "--eval-freq", -1,
        "-f", tmp_path / "retrain", *study_args, "--trial-id", 0, "--env-kwargs", "max_steps:20",
        "-params", "n_envs:3", "policy_kwargs:dict(torso_arch=[32],n_cos=16)", *TINY, cwd=tmp_path,
    )  # fmt: skip
    run, name = run_folder(tmp_path / "retrain", "iqn", MARITIME)
    model = load(IQN, run / f"{name}.zip")
    assert model.gamma == pytest.approx(1 - trial["one_minus_gamma"]) and model.batch_size == 2 ** trial["batch_size_pow"]
    assert model.target_mode == trial["target_mode"] and model.n_tau_train == trial["n_tau_train"]
    assert model.policy_kwargs["net_arch"] == NET_ARCHS[trial["net_arch"]] and model.policy_kwargs["n_cos"] == 16
    assert "net_arch" in (run / name / "config.yml").read_text()  # the saved config records the merged dict


def test_pgm_iqn_guides_collection_and_saves_the_pgm(tmp_path):
    # A tiny PGM trained on a constant rule ("keep course", action 4); thresholds 0 so the gate always accepts
    obs = np.random.default_rng(0).normal(size=(256, 39)).astype(np.float32)
    config = PGMConfig(d_model=16, n_heads=2, d_ff=32, tau_fine=0.0, tau_coarse=0.0)
    pgm = train_pgm(obs, np.full(256, 4), config=config, train=TrainConfig(epochs=2, batch_size=128)).model
    pgm.save(tmp_path / "pgm.pt")
    guidance = {"pgm": str(tmp_path / "pgm.pt"), "percentile": 0.0, "min_history": 1}  # always triggered
    callback = f"callback:[{{'sb3_guider.guidance.PGMGuidance': {guidance!r}}}]"  # -params replaces the YAML's callback
    result = zoo(
        "train", "--algo", "iqn", "--env", MARITIME, "--conf-file", CONFIGS / "pgm_iqn.yml", "-n", 240,
        "--eval-freq", -1, "-f", tmp_path, "--log-interval", 3, "--env-kwargs", "max_steps:20",
        "-params", "n_envs:3", *TINY, callback, cwd=tmp_path,
    )  # fmt: skip
    assert "guidance/" in result.stdout and "trigger_rate" in result.stdout  # the callback ran in the zoo's learn()
    run, name = run_folder(tmp_path, "iqn", MARITIME)
    model = load(IQN, run / f"{name}.zip")
    assert isinstance(model.policy.pgm, PolicyGuidanceModel)  # saved inside the model: enjoy needs no PGM file
    saved = PolicyGuidanceModel.load(tmp_path / "pgm.pt").state_dict()
    assert all(th.equal(saved[k], v) for k, v in model.policy.pgm.state_dict().items())
    assert_predicts_on_a_world(model)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train", "--algo", "nope", "--env", MARITIME], "argument --algo: invalid choice: 'nope'"),
        (
            ["train", "--algo", "iqn", "--env", MARITIME, "--conf-file", CONFIGS / "iqn.yml", "--env-kwargs", "n_robot:3"],
            "error: unknown env_kwargs ['n_robot'] for a guider env; valid keys: ['curriculum', 'map_size', 'max_steps'",
        ),
        (
            ["enjoy", "--algo", "iqn", "--env", MARITIME, "-f", "logs"],
            "error: enjoy on guider/Maritime-v0: pass --n-envs N >= 2",
        ),
    ],
)
def test_bad_input_gets_a_clear_error(tmp_path, args, message):
    result = zoo(*args, cwd=tmp_path, expect=2)
    assert message in result.stderr
    if "nope" in message:
        assert "'iqn', 'ieqn'" in result.stderr  # our algorithms are in the zoo's --algo choices
    else:
        assert "Traceback" not in result.stderr


def test_wrapper_arguments_are_checked_before_the_zoo_starts(tmp_path, capsys):
    assert main(["train", "--algo", "iqn", "--conf-file", str(tmp_path / "missing.yml")]) == 2
    assert f"error: --conf-file {tmp_path / 'missing.yml'}: no such file" in capsys.readouterr().err
    assert main(["fly"]) == 2 and "unknown command 'fly'; choose from ('train', 'enjoy')" in capsys.readouterr().err
    assert main([]) == 2 and main(["--help"]) == 0 and "python -m sb3_guider.zoo {train,enjoy}" in capsys.readouterr().out


def test_train_without_conf_file_names_the_shipped_configs(capsys):
    assert main(["train", "--algo", "iqn", "--env", MARITIME]) == 2
    err = capsys.readouterr().err
    assert "--algo iqn needs --conf-file (rl-zoo3 ships no hyperparameters for it)" in err and "ieqn, iqn, pgm_iqn" in err


def test_without_rl_zoo3_the_error_says_what_to_install(monkeypatch, capsys):
    import sb3_guider.zoo.cli as zoo_cli

    real = zoo_cli.importlib.util.find_spec
    monkeypatch.setattr(zoo_cli.importlib.util, "find_spec", lambda name, *a: None if name == "rl_zoo3" else real(name, *a))
    assert main(["train", "--algo", "iqn", "--conf-file", "iqn"]) == 2
    assert "rl-zoo3 is not installed: pip install 'sb3-guider[zoo]'" in capsys.readouterr().err


def test_a_shipped_config_name_is_the_installed_file(tmp_path, monkeypatch):
    import argparse

    from sb3_guider.common.resources import shipped
    from sb3_guider.zoo.cli import _shipped_conf_file

    monkeypatch.chdir(tmp_path)
    path = str(shipped("zoo", "pgm_iqn.yml"))
    options = argparse.Namespace(conf_file="pgm_iqn")
    assert _shipped_conf_file(["--algo", "iqn", "-conf", "pgm_iqn"], options) == ["--algo", "iqn", "-conf", path]
    assert options.conf_file == path and Path(path).is_file()
    assert _shipped_conf_file(["--conf-file=iqn"], argparse.Namespace(conf_file="iqn"))[0].endswith("configs/zoo/iqn.yml")
    (tmp_path / "iqn").mkdir()  # a local folder or module of that name is left to rl-zoo3
    assert _shipped_conf_file(["--conf-file", "iqn"], argparse.Namespace(conf_file="iqn")) == ["--conf-file", "iqn"]
