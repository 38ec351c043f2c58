"""A CPU stand-in for BatchSim, for tests and benchmarks of ``GtsamSlam``: a 2D world of
line segments, a numpy ray-caster with the lidar's reading conventions, a waypoint-following
unicycle, and odometry noise drawn like the simulator's.

Worlds come from the maze layout schema (``aslam.scenes.maze``), so env1's exact geometry
(rough walls included) is available without MuJoCo: layout point (x, y) maps to
(x - width/2, y - height/2) as in the generated MJCF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aslam import se2
from aslam.scenes.maze import MazeLayout, RoughWalls, load_layouts, rough_bumps

__all__ = [
  "SegmentWorld",
  "pillar_room",
  "env1_world",
  "ENV1_LOOP",
  "ROOM_LOOP",
  "scan",
  "follow_waypoints",
  "odometry",
  "SyntheticRun",
  "rollout",
]

ROOM_LOOP = [(2.0, -1.9), (2.0, 1.9), (-2.0, 1.9), (-2.0, -1.9), (0.0, -1.9)]
"""Waypoints of one lap around the pillar of ``pillar_room`` (start at (0, -1.9), heading +x)."""

ENV1_LOOP = [(3.3, -3.3), (3.3, 3.3), (-3.2, 3.3), (-3.2, -0.3), (-0.3, -0.3), (-0.3, -3.3)]
"""Waypoints of one lap (about 26 m) through env1's free space around its L-shaped block chain
(start at (-0.3, -3.3), heading +x), in the centred frame of the env1 scene."""


class SegmentWorld:
  """Static 2D obstacles as segments (S, 4) = (ax, ay, bx, by)."""

  def __init__(self, segments: np.ndarray):
    self.segments = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    self._a = self.segments[:, :2]
    self._e = self.segments[:, 2:] - self.segments[:, :2]

  @classmethod
  def from_polygons(cls, polys: list[np.ndarray]) -> SegmentWorld:
    segs = [np.concatenate([p, np.roll(p, -1, axis=0)], axis=1) for p in polys]
    return cls(np.concatenate(segs, axis=0))

  @classmethod
  def from_layout(cls, layout: MazeLayout, rough: bool = True) -> SegmentWorld:
    """Border, rectangles, triangles and (optionally) rough-wall bumps of a layout, centred."""
    w, h = layout.arena
    b = layout.border
    rect = lambda x, y, rw, rh: np.array([[x, y], [x + rw, y], [x + rw, y + rh], [x, y + rh]], dtype=np.float64)
    polys = [rect(0, 0, w, b), rect(0, h - b, w, b), rect(0, b, b, h - 2 * b), rect(w - b, b, b, h - 2 * b)]
    polys += [rect(*r) for r in layout.rects]
    polys += [np.array(t, dtype=np.float64).reshape(3, 2) for t in layout.tris]
    if rough:
      polys += rough_bumps(layout)
    centre = np.array([w / 2.0, h / 2.0])
    return cls.from_polygons([p - centre for p in polys])

  def raycast(self, origins: np.ndarray, angles: np.ndarray, max_range: float) -> np.ndarray:
    """Distance along rays from ``origins`` (B, 2) at world ``angles`` (B,) to the first
    segment, inf when nothing lies within max_range.

    Ray o + t d meets segment a + s e where t = cross(a - o, e) / cross(d, e) and
    s = cross(a - o, d) / cross(d, e), with 0 <= s <= 1 and t > 0.
    """
    d = np.stack([np.cos(angles), np.sin(angles)], axis=1)[:, None, :]  # (B, 1, 2)
    ao = self._a[None, :, :] - origins[:, None, :]  # (B, S, 2)
    e = self._e[None, :, :]
    den = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
      t = (ao[..., 0] * e[..., 1] - ao[..., 1] * e[..., 0]) / den
      s = (ao[..., 0] * d[..., 1] - ao[..., 1] * d[..., 0]) / den
    hit = (np.abs(den) > 1e-12) & (t > 1e-9) & (s >= 0.0) & (s <= 1.0) & (t <= max_range)
    t = np.where(hit, t, np.inf)
    return t.min(axis=1)


def pillar_room(seed: int = 1, rough: bool = True) -> SegmentWorld:
  """A 7 x 6 m room with a 2 x 2 m central pillar, two wall boxes and (optionally) rough
  walls like env1's (0.1 m bumps on 35 % of 0.1 m edge segments, seeded)."""
  layout = MazeLayout(
    name="gtsam_test_room",
    arena=(7.0, 6.0),
    border=0.26,
    wall_height=0.5,
    rects=[(2.5, 2.0, 2.0, 2.0), (0.26, 4.6, 0.6, 0.4), (5.9, 0.26, 0.5, 0.7)],
    rough=RoughWalls(depth=0.1, length=0.1, probability=0.35, seed=seed),
  )
  return SegmentWorld.from_layout(layout, rough=rough)


