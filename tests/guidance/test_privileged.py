"""Distillation from the simulator teacher in DAgger rounds: files, resume, the safety head, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from guider_envs import ScenarioConfig
from sb3_guider import IQN, MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.cli import main
from sb3_guider.guidance import PGMConfig, PolicyGuidanceModel
from sb3_guider.guidance.privileged import PrivilegedDistillConfig, distill_privileged


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2), n_worlds=2, seed=0)
    model = IQN("MultiRobotPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, learning_starts=100, seed=0)
    model.learn(200)
    path = tmp_path_factory.mktemp("ckpt") / "iqn.zip"
    model.save(path)
    return str(path)


def test_rounds_write_their_files_and_a_rerun_skips_them(tmp_path, checkpoint):
    scenarios = [ScenarioConfig(n_robots=3, n_obstacles=3, n_vortices=2, min_start_goal=20.0)]
    config = PrivilegedDistillConfig(rounds=2, states_per_round=120, epochs=2, pgm={"d_model": 16, "n_heads": 2})
    lines: list[str] = []
    report = distill_privileged(tmp_path, checkpoint, config, scenarios, progress=False, log=lines.append)
    for name in ("labels_0.npz", "labels_1.npz", "heldout_1.npz", "pgm_0.pt", "pgm_1.pt", "pgm.pt", "reliability.png"):
        assert (tmp_path / name).is_file(), name
    assert set(report["safety_by_round"]) == {"0", "1"}
    assert 0.0 <= report["safety"]["brier"] <= 1.0
    assert PolicyGuidanceModel.load(tmp_path / "pgm.pt").safety_head is not None
    stages = json.loads((tmp_path / "stages.json").read_text())
    assert stages["train-1"]["n_train"] == 240  # round 1 trains on the union of both rounds
    with np.load(tmp_path / "labels_1.npz") as labels:
        assert labels["doomed"].shape == (120, 9)

    lines.clear()
    distill_privileged(tmp_path, checkpoint, config, scenarios, progress=False, log=lines.append)
    assert all("skipped" in line for line in lines) and len(lines) == 5

    lines.clear()  # more epochs: round 0's collection stands; round 1 collects again, under the new round-0 veto
    distill_privileged(tmp_path, checkpoint, config.__class__(**{**config.__dict__, "epochs": 3}), scenarios,
                       progress=False, log=lines.append)  # fmt: skip
    ran = [line.split(":")[0].split()[-1] for line in lines if "running" in line]
    assert ran == ["train-0", "collect-1", "train-1", "validate"]

    assert json.loads((tmp_path / "stages.json").read_text())["train-0"]["config"]["safety_target"] == "risk"
    lines.clear()  # the safety target only trains: round 0's states stand again
    doomed = config.__class__(**{**config.__dict__, "safety_target": "doomed"})
    distill_privileged(tmp_path, checkpoint, doomed, scenarios, progress=False, log=lines.append)
    ran = [line.split(":")[0].split()[-1] for line in lines if "running" in line]
    assert ran == ["train-0", "collect-1", "train-1", "validate"]
    assert "safety_target" not in json.loads((tmp_path / "stages.json").read_text())["train-0"]["config"]


@pytest.mark.parametrize("target", ["risk", "doomed"])
def test_the_safety_head_learns_the_chosen_target(tmp_path, checkpoint, monkeypatch, target):
    import sb3_guider.guidance.pgm as pgm

    learned = []

    def recording_train_pgm(*args, doomed=None, **kwargs):
        learned.append(np.asarray(doomed))
        return real_train_pgm(*args, doomed=doomed, **kwargs)

    real_train_pgm = pgm.train_pgm
    monkeypatch.setattr(pgm, "train_pgm", recording_train_pgm)
    scenarios = [ScenarioConfig(n_robots=6, n_obstacles=6, n_vortices=2, min_start_goal=20.0)]
    config = PrivilegedDistillConfig(
        rounds=1, states_per_round=150, epochs=1, pgm={"d_model": 16, "n_heads": 2}, safety_target=target
    )
    distill_privileged(tmp_path, checkpoint, config, scenarios, progress=False, log=lambda line: None)
    with np.load(tmp_path / "labels_0.npz") as labels:
        risk, doomed = labels["risk"], labels["doomed"]
    assert not np.array_equal(risk, doomed)  # some actions collide in some continuations only: the targets differ
    (trained_on,) = learned
    np.testing.assert_array_equal(trained_on, risk if target == "risk" else doomed)


def test_a_second_round_added_to_a_finished_distillation_reuses_the_first(tmp_path, checkpoint):
    scenarios = [ScenarioConfig(n_robots=3, n_obstacles=3, n_vortices=2, min_start_goal=20.0)]
    one = PrivilegedDistillConfig(rounds=1, states_per_round=120, epochs=2, pgm={"d_model": 16, "n_heads": 2})
    distill_privileged(tmp_path, checkpoint, one, scenarios, progress=False, log=lambda line: None)
    labels_0 = (tmp_path / "labels_0.npz").read_bytes()
    lines: list[str] = []
    two = PrivilegedDistillConfig(**{**one.__dict__, "rounds": 2})
    report = distill_privileged(tmp_path, checkpoint, two, scenarios, progress=False, log=lines.append)
    ran = [line.split(":")[0].split()[-1] for line in lines if "running" in line]
    assert ran == ["collect-1", "train-1", "validate"]  # round 0's labels and PGM stand
    assert (tmp_path / "labels_0.npz").read_bytes() == labels_0
    assert set(report["safety_by_round"]) == {"0", "1"}  # one round against two, on round 1's held-out states


def test_bad_settings_are_refused(tmp_path, checkpoint):
    with pytest.raises(ValueError, match="rounds"):
        PrivilegedDistillConfig(rounds=0)
    with pytest.raises(ValueError, match=r"safety_target must be one of \('doomed', 'risk'\), got 'all'"):
        PrivilegedDistillConfig(safety_target="all")
    with pytest.raises(ValueError, match="behaviour"):
        distill_privileged(tmp_path, str(tmp_path / "nope.zip"), PrivilegedDistillConfig())


def test_cli_needs_an_iqn_behaviour(tmp_path, capsys):
    code = main(["distill", "--teacher", "simulator", "--behaviour", "iapf", "--out", str(tmp_path)])
    assert code == 2
    assert "IQN checkpoint" in capsys.readouterr().err


def test_cli_passes_the_safety_pos_weight_and_refuses_a_bad_one(tmp_path, checkpoint, capsys, monkeypatch):
    seen = {}

    def fake(out, behaviour, config, progress):  # records what the CLI builds, skips the collection
        seen["config"] = config
        safety = {"n_states": 1, "auc": 0.5, "brier": 0.0, "precision": 0.0, "recall": 0.0, "threshold": 0.5}
        return {"safety": safety, "fine_coverage": 0.0, "fine_accuracy": 0.0}

    monkeypatch.setattr("sb3_guider.guidance.privileged.distill_privileged", fake)
    argv = ["distill", "--teacher", "simulator", "--behaviour", checkpoint, "--out", str(tmp_path)]
    assert main([*argv, "--safety-pos-weight", "5"]) == 0
    assert seen["config"].pgm["safety_pos_weight"] == 5.0
    assert PGMConfig(**seen["config"].pgm).d_model == PGMConfig().d_model  # the default size unless asked
    assert seen["config"].safety_target == "risk"  # the soft target unless asked
    assert main([*argv, "--d-model", "64", "--n-layers", "2", "--safety-target", "doomed"]) == 0
    assert seen["config"].safety_target == "doomed"
    assert PGMConfig(**seen["config"].pgm).d_model == 64 and seen["config"].pgm["n_layers"] == 2
    assert main([*argv, "--safety-pos-weight", "0"]) == 2
    assert "--safety-pos-weight must be > 0" in capsys.readouterr().err
