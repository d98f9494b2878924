"""IQN: implicit quantile networks with CVaR acting (Dabney et al., 2018), as GUIDER's base agent."""

from sb3_guider.iqn.iqn import IQN
from sb3_guider.iqn.policies import CnnPolicy, IQNPolicy, MlpPolicy, MultiInputPolicy, MultiRobotPolicy
from sb3_guider.iqn.reference import convert_reference_iqn, load_reference_iqn

__all__ = [
    "IQN",
    "CnnPolicy",
    "IQNPolicy",
    "MlpPolicy",
    "MultiInputPolicy",
    "MultiRobotPolicy",
    "convert_reference_iqn",
    "load_reference_iqn",
]
