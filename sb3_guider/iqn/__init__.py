"""IQN: implicit quantile networks with CVaR acting (Dabney et al., 2018), as GUIDER's base agent."""

from sb3_guider.iqn.iqn import IQN
from sb3_guider.iqn.policies import CnnPolicy, IQNPolicy, MlpPolicy, MultiInputPolicy, MultiRobotPolicy

__all__ = ["IQN", "CnnPolicy", "IQNPolicy", "MlpPolicy", "MultiInputPolicy", "MultiRobotPolicy"]
