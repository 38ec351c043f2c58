"""The SLAM-agnostic protocol: what the environment, the training bridge and evaluation
need from any SLAM backend (the Warp fixed-lag SLAM, gtsam's iSAM2 ``GtsamSlam``, a toy).

Conventions:
- ``scans``: (N, n_beams) lidar ranges as BatchSim reports them (no return reads max_range,
  below minimum range reads min_range); beam angles are given to the backend at
  construction.
- ``odometry``: (N, 3) body-frame increment (dx, dy, dtheta) of the last control step,
  the gtsam ``Pose2.between(prev, cur)`` convention.
- returned ``poses``: (N, 3) estimated (x, y, theta) in the world frame.
- returned ``covariances``: (N, 3, 3) of the newest pose in gtsam Pose2 tangent
  coordinates (x, y, theta), right perturbation, body frame.
- tensors may live on any device; a backend returns them on the device of ``scans``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

__all__ = ["SlamBackend"]


@runtime_checkable
class SlamBackend(Protocol):
  num_envs: int

  def reset(self, env_ids: torch.Tensor, poses: torch.Tensor) -> None:
    """Starts a new trajectory for ``env_ids`` at the known ``poses`` (k, 3)."""
    ...

  def step(self, scans: torch.Tensor, odometry: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Integrates one control step for every env; returns (poses (N, 3), covariances (N, 3, 3))."""
    ...
