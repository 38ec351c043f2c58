"""RL stage: PPO + GRU training (rsl-rl), rollouts and export of the recurrent actor."""

from aslam.rl.config import PolicyConfig, PPOConfig, TrainConfig, resolve, rsl_rl_cfg

__all__ = ["PPOConfig", "PolicyConfig", "TrainConfig", "resolve", "rsl_rl_cfg"]
