"""Configuration of the Active-SLAM environment (one frozen dataclass per part)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

import torch
import tyro

from aslam.env.map_obs import MapObsConfig
from aslam.reward import RewardConfig
from aslam.sim import SimConfig
from aslam.slam import SlamConfig
from aslam.slam.toy import ToySlamConfig
from aslam.uncertainty import UncertaintyConfig

__all__ = ["ActionConfig", "CurriculumConfig", "EnvConfig", "action_to_command", "map_obs_shape", "obs_dim", "squashed_to_command"]


@dataclass(frozen=True)
class ActionConfig:
  """How the policy's unbounded Gaussian action a = (a0, a1) becomes the command (v, w).

  mode 'tanh' (default): v = v_max / 2 * (1 + tanh a0) in (0, v_max), w = w_max * tanh a1 in (-w_max, w_max);
  mode 'clip': the same with tanh replaced by clip(., -1, 1), so v in [0, v_max], w in [-w_max, w_max].
  a = 0 (the initial policy mean) drives at v_max / 2 straight ahead.
  v_deadband > 0: a forward speed below it becomes 0 (a motor's dead band). It makes "stop" reachable
  for a policy whose raw action cannot reach the box's end: the map policy learns the expert's stop as
  atanh(-0.9) (aslam.imitate's target clip), 0.05 v_max = 0.02 m/s, and crept into walls after its map
  was complete (docs/imitation.md).
  """

  mode: Literal["tanh", "clip"] = "tanh"
  """Squashing of the raw action: 'tanh' (smooth, open interval) or 'clip'."""
  v_max: float = 0.4
  """Largest forward speed (m/s); v is never negative."""
  w_max: float = 1.0
  """Largest turn rate magnitude (rad/s)."""
  v_deadband: float = 0.0
  """Forward speeds below this (m/s) become 0; 0 (the paper variants) maps every speed through."""

  def __post_init__(self) -> None:
    if self.mode not in ("tanh", "clip"):
      raise ValueError(f"action.mode must be 'tanh' or 'clip', got {self.mode!r}")
    if not self.v_max > 0 or not self.w_max > 0:
      raise ValueError(f"action.v_max and action.w_max must be > 0, got {self.v_max}, {self.w_max}")
    if not 0.0 <= self.v_deadband < self.v_max:
      raise ValueError(f"action.v_deadband must be in [0, v_max = {self.v_max}), got {self.v_deadband}")


def action_to_command(actions: torch.Tensor, cfg: ActionConfig) -> torch.Tensor:
  """(N, 2) raw actions -> (N, 2) commands [v, w] (see ``ActionConfig``)."""
  s = torch.tanh(actions) if cfg.mode == "tanh" else actions.clamp(-1.0, 1.0)
  return squashed_to_command(s, cfg.v_max, cfg.w_max, cfg.v_deadband)


def squashed_to_command(s: torch.Tensor, v_max: float, w_max: float, v_deadband: float) -> torch.Tensor:
  """(N, 2) squashed actions in [-1, 1] -> (N, 2) commands [v, w]: the scaling and dead band of
  ``action_to_command``, in plain arguments so that the exported actor (TorchScript, ONNX) runs the
  same code (aslam.rl.export)."""
  v = 0.5 * v_max * (1.0 + s[:, 0])
  if v_deadband > 0.0:
    v = torch.where(v < v_deadband, torch.zeros_like(v), v)
  return torch.stack([v, w_max * s[:, 1]], dim=-1)


@dataclass(frozen=True)
class CurriculumConfig:
  """Easy -> hard over training for per-world procedural layouts (scene 'procedural'): the bank is
  sorted by difficulty; at iteration k resets draw among its easiest fraction
  ``min(1, start + (1 - start) * k / ramp_iterations)`` (aslam.sim.layouts.WorldLayouts.set_window)."""

  enabled: bool = False
  """Use the curriculum (needs a 'procedural' scene)."""
  start: float = 0.25
  """Fraction of the bank (easiest first) in play at iteration 0."""
  ramp_iterations: int = 200
  """Iterations after which the whole bank is in play."""

  def __post_init__(self) -> None:
    if not 0 < self.start <= 1:
      raise ValueError(f"curriculum.start must be in (0, 1], got {self.start}")
    if self.ramp_iterations < 1:
      raise ValueError(f"curriculum.ramp_iterations must be >= 1, got {self.ramp_iterations}")

  def fraction(self, iteration: int) -> float:
    return min(1.0, self.start + (1.0 - self.start) * max(iteration, 0) / self.ramp_iterations)


@dataclass(frozen=True)
class EnvConfig:
  sim: SimConfig = field(default_factory=SimConfig)
  """Simulator (scene, number of envs, seed, device: CLI flags --scene, --num-envs, --seed, --device)."""
  slam: Literal["warp", "toy"] = "warp"
  """SLAM backend: 'warp' (aslam.slam.WarpSlam, the fixed-lag GPU SLAM) or 'toy'
  (GroundTruthNoiseSlam: true pose plus noise of a known covariance)."""
  warp_slam: SlamConfig = field(default_factory=SlamConfig)
  """Configuration of the Warp SLAM (used when slam == 'warp')."""
  toy_slam: ToySlamConfig = field(default_factory=ToySlamConfig)
  """Noise of the toy backend (used when slam == 'toy')."""
  uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)
  """How U_t is made from the newest pose covariance."""
  reward: RewardConfig = field(default_factory=RewardConfig)
  """Reward constants."""
  action: ActionConfig = field(default_factory=ActionConfig)
  """Action squashing into (v, w)."""
  variant: Annotated[Literal["uncertainty", "exploratory", "map"], tyro.conf.arg(prefix_name=False)] = "uncertainty"
  """'uncertainty': U_t in the observation and the U reward terms; 'exploratory': neither, I = 1;
  'map': the uncertainty variant's observation and reward plus the 'map' group, egocentric crops of
  the robot's own SLAM map (``map_obs``; needs the Warp SLAM)."""
  map_obs: MapObsConfig = field(default_factory=MapObsConfig)
  """The map variant's crops (aslam.env.map_obs); unused by the other variants."""
  episode_length: int = 2048
  """Steps after which an episode times out (time_outs set, bootstrapped by PPO)."""
  collision_range: float = 0.3
  """An episode ends by collision when the smallest lidar reading is below this (m; the release's
  0.30 m); 0 disables the lidar criterion. Readings are clamped at the lidar's 0.1 m minimum."""
  terminate_on_contact: bool = True
  """Also end the episode by collision on physical contact (sim.collided): covers the robot's
  back and sides, which the front 180 degree scan cannot see."""
  auto_reset: bool = True
  """Reset finished envs inside ``step`` (spawn sampling, SLAM reset). False leaves them as they are
  (for play/evaluation, which stops at the end of the episode)."""
  spawn_clearance: float = 0.35
  """Spawn poses keep at least this 2D distance (m) between the lidar centre and any static obstacle
  (aslam.sim.clearance): above collision_range, so no episode ends before the robot moves; 0 keeps all of
  the sim's candidates."""
  u_at_reset: float = 0.0
  """U shown in the observation right after a reset (the start pose is known). On the first step of
  an episode U_{t-1} is taken equal to U_t, so no delta term is paid for the SLAM's first covariance."""
  privileged_critic: bool = False
  """Add the observation group 'privileged' for the critic: the SLAM pose error in the estimate's frame
  (dx, dy, dyaw), U_t and the episode progress t / episode_length."""
  visited_capacity: int = 4096
  """Hash-table slots per env for visited cells (a power of two; see aslam.env.visited)."""
  visited_max_probes: int = 64
  """Linear-probing limit; an update that reaches it counts as overflow (no reward, logged)."""
  curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
  """Easy -> hard layouts over training (scene 'procedural' only)."""

  def __post_init__(self) -> None:
    if self.variant not in ("uncertainty", "exploratory", "map"):
      raise ValueError(f"variant must be 'uncertainty', 'exploratory' or 'map', got {self.variant!r}")
    if self.variant == "map" and self.slam != "warp":
      raise ValueError("variant 'map' needs the Warp SLAM's map (slam='warp'); the toy backend keeps none")
    if self.slam not in ("warp", "toy"):
      raise ValueError(f"slam must be 'warp' or 'toy', got {self.slam!r}")
    if self.action.mode not in ("tanh", "clip"):
      raise ValueError(f"action.mode must be 'tanh' or 'clip', got {self.action.mode!r}")
    if self.episode_length < 1:
      raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
    if self.collision_range < 0:
      raise ValueError(f"collision_range must be >= 0, got {self.collision_range}")

  @property
  def use_uncertainty(self) -> bool:
    """U_t in the observation and the reward: the uncertainty and map variants."""
    return self.variant in ("uncertainty", "map")

  @property
  def use_map(self) -> bool:
    """The 'map' observation group (egocentric SLAM-map crops)."""
    return self.variant == "map"


def obs_dim(cfg: EnvConfig) -> int:
  """Size of the 'policy' observation: n_beams + yaw (+ U in the uncertainty and map variants) (+ the
  frontier planner's hint in the map variant with ``map_obs.frontier_hint``)."""
  hint = 5 if cfg.use_map and cfg.map_obs.frontier_hint else 0  # aslam.env.frontier.HINT_DIM
  return cfg.sim.lidar.n_beams + 1 + int(cfg.use_uncertainty) + hint


def map_obs_shape(cfg: EnvConfig) -> tuple[int, int, int] | None:
  """(C, H, W) of the 'map' observation group, None without it."""
  from aslam.env.map_obs import map_shape

  return map_shape(cfg.map_obs) if cfg.use_map else None
