"""The uncertainty signal U_t: one function of the newest pose's covariance, shared by every
SLAM backend (the Warp fixed-lag SLAM, gtsam's iSAM2, a toy backend).

Covariance convention (all backends): a 3x3 matrix over gtsam Pose2's tangent coordinates
(x, y, theta) with right perturbation, i.e. x_true = x_est * Exp(xi), xi ~ N(0, Sigma),
expressed in the body frame of the estimate.

D-optimality: D(Sigma) = det(Sigma)^(1/3) (the geometric mean of the eigenvalues).

Fixed normalization (default):
    U = clip( (log D - log d_min) / (log d_max - log d_min), 0, 1 )
with d_min, d_max fixed in UncertaintyConfig, so the same covariance always gives the same
U in every env, backend and episode.

Episode normalization (the paper's release, optional): U = (log det Sigma - lo) / (hi - lo)
per env, where lo is the running minimum of log det Sigma over the episode and hi a
running maximum that decays towards lo by ``decay`` per step; reset at episode start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["GRADIENT_CALIBRATION", "UncertaintyConfig", "d_optimality", "log_d_optimality", "u_fixed", "EpisodeNormalizer", "UncertaintySignal"]

_TINY = 1e-30


@dataclass(frozen=True)
class UncertaintyConfig:
  mode: str = "fixed"
  """'fixed' (default) or 'episode' (the paper's per-episode normalization)."""
  d_min: float = 0.005
  """D-optimality mapped to U = 0 (sd 5 cm, 5 cm, 0.1 rad gives 0.0063). Calibrated on the Warp
  SLAM with the paper's noise models (docs/slam.md): a well-localized robot sits near 0.01-0.015."""
  d_max: float = 0.3
  """D-optimality mapped to U = 1 (sd 0.4 m, 0.4 m, 0.6 rad gives 0.26): 15 steps of odometry only."""
  decay: float = 0.01
  """Episode mode: fraction of (hi - lo) by which the running maximum decays per step."""


GRADIENT_CALIBRATION = UncertaintyConfig(d_min=1e-4, d_max=0.03)
"""The fixed normalization for the Warp SLAM's gradient match covariance (``SlamConfig(match_covariance=
"gradient")`` with odometry sd 0.0015 + 0.03 |inc|, the bench variant 'gradient covariance'; docs/slam.md):
on env1-3 its D-optimality has median 3.3e-4 (U 0.21), 95th percentile 7.2e-4 (U 0.35) and reaches the
anchor prior's 0.032 (U 1) after 15 steps without scans. The default (d_min 0.005, d_max 0.3) is the
calibration of the release's covariance and clips the gradient model's U to 0."""


def log_d_optimality(cov: torch.Tensor) -> torch.Tensor:
  """log det(Sigma)^(1/3) of (..., 3, 3) covariances; non-finite or non-PD input gives 1e3
  (treated as 'very uncertain').

  Closed form in float64 on the symmetric part S = [[a, b, c], [b, d, e], [c, e, f]]:
  det S = a (d f - e^2) - b (b f - c e) + c (b e - c d), and S is positive definite iff its
  leading principal minors a, a d - b^2 and det S are all > 0 (Sylvester's criterion).
  Element-wise kernels only, no batched LU (this runs at every training step for every env).
  """
  cov = torch.as_tensor(cov)
  if cov.shape[-2:] != (3, 3):
    raise ValueError(f"log_d_optimality takes (..., 3, 3) covariances, got shape {tuple(cov.shape)}")
  m = cov.double()
  a, d, f = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
  b = 0.5 * (m[..., 0, 1] + m[..., 1, 0])
  c = 0.5 * (m[..., 0, 2] + m[..., 2, 0])
  e = 0.5 * (m[..., 1, 2] + m[..., 2, 1])
  minor2 = a * d - b * b
  det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
  ok = (a > 0) & (minor2 > 0) & (det > 0) & torch.isfinite(det)
  out = torch.where(ok, torch.log(torch.where(ok, det, torch.ones_like(det))) / 3.0, torch.full_like(det, 1e3))
  return out.to(cov.dtype if cov.is_floating_point() else torch.float32)


def d_optimality(cov: torch.Tensor) -> torch.Tensor:
  """det(Sigma)^(1/3) of (..., 3, 3) covariances."""
  return torch.exp(log_d_optimality(cov))


def u_fixed(cov: torch.Tensor, d_min: float = 0.005, d_max: float = 0.3) -> torch.Tensor:
  """U in [0, 1] from the fixed log-scale normalization of D-optimality."""
  lo, hi = math.log(d_min), math.log(d_max)
  return ((log_d_optimality(cov) - lo) / (hi - lo)).clamp(0.0, 1.0)


class EpisodeNormalizer:
  """The paper's per-episode normalization of log det Sigma, per env (torch, batched)."""

  def __init__(self, num_envs: int, device: torch.device | str = "cpu", decay: float = 0.01):
    self.decay = decay
    self.lo = torch.full((num_envs,), float("inf"), device=device)
    self.hi = torch.full((num_envs,), float("-inf"), device=device)

  def reset(self, env_ids: torch.Tensor) -> None:
    """Restarts the normalization of ``env_ids`` (indices, or an (N,) boolean mask: no host sync)."""
    env_ids = torch.as_tensor(env_ids, device=self.lo.device)
    if env_ids.dtype == torch.bool:
      self.lo.masked_fill_(env_ids, float("inf"))
      self.hi.masked_fill_(env_ids, float("-inf"))
    else:
      self.lo[env_ids] = float("inf")
      self.hi[env_ids] = float("-inf")

  def __call__(self, cov: torch.Tensor) -> torch.Tensor:
    ld = 3.0 * log_d_optimality(cov).to(self.lo.dtype)  # log det
    # in place: the tensors keep their storage (a captured CUDA graph of the env step reads them)
    self.lo.copy_(torch.minimum(self.lo, ld))
    decayed = self.hi - self.decay * (self.hi - self.lo)
    self.hi.copy_(torch.maximum(torch.where(torch.isfinite(self.hi), decayed, ld), ld))
    span = (self.hi - self.lo).clamp_min(1e-6)
    return ((ld - self.lo) / span).clamp(0.0, 1.0)


class UncertaintySignal:
  """U_t for N envs under one UncertaintyConfig: ``u = signal(cov)``; ``signal.reset(ids)``."""

  def __init__(self, cfg: UncertaintyConfig, num_envs: int, device: torch.device | str = "cpu"):
    if cfg.mode not in ("fixed", "episode"):
      raise ValueError(f"uncertainty mode must be 'fixed' or 'episode', got {cfg.mode!r}")
    if not (0 < cfg.d_min < cfg.d_max):
      raise ValueError(f"need 0 < d_min < d_max, got {cfg.d_min}, {cfg.d_max}")
    self.cfg = cfg
    self._episode = EpisodeNormalizer(num_envs, device, cfg.decay) if cfg.mode == "episode" else None

  def reset(self, env_ids: torch.Tensor) -> None:
    if self._episode is not None:
      self._episode.reset(env_ids)

  def __call__(self, cov: torch.Tensor) -> torch.Tensor:
    if self._episode is not None:
      return self._episode(cov)
    return u_fixed(cov, self.cfg.d_min, self.cfg.d_max).float()