def env1_world(layout_file: str | None = None) -> SegmentWorld:
  """env1 of paper_mazes.json (rough walls included), centred like the env1 scene."""
  if layout_file is None:
    from aslam.scenes.registry import assets_dir

    layout_file = str(assets_dir() / "layouts" / "paper_mazes.json")
  return SegmentWorld.from_layout(load_layouts(layout_file)["env1"])


def scan(
  world: SegmentWorld,
  pose: np.ndarray,
  angles: np.ndarray,
  mount: np.ndarray,
  rng: np.random.Generator,
  noise_sd: float = 0.01,
  resolution: float = 0.01,
  min_range: float = 0.1,
  max_range: float = 10.0,
) -> np.ndarray:
  """One lidar scan with BatchSim's reading conventions (aslam/lidar/lidar.py): no return
  reads max_range, d < min_range reads min_range, else round((d + noise) / res) * res clamped."""
  origin = se2.transform_points(pose, np.asarray(mount, dtype=np.float64).reshape(1, 2))
  d = world.raycast(np.repeat(origin, len(angles), axis=0), pose[2] + angles, max_range)
  r = d + noise_sd * rng.standard_normal(len(angles))
  if resolution > 0:
    r = np.round(r / resolution) * resolution
  r = np.clip(r, min_range, max_range)
  r = np.where(d < min_range, min_range, r)
  return np.where(np.isfinite(d), r, max_range)


def follow_waypoints(
  start: np.ndarray,
  waypoints: list[tuple[float, float]],
  laps: float = 1.0,
  v_max: float = 0.3,
  w_max: float = 1.0,
  dt: float = 0.1,
  reach: float = 0.15,
) -> np.ndarray:
  """Ground-truth poses (T + 1, 3) of a unicycle driving the closed polyline ``waypoints``
  ``laps`` times (fractional laps stop part-way), from ``start``.

  Control: w = clip(2 e, +-w_max) with e the heading error to the active waypoint, and
  v = v_max cos(e)^4 for |e| < pi/2 (turn nearly in place at corners); exact arc integration.
  """
  pose = np.asarray(start, dtype=np.float64).copy()
  out = [pose.copy()]
  n_targets = int(round(laps * len(waypoints)))
  for k in range(n_targets):
    target = np.asarray(waypoints[k % len(waypoints)], dtype=np.float64)
    for _ in range(10000):
      dx, dy = target - pose[:2]
      if math.hypot(dx, dy) < reach:
        break
      e = se2.wrap(math.atan2(dy, dx) - pose[2])
      w = float(np.clip(2.0 * e, -w_max, w_max))
      v = v_max * math.cos(e) ** 4 if abs(e) < math.pi / 2 else 0.0
      pose = se2.compose(pose, se2.exp(np.array([v * dt, 0.0, w * dt])))
      out.append(pose.copy())
  return np.array(out)


def odometry(
  poses: np.ndarray, rng: np.random.Generator, noise: tuple[float, float, float, float] = (0.001, 0.02, 0.001, 0.02)
) -> tuple[np.ndarray, np.ndarray]:
  """(noisy, exact) body-frame increments (T, 3) between consecutive poses, noise drawn like
  BatchSim's readout: sd_xy = a + b |t|, sd_theta = c + d |dtheta|, added to (dx, dy, dtheta)."""
  gt = np.array([se2.between(poses[k], poses[k + 1]) for k in range(len(poses) - 1)])
  trans = np.hypot(gt[:, 0], gt[:, 1])
  sxy = noise[0] + noise[1] * trans
  sth = noise[2] + noise[3] * np.abs(gt[:, 2])
  noisy = gt + rng.standard_normal(gt.shape) * np.stack([sxy, sxy, sth], axis=1)
  return noisy, gt


@dataclass
class SyntheticRun:
  poses: np.ndarray
  """(T + 1, 3) ground truth; poses[0] is the reset pose."""
  scans: np.ndarray
  """(T, n_beams) scans taken at poses[1:]."""
  odom: np.ndarray
  """(T, 3) noisy increments poses[k] -> poses[k + 1]."""
  odom_gt: np.ndarray
  """(T, 3) exact increments."""


def rollout(
  world: SegmentWorld,
  start: np.ndarray,
  waypoints: list[tuple[float, float]],
  angles: np.ndarray,
  mount: np.ndarray,
  laps: float = 1.0,
  seed: int = 0,
  odom_noise: tuple[float, float, float, float] = (0.001, 0.02, 0.001, 0.02),
  **drive,
) -> SyntheticRun:
  """Drives ``waypoints`` and records scans and odometry like BatchSim.step would."""
  rng = np.random.default_rng(seed)
  poses = follow_waypoints(start, waypoints, laps=laps, **drive)
  scans = np.array([scan(world, p, angles, mount, rng) for p in poses[1:]])
  noisy, gt = odometry(poses, rng, odom_noise)
  return SyntheticRun(poses, scans, noisy, gt)
