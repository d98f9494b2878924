import itertools
import json
import math
import zipfile
from pathlib import Path

import pytest
import torch as th

from guider_envs import paper_curriculum
from sb3_guider.cli import main
from sb3_guider.common.callbacks import read_curve
from sb3_guider.experiments.training import joint_steps_after, load_preset, newest_checkpoint, timesteps_for
from sb3_guider.guidance import PGMConfig, PolicyGuidanceModel

PRESETS = Path(__file__).resolve().parents[2] / "zoo_configs" / "train"
TINY = "buffer_size: 5000\nlearning_starts: 100\ntarget_update_interval: 200\ntrain_freq: 20\n"


@pytest.fixture
def preset(tmp_path):
    path = tmp_path / "tiny.yml"
    path.write_text(TINY)
    return path


def _train(out, preset, capsys, *extra):
    args = ["train", "--env", "terrestrial", "--out", str(out), "--config", str(preset), "--stage-steps", "60"]
    code = main([*args, "--checkpoint-every", "105", "--curve-every", "5", *extra])
    captured = capsys.readouterr()
    return code, (json.loads(captured.out[captured.out.index("{") :]) if code == 0 else captured.err)


def _no_nan(row):
    return {key: None if math.isnan(value) else value for key, value in row.items()}


def _clock(out, steps):
    return json.loads((out / "checkpoints" / f"rl_model_clock_{steps}_steps.json").read_text())


def test_train_writes_checkpoints_and_resumes_from_the_newest(tmp_path, preset, capsys):
    out = tmp_path / "run"
    code, first = _train(out, preset, capsys, "--timesteps", "420")
    assert code == 0 and first["num_timesteps"] == 420 and first["resumed_from"] is None
    assert (out / "final_model.zip").is_file() and (out / "run.json").is_file()
    assert not {"curriculum", "target_update_joint_steps"} & set(json.loads((out / "run.json").read_text()))
    model, buffer, clock = newest_checkpoint(out / "checkpoints")
    assert model.name == "rl_model_420_steps.zip" and buffer.is_file()
    assert {k: clock[k] for k in ("num_timesteps", "joint_steps")} == {
        "num_timesteps": 420,
        "joint_steps": first["joint_steps"],
    }
    assert first["stage"] == 1 and clock["curve"]["num_timesteps"] == 420  # the curve's state at the checkpoint

    first_curve = read_curve(out / "curve.csv")
    assert [row["num_timesteps"] for row in first_curve] == [105.0 * k for k in range(1, 5)]

    code, second = _train(out, preset, capsys, "--timesteps", "840")
    assert code == 0 and second["resumed_from"].endswith("rl_model_420_steps.zip")
    assert second["num_timesteps"] == 840 and second["stage"] == 2
    # num_timesteps continued: the first checkpoint of the second run is at 525, not at 105
    assert _clock(out, 525)["num_timesteps"] == 525
    # the curriculum clock was restored (a fresh run would be at 5 * 7 = 35 joint world steps after 105 slot steps)
    assert _clock(out, 420)["joint_steps"] < _clock(out, 525)["joint_steps"] <= _clock(out, 420)["joint_steps"] + 5 * 7
    # the loaded buffer came along: more transitions than the 420 slot steps of the second run alone can give
    assert second["replay_buffer_size"] > 420
    # one replay buffer is kept (the newest); every checkpoint keeps its model and clock
    assert [p.name for p in (out / "checkpoints").glob("*.pkl")] == ["rl_model_replay_buffer_840_steps.pkl"]
    assert len(list((out / "checkpoints").glob("rl_model_clock_*.json"))) == 8
    # the learning curve went on from the checkpoint: one row per 105 slot steps, cumulative counts never drop
    curve = read_curve(out / "curve.csv")
    assert [row["num_timesteps"] for row in curve] == [105.0 * k for k in range(1, 9)]
    assert [_no_nan(row) for row in curve[:4]] == [_no_nan(row) for row in first_curve]
    for key in ("episodes", "successes", "collisions"):
        assert all(a[key] <= b[key] for a, b in itertools.pairwise(curve))
    assert curve[-1]["episodes"] > 0 and curve[-1]["stage"] == 2

    # the same command again: the run is finished, nothing is retrained from its newest checkpoint
    model_bytes, curve_text = (out / "final_model.zip").read_bytes(), (out / "curve.csv").read_text()
    code, again = _train(out, preset, capsys, "--timesteps", "840")
    assert code == 0 and again["finished_before"] and again["num_timesteps"] == 840
    assert (out / "final_model.zip").read_bytes() == model_bytes and (out / "curve.csv").read_text() == curve_text

    code, err = _train(out, preset, capsys, "--timesteps", "900", "--seed", "1")  # a different run in the same folder
    assert code == 2 and "different seed" in err


