"""Off-screen rendering of one world of a :class:`BatchedWorld` to RGB frames, and saving episodes as PNG + GIF.

Figures are built with :class:`matplotlib.figure.Figure` on an Agg canvas, never through ``pyplot``: nothing is
registered globally, no window can open, and a frame's figure is released as soon as its pixels are copied out.
Everything per robot, obstacle or vortex is drawn with one collection each (no Python loop over entities).

What a frame shows:

* the vortex current (Maritime only) as unit arrows on a grid, coloured by speed on a log scale, and the vortex
  cores, red for clockwise and blue for counter-clockwise circulation, with a rotation-arrow marker;
* obstacles as filled grey discs of their true radius;
* every robot as a disc of ``robot_radius`` with a heading line, in its own colour; its goal as a star of the same
  colour inside a dashed circle of ``goal_radius``; its trajectory so far (when the world records trajectories);
* inactive robots greyed out, with a check mark when they arrived and a cross when they collided (a robot
  stopped by the step cap is only greyed).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from guider_envs.world import BatchedWorld

CURRENT_GRID = 25  # arrows per side of the current field
_CLOCKWISE_COLOR = "tab:red"
_COUNTER_CLOCKWISE_COLOR = "tab:blue"
_INACTIVE_GREY = np.array([0.6, 0.6, 0.6, 1.0])


def _check_world_index(world: BatchedWorld, index: int) -> int:
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
        raise ValueError(f"index must be an integer, got {index!r}")
    if not 0 <= index < world.n_worlds:
        raise ValueError(f"index must be in [0, {world.n_worlds}) for a world batch of {world.n_worlds}, got {index}")
    return int(index)


def robot_colors(n_robots: int) -> np.ndarray:
    """
    The RGBA colour of each robot, ``(n_robots, 4)``: the ``tab10`` cycle, so robot ``i`` keeps its colour across
    frames and episodes.

    :param n_robots: Number of robots.
    """
    return np.asarray(colormaps["tab10"](np.arange(n_robots) % 10))


def _draw_currents(ax: Any, world: BatchedWorld, index: int, map_size: float) -> None:
    physics = world.physics
    spacing = map_size / CURRENT_GRID
    ticks = (np.arange(CURRENT_GRID) + 0.5) * spacing  # cell centres, so no arrow sits on the map border
    gx, gy = np.meshgrid(ticks, ticks)
    points = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    current = world.current_at(index, points)
    speed = np.hypot(current[:, 0], current[:, 1])
    # The Rankine field spans two orders of magnitude (v_edge at the core, ~v_edge r_c / d far away): draw the
    # direction with unit arrows and the speed as colour on a log scale, or the far field would be invisible.
    direction = current / np.maximum(speed, 1e-12)[:, None]
    v_max = max(physics.vortex_edge_speed[1], 1e-2)
    norm = LogNorm(vmin=v_max / 1000.0, vmax=v_max, clip=True)
    ax.quiver(
        points[:, 0],
        points[:, 1],
        direction[:, 0],
        direction[:, 1],
        np.maximum(speed, v_max / 1000.0),
        cmap="Blues",
        norm=norm,
        angles="xy",
        scale_units="xy",
        scale=1.0 / (0.6 * spacing),
        width=0.0025,
        alpha=0.7,
        zorder=1,
    )
    centers = world.vortex_centers[index]
    colors = np.where(world.vortex_clockwise[index], _CLOCKWISE_COLOR, _COUNTER_CLOCKWISE_COLOR)
    xy = np.stack([centers.real, centers.imag], axis=-1)
    core = 2 * physics.vortex_core_radius
    ax.add_collection(
        EllipseCollection(
            core, core, 0.0, units="xy", offsets=xy, offset_transform=ax.transData, facecolors=colors, alpha=0.5, zorder=2
        )
    )
    clockwise = world.vortex_clockwise[index]
    for mask, marker, color in (
        (clockwise, r"$\circlearrowright$", _CLOCKWISE_COLOR),
        (~clockwise, r"$\circlearrowleft$", _COUNTER_CLOCKWISE_COLOR),
    ):
        if mask.any():
            ax.scatter(xy[mask, 0], xy[mask, 1], s=260, marker=marker, color=color, linewidths=0.5, zorder=2)


def render_world(
    world: BatchedWorld,
    index: int = 0,
    *,
    show_current: bool = True,
    show_trajectories: bool = True,
    size_inches: float = 6.0,
    dpi: int = 100,
) -> np.ndarray:
    """
    Render one world of a batch as an RGB image.

    :param world: The engine to draw from (its present state; nothing is stepped).
    :param index: Which world of the batch.
    :param show_current: Draw the current field and the vortex cores (only where the physics has currents and the
        world has vortices).
    :param show_trajectories: Draw each robot's path since the last reset; needs ``record_trajectories=True`` on the
        engine, otherwise nothing is drawn.
    :param size_inches: Side of the square figure (inches).
    :param dpi: Resolution; the frame is ``round(size_inches * dpi)`` pixels square.
    :return: ``(H, W, 3)`` uint8 frame.
    """
    index = _check_world_index(world, index)
    if (
        isinstance(size_inches, bool)
        or not isinstance(size_inches, (int, float))
        or not math.isfinite(size_inches)
        or size_inches <= 0
    ):
        raise ValueError(f"size_inches must be a positive finite number, got {size_inches!r}")
    if isinstance(dpi, bool) or not isinstance(dpi, (int, np.integer)) or dpi < 1:
        raise ValueError(f"dpi must be a positive integer, got {dpi!r}")
    physics = world.physics
    map_size = world.scenario_config.map_size
    margin = 0.03 * map_size

    fig = Figure(figsize=(size_inches, size_inches), dpi=int(dpi), layout="constrained")
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_xlim(-margin, map_size + margin)
    ax.set_ylim(-margin, map_size + margin)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.add_line(Line2D([0, map_size, map_size, 0, 0], [0, 0, map_size, map_size, 0], color="0.3", linewidth=0.8, zorder=0))

    has_current = show_current and physics.currents and world.n_vortices > 0
    if has_current:
        _draw_currents(ax, world, index, map_size)

    if world.n_obstacles:
        obstacles = world.obstacles[index]
        diameters = 2 * world.obstacle_radii[index]
        ax.add_collection(
            EllipseCollection(
                diameters,
                diameters,
                0.0,
                units="xy",
                offsets=np.stack([obstacles.real, obstacles.imag], axis=-1),
                offset_transform=ax.transData,
                facecolors="0.35",
                edgecolors="0.1",
                zorder=2,
            )
        )

    colors = robot_colors(world.n_robots)
    goals = np.stack([world.goals[index].real, world.goals[index].imag], axis=-1)
    goal_d = 2 * physics.goal_radius
    ax.add_collection(
        EllipseCollection(
            goal_d,
            goal_d,
            0.0,
            units="xy",
            offsets=goals,
            offset_transform=ax.transData,
            facecolors="none",
            edgecolors=colors,
            linestyles="--",
            linewidths=1.0,
            zorder=2,
        )
    )
    ax.scatter(goals[:, 0], goals[:, 1], s=140, marker="*", c=colors, edgecolors="k", linewidths=0.5, zorder=3)

    if show_trajectories and world.trajectories is not None:
        path = world.trajectory(index)  # (T, R, 2)
        if len(path) > 1:
            ax.add_collection(
                LineCollection(list(path.transpose(1, 0, 2)), colors=colors, linewidths=1.2, alpha=0.8, zorder=3)
            )

    active = world.active[index]
    reached = world.reached[index] & ~world.collided[index]  # a collision in the arrival step counts as a collision
    collided = world.collided[index]
    positions = world.positions_xy(index)
    # Inactive robots: half-way to grey, so the colour still tells whose goal was theirs.
    faces = np.where(active[:, None], colors, 0.5 * colors + 0.5 * _INACTIVE_GREY)
    faces[:, 3] = np.where(active, 0.9, 0.6)
    robot_d = 2 * physics.robot_radius
    ax.add_collection(
        EllipseCollection(
            robot_d,
            robot_d,
            0.0,
            units="xy",
            offsets=positions,
            offset_transform=ax.transData,
            facecolors=faces,
            edgecolors="k",
            linewidths=0.8,
            zorder=4,
        )
    )
    heading = world.headings[index]
    tips = positions + 2.0 * physics.robot_radius * np.stack([heading.real, heading.imag], axis=-1)
    ax.add_collection(LineCollection(list(np.stack([positions, tips], axis=1)), colors="k", linewidths=1.5, zorder=5))
    if reached.any():
        ax.scatter(positions[reached, 0], positions[reached, 1], s=120, marker=r"$\checkmark$", color="darkgreen", zorder=6)
    if collided.any():
        ax.scatter(
            positions[collided, 0], positions[collided, 1], s=120, marker="X", color="darkred", edgecolors="w", zorder=6
        )

    if has_current:
        handles = [
            Line2D(
                [],
                [],
                linestyle="none",
                marker=r"$\circlearrowright$",
                markersize=12,
                color=_CLOCKWISE_COLOR,
                label="clockwise",
            ),
            Line2D(
                [],
                [],
                linestyle="none",
                marker=r"$\circlearrowleft$",
                markersize=12,
                color=_COUNTER_CLOCKWISE_COLOR,
                label="counter-cw",
            ),
        ]
        ax.legend(handles=handles, loc="upper right", fontsize="x-small", framealpha=0.7)
    kind = "maritime" if physics.currents else "terrestrial"
    ax.set_title(
        f"{kind} | step {int(world.steps[index])} | active {int(active.sum())}  "
        f"reached {int(reached.sum())}  collided {int(collided.sum())}",
        fontsize="medium",
    )

    canvas.draw()
    frame = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    fig.clear()  # drop the artists now; the figure is not registered anywhere, so it is collected with the canvas
    return frame


def _episode_paths(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    base = Path(path)
    if base.suffix.lower() in (".png", ".gif"):
        base = base.with_suffix("")
    # Append rather than with_suffix: "run.v2" must become "run.v2.png", not "run.png".
    return base.with_name(base.name + ".png"), base.with_name(base.name + ".gif")


def save_episode(frames: Sequence[np.ndarray], path: str | os.PathLike[str], fps: float = 4.0) -> tuple[Path, Path]:
    """
    Save an episode's frames as ``<path>.png`` (the last frame) and ``<path>.gif`` (all frames, looping forever).

    Pillow merges consecutive identical frames of a GIF into one longer frame, so the GIF can hold fewer frames than
    given when the world did not change between two of them (the total duration is unchanged).

    :param frames: ``(H, W, 3)`` uint8 frames, all of one shape (e.g. from :func:`render_world`).
    :param path: Output path without suffix, or with ``.png`` / ``.gif`` (stripped). Parent folders are created.
    :param fps: Frames per second of the GIF.
    :return: The PNG and GIF paths.
    """
    from PIL import Image  # Pillow is only needed here; keep importing the rendering module cheap

    if len(frames) == 0:
        raise ValueError("save_episode needs at least one frame, got an empty sequence")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be a positive finite number, got {fps!r}")
    arrays = [np.asarray(frame) for frame in frames]
    shape = arrays[0].shape
    if len(shape) != 3 or shape[-1] != 3:
        raise ValueError(f"frames must have shape (H, W, 3), frame 0 has shape {shape}")
    for i, frame in enumerate(arrays):
        if frame.shape != shape:
            raise ValueError(f"all frames must have one shape: frame 0 is {shape}, frame {i} is {frame.shape}")
        if frame.dtype != np.uint8:
            raise ValueError(f"frames must be uint8, frame {i} is {frame.dtype}")
    png, gif = _episode_paths(path)
    png.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.ascontiguousarray(frame)) for frame in arrays]
    images[-1].save(png)
    images[0].save(gif, save_all=True, append_images=images[1:], duration=max(1, round(1000.0 / fps)), loop=0)
    return png, gif


def rollout_frames(
    world: BatchedWorld,
    policy: Callable[[np.ndarray], np.ndarray],
    index: int = 0,
    max_steps: int | None = None,
    every: int = 1,
    **render_kwargs: Any,
) -> list[np.ndarray]:
    """
    Step the whole batch with ``policy`` and render world ``index`` along the way.

    The world is not reset: call ``world.reset(...)`` (or ``load_scenario``) first. Stepping stops when world
    ``index`` has no active robot left (the engine's own step cap guarantees that) or after ``max_steps`` steps.

    :param world: The engine, already reset.
    :param policy: Maps observations ``(n_worlds, n_robots, obs_size)`` to integer actions ``(n_worlds, n_robots)``.
    :param index: Which world to render.
    :param max_steps: Optional bound on the number of steps taken here.
    :param every: Render every ``every``-th step; the first and the last frame are always rendered.
    :param render_kwargs: Passed on to :func:`render_world` (``show_current``, ``size_inches``, ...).
    :return: The frames, the initial state first.
    """
    index = _check_world_index(world, index)
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise ValueError(f"every must be a positive integer, got {every!r}")
    if max_steps is not None and (
        isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 0
    ):
        raise ValueError(f"max_steps must be None or a non-negative integer, got {max_steps!r}")
    frames = [render_world(world, index, **render_kwargs)]
    steps = 0
    last_rendered = 0
    while world.active[index].any() and (max_steps is None or steps < max_steps):
        world.step(policy(world.observe()))
        steps += 1
        if steps % every == 0:
            frames.append(render_world(world, index, **render_kwargs))
            last_rendered = steps
    if last_rendered != steps:
        frames.append(render_world(world, index, **render_kwargs))
    return frames
