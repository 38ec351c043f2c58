"""A toy SLAM backend: the ground-truth pose perturbed by noise of a known covariance.

``GroundTruthNoiseSlam`` implements ``aslam.slam.protocol.SlamBackend`` without looking at the
scans: every ``step`` it reads the true poses from ``pose_source``, draws
xi ~ N(0, Sigma) per env and returns

    x_est = x_true (+) xi = x_true * Exp(xi)       (SE(2), right perturbation)

together with Sigma itself. Since Exp(xi)^-1 = Exp(-xi) and -xi ~ N(0, Sigma), this matches the
protocol's convention x_true = x_est * Exp(xi') with xi' ~ N(0, Sigma) in the body frame of the
estimate: the reported covariance is exactly the error's covariance, which makes the toy
a reference for protocol-conformance tests (and a fast stand-in for the env and PPO).

Sigma is either a fixed (3, 3) matrix or a schedule ``cov(steps) -> (N, 3, 3)`` of the number
of steps since each env's reset (e.g. a growing covariance to make U rise).

SE(2) exponential of xi = (v_x, v_y, w): rotation w and translation V(w) (v_x, v_y) with
V(w) = [[sin w / w, -(1 - cos w) / w], [(1 - cos w) / w, sin w / w]] (V -> I as w -> 0).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from aslam.se2 import wrap

if TYPE_CHECKING:
  from aslam.sim import BatchSim

__all__ = ["ToySlamConfig", "GroundTruthNoiseSlam", "se2_exp", "se2_compose", "growing_cov"]


@dataclass(frozen=True)
class ToySlamConfig:
  sd: tuple[float, float, float] = (0.1, 0.1, 0.1)
  """Noise sd of (x, y, theta) right after a reset (m, m, rad); D-optimality sd^2 = 0.01 for equal sds."""
  growth: float = 0.0
  """The sd grows linearly with steps since reset: sd_t = sd * (1 + growth * t); 0 keeps it fixed."""
  seed: int = 0
  """Offset of the noise stream's seed: a backend built for a sim (the env's) is seeded with the sim's
  seed plus this."""


def se2_exp(xi: torch.Tensor) -> torch.Tensor:
  """Exp of (..., 3) tangent vectors (v_x, v_y, w) as (..., 3) poses (x, y, theta)."""
  vx, vy, w = xi.unbind(-1)
  small = w.abs() < 1e-6
  ws = torch.where(small, torch.ones_like(w), w)
  # sin(w)/w and (1 - cos w)/w with their Taylor limits 1 - w^2/6 and w/2 near 0
  a = torch.where(small, 1.0 - w * w / 6.0, torch.sin(ws) / ws)
  b = torch.where(small, 0.5 * w, (1.0 - torch.cos(ws)) / ws)
  return torch.stack([a * vx - b * vy, b * vx + a * vy, w], dim=-1)


def se2_compose(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
  """p * q for (..., 3) poses: translation p_t + R(p_theta) q_t, angle wrapped to [-pi, pi)."""
  c, s = torch.cos(p[..., 2]), torch.sin(p[..., 2])
  x = p[..., 0] + c * q[..., 0] - s * q[..., 1]
  y = p[..., 1] + s * q[..., 0] + c * q[..., 1]
  return torch.stack([x, y, wrap(p[..., 2] + q[..., 2])], dim=-1)


def growing_cov(sd: tuple[float, float, float], growth: float) -> Callable[[torch.Tensor], torch.Tensor]:
  """A schedule Sigma(t) = diag(sd * (1 + growth * t))^2 of steps since reset t (N,)."""
  sd0 = torch.tensor(sd, dtype=torch.float32)

  def cov(steps: torch.Tensor) -> torch.Tensor:
    s = sd0.to(steps.device) * (1.0 + growth * steps.float())[:, None]
    return torch.diag_embed(s * s)

  return cov


class GroundTruthNoiseSlam:
  """Toy ``SlamBackend`` (see the module docstring).

  Args:
    pose_source: returns the true poses (N, 3) (x, y, theta) when called, e.g. ``lambda: sim.pose``.
    cov: a (3, 3) covariance, or a schedule ``cov(steps (N,) int64) -> (N, 3, 3)``.
    seed: seed of the noise stream (a torch.Generator on the poses' device).

  Attributes (allocated once, written in place): ``poses`` (N, 3), ``cov`` (N, 3, 3) of the last
  step; ``steps`` (N,) steps since reset; ``reset_count`` (N,) resets per env (for tests).
  """

  def __init__(self, pose_source: Callable[[], torch.Tensor], cov: torch.Tensor | Callable[[torch.Tensor], torch.Tensor], seed: int = 0):
    self.pose_source = pose_source
    true = pose_source()
    if true.ndim != 2 or true.shape[1] != 3:
      raise ValueError(f"pose_source must return (N, 3) poses, got {tuple(true.shape)}")
    self.num_envs = int(true.shape[0])
    self.device = true.device
    n, dev = self.num_envs, self.device
    if callable(cov):
      self._schedule = cov
      self._fixed = None
    else:
      c = torch.as_tensor(cov, dtype=torch.float32, device=dev)
      if c.shape != (3, 3):
        raise ValueError(f"cov must be (3, 3) or a schedule, got shape {tuple(c.shape)}")
      c = 0.5 * (c + c.T)
      self._schedule = None
      self._fixed = c
      self._chol = torch.linalg.cholesky(c)  # raises here if not positive definite
    self.poses = true.detach().clone().float()
    self.cov = torch.zeros(n, 3, 3, device=dev)
    self.steps = torch.zeros(n, dtype=torch.int64, device=dev)
    self.reset_count = torch.zeros(n, dtype=torch.int64, device=dev)
    self._gen = torch.Generator(device=dev)
    self._gen.manual_seed(int(seed))

  @classmethod
  def from_sim(cls, cfg: ToySlamConfig, sim: BatchSim) -> GroundTruthNoiseSlam:
    """The toy for every env of ``sim``: its true poses plus ``cfg``'s noise, seeded with the sim's seed + ``cfg.seed``."""
    cov = growing_cov(cfg.sd, cfg.growth) if cfg.growth else torch.diag(torch.tensor(cfg.sd, dtype=torch.float32) ** 2)
    return cls(lambda: sim.pose, cov, seed=sim.cfg.seed + cfg.seed)

  def _current_cov(self) -> torch.Tensor:
    if self._fixed is not None:
      return self._fixed.expand(self.num_envs, 3, 3)
    return self._schedule(self.steps).to(self.device, torch.float32)

  def reset(self, env_ids: torch.Tensor, poses: torch.Tensor) -> None:
    """Starts a new trajectory for ``env_ids`` at the known ``poses`` (k, 3)."""
    env_ids = torch.as_tensor(env_ids, device=self.device).long().reshape(-1)
    self.steps[env_ids] = 0
    self.reset_count[env_ids] += 1
    self.poses[env_ids] = torch.as_tensor(poses, dtype=torch.float32, device=self.device).reshape(-1, 3)

  def reset_masked(self, mask: torch.Tensor, poses: torch.Tensor) -> None:
    """Like ``reset`` for the envs where ``mask`` (N,) is true, ``poses`` (N, 3); no host sync."""
    m = mask.to(self.device).bool()
    self.steps.masked_fill_(m, 0)
    self.reset_count.add_(m.long())
    self.poses.copy_(torch.where(m[:, None], poses.to(self.device, torch.float32), self.poses))

  def step(self, scans: torch.Tensor, odometry: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Returns (x_true (+) xi, Sigma) with xi ~ N(0, Sigma); ``scans`` and ``odometry`` are not used."""
    self.steps += 1
    cov = self._current_cov()
    # cholesky_ex: no error check, hence no host sync on CUDA
    chol = self._chol.expand(self.num_envs, 3, 3) if self._fixed is not None else torch.linalg.cholesky_ex(cov)[0]
    z = torch.randn(self.num_envs, 3, 1, generator=self._gen, device=self.device)
    xi = (chol @ z).squeeze(-1)
    true = self.pose_source().to(self.device, torch.float32)
    self.poses.copy_(se2_compose(true, se2_exp(xi)))
    self.cov.copy_(cov)
    return self.poses, self.cov