def _tiny_pgm(path):
    return PolicyGuidanceModel(PGMConfig(d_model=16, n_heads=2, n_layers=1, d_ff=32)).save(path)


@pytest.mark.parametrize("algo", ["iqn", "ieqn"])
def test_train_with_guidance_stores_the_pgm_and_resumes(tmp_path, preset, capsys, algo):
    from sb3_guider.experiments.training import algorithm_class

    pgm = _tiny_pgm(tmp_path / "pgm.pt")
    out = tmp_path / "guided"
    extra = ("--algo", algo, "--guidance", str(pgm), "--percentile", "80")
    code, summary = _train(out, preset, capsys, "--timesteps", "210", *extra)
    assert code == 0 and summary["num_timesteps"] == 210
    with zipfile.ZipFile(out / "final_model.zip") as archive, archive.open("policy.pth") as handle:
        state = th.load(handle, weights_only=True)
    assert any(key.startswith("pgm.") for key in state)
    assert json.loads((out / "run.json").read_text())["percentile"] == 80.0
    code, summary = _train(out, preset, capsys, "--timesteps", "315", *extra)  # a guided run resumes guided
    assert code == 0 and summary["resumed_from"].endswith("rl_model_210_steps.zip") and summary["num_timesteps"] == 315
    assert algorithm_class(algo).load(out / "final_model.zip", device="cpu").policy.pgm is not None


def test_train_with_a_learner_process_keeps_every_update_and_resumes(tmp_path, preset, capsys):
    from sb3_guider.iqn import IQN

    pgm = _tiny_pgm(tmp_path / "pgm.pt")
    out = tmp_path / "run"
    extra = ("--guidance", str(pgm), "--learner-process")
    code, summary = _train(out, preset, capsys, "--timesteps", "420", *extra)
    assert code == 0 and summary["num_timesteps"] == 420
    # 21 slots per VecEnv step, train_freq 20 transitions: one update per VecEnv step after the 100-transition warm-up
    model = IQN.load(out / "final_model.zip", device="cpu")
    n_updates = 420 // 21 - 100 // 21
    assert model._n_updates == n_updates
    assert {int(state["step"]) for state in model.policy.optimizer.state.values()} == {n_updates}
    # The checkpoint, saved before the last step's update, holds every update sent before it, brought back
    assert IQN.load(out / "checkpoints" / "rl_model_420_steps.zip", device="cpu")._n_updates == n_updates - 1
    code, summary = _train(out, preset, capsys, "--timesteps", "525", *extra)
    assert code == 0 and summary["resumed_from"].endswith("rl_model_420_steps.zip")
    assert IQN.load(out / "final_model.zip", device="cpu")._n_updates == n_updates - 1 + 105 // 21


@pytest.mark.parametrize(
    ("text", "extra", "message"),
    [
        ("learning_rat: 1.0e-4\n", [], "unknown key(s) ['learning_rat']"),
        ("learning_rate: 1e-4\n", [], "must be a number"),
        ("n_slots: 0\n", [], "n_slots must be a positive integer"),
        ("- 1\n", [], "expected a mapping"),
        ("target_mode: greedy\n", ["--algo", "ieqn"], "(ieqn): unknown key(s) ['target_mode']"),
        (TINY, ["--guidance", "missing.pt"], "--guidance: no PGM file"),
        (TINY, ["--percentile", "100"], "--percentile"),
        (TINY, ["--threads", "0"], "--threads must be >= 1"),
        ("curriculum: reference\n", [], "curriculum must be one of paper, dense, got 'reference'"),
        ("target_update_joint_steps: 0\n", [], "target_update_joint_steps must be a positive integer, got 0"),
    ],
)
def test_bad_presets_and_paths_exit_2_before_training(tmp_path, capsys, text, extra, message):
    path = tmp_path / "bad.yml"
    path.write_text(text)
    out = tmp_path / "run"
    assert main(["train", "--timesteps", "100", "--out", str(out), "--config", str(path), *extra]) == 2
    err = capsys.readouterr().err
    assert "guider train: error:" in err and message in err
    assert not out.exists()


