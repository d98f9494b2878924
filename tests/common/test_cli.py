import json

import numpy as np
from PIL import Image

from guider_envs import TERRESTRIAL_PHYSICS, BatchedWorld, ScenarioConfig
from guider_envs.scripted import steer_to_goal
from sb3_guider import MultiRobotVecEnv
from sb3_guider.cli import main


def test_steer_to_goal_reaches_goals_in_an_empty_world():
    world = BatchedWorld(
        8,
        ScenarioConfig(n_robots=2, n_obstacles=0, n_vortices=0, min_start_goal=30),
        TERRESTRIAL_PHYSICS,
        max_steps=200,
        seed=0,
    )
    world.reset()
    while world.active.any() and world.steps[0] < 200:
        world.step(steer_to_goal(world.observe()))
    assert world.reached.mean() >= 0.75  # only robot-robot collisions can stop it


def test_demo_writes_png_and_gif(tmp_path, capsys):
    code = main(
        [
            "demo",
            "--world",
            "terrestrial",
            "--robots",
            "3",
            "--obstacles",
            "2",
            "--max-steps",
            "40",
            "--every",
            "10",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["robots"] == 3 and 1 <= summary["steps"] <= 40
    with Image.open(summary["gif"]) as gif:
        assert gif.n_frames >= 2
    assert Image.open(summary["png"]).size[0] > 100


def test_demo_bad_input_is_a_clear_error(tmp_path, capsys):
    assert main(["demo", "--robots", "0", "--out", str(tmp_path)]) == 2
    assert "n_robots" in capsys.readouterr().err


def test_vec_env_renders_one_frame_per_world():
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=2, render_mode="rgb_array", seed=0)
    venv.reset()
    venv.step(np.zeros(6, dtype=int))
    frames = venv.get_images()
    assert len(frames) == 2 and frames[0].shape == frames[1].shape and frames[0].dtype == np.uint8
    assert not np.array_equal(frames[0], frames[1])
    tiled = venv.render(mode="rgb_array")
    assert tiled.shape[0] * tiled.shape[1] == 2 * frames[0].shape[0] * frames[0].shape[1]  # the two worlds tiled


def _subparsers():
    import argparse

    from sb3_guider.cli import build_parser

    parser = build_parser()
    return parser, next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


COMMANDS = ("demo", "evaluate", "evolve", "distill", "train", "tune", "reproduce")


def test_every_option_has_help_and_shows_its_default():
    _, commands = _subparsers()
    for name in COMMANDS:
        command = commands[name]
        bare = [a.option_strings[-1] for a in command._actions if a.option_strings and not a.help]
        assert bare == [], f"guider {name}: options without help"
        assert "(default: " in command.format_help(), name


def test_env_and_world_are_one_option_in_every_command():
    parser, _ = _subparsers()
    assert parser.parse_args(["demo", "--env", "terrestrial"]).world == "terrestrial"
    assert parser.parse_args(["demo", "--world", "terrestrial"]).world == "terrestrial"
    for argv in (["train", "--out", "x"], ["distill", "--out", "x"], ["evolve", "--checkpoint", "m.zip"], ["reproduce"]):
        assert parser.parse_args([*argv, "--world", "terrestrial"]).env == "terrestrial", argv[0]
        assert parser.parse_args([*argv, "--env", "terrestrial"]).env == "terrestrial", argv[0]


def test_guider_alone_lists_the_commands_and_version(capsys):
    import pytest

    assert main([]) == 2
    err = capsys.readouterr().err
    assert all(f"    {name}" in err for name in COMMANDS) and "Traceback" not in err
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    from sb3_guider import __version__

    assert capsys.readouterr().out.strip() == f"guider (sb3-guider) {__version__}"
