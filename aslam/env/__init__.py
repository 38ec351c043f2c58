"""Environment stage: the Active-SLAM task (sim + SLAM + U_t + reward) as an rsl-rl VecEnv."""

from aslam.env.config import ActionConfig, EnvConfig, action_to_command, obs_dim
from aslam.env.env import EPISODE_KEYS, ActiveSlamEnv, make_slam_backend
from aslam.env.visited import VisitedCells

__all__ = ["ActionConfig", "ActiveSlamEnv", "EPISODE_KEYS", "EnvConfig", "VisitedCells", "action_to_command", "make_slam_backend", "obs_dim"]
