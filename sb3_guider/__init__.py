"""sb3_guider: GUIDER for Stable-Baselines3 (knowledge-guided distributional RL for multi-robot navigation)."""

import guider_envs.registration  # noqa: F401  (registers the gymnasium ids)
from sb3_guider.baselines import BaselineController, IAPFController, RVOController
from sb3_guider.common.buffers import (
    MultiRobotDictReplayBuffer,
    MultiRobotNStepDictReplayBuffer,
    MultiRobotNStepReplayBuffer,
    MultiRobotReplayBuffer,
)
from sb3_guider.common.risk import ConstantRisk, RiskAdapter
from sb3_guider.common.risk_adapters import AdaRisk, ARTRisk
from sb3_guider.common.vec_env import MultiRobotVecEnv, make_multi_robot_vec_env
from sb3_guider.evolution.risk import FunctionRisk
from sb3_guider.ieqn import IEQN
from sb3_guider.iqn import IQN
from sb3_guider.version import __version__

__all__ = [
    "IEQN",
    "IQN",
    "ARTRisk",
    "AdaRisk",
    "BaselineController",
    "ConstantRisk",
    "FunctionRisk",
    "IAPFController",
    "MultiRobotDictReplayBuffer",
    "MultiRobotNStepDictReplayBuffer",
    "MultiRobotNStepReplayBuffer",
    "MultiRobotReplayBuffer",
    "MultiRobotVecEnv",
    "RVOController",
    "RiskAdapter",
    "__version__",
    "make_multi_robot_vec_env",
]
