"""The SLAM-agnostic protocol: what the environment, the training bridge and evaluation
need from any SLAM backend (the Warp fixed-lag SLAM, gtsam's iSAM2 ``GtsamSlam``, a toy).

Conventions:
- ``scans``: (N, n_beams) lidar ranges as BatchSim reports them (no return reads max_range,
  below minimum range reads min_range); the lidar geometry (``aslam.lidar.LidarGeometry``) is
  given to the backend at construction: ``Backend.from_sim(cfg, sim)`` reads it from the sim.
- ``odometry``: (N, 3) body-frame increment (dx, dy, dtheta) of the last control step,
  the gtsam ``Pose2.between(prev, cur)`` convention.
- returned ``poses``: (N, 3) estimated (x, y, theta) in the world frame.
- returned ``covariances``: (N, 3, 3) of the newest pose in gtsam Pose2 tangent
  coordinates (x, y, theta), right perturbation, body frame.
- tensors may live on any device; a backend returns them on the device of ``scans``.

What the env reads of a backend is exactly this protocol: ``num_envs``, ``reset_masked`` (its
resets), ``step``'s poses and covariances. ``MapBackend`` adds the occupancy map that the
frontier explorer and the evaluation figures read.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

__all__ = ["SlamBackend", "MapBackend", "reset_by_ids"]


@runtime_checkable
class SlamBackend(Protocol):
  num_envs: int

  def reset(self, env_ids: torch.Tensor, poses: torch.Tensor) -> None:
    """Starts a new trajectory for ``env_ids`` at the known ``poses`` (k, 3)."""
    ...

  def reset_masked(self, mask: torch.Tensor, poses: torch.Tensor) -> None:
    """``reset`` for the envs where ``mask`` (N,) is true, to ``poses`` (N, 3) (rows where the mask is
    false are ignored); without a host sync where the backend can (``reset_by_ids`` is the fallback)."""
    ...

  def step(self, scans: torch.Tensor, odometry: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Integrates one control step for every env; returns (poses (N, 3), covariances (N, 3, 3))."""
    ...


@runtime_checkable
class MapBackend(SlamBackend, Protocol):
  """A backend that also keeps a per-env occupancy grid (WarpSlam)."""

  logodds: torch.Tensor
  """(N, H, W) log-odds occupancy of each env's map, row 0 at the bottom."""
  grid_origin: tuple[float, float]
  """(x, y) of the grid's lower-left corner (m): cell (r, c) is centred at origin + (c + 0.5, r + 0.5) * resolution."""

  @property
  def grid_extent(self) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the grid (m), for imshow."""
    ...

  @property
  def resolution(self) -> float:
    """Grid cell size (m)."""
    ...


def reset_by_ids(backend: SlamBackend, mask: torch.Tensor, poses: torch.Tensor) -> None:
  """``reset_masked`` through ``reset(ids, poses[ids])``: one host sync for ``nonzero``."""
  ids = mask.nonzero().squeeze(-1)
  if len(ids):
    backend.reset(ids, poses[ids])