def test_train_runs_on_the_requested_threads_and_gives_the_caller_its_setting_back(tmp_path, preset, capsys, monkeypatch):
    from sb3_guider.experiments import training as train

    seen = []
    real = train._run_resolved
    monkeypatch.setattr(train, "_run_resolved", lambda args, config: seen.append(th.get_num_threads()) or real(args, config))
    code, _ = _train(tmp_path / "run", preset, capsys, "--timesteps", "105", "--threads", "2")
    assert code == 0 and seen == [2]
    assert th.get_num_threads() == 1  # the fixture's setting, restored


def test_missing_preset_and_timesteps_exit_2(tmp_path, capsys):
    assert main(["train", "--timesteps", "100", "--out", str(tmp_path), "--config", str(tmp_path / "no.yml")]) == 2
    assert "no.yml not found" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path)]) == 2
    assert "--timesteps" in capsys.readouterr().err


@pytest.mark.parametrize("algo", ["iqn", "ieqn"])
@pytest.mark.parametrize("name", ["iqn_maritime", "iqn_terrestrial", "quick"])
def test_shipped_presets_are_valid(algo, name):
    run, hyper = load_preset(PRESETS / f"{name}.yml", algo)
    assert run["n_slots"] == 21 and hyper["batch_size"] == 32 and hyper["learning_rate"] == 1e-4
    if name != "quick":
        assert hyper["buffer_size"] == 1_000_000 and hyper["target_update_interval"] == 10_000
        assert hyper["learning_starts"] == 2000 and hyper["exploration_initial_eps"] == 0.6


def test_step_conversion_matches_the_paper_curriculum():
    curriculum = paper_curriculum(stage_steps=500_000)
    # 21 slots: 7 / 4 / 3 worlds per VecEnv step in stages of 3 / 5 / 7 robots
    assert abs(timesteps_for(1_500_000, 21, curriculum) - 7_625_000) <= 21
    assert abs(joint_steps_after(7_625_000, 21, curriculum) - 1_500_000) <= 7
    assert joint_steps_after(21 * 10, 21, curriculum) == 70


def test_the_dense_curriculum_and_a_target_copy_in_joint_steps_follow_the_worlds(tmp_path, preset, capsys, monkeypatch):
    """The target is copied every 28 joint world steps: every 28 / worlds VecEnv steps as the curriculum repacks the
    21 slots into 7 / 4 / 3 / 2 worlds of 3 / 5 / 7 / 10 robots (the dense fourth stage)"""
    from sb3_guider import IQN

    copies = []
    real = IQN._update_target_network
    monkeypatch.setattr(
        IQN, "_update_target_network", lambda self: copies.append((self._n_calls, self.env.n_worlds)) or real(self)
    )
    preset.write_text(TINY + "curriculum: dense\ntarget_update_joint_steps: 28\n")
    out = tmp_path / "run"
    code, summary = _train(out, preset, capsys, "--timesteps", "1600")
    assert code == 0 and summary["stage"] == 3 and summary["joint_steps"] >= 180
    gaps: dict[int, set[int]] = {}
    for (before, worlds), (after, worlds_after) in itertools.pairwise(copies):
        if worlds == worlds_after:
            gaps.setdefault(worlds, set()).add(after - before)
    assert gaps == {7: {4}, 4: {7}, 3: {9}, 2: {14}}  # 28 * 21 // worlds transitions, // 21 slots
    run = json.loads((out / "run.json").read_text())
    assert run["curriculum"] == "dense" and run["target_update_joint_steps"] == 28


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("buffer_size: -5", "buffer_size must be a positive integer, got -5"),
        ("learning_starts: -1", "learning_starts must be an integer >= 0"),
    ],
)
def test_a_nonsense_size_in_the_preset_is_named(tmp_path, capsys, line, message):
    preset = tmp_path / "bad.yml"
    preset.write_text(f"{line}\n")
    assert main(["train", "--timesteps", "100", "--out", str(tmp_path / "run"), "--config", str(preset)]) == 2
    assert f"--config {preset}: {message}" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_the_replay_buffer_refuses_a_nonpositive_size():
    from gymnasium import spaces

    from sb3_guider import MultiRobotReplayBuffer

    with pytest.raises(ValueError, match="buffer_size must be a positive integer"):
        MultiRobotReplayBuffer(-5, spaces.Box(-1, 1, (3,)), spaces.Discrete(9))


