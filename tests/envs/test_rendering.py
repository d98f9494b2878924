import numpy as np
import pytest
from PIL import Image

from guider_envs import MARITIME_PHYSICS, TERRESTRIAL_PHYSICS, BatchedWorld, ScenarioConfig
from guider_envs.rendering import render_world, robot_colors, rollout_frames, save_episode

from .helpers import make_scenario, world_with

SMALL = {"size_inches": 3.0, "dpi": 40}  # 120 x 120 frames keep the tests fast
FORWARD = 7  # full throttle, straight ahead


def make_world(physics=MARITIME_PHYSICS, record=True, max_steps=1000, seed=0):
    config = ScenarioConfig() if physics.currents else ScenarioConfig(n_vortices=0)
    world = BatchedWorld(2, config, physics, max_steps=max_steps, seed=seed, record_trajectories=record)
    world.reset()
    return world


def forward(world, n):
    for _ in range(n):
        world.step(np.full((world.n_worlds, world.n_robots), FORWARD))


@pytest.mark.parametrize("physics", [MARITIME_PHYSICS, TERRESTRIAL_PHYSICS])
def test_frame_shape_and_dtype(physics):
    world = make_world(physics)
    frame = render_world(world, 1, **SMALL)
    assert frame.shape == (120, 120, 3)
    assert frame.dtype == np.uint8
    assert frame.flags.owndata  # a copy, not a view of the released canvas
    assert render_world(world).shape == (600, 600, 3)  # the default size


def test_frame_changes_when_robots_move():
    world = make_world()
    before = render_world(world, 0, **SMALL)
    start = world.positions_xy(0)
    forward(world, 5)
    assert not np.allclose(world.positions_xy(0), start)
    assert not np.array_equal(render_world(world, 0, **SMALL), before)


def test_trajectories_are_drawn_only_when_recorded():
    recorded, plain = make_world(record=True), make_world(record=False)
    forward(recorded, 8)
    forward(plain, 8)
    np.testing.assert_allclose(recorded.positions, plain.positions)
    with_paths = render_world(recorded, 0, **SMALL)
    without = render_world(plain, 0, **SMALL)
    assert not np.array_equal(with_paths, without)
    np.testing.assert_array_equal(render_world(recorded, 0, show_trajectories=False, **SMALL), without)
    np.testing.assert_array_equal(render_world(plain, 0, show_trajectories=True, **SMALL), without)


def test_current_is_drawn_only_in_worlds_with_vortices():
    maritime = make_world(MARITIME_PHYSICS)
    assert not np.array_equal(render_world(maritime, **SMALL), render_world(maritime, show_current=False, **SMALL))
    terrestrial = make_world(TERRESTRIAL_PHYSICS)
    np.testing.assert_array_equal(render_world(terrestrial, **SMALL), render_world(terrestrial, show_current=False, **SMALL))


def test_inactive_robots_are_marked_differently_when_reached_or_collided():
    scenario = make_scenario(starts=[[10, 10], [30, 30]], goals=[[40, 40], [5, 40]], headings=[0, 0], speeds=[0, 0])
    world = world_with(scenario, TERRESTRIAL_PHYSICS)
    live = render_world(world, **SMALL)
    world.active[0, 0] = False
    world.reached[0, 0] = True
    reached = render_world(world, **SMALL)
    world.reached[0, 0] = False
    world.collided[0, 0] = True
    collided = render_world(world, **SMALL)
    assert not np.array_equal(live, reached)
    assert not np.array_equal(live, collided)
    assert not np.array_equal(reached, collided)


def test_robot_colors_are_stable_rgba():
    colors = robot_colors(12)
    assert colors.shape == (12, 4)
    np.testing.assert_array_equal(colors[10], colors[0])  # tab10 cycles


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"index": 2}, "index"), ({"index": -1}, "index"), ({"size_inches": 0.0}, "size_inches"), ({"dpi": 0}, "dpi")],
)
def test_render_world_rejects_bad_arguments(kwargs, match):
    world = make_world()
    with pytest.raises(ValueError, match=match):
        render_world(world, **kwargs)


def synthetic_frames(n, shape=(20, 30, 3)):
    return [np.full(shape, 40 * k, dtype=np.uint8) for k in range(n)]


@pytest.mark.parametrize("name", ["ep", "ep.gif", "ep.png"])
def test_save_episode_writes_png_and_gif(tmp_path, name):
    frames = synthetic_frames(5)
    frames[-1][3, 4] = (255, 0, 0)
    png, gif = save_episode(frames, tmp_path / "a" / "b" / name, fps=4.0)
    assert (png, gif) == (tmp_path / "a" / "b" / "ep.png", tmp_path / "a" / "b" / "ep.gif")
    with Image.open(png) as image:
        np.testing.assert_array_equal(np.asarray(image.convert("RGB")), frames[-1])
    with Image.open(gif) as image:
        assert image.n_frames == 5
        assert image.size == (30, 20)
        assert image.info["loop"] == 0
        assert image.info["duration"] == 250


def test_save_episode_keeps_dots_in_the_name(tmp_path):
    png, gif = save_episode(synthetic_frames(2), str(tmp_path / "run.v2"))
    assert (png.name, gif.name) == ("run.v2.png", "run.v2.gif")
    assert png.exists()
    assert gif.exists()


@pytest.mark.parametrize(
    ("frames", "kwargs", "match"),
    [
        ([], {}, "at least one frame"),
        (synthetic_frames(1) + synthetic_frames(1, (21, 30, 3)), {}, "one shape"),
        ([np.zeros((20, 30))], {}, "shape"),
        ([np.zeros((20, 30, 3))], {}, "uint8"),
        (synthetic_frames(2), {"fps": 0.0}, "fps"),
    ],
)
def test_save_episode_rejects_bad_input(tmp_path, frames, kwargs, match):
    with pytest.raises(ValueError, match=match):
        save_episode(frames, tmp_path / "ep", **kwargs)


def test_rollout_frames_renders_every_nth_step_plus_first_and_last():
    world = make_world(max_steps=11)
    frames = rollout_frames(world, lambda obs: np.full(obs.shape[:2], FORWARD), index=1, every=4, **SMALL)
    steps = int(world.steps[1])
    assert not world.active[1].any()  # ran until the step cap (or earlier arrivals and collisions)
    assert steps <= 11
    assert len(frames) == 1 + steps // 4 + (steps % 4 != 0)
    assert all(frame.shape == (120, 120, 3) for frame in frames)


def test_rollout_frames_stops_at_max_steps_and_validates():
    world = make_world()
    frames = rollout_frames(world, lambda obs: np.full(obs.shape[:2], 4), max_steps=3, **SMALL)
    assert world.steps.tolist() == [3, 3]
    assert len(frames) == 4
    with pytest.raises(ValueError, match="every"):
        rollout_frames(world, lambda obs: np.full(obs.shape[:2], 4), every=0)
    with pytest.raises(ValueError, match="shape"):
        rollout_frames(world, lambda obs: np.zeros(3, dtype=int), max_steps=1, **SMALL)
