"""IEQN: dual expectile–quantile regression (Jullien et al., UAI 2025), reconstructed on top of IQN."""

from sb3_guider.ieqn.ieqn import IEQN
from sb3_guider.ieqn.losses import expectile_loss, pinball_loss
from sb3_guider.ieqn.policies import (
    CnnPolicy,
    IEQNPolicy,
    ImplicitExpectileNetwork,
    MlpPolicy,
    MultiInputPolicy,
    MultiRobotPolicy,
)

__all__ = [
    "IEQN",
    "CnnPolicy",
    "IEQNPolicy",
    "ImplicitExpectileNetwork",
    "MlpPolicy",
    "MultiInputPolicy",
    "MultiRobotPolicy",
    "expectile_loss",
    "pinball_loss",
]
