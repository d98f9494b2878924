"""Gymnasium registration of ``guider/Maritime-v0`` and ``guider/Terrestrial-v0``.

Gymnasium 1.x no longer loads plugin entry points, so the ids are registered when ``guider_envs`` (or
``sb3_guider``) is imported; ``gym.make("guider_envs:guider/Maritime-v0")`` imports the package by itself.
"""

from __future__ import annotations

import gymnasium as gym

ENV_IDS = ("guider/Maritime-v0", "guider/Terrestrial-v0")


def register_envs() -> None:
    """Register the gymnasium ids (idempotent)."""
    for env_id, world in zip(ENV_IDS, ("maritime", "terrestrial"), strict=False):
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="guider_envs.navigation_env:NavigationEnv",
                kwargs={"world": world},
                disable_env_checker=False,
            )


register_envs()
