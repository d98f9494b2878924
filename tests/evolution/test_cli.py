"""``guider evolve``: its inputs are checked before the search records anything in its folder."""

import json

import pytest

from sb3_guider.cli import main
from sb3_guider.commands.evolve import _check_resume
from sb3_guider.evolution.ga import CONFIG_FILE, SCORES_FILE


def test_a_missing_checkpoint_is_one_sentence_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "evolve"
    assert main(["evolve", "--checkpoint", str(tmp_path / "nope.zip"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"guider evolve: error: --checkpoint {tmp_path / 'nope.zip'}: no such file" in err
    assert "Traceback" not in err and not (out / CONFIG_FILE).exists()
    text = tmp_path / "notes.txt"
    text.write_text("not a model")
    assert main(["evolve", "--checkpoint", str(text), "--out", str(out)]) == 2
    assert "not a saved model" in capsys.readouterr().err and not (out / CONFIG_FILE).exists()


def header(population=10, checkpoint="a.zip", generations=10):
    config = {"population": population, "generations": generations, "elites": 1, "seed": 0}
    return {"config": config, "operator": "program", "fitness": {"kind": "deployment", "checkpoint": checkpoint}}


def test_a_failed_attempt_does_not_bind_the_next_run(tmp_path):
    (tmp_path / CONFIG_FILE).write_text(json.dumps(header(checkpoint="wrong.zip")))
    _check_resume(str(tmp_path), header())  # nothing was scored: the stale config.json goes
    assert not (tmp_path / CONFIG_FILE).exists()


def test_other_settings_are_named_in_one_sentence(tmp_path):
    (tmp_path / CONFIG_FILE).write_text(json.dumps(header()))
    (tmp_path / SCORES_FILE).write_text('{"hash": "x", "fitness": 0.1, "metrics": {}}\n')
    _check_resume(str(tmp_path), header(generations=20))  # more generations: a resume that extends the run
    with pytest.raises(ValueError, match=r"other settings \(config\.population: 10 there, 6 now; fitness\.checkpoint") as info:
        _check_resume(str(tmp_path), header(population=6, checkpoint="b.zip"))
    assert len(str(info.value)) < 250 and "\n" not in str(info.value)
    assert (tmp_path / CONFIG_FILE).exists()


@pytest.mark.slow
def test_a_rerun_with_the_same_settings_resumes_and_other_settings_are_named(tmp_path, capsys):
    from guider_envs import ScenarioConfig
    from sb3_guider import IQN, MultiRobotReplayBuffer, MultiRobotVecEnv

    checkpoint = tmp_path / "iqn.zip"
    env = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=2, seed=0)
    IQN("MultiRobotPolicy", env, replay_buffer_class=MultiRobotReplayBuffer, learning_starts=100, seed=0).learn(200).save(
        checkpoint
    )
    out = tmp_path / "evolve"
    argv = ["evolve", "--checkpoint", str(checkpoint), "--out", str(out), "--population", "3", "--trials", "1"]
    argv += ["--max-steps", "20", "--workers", "1"]
    assert main([*argv, "--generations", "1"]) == 0
    assert main([*argv, "--generations", "2"]) == 0  # the header our check rebuilds is the one the search wrote
    capsys.readouterr()
    assert main([*argv, "--generations", "2", "--trials", "2"]) == 2
    err = capsys.readouterr().err
    assert "holds a run with other settings (fitness." in err and "; use another --out or the same settings" in err
    assert len(err.strip().splitlines()) == 1 and len(err) < 400