def _scalar_tags(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    return set(EventAccumulator(str(folder)).Reload().Tags()["scalars"])


def test_train_shows_a_bar_and_a_short_run_still_writes_tensorboard_scalars(tmp_path, preset):
    import subprocess
    import sys

    tb, pgm = tmp_path / "tb", _tiny_pgm(tmp_path / "pgm.pt")
    common = ["train", "--env", "terrestrial", "--config", str(preset), "--stage-steps", "60", "--timesteps", "210"]
    command = [sys.executable, "-c", "import sys; from sb3_guider.cli import main; sys.exit(main(sys.argv[1:]))"]
    env_cmd = [*command, *common, "--tensorboard", str(tb)]
    guided = subprocess.run([*env_cmd, "--out", str(tmp_path / "g"), "--guidance", str(pgm)], capture_output=True, text=True)
    assert guided.returncode == 0, guided.stderr[-2000:]
    assert "train g: 100%" in guided.stderr and "210/210" in guided.stderr  # the bar, on stderr
    plain = subprocess.run([*env_cmd, "--out", str(tmp_path / "p"), "--no-progress"], capture_output=True, text=True)
    assert plain.returncode == 0 and "210/210" not in plain.stderr
    # the default --log-interval 200 is never reached in 210 slot steps: the final dump still writes the scalars
    assert sorted(p.name for p in tb.iterdir()) == ["IQN_1", "PGM-IQN_1"]  # a guided run is told apart
    for run in ("IQN_1", "PGM-IQN_1"):
        assert {"train/loss", "rollout/exploration_rate"} <= _scalar_tags(tb / run)


def test_a_resumed_run_counts_the_episodes_of_an_uninterrupted_one(tmp_path, preset, capsys, monkeypatch):
    from sb3_guider import MultiRobotVecEnv
    from sb3_guider.experiments import training as train

    # Episodes of 2 steps (the cap; nobody arrives 30 m away in 2 steps): every world ends all its robots' episodes
    # every second VecEnv step whatever the actions, so the counts do not depend on what the policy does.
    def two_step_worlds(env, n_slots, stage_steps, seed, curriculum="paper"):
        assert curriculum == "paper"
        return MultiRobotVecEnv(
            env, curriculum=paper_curriculum(currents=False, stage_steps=stage_steps), n_slots=n_slots, seed=seed, max_steps=2
        )

    monkeypatch.setattr(train, "curriculum_vec_env", two_step_worlds)

    def run(out, timesteps):
        args = ["train", "--env", "terrestrial", "--out", str(out), "--config", str(preset), "--stage-steps", "1000000"]
        code = main(
            [*args, "--checkpoint-every", "420", "--curve-every", "30", "--timesteps", str(timesteps), "--no-progress"]
        )
        assert code == 0, capsys.readouterr().err
        return read_curve(out / "curve.csv")

    whole = run(tmp_path / "whole", 840)  # 40 VecEnv steps of 21 slots, rows at steps 30 and 40
    assert [(r["num_timesteps"], r["episodes"]) for r in whole] == [(630, 21 * 15), (840, 21 * 20)]
    # Stopped after step 25 (its checkpoint at step 20, no curve row before): the rerun resumes from step 20
    stopped = run(tmp_path / "resumed", 525)
    assert [r["num_timesteps"] for r in stopped] == [525]  # only the end-of-training row, after the checkpoint
    resumed = run(tmp_path / "resumed", 840)
    assert [(r["num_timesteps"], r["episodes"]) for r in resumed] == [(r["num_timesteps"], r["episodes"]) for r in whole]


@pytest.mark.parametrize("damaged", ["rl_model_210_steps.zip", "rl_model_replay_buffer_210_steps.pkl"])
def test_a_truncated_newest_checkpoint_falls_back_to_the_previous_complete_one(tmp_path, preset, capsys, damaged):
    out = tmp_path / "run"
    code, _ = _train(out, preset, capsys, "--timesteps", "210", "--keep-buffers", "0")
    assert code == 0
    path = out / "checkpoints" / damaged
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # cut short; its clock JSON is there
    with pytest.warns(UserWarning, match=f"checkpoint file {path} cannot be loaded .*trying the previous") as caught:
        code, resumed = _train(out, preset, capsys, "--timesteps", "315", "--keep-buffers", "0")
    assert code == 0 and resumed["resumed_from"].endswith("rl_model_105_steps.zip") and resumed["num_timesteps"] == 315
    assert len([w for w in caught if "cannot be loaded" in str(w.message)]) == 1
    # with nothing older to fall back to, the error names the damaged files (and does not start over)
    for older in (out / "checkpoints").glob("rl_model_replay_buffer_*_steps.pkl"):
        older.write_bytes(b"")
    with pytest.warns(UserWarning, match="cannot be loaded"):
        code, err = _train(out, preset, capsys, "--timesteps", "420", "--keep-buffers", "0")
    assert code == 2 and "no checkpoint in" in err
    assert "rl_model_replay_buffer_315_steps.pkl (" in err and "rl_model_replay_buffer_105_steps.pkl (" in err


def test_training_time_guidance_options_reach_pgm_guidance_and_run_json(tmp_path, preset, capsys, monkeypatch):
    import sb3_guider.guidance as guidance

    pgm = PolicyGuidanceModel(PGMConfig(d_model=16, n_heads=2, n_layers=1, d_ff=32, safety_head=True)).save(tmp_path / "p.pt")
    seen = []

    class Recording(guidance.PGMGuidance):
        def __init__(self, *args, **kwargs):
            seen.append(kwargs)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(guidance, "PGMGuidance", Recording)
    flags = ("--guidance", str(pgm), "--guidance-veto", "0.4", "--guided-exploration", "--guidance-mode", "additive")
    code, summary = _train(tmp_path / "run", preset, capsys, "--timesteps", "210", *flags)
    assert code == 0 and summary["num_timesteps"] == 210
    options = {"mode": "additive", "veto_threshold": 0.4, "guided_exploration": True}
    assert {k: seen[0][k] for k in options} == options
    assert json.loads((tmp_path / "run" / "run.json").read_text())["guidance"]["options"] == options
    plain = tmp_path / "plain"  # the defaults leave run.json as earlier guided runs wrote it
    assert _train(plain, preset, capsys, "--timesteps", "105", "--guidance", str(pgm))[0] == 0
    assert "options" not in json.loads((plain / "run.json").read_text())["guidance"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--guided-exploration"], "need --guidance PGM"),
        (["--guidance", "PGM", "--guidance-veto", "0.5"], "has no safety head"),
        (["--guidance", "PGM", "--guidance-veto", "1.5"], "--guidance-veto must be in (0, 1)"),
    ],
)
def test_bad_training_time_guidance_options_exit_2(tmp_path, preset, capsys, extra, message):
    pgm = str(_tiny_pgm(tmp_path / "pgm.pt"))  # no safety head
    code, err = _train(tmp_path / "run", preset, capsys, "--timesteps", "105", *[pgm if a == "PGM" else a for a in extra])
    assert code == 2 and message in err


def test_training_runs_from_python_with_typed_settings(tmp_path, preset):
    from sb3_guider.experiments.training import TrainSettings, run_train

    settings = TrainSettings(out=str(tmp_path / "run"), env="terrestrial", config=str(preset), timesteps=105,
                             stage_steps=60, checkpoint_every=105, progress=False)  # fmt: skip
    summary = run_train(settings)
    assert summary["num_timesteps"] == 105 and (tmp_path / "run" / "final_model.zip").is_file()
    with pytest.raises(ValueError, match="--threads must be >= 1"):
        run_train(TrainSettings(out=str(tmp_path / "bad"), config=str(preset), timesteps=105, threads=0))
