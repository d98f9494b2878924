"""guider_envs: the Maritime and Terrestrial multi-robot navigation simulators of GUIDER.

The engine (config, scenarios, world, observation, curriculum) needs numpy only. The API facades load on first use:
``NavigationEnv`` (gymnasium) and ``MultiRobotParallelEnv`` (PettingZoo); rendering needs matplotlib. The gymnasium
ids ``guider/Maritime-v0`` and ``guider/Terrestrial-v0`` are registered at import when gymnasium is installed.
"""

from typing import Any

from guider_envs.config import (
    MARITIME_PHYSICS,
    REWARD_PRESETS,
    TERRESTRIAL_PHYSICS,
    WORLD_PHYSICS,
    PhysicsConfig,
    RewardConfig,
    ScenarioConfig,
    SpawnRules,
    resolve_world,
    reward_preset,
)
from guider_envs.curriculum import (
    CURRICULA,
    Curriculum,
    CurriculumStage,
    dense_curriculum,
    named_curriculum,
    paper_curriculum,
    reference_curriculum,
)
from guider_envs.observation import (
    DEFAULT_LAYOUT,
    ObservationLayout,
    Situation,
    decode_situation,
    decode_situations,
    min_clearance,
)
from guider_envs.scenario import Scenario, ScenarioError, generate_scenario
from guider_envs.world import N_ACTIONS, BatchedWorld, StepResult

__version__ = "0.1.0"

__all__ = [
    "CURRICULA",
    "DEFAULT_LAYOUT",
    "MARITIME_PHYSICS",
    "N_ACTIONS",
    "REWARD_PRESETS",
    "TERRESTRIAL_PHYSICS",
    "WORLD_PHYSICS",
    "BatchedWorld",
    "Curriculum",
    "CurriculumStage",
    "MultiRobotParallelEnv",
    "NavigationEnv",
    "ObservationLayout",
    "PhysicsConfig",
    "RewardConfig",
    "Scenario",
    "ScenarioConfig",
    "ScenarioError",
    "Situation",
    "SpawnRules",
    "StepResult",
    "decode_situation",
    "decode_situations",
    "dense_curriculum",
    "generate_scenario",
    "min_clearance",
    "named_curriculum",
    "paper_curriculum",
    "reference_curriculum",
    "resolve_world",
    "reward_preset",
]
_LAZY = {"NavigationEnv": "guider_envs.navigation_env", "MultiRobotParallelEnv": "guider_envs.parallel_env"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'guider_envs' has no attribute {name!r}")


try:
    import gymnasium  # noqa: F401
except ImportError:  # the numpy-only engine still works
    pass
else:
    import guider_envs.registration  # noqa: F401  (registers the gymnasium ids)
