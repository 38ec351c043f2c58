"""Configuration of the training bridge and of ``aslam finetune`` (typed, frozen dataclasses).

Defaults from the paper's release (docs/bridge.md): T_bridge = 204,800 environment steps,
fine-tuning with lr 1e-5, 3 epochs, 2 mini-batches, 4-16 envs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

import tyro

from aslam.gtsam_backend.config import PAPER_ODOM_SIGMA, GtsamSlamConfig
from aslam.rl.config import PPOConfig, RunConfig
from aslam.slam.toy import ToySlamConfig

__all__ = ["BridgeConfig", "FinetuneConfig", "default_gtsam_config"]


@dataclass(frozen=True)
class BridgeConfig:
  """The blend U_bridge = alpha_t U_new + (1 - alpha_t) U_old, alpha_t = min(1, t / T_bridge), and the
  external SLAM's asynchrony and fault handling."""

  t_bridge: int = 204_800
  """T_bridge: environment steps over which alpha rises linearly from 0 to 1 (release: 204,800)."""
  count: Literal["total", "per_env"] = "total"
  """What t counts: 'total' = env-steps summed over all envs (every env.step adds num_envs; the
  release's 204,800 with 4 envs = 100 iterations of 512 steps), 'per_env' = env.step calls."""
  abrupt: bool = False
  """alpha = 1 from the first step (the ablation's abrupt swap to the external SLAM)."""
  lag: Literal[0, 1] = 1
  """Steps between feeding the external SLAM a scan and using its U: 1 (default) overlaps the
  external step with the rest of the env step, the policy and the next sim step, so step t
  blends U_new(t - 1) with U_old(t); 0 waits for U_new(t) in the same step (only the U_old
  backend's step overlaps)."""
  timeout_s: float = 2.0
  """A shard (external worker) whose step is not back this long after the env starts waiting
  for it is declared late: its envs fall back to U_old and the worker is restarted."""
  shards: int | None = None
  """External backend instances, each with its own thread (and, for gtsam, one worker process),
  owning contiguous blocks of envs; faults are isolated per shard. None: min(num_envs, cpu_count)."""
  max_restarts: int = 5
  """Consecutive failed restarts of a shard before it is given up (its envs then use U_old for
  the rest of the run); a successful restart resets the count."""

  def __post_init__(self) -> None:
    if self.t_bridge < 1:
      raise ValueError(f"t_bridge must be >= 1, got {self.t_bridge}")
    if self.count not in ("total", "per_env"):
      raise ValueError(f"count must be 'total' or 'per_env', got {self.count!r}")
    if self.lag not in (0, 1):
      raise ValueError(f"lag must be 0 or 1, got {self.lag}")
    if self.timeout_s <= 0:
      raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")
    if self.shards is not None and self.shards < 1:
      raise ValueError(f"shards must be None or >= 1, got {self.shards}")
    if self.max_restarts < 0:
      raise ValueError(f"max_restarts must be >= 0, got {self.max_restarts}")


def default_gtsam_config() -> GtsamSlamConfig:
  """GtsamSlam for the bridge (docs/bridge.md, "Scale of U_new"): the paper's odometry noise model, so
  that its D-optimality lands in the fixed U normalization calibrated on the Warp SLAM (with the
  default noise D is about 1e-4 and U_new sits at 0), and a keyframe every step, which removes the
  between-keyframe sawtooth that this noise model makes (U swinging about 0.2 -> 0.8 -> 0.2 every
  10 steps) at about ten times the cost per step (docs/bridge.md)."""
  return GtsamSlamConfig(odom_sigma=PAPER_ODOM_SIGMA, keyframe_max_steps=1)


@dataclass(frozen=True)
class FinetuneConfig:
  checkpoint: str
  """Policy to fine-tune: a model_<k>.pt of an ``aslam train`` (or ``aslam finetune``) run, a run folder
  (its newest checkpoint) or 'latest' (under log_root). Actor and critic weights are loaded; the
  optimizer starts fresh at ``learning_rate`` and the iteration count at 0."""
  external: Literal["gtsam", "toy"] = "gtsam"
  """External SLAM that provides U_new: 'gtsam' (GtsamSlam, CPU worker processes) or 'toy'
  (GroundTruthNoiseSlam with the ``toy`` noise)."""
  num_envs: int = 16
  """Parallel robots (the release fine-tunes with 4); replaces the checkpoint's env.sim.num_envs."""
  seed: int = 0
  """Seeds torch, the sim (spawns, sensor noise), the toy SLAMs; replaces the checkpoint's env.sim.seed."""
  device: str | None = None
  """'cpu', 'cuda:0', ...; None picks CUDA when present; replaces the checkpoint's env.sim.device."""
  scene: str | None = None
  """Scene to fine-tune in; None keeps the checkpoint's env.sim.scene."""
  run: Annotated[RunConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=lambda: RunConfig(iterations=100, save_interval=25))
  """Length and output of the fine-tune, as for ``aslam train`` (flags without prefix: --iterations, --log-root, ...)."""
  ppo: PPOConfig = field(default_factory=lambda: PPOConfig(learning_rate=1e-5, num_learning_epochs=3, num_mini_batches=2))
  """The fine-tune's PPO step (replaces the checkpoint's; defaults: the release's fine-tune, lr 1e-5 fixed,
  3 epochs, 2 mini-batches; recurrent batches split the envs)."""
  uncertainty_mode: Literal["checkpoint", "fixed", "episode"] = "checkpoint"
  """U normalization for both sources: the checkpoint's (default), or override with 'fixed' /
  'episode'. U_old and U_new always share one UncertaintyConfig."""
  bridge: Annotated[BridgeConfig, tyro.conf.arg(name="")] = field(default_factory=BridgeConfig)
  """The blend schedule and the external SLAM's asynchrony and faults (flags without prefix:
  --t-bridge, --abrupt, --lag, --timeout-s, ...)."""
  gtsam: GtsamSlamConfig = field(default_factory=default_gtsam_config)
  """GtsamSlam settings (default: the paper's odometry noise, a keyframe every step; num_workers is forced
  to 1 per shard; min/max range come from the sim)."""
  toy: ToySlamConfig = field(default_factory=lambda: ToySlamConfig(sd=(0.2, 0.2, 0.2), growth=0.0))
  """Noise of the toy external backend (sd 0.2 m, 0.2 m, 0.2 rad: D = 0.04, U = 0.51 in the fixed normalization)."""

  def __post_init__(self) -> None:
    if self.num_envs < 1:
      raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")
    p = self.ppo
    if p.learning_rate <= 0 or p.num_learning_epochs < 1 or p.num_mini_batches < 1:
      raise ValueError("ppo.learning_rate must be > 0, ppo.num_learning_epochs and ppo.num_mini_batches >= 1")
    if self.external not in ("gtsam", "toy"):
      raise ValueError(f"external must be 'gtsam' or 'toy', got {self.external!r}")
