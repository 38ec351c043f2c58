"""Spawn clearance: keep only spawn poses whose lidar centre is far enough from every obstacle.

BatchSim draws collision-checked spawn candidates at start-up; the environment additionally
requires that the 2D distance from the lidar's optical centre to the nearest static obstacle
be at least ``EnvConfig.spawn_clearance``. Every lidar ray then reads at least that much on
the first step (a ray's hit distance is never below the Euclidean distance to the nearest
obstacle), so an episode cannot end by the collision range before the robot has moved, and
the footprint (about 0.1 m around the lidar) is clear as well.

Obstacles are the x-y projections of the static scene triangles between ``z_lo`` and
``z_hi`` (the floor and anything above the robot are left out); the distance is the minimum
point-to-segment distance over the triangles' edges (a spawn inside an obstacle would be in
contact, which BatchSim's check already excludes).
"""

from __future__ import annotations

import mujoco
import numpy as np

from aslam.lidar import static_scene_triangles

__all__ = ["obstacle_segments", "clearance", "lidar_positions"]


def obstacle_segments(model: mujoco.MjModel, exclude_body: int | None, z_lo: float = 0.02, z_hi: float = 0.25) -> np.ndarray:
  """(S, 4) unique x-y segments [x0, y0, x1, y1] of the edges of static triangles that reach into [z_lo, z_hi]."""
  verts, faces, _ = static_scene_triangles(model, groups=tuple(range(6)), collision_only=True, exclude_body=exclude_body)
  if len(faces) == 0:
    return np.zeros((0, 4))
  tri = verts[faces]
  keep = (tri[:, :, 2].max(1) > z_lo) & (tri[:, :, 2].min(1) < z_hi)
  tri = tri[keep][:, :, :2]
  seg = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]).reshape(-1, 4)
  # orient each segment canonically so duplicates (shared edges) coincide, then drop them
  flip = (seg[:, 0] > seg[:, 2]) | ((seg[:, 0] == seg[:, 2]) & (seg[:, 1] > seg[:, 3]))
  seg[flip] = seg[flip][:, [2, 3, 0, 1]]
  seg = np.unique(np.round(seg, 6), axis=0)
  return seg[np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]) > 1e-9]


def clearance(points: np.ndarray, segments: np.ndarray, chunk: int = 256) -> np.ndarray:
  """(K,) minimum distance from each of ``points`` (K, 2) to ``segments`` (S, 4); inf without segments."""
  points = np.asarray(points, dtype=np.float64)
  out = np.full(len(points), np.inf)
  if len(segments) == 0:
    return out
  # x and y as separate arrays: the same sums in the same order as the vector form (bit for bit), ~6x faster
  ax, ay = segments[:, 0], segments[:, 1]
  abx, aby = segments[:, 2] - ax, segments[:, 3] - ay
  ab2 = abx * abx + aby * aby
  for i in range(0, len(points), chunk):
    px, py = points[i : i + chunk, 0:1], points[i : i + chunk, 1:2]
    # closest point a + s (b - a) with s = clip(((p - a) . (b - a)) / |b - a|^2, 0, 1)
    s = np.clip(((px - ax) * abx + (py - ay) * aby) / ab2, 0.0, 1.0)
    dx, dy = px - (ax + s * abx), py - (ay + s * aby)
    out[i : i + chunk] = np.sqrt((dx * dx + dy * dy).min(1))
  return out


def lidar_positions(poses: np.ndarray, mount: tuple[float, float, float]) -> np.ndarray:
  """(K, 2) world x-y of the lidar centre for robot poses (K, 3): p + R(theta) mount_xy."""
  c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
  return np.stack([poses[:, 0] + c * mount[0] - s * mount[1], poses[:, 1] + s * mount[0] + c * mount[1]], axis=-1)
