"""Metrics of rollouts (evaluation, the SLAM benchmarks, validation, the demo): pure functions of
trajectories and scans, and the on-device "seen" accumulator.

Definitions (docs/evaluation.md):
- unique visited cells: distinct 0.10 m cells of the ground-truth robot position (base origin)
  over the episode, start cell included; the grid is anchored at the world origin, the same
  cells as the training reward (``aslam.env.visited``);
- seen cells: raster cells crossed by a lidar beam, traced from the true lidar position along the
  beam up to the reported range (a no-return reading traces to ``max_range``), the cell holding
  the end point included;
- map explored %: 100 * |seen & free| / |free|, free = the scene's reachable free raster
  (``aslam.eval.raster``);
- collision: any physical contact of the robot with an obstacle (``BatchSim.collided``); the
  episode ends at the first one (that step counts) or after ``steps`` steps;
- ATE RMSE: sqrt(mean over the episode's steps of |p_SLAM - p_true|^2), position only, no
  alignment (the SLAM starts at the true spawn pose);
- mean U: mean of U_t over the episode's steps.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import warp as wp

from aslam.slam.grid import cell_walk, cell_walk_next, lidar_origin

__all__ = [
  "visited_cells",
  "episode_end",
  "rmse",
  "ate_rmse",
  "lag_correlation",
  "lagged_correlation",
  "explored_fraction",
  "trace_beams",
  "summarize",
  "SeenCells",
]


def visited_cells(xy: np.ndarray, cell: float = 0.1) -> int:
  """Distinct cells of side ``cell`` (grid anchored at the origin) holding the points ``xy`` (T, 2)."""
  xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
  if len(xy) == 0:
    return 0
  ij = np.floor(xy / cell).astype(np.int64)
  return int(len(np.unique(ij, axis=0)))


def episode_end(contact: np.ndarray, steps: int | None = None) -> tuple[np.ndarray, np.ndarray]:
  """Per run: (collided (N,) bool, length (N,) int) from per-step contact flags (T, N).

  The episode ends at the first step with contact (counted in the length) or after T steps
  (``steps`` when given, which must be >= T).
  """
  contact = np.asarray(contact, dtype=bool)
  t, n = contact.shape
  total = t if steps is None else int(steps)
  collided = contact.any(0)
  first = np.where(collided, contact.argmax(0) + 1, total)
  return collided, first.astype(np.int64)


def rmse(err) -> float:
  """sqrt(mean(err^2)) over all entries of ``err`` (e.g. position-error norms); NaN when empty."""
  err = np.asarray(err, dtype=np.float64)
  return float(np.sqrt(np.mean(err**2))) if err.size else float("nan")


def ate_rmse(gt: np.ndarray, est: np.ndarray) -> float:
  """ATE: RMSE of the position error between (..., >=2) trajectories (x, y first), pooled over all
  leading axes, no alignment (both start at the known reset pose); NaN when empty."""
  gt, est = np.asarray(gt, dtype=np.float64), np.asarray(est, dtype=np.float64)
  return rmse(np.linalg.norm(gt[..., :2] - est[..., :2], axis=-1))


def lag_correlation(err: np.ndarray, u: np.ndarray, lag: int, alive: np.ndarray | None = None) -> float:
  """Pearson corr(err[t], u[t + lag]) of (T, ...) arrays pooled over runs, over the pairs where
  ``alive[t + lag]`` (all pairs when None; a run never comes back to life); NaN with fewer than 3
  pairs or a constant side."""
  a, b = np.asarray(err)[: len(err) - lag], np.asarray(u)[lag:]
  if alive is not None:
    m = np.asarray(alive)[lag:]
    a, b = a[m], b[m]
  a, b = a.ravel(), b.ravel()
  if len(a) < 3 or a.std() < 1e-12 or b.std() < 1e-12:
    return float("nan")
  return float(np.corrcoef(a, b)[0, 1])


def lagged_correlation(err: np.ndarray, u: np.ndarray, max_lag: int = 50, alive: np.ndarray | None = None) -> tuple[int, float]:
  """(L, r): the lag L in 0..max_lag maximizing ``lag_correlation`` (U lags the error), pooled over
  runs; (0, NaN) when no lag has a defined correlation."""
  best = (0, float("nan"))
  for lag in range(0, min(max_lag, len(err) - 3) + 1):
    r = lag_correlation(err, u, lag, alive)
    if np.isfinite(r) and not r <= best[1]:
      best = (lag, r)
  return best


def explored_fraction(seen: np.ndarray | torch.Tensor, free: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
  """|seen & free| / |free| for seen (H, W) or (N, H, W) and the free raster (H, W), or (N, H, W) per
  world (per-world layouts: each world's share of its own free space)."""
  if isinstance(seen, torch.Tensor):
    free_t = torch.as_tensor(free, device=seen.device).bool()
    if free_t.dim() == 3:
      return (seen.bool() & free_t).sum((-2, -1)).double() / free_t.sum((-2, -1)).clamp_min(1).double()
    return (seen.bool() & free_t).sum((-2, -1)).double() / max(int(free_t.sum()), 1)
  seen, free = np.asarray(seen, dtype=bool), np.asarray(free, dtype=bool)
  if free.ndim == 3:
    return (seen & free).sum((-2, -1)) / np.maximum(free.sum((-2, -1)), 1)
  return (seen & free).sum((-2, -1)) / max(int(free.sum()), 1)


def trace_beams(
  shape: tuple[int, int],
  origin: tuple[float, float],
  resolution: float,
  start: np.ndarray,
  angles: np.ndarray,
  ranges: np.ndarray,
  max_range: float = 10.0,
  out: np.ndarray | None = None,
) -> np.ndarray:
  """NumPy reference of the seen-cell tracing: marks in ``out`` (H, W) bool every cell crossed by
  the segments from ``start`` (2,) along world ``angles`` (B,) for ``ranges`` (B,) (clipped to
  ``max_range``), end cells included (grid traversal, Amanatides and Woo)."""
  h, w = shape
  out = np.zeros(shape, dtype=bool) if out is None else out
  gx, gy = (start[0] - origin[0]) / resolution, (start[1] - origin[1]) / resolution
  for a, r in zip(np.asarray(angles, dtype=np.float64), np.minimum(np.asarray(ranges, dtype=np.float64), max_range)):
    if not r >= 0.0:
      continue
    dx, dy = math.cos(a), math.sin(a)
    cx, cy = math.floor(gx), math.floor(gy)
    ex, ey = math.floor(gx + r * dx / resolution), math.floor(gy + r * dy / resolution)
    sx, sy = (1 if dx >= 0 else -1), (1 if dy >= 0 else -1)
    tdx = abs(1.0 / dx) if abs(dx) > 1e-12 else math.inf
    tdy = abs(1.0 / dy) if abs(dy) > 1e-12 else math.inf
    tmx = ((cx + 1 - gx) if dx >= 0 else (gx - cx)) * tdx if tdx < math.inf else math.inf
    tmy = ((cy + 1 - gy) if dy >= 0 else (gy - cy)) * tdy if tdy < math.inf else math.inf
    for _ in range(abs(ex - cx) + abs(ey - cy)):
      if 0 <= cx < w and 0 <= cy < h:
        out[cy, cx] = True
      if tmx < tmy:
        tmx += tdx
        cx += sx
      else:
        tmy += tdy
        cy += sy
    if 0 <= cx < w and 0 <= cy < h:
      out[cy, cx] = True
  return out


def summarize(values, better: str = "max") -> dict[str, float]:
  """mean, sd (population), best (max or min by ``better``) and n of the finite values."""
  v = np.asarray(values, dtype=np.float64).ravel()
  v = v[np.isfinite(v)]
  if len(v) == 0:
    return {"mean": float("nan"), "sd": float("nan"), "best": float("nan"), "n": 0}
  best = v.max() if better == "max" else v.min()
  return {"mean": float(v.mean()), "sd": float(v.std()), "best": float(best), "n": int(len(v))}


# --- seen cells on the device -------------------------------------------------------------------


@wp.kernel
def _seen_kernel(
  # Model:
  angles: wp.array[float],
  mount: wp.vec3,
  origin: wp.vec2,
  res: float,
  max_range: float,
  # Data in:
  pose_in: wp.array2d[float],
  ranges_in: wp.array2d[float],
  active_in: wp.array[int],
  # Data out:
  seen_out: wp.array3d[wp.uint8],
):
  e, b = wp.tid()
  if active_in[e] == 0:
    return
  r = ranges_in[e, b]
  if not (r >= 0.0):
    return
  r = wp.min(r, max_range)
  th = pose_in[e, 2]
  o = lidar_origin(pose_in[e, 0], pose_in[e, 1], th, mount)
  a = th + angles[b]
  dx = wp.cos(a)
  dy = wp.sin(a)
  gx = (o[0] - origin[0]) / res
  gy = (o[1] - origin[1]) / res
  wk = cell_walk(gx, gy, dx, dy)
  end_x = int(wp.floor(gx + r * dx / res))
  end_y = int(wp.floor(gy + r * dy / res))
  h = seen_out.shape[1]
  w = seen_out.shape[2]
  # exactly |end - start|_1 moves of a 4-connected traversal, then the end cell
  n = wp.abs(end_x - wk.cx) + wp.abs(end_y - wk.cy)
  for _ in range(n):
    if wk.cx >= 0 and wk.cy >= 0 and wk.cx < w and wk.cy < h:
      seen_out[e, wk.cy, wk.cx] = wp.uint8(1)
    wk = cell_walk_next(wk)
  if wk.cx >= 0 and wk.cy >= 0 and wk.cx < w and wk.cy < h:
    seen_out[e, wk.cy, wk.cx] = wp.uint8(1)


class SeenCells:
  """Per-world "seen" raster (N, H, W) uint8 on the device, accumulated from lidar scans.

  Args:
    num_envs: N.
    shape, origin, resolution: the raster geometry (``FreeSpaceRaster``).
    beam_angles: (B,) beam angles in the robot frame; lidar_mount: lidar position in the robot frame.
    max_range: readings are traced up to this range (a no-return reads max_range).
    device: torch device.
  """

  def __init__(self, num_envs: int, shape, origin, resolution: float, beam_angles, lidar_mount, max_range: float = 10.0, device="cpu"):
    wp.init()
    self.device = torch.device(device)
    self.wp_device = wp.device_from_torch(self.device)
    self.seen = torch.zeros((num_envs, *shape), dtype=torch.uint8, device=self.device)
    self._seen_wp = wp.from_torch(self.seen, dtype=wp.uint8)
    self._angles = wp.array(np.asarray(beam_angles, dtype=np.float32), dtype=float, device=self.wp_device)
    self._mount = wp.vec3(*[float(v) for v in lidar_mount])
    self._origin = wp.vec2(float(origin[0]), float(origin[1]))
    self.resolution = float(resolution)
    self.max_range = float(max_range)
    self.nbeam = len(beam_angles)

  def update(self, pose: torch.Tensor, ranges: torch.Tensor, active: torch.Tensor | None = None) -> None:
    """Traces one scan per world: true robot poses (N, 3), readings (N, B), worlds to update (N,) bool."""
    n = self.seen.shape[0]
    pose = pose.to(self.device, torch.float32).contiguous()
    ranges = ranges.to(self.device, torch.float32).contiguous()
    act = torch.ones(n, dtype=torch.int32, device=self.device) if active is None else active.to(self.device, torch.int32).contiguous()
    stream = wp.stream_from_torch(torch.cuda.current_stream(self.device)) if self.device.type == "cuda" else None
    wp.launch(
      _seen_kernel,
      dim=(n, self.nbeam),
      inputs=[
        self._angles,
        self._mount,
        self._origin,
        self.resolution,
        self.max_range,
        wp.from_torch(pose),
        wp.from_torch(ranges),
        wp.from_torch(act),
      ],
      outputs=[self._seen_wp],
      device=self.wp_device,
      stream=stream,
    )

  def explored(self, free: torch.Tensor) -> torch.Tensor:
    """(N,) float64 share of ``free`` (H, W) seen, on the device."""
    return explored_fraction(self.seen, free)
