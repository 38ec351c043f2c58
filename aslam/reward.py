"""The Active-SLAM reward: pure functions of (N,) tensors and one config dataclass.

Per step t and env (paper formulas, release constants; see docs/training.md):

    R_t = -lambda_col                               on collision
    R_t = clip(R_explore* - R_abs + R_delta*, +-R_clip)   otherwise

    dcells    = 1                                   entering a never-visited cell
              = f_rev * min(age / T_ep, 1)          entering a cell last visited ``age`` steps ago
              = 0                                   staying in the previous step's cell
    c         = clip((U_hi - U_{t-1}) / U_hi, 0, 1)^2
    iota      = clip(max(U_{t-1} - U_t, 0) / kappa, 0, 1)
    I         = c + (1 - c) * iota                  (I = 1 in the exploratory variant)
    R_explore = lambda_explore * dcells * I
    R_abs     = lambda_abs * exp(k U_{t-1}) * U_{t-1}
    R_delta   = lambda_delta * exp(k U_{t-1}) * (U_{t-1} - U_t)
    alpha_hug = clip((d_min - d_crash) / (d_full - d_crash), 0, 1)
    R_explore* = alpha_hug * R_explore
    R_delta*   = alpha_hug * R_delta  if U decreased (U_t < U_{t-1}), else R_delta

The paper writes exp(U); the release uses exp(2U): ``k`` = ``RewardConfig.exp_factor`` (2).
The exploratory variant drops R_abs and R_delta and uses I = 1.

Visited cells come from the ground-truth position (``aslam.env.visited.VisitedCells``);
this module only turns its (new, entered, age) outputs into dcells.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = [
  "RewardConfig",
  "REWARD_TERMS",
  "cell_increment",
  "intrinsic_factor",
  "hug_factor",
  "explore_reward",
  "abs_penalty",
  "delta_reward",
  "compute_reward",
]

REWARD_TERMS = ("explore", "abs", "delta", "collision", "clip")
"""Keys of the per-term dict returned by ``compute_reward``; the terms sum to the step reward."""


@dataclass(frozen=True)
class RewardConfig:
  collision_penalty: float = 500.0
  """lambda_col: the reward on a collision step is -collision_penalty."""
  explore_scale: float = 3.0
  """lambda_explore: scale of the exploration term."""
  cell_size: float = 0.10
  """Side of a visited-grid cell (m); the grid is unbounded and anchored at the world origin."""
  revisit_horizon: int = 2048
  """T_episode: the revisit reward is revisit_factor * min(age / revisit_horizon, 1)."""
  revisit_factor: float = 0.5
  """f_rev: the revisit reward for a cell last visited revisit_horizon (or more) steps ago."""
  u_hi: float = 0.7
  """U_hi: above this uncertainty the exploration reward needs a falling U (c = 0)."""
  kappa: float = 0.05
  """kappa: a drop of U by kappa in one step gives the full intrinsic factor (iota = 1)."""
  abs_scale: float = 0.2
  """lambda_abs: scale of the absolute-uncertainty penalty."""
  delta_scale: float = 1.5
  """lambda_delta: scale of the uncertainty-change reward."""
  exp_factor: float = 2.0
  """k in exp(k * U_{t-1}) weighting R_abs and R_delta (paper text: 1; release: 2)."""
  d_crash: float = 0.3
  """d_crash: at or below this minimum lidar range (m) exploration earns nothing (alpha_hug = 0)."""
  d_full: float = 0.5
  """d_full: at or above this minimum lidar range (m) exploration earns in full (alpha_hug = 1)."""
  clip: float = 100.0
  """The shaped (non-collision) step reward is clipped to [-clip, clip]."""
  clip_collision: bool = False
  """Also clip the collision step (the penalty then pays min(collision_penalty, clip)); the release's
  order of clip and penalty is not known, False keeps lambda_col meaningful."""

  def __post_init__(self) -> None:
    if self.cell_size <= 0:
      raise ValueError(f"cell_size must be > 0, got {self.cell_size}")
    if self.revisit_horizon < 1:
      raise ValueError(f"revisit_horizon must be >= 1, got {self.revisit_horizon}")
    if self.u_hi <= 0 or self.kappa <= 0:
      raise ValueError(f"u_hi and kappa must be > 0, got {self.u_hi}, {self.kappa}")
    if not self.d_full > self.d_crash:
      raise ValueError(f"need d_full > d_crash, got {self.d_full}, {self.d_crash}")
    if self.clip <= 0:
      raise ValueError(f"clip must be > 0, got {self.clip}")


def cell_increment(is_new: torch.Tensor, entered: torch.Tensor, age: torch.Tensor, horizon: int, revisit_factor: float) -> torch.Tensor:
  """dcells per env: 1 for a new cell, revisit_factor * min(age / horizon, 1) on entering an old cell, else 0.

  Args:
    is_new: (N,) bool, the current cell was never visited this episode.
    entered: (N,) bool, the current cell differs from the previous step's cell.
    age: (N,) steps since the current cell was last occupied (ignored unless entered and not new).
    horizon: T_episode.
    revisit_factor: f_rev.
  """
  revisit = revisit_factor * (age.float() / float(horizon)).clamp(0.0, 1.0)
  return torch.where(is_new, torch.ones_like(revisit), torch.where(entered, revisit, torch.zeros_like(revisit)))


def intrinsic_factor(u_prev: torch.Tensor, u: torch.Tensor, u_hi: float, kappa: float) -> torch.Tensor:
  """I = c + (1 - c) iota with c = clip((U_hi - U_{t-1}) / U_hi, 0, 1)^2, iota = clip(max(U_{t-1} - U_t, 0) / kappa, 0, 1)."""
  c = ((u_hi - u_prev) / u_hi).clamp(0.0, 1.0).square()
  iota = ((u_prev - u).clamp_min(0.0) / kappa).clamp(0.0, 1.0)
  return c + (1.0 - c) * iota


def hug_factor(d_min: torch.Tensor, d_crash: float, d_full: float) -> torch.Tensor:
  """alpha_hug = clip((d_min - d_crash) / (d_full - d_crash), 0, 1)."""
  return ((d_min - d_crash) / (d_full - d_crash)).clamp(0.0, 1.0)


def explore_reward(dcells: torch.Tensor, intrinsic: torch.Tensor, alpha: torch.Tensor, scale: float) -> torch.Tensor:
  """R_explore* = alpha_hug * lambda_explore * dcells * I."""
  return alpha * scale * dcells * intrinsic


def abs_penalty(u_prev: torch.Tensor, scale: float, exp_factor: float) -> torch.Tensor:
  """R_abs = lambda_abs * exp(k U_{t-1}) * U_{t-1} (subtracted from the reward)."""
  return scale * torch.exp(exp_factor * u_prev) * u_prev


def delta_reward(u_prev: torch.Tensor, u: torch.Tensor, alpha: torch.Tensor, scale: float, exp_factor: float) -> torch.Tensor:
  """R_delta* = lambda_delta * exp(k U_{t-1}) * (U_{t-1} - U_t), times alpha_hug only when U decreased."""
  r = scale * torch.exp(exp_factor * u_prev) * (u_prev - u)
  return torch.where(u < u_prev, alpha * r, r)


def compute_reward(
  cfg: RewardConfig,
  dcells: torch.Tensor,
  u_prev: torch.Tensor,
  u: torch.Tensor,
  d_min: torch.Tensor,
  collided: torch.Tensor,
  use_uncertainty: bool = True,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
  """The step reward and its terms.

  Args:
    cfg: constants.
    dcells: (N,) from ``cell_increment``.
    u_prev, u: (N,) U_{t-1} and U_t in [0, 1].
    d_min: (N,) smallest lidar reading of this step (m).
    collided: (N,) bool, this step ends the episode by collision.
    use_uncertainty: False for the exploratory variant (I = 1, no R_abs, no R_delta).

  Returns:
    reward (N,) and a dict over ``REWARD_TERMS`` of (N,) signed contributions that sum to the
    reward: explore (R_explore*), abs (-R_abs), delta (R_delta*), collision (-lambda_col or 0),
    clip (what the clip removed, 0 when it does not bind).
  """
  alpha = hug_factor(d_min, cfg.d_crash, cfg.d_full)
  zero = torch.zeros_like(dcells)
  if use_uncertainty:
    intrinsic = intrinsic_factor(u_prev, u, cfg.u_hi, cfg.kappa)
    r_abs = -abs_penalty(u_prev, cfg.abs_scale, cfg.exp_factor)
    r_delta = delta_reward(u_prev, u, alpha, cfg.delta_scale, cfg.exp_factor)
  else:
    intrinsic = torch.ones_like(dcells)
    r_abs, r_delta = zero, zero
  r_explore = explore_reward(dcells, intrinsic, alpha, cfg.explore_scale)
  # a collision step earns only the penalty
  ok = ~collided
  r_explore, r_abs, r_delta = r_explore * ok, r_abs * ok, r_delta * ok
  r_col = torch.where(collided, torch.full_like(dcells, -cfg.collision_penalty), zero)
  raw = r_explore + r_abs + r_delta + r_col
  clipped = raw.clamp(-cfg.clip, cfg.clip)
  reward = clipped if cfg.clip_collision else torch.where(collided, raw, clipped)
  terms = {"explore": r_explore, "abs": r_abs, "delta": r_delta, "collision": r_col, "clip": reward - raw}
  return reward, terms
