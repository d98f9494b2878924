"""Classical baselines of the GUIDER paper (IAPF, RVO) with the SB3 ``PolicyPredictor`` interface."""

from sb3_guider.baselines.apf import IAPFController
from sb3_guider.baselines.base import BaselineController
from sb3_guider.baselines.rvo import RVOController

__all__ = ["BaselineController", "IAPFController", "RVOController"]
