"""Hand-built observations and scene generators for the baseline tests."""

from __future__ import annotations

import numpy as np

from guider_envs import DEFAULT_LAYOUT, ScenarioConfig
from sb3_guider import MultiRobotVecEnv


def make_obs(goal=(0.0, 0.0), velocity=(0.0, 0.0), obstacles=(), robots=(), obstacle_slots=None, robot_slots=None):
    """
    One 39-D observation; ``obstacles`` are ``(x, y, r)``, ``robots`` are ``(x, y, vx, vy)``, put in slots 0, 1, ...
    unless ``*_slots`` name the slots.
    """
    obs = np.zeros(DEFAULT_LAYOUT.size)
    obs[DEFAULT_LAYOUT.goal] = goal
    obs[DEFAULT_LAYOUT.velocity] = velocity
    obstacle_view = obs[DEFAULT_LAYOUT.obstacles].reshape(-1, 3)  # views into obs
    robot_view = obs[DEFAULT_LAYOUT.robots].reshape(-1, 4)
    for slot, obstacle in zip(obstacle_slots or range(len(obstacles)), obstacles, strict=True):
        obstacle_view[slot] = obstacle
    for slot, robot in zip(robot_slots or range(len(robots)), robots, strict=True):
        robot_view[slot] = robot
    return obs


def random_scenes(n, seed=0, near=False):
    """
    Random observations without contact (every clearance > 5 cm, as for an active robot).

    :param near: Put every object 2-5 m from the robot, which fills most velocities with cones.
    """
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, DEFAULT_LAYOUT.size))
    obs[:, DEFAULT_LAYOUT.goal] = rng.uniform(-30, 30, (n, 2))
    obs[:, DEFAULT_LAYOUT.velocity] = rng.uniform(-2, 2, (n, 2))
    obstacles = obs[:, DEFAULT_LAYOUT.obstacles].reshape(n, -1, 3)
    robots = obs[:, DEFAULT_LAYOUT.robots].reshape(n, -1, 4)
    for slots, radius, contact in ((obstacles, 1.0, 1.8), (robots, None, 1.6)):
        k = slots.shape[1]
        distance = rng.uniform(contact + 0.05, 5.0 if near else 14.0, (n, k))
        angle = rng.uniform(-np.pi, np.pi, (n, k))
        present = rng.random((n, k)) < (1.0 if near else 0.6)
        slots[..., 0] = np.where(present, distance * np.cos(angle), 0.0)
        slots[..., 1] = np.where(present, distance * np.sin(angle), 0.0)
        if radius is not None:
            slots[..., 2] = np.where(present, radius, 0.0)
        else:
            slots[..., 2:] = np.where(present[..., None], rng.uniform(-2, 2, (n, k, 2)), 0.0)
    obs[:, DEFAULT_LAYOUT.obstacles] = obstacles.reshape(n, -1)
    obs[:, DEFAULT_LAYOUT.robots] = robots.reshape(n, -1)
    return obs


def terrestrial_env(n_worlds=2, max_steps=100, seed=0):
    return MultiRobotVecEnv(
        "terrestrial",
        ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=0),
        n_worlds=n_worlds,
        max_steps=max_steps,
        seed=seed,
    )


def env_observations(controller, n_steps=40, seed=0):
    """Observations met while ``controller`` drives a small terrestrial env (inactive zero rows included)."""
    env = terrestrial_env(n_worlds=2, max_steps=n_steps, seed=seed)
    obs = env.reset()
    seen = []
    for _ in range(n_steps):
        seen.append(obs)
        obs, _, _, _ = env.step(controller.predict(obs)[0])
    return np.concatenate(seen)


def first_episode_outcomes(policy, n_worlds=10, max_steps=360, seed=0):
    """
    Run every slot of a terrestrial env (3 robots, 2 obstacles) to the end of its first episode.

    :return: per-slot success and collision flags.
    """
    env = terrestrial_env(n_worlds=n_worlds, max_steps=max_steps, seed=seed)
    obs = env.reset()
    success = np.zeros(env.num_envs, dtype=bool)
    collided = np.zeros(env.num_envs, dtype=bool)
    finished = np.zeros(env.num_envs, dtype=bool)
    while not finished.all():
        obs, _, dones, infos = env.step(policy(obs))
        for slot in np.flatnonzero(dones & ~finished):
            success[slot], collided[slot] = infos[slot]["is_success"], infos[slot]["collided"]
            finished[slot] = True
    return success, collided
