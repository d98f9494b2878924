"""VecEnvs for multi-robot worlds."""

from sb3_guider.common.vec_env.multi_robot_vec_env import MultiRobotVecEnv, WorldHandle, make_multi_robot_vec_env

__all__ = ["MultiRobotVecEnv", "WorldHandle", "make_multi_robot_vec_env"]
