"""Egocentric crops of the robot's own SLAM map: the 2D observation of the ``map`` variant.

One function, ``map_crops``, builds them for the env (inside ``ActiveSlamEnv.step``), the evaluation
(through the env) and the ROS 2 explorer (``aslam ros2 explore``, from its own one-robot SLAM), on the
map's device, with no host synchronization (a few torch operations, capturable in a CUDA graph).

Every crop is a square of ``size`` x ``size`` cells of ``cell`` metres, centred on the SLAM's
estimated pose and rotated to its estimated heading. Crop cell (i, j) covers the robot-frame square
centred at

    x = (size / 2 - i - 0.5) * cell      (forward: row 0 is the farthest ahead)
    y = (size / 2 - j - 0.5) * cell      (left: column 0 is the farthest to the left)

and holds, over ``supersample`` x ``supersample`` points spread evenly inside it, the fraction of
points that fall on a *free* SLAM cell (log-odds < -free_threshold), on an *occupied* one (log-odds >
occupied_threshold), on an *unknown* one (anything else, and everything outside the grid), and on a
cell the robot has *visited* (its estimated position passed through that SLAM cell; optional). Each
fraction is stored as a byte, 255 = 1 (observation memory: a rollout of 4096 envs x 128 steps holds
4.3 GB of crops as bytes, 17 GB as float32); the encoder divides by 255.

Two scales (``MapObsConfig``): a fine crop at the SLAM resolution around the robot (obstacles,
nearby frontiers) and a coarse one that covers a whole arena from anywhere in it (where the unknown
space lies). Both have the same size, so they are stacked as channels of one image: the
observation group ``map`` is (N, 4 * 2, size, size) uint8 with channels [free, occupied, unknown,
visited] of the fine crop, then the same of the coarse one (3 per scale without ``visited``).
Nothing privileged enters it: the map, the pose and the visited cells are the SLAM's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["MapObsConfig", "VisitedGrid", "map_crops", "map_channels", "map_shape"]


@dataclass(frozen=True)
class MapObsConfig:
  """The two egocentric crops of the ``map`` variant (see the module docstring)."""

  size: int = 32
  """Cells per side of each crop (both scales)."""
  fine_cell: float = 0.2
  """Cell of the fine crop (m): 6.4 m across, a 3.2 m reach around the robot."""
  coarse_cell: float = 1.5
  """Cell of the coarse crop (m): 48 m across, so a 24 m reach on every side covers the largest
  procedural arena (30 x 20 m) from any point in it but its far corners."""
  fine_supersample: int = 2
  """Points per axis averaged in a fine crop cell (4 points 0.1 m apart: the SLAM's resolution, so a
  one-cell wall is never missed)."""
  coarse_supersample: int = 2
  """Points per axis averaged in a coarse crop cell (4 points, 0.75 m apart)."""
  free_threshold: float = 0.3
  """A SLAM cell is free when its log-odds is below -free_threshold (as the frontier explorer's)."""
  occupied_threshold: float = 0.5
  """A SLAM cell is occupied when its log-odds is above occupied_threshold; unknown otherwise."""
  visited: bool = True
  """Add the visited channel (the SLAM cells the estimated position passed through)."""
  frontier_hint: bool = False
  """Append the frontier planner's view to the 1D ``policy`` observation (``aslam.env.frontier.HINT_DIM``
  values: the bearing and distance of its lookahead point in the robot's estimated frame, or that it
  turns in place, or that it has finished). The env then runs ``FrontierAgent`` as a planner on the
  robot's own SLAM map at every step: a hierarchy in which the planner picks the frontier and the
  path, and the policy drives (docs/imitation.md)."""

  def __post_init__(self) -> None:
    if not 4 <= self.size <= 256:
      raise ValueError(f"map_obs.size must be in [4, 256], got {self.size}")
    for name in ("fine_cell", "coarse_cell", "free_threshold", "occupied_threshold"):
      v = getattr(self, name)
      if not (math.isfinite(v) and v > 0):
        raise ValueError(f"map_obs.{name} must be a finite number > 0, got {v}")
    for name in ("fine_supersample", "coarse_supersample"):
      v = getattr(self, name)
      if not 1 <= v <= 16:
        raise ValueError(f"map_obs.{name} must be in [1, 16], got {v}")


def map_channels(cfg: MapObsConfig) -> int:
  """Channels per scale: free, occupied, unknown (+ visited)."""
  return 4 if cfg.visited else 3


def map_shape(cfg: MapObsConfig) -> tuple[int, int, int]:
  """(channels, size, size) of the ``map`` observation group (two scales stacked)."""
  return (2 * map_channels(cfg), cfg.size, cfg.size)


class VisitedGrid:
  """Per-env visited SLAM cells from the *estimated* positions: (N, H, W) on the SLAM grid."""

  def __init__(self, num_envs: int, grid_size: tuple[int, int], grid_origin: tuple[float, float], resolution: float, device: torch.device):
    h, w = grid_size
    self.cells = torch.zeros((num_envs, h, w), dtype=torch.float32, device=device)
    """(N, H, W) 1.0 where the estimated position has been, 0.0 elsewhere; row 0 at the bottom like the
    SLAM grid (float32: ``map_crops`` samples it like the log-odds)."""
    self.origin = (float(grid_origin[0]), float(grid_origin[1]))
    self.resolution = float(resolution)
    self._rows = torch.arange(num_envs, device=device)

  def mark(self, est_pose: torch.Tensor) -> None:
    """Marks each env's cell under ``est_pose`` (N, 3) (no host sync; a position off the grid marks nothing)."""
    n, h, w = self.cells.shape
    col = torch.floor((est_pose[:, 0].float() - self.origin[0]) / self.resolution).long()
    row = torch.floor((est_pose[:, 1].float() - self.origin[1]) / self.resolution).long()
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    r, c = row.clamp(0, h - 1), col.clamp(0, w - 1)
    self.cells[self._rows, r, c] = torch.maximum(self.cells[self._rows, r, c], inside.float())

  def reset(self, mask: torch.Tensor) -> None:
    """Clears the envs where ``mask`` (N,) is true."""
    self.cells.mul_((~mask).float().view(-1, 1, 1))


def _scale_points(size: int, cell: float, ss: int, device: torch.device) -> torch.Tensor:
  """(size * ss, size * ss, 2) robot-frame (x forward, y left) sample points of one crop, row-major
  (row r = crop row r // ss, column q = crop column q // ss)."""
  k = torch.arange(size * ss, device=device, dtype=torch.float32)
  off = (k % ss + 0.5) / ss
  lin = (0.5 * size - torch.div(k, ss, rounding_mode="floor") - off) * cell
  x = lin[:, None].expand(-1, size * ss)
  y = lin[None, :].expand(size * ss, -1)
  return torch.stack([x, y], dim=-1)


_POINTS: dict[tuple, torch.Tensor] = {}


def map_crops(
  logodds: torch.Tensor,
  grid_origin: tuple[float, float],
  resolution: float,
  pose: torch.Tensor,
  cfg: MapObsConfig,
  visited: torch.Tensor | None = None,
  out: torch.Tensor | None = None,
) -> torch.Tensor:
  """The ``map`` observation (N, *map_shape(cfg)) uint8 of N maps (see the module docstring).

  Args:
    logodds: (N, H, W) SLAM log-odds, row 0 at the bottom, cell (r, c) centred at
      grid_origin + ((c + 0.5), (r + 0.5)) * resolution.
    grid_origin: (x, y) of the grid's lower-left corner (m).
    resolution: SLAM cell size (m).
    pose: (N, 3) estimated poses (x, y, yaw) the crops are centred on and rotated to.
    cfg: crop sizes and thresholds.
    visited: (N, H, W) float visited cells (``VisitedGrid.cells``); needed when ``cfg.visited``.
    out: a preallocated (N, C, size, size) uint8 tensor to write in place (e.g. inside a CUDA graph).

  Torch only (no host sync, any device): each sample point's SLAM cell is read by
  ``grid_sample(mode='nearest')`` with zero padding (log-odds 0 = unknown, visited 0 off the grid),
  classified, and averaged over the ``supersample`` x ``supersample`` points of its crop cell.
  """
  n, h, w = logodds.shape
  if tuple(pose.shape) != (n, 3):
    raise ValueError(f"map_crops: pose must be ({n}, 3) for {n} maps, got {tuple(pose.shape)}")
  if cfg.visited and (visited is None or tuple(visited.shape) != (n, h, w)):
    raise ValueError(f"map_crops: the visited channel needs a ({n}, {h}, {w}) visited grid")
  shape = (n, *map_shape(cfg))
  if out is not None and (tuple(out.shape) != shape or out.dtype != torch.uint8):
    raise ValueError(f"map_crops: out must be uint8 {shape}, got {out.dtype} {tuple(out.shape)}")
  dev = logodds.device
  lo = logodds.float()[:, None]
  vis = visited.float()[:, None] if cfg.visited else None
  p = pose.float()
  c, s = torch.cos(p[:, 2]), torch.sin(p[:, 2])
  # world -> grid_sample's normalized coordinates (align_corners=False: -1 and 1 are the grid's outer edges)
  kx, ky = 2.0 / (w * resolution), 2.0 / (h * resolution)
  tx = kx * (p[:, 0] - grid_origin[0]) - 1.0
  ty = ky * (p[:, 1] - grid_origin[1]) - 1.0
  parts = []
  for cell, ss in ((cfg.fine_cell, cfg.fine_supersample), (cfg.coarse_cell, cfg.coarse_supersample)):
    key = (cfg.size, cell, ss, str(dev))
    pts = _POINTS.get(key)
    if pts is None:
      pts = _POINTS[key] = _scale_points(cfg.size, cell, ss, dev)
    x, y = pts[..., 0][None], pts[..., 1][None]  # (1, S, S)
    gx = tx.view(-1, 1, 1) + kx * (c.view(-1, 1, 1) * x - s.view(-1, 1, 1) * y)
    gy = ty.view(-1, 1, 1) + ky * (s.view(-1, 1, 1) * x + c.view(-1, 1, 1) * y)
    grid = torch.stack([gx, gy], dim=-1)
    v = F.grid_sample(lo, grid, mode="nearest", padding_mode="zeros", align_corners=False)
    free = (v < -cfg.free_threshold).float()
    occ = (v > cfg.occupied_threshold).float()
    chans = [free, occ, 1.0 - free - occ]
    if vis is not None:
      chans.append((F.grid_sample(vis, grid, mode="nearest", padding_mode="zeros", align_corners=False) > 0.5).float())
    x4 = torch.cat(chans, dim=1)
    parts.append(F.avg_pool2d(x4, ss) if ss > 1 else x4)
  crops = torch.round(torch.cat(parts, dim=1) * 255.0).to(torch.uint8)
  if out is None:
    return crops
  out.copy_(crops)
  return out


def map_crops_reference(
  logodds: torch.Tensor,
  grid_origin: tuple[float, float],
  resolution: float,
  pose: torch.Tensor,
  cfg: MapObsConfig,
  visited: torch.Tensor | None = None,
) -> torch.Tensor:
  """``map_crops`` computed independently in float64 from the module docstring's definition (the tests' reference)."""
  lo = logodds.double().cpu()
  n, h, w = lo.shape
  nch = map_channels(cfg)
  out = torch.zeros((n, 2 * nch, cfg.size, cfg.size), dtype=torch.float64)
  half = cfg.size / 2
  for s, (cell, ss) in enumerate(((cfg.fine_cell, cfg.fine_supersample), (cfg.coarse_cell, cfg.coarse_supersample))):
    ii = torch.arange(cfg.size, dtype=torch.float64)
    off = (torch.arange(ss, dtype=torch.float64) + 0.5) / ss
    x = (half - ii[:, None] - off[None, :]) * cell  # (size, ss) forward
    y = (half - ii[:, None] - off[None, :]) * cell  # (size, ss) left
    X = x[:, None, :, None].expand(cfg.size, cfg.size, ss, ss)
    Y = y[None, :, None, :].expand(cfg.size, cfg.size, ss, ss)
    for e in range(n):
      px, py, th = (float(v) for v in pose[e].double().cpu())
      gx = px + math.cos(th) * X - math.sin(th) * Y
      gy = py + math.sin(th) * X + math.cos(th) * Y
      col = torch.floor((gx - grid_origin[0]) / resolution).long()
      row = torch.floor((gy - grid_origin[1]) / resolution).long()
      inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
      v = lo[e][row.clamp(0, h - 1), col.clamp(0, w - 1)]
      free = inside & (v < -cfg.free_threshold)
      occ = inside & (v > cfg.occupied_threshold)
      chans = [free, occ, ~free & ~occ]
      if cfg.visited:
        vis = visited[e].cpu()[row.clamp(0, h - 1), col.clamp(0, w - 1)] > 0
        chans.append(inside & vis)
      for k, m in enumerate(chans):
        out[e, s * nch + k] = m.double().mean(dim=(-1, -2))
  return torch.round(out * 255.0).to(torch.uint8)
