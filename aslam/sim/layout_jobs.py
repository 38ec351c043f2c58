"""The host side of a procedural bank that runs in worker processes: generating layouts and drawing their
spawn pools (numpy only; ``aslam.sim.layouts`` builds the device side).

It imports neither torch nor Warp nor MuJoCo-Warp, so the spawned workers of ``parallel_map`` start in
about a second instead of re-importing the simulator stack (which cost more than the work itself on 2
cores: a bank of 256 layouts took as long with 2 workers as with one).
"""

from __future__ import annotations

import numpy as np

from aslam.scenes.maze import MazeLayout, ccw, rect_poly, rough_bumps


def obstacles_2d(layout: MazeLayout, ox: float, oy: float) -> tuple[list[np.ndarray], np.ndarray]:
  """Convex polygons (world frame) and circles (n, 3) of a layout."""
  w, h = layout.arena
  b = layout.border
  polys = [rect_poly(0, 0, w, b), rect_poly(0, h - b, w, b), rect_poly(0, b, b, h - 2 * b), rect_poly(w - b, b, b, h - 2 * b)]
  polys += [rect_poly(*r) for r in layout.rects] + rough_bumps(layout)
  polys += [ccw(np.asarray(t, dtype=np.float64).reshape(3, 2)) for t in layout.tris]
  polys = [p - [ox, oy] for p in polys]
  circ = np.asarray([(x - ox, y - oy, r) for x, y, r in layout.circles], dtype=np.float64).reshape(-1, 3)
  return polys, circ


def obstacle_clearance(points: np.ndarray, polys: list[np.ndarray], circles: np.ndarray) -> np.ndarray:
  """(K,) signed-free 2D distance from points (K, 2) to the obstacles: 0 inside any obstacle."""
  from aslam.sim.clearance import clearance

  segs = np.concatenate([np.concatenate([p, np.roll(p, -1, axis=0)], axis=1) for p in polys]) if polys else np.zeros((0, 4))
  d = clearance(points, segs)
  for p in polys:  # inside a convex CCW polygon: left of every edge
    a, e = p, np.roll(p, -1, axis=0) - p
    cross = e[None, :, 0] * (points[:, None, 1] - a[None, :, 1]) - e[None, :, 1] * (points[:, None, 0] - a[None, :, 0])
    d[np.all(cross >= 0, axis=1)] = 0.0
  if len(circles):
    dc = np.linalg.norm(points[:, None, :] - circles[None, :, :2], axis=-1) - circles[None, :, 2]
    d = np.minimum(d, np.maximum(dc.min(1), 0.0))
  return d


def spawn_job(job) -> np.ndarray:
  L, count, clearance_m, seed, i, mount = job
  return spawn_pool(L, count, clearance_m, np.random.default_rng([seed, 0x5A17, i]), mount)


def build_job(job) -> MazeLayout:
  spec, gen = job
  return spec.build(gen)


def parallel_map(fn, items: list, workers: int = 0) -> list:
  """``[fn(x) for x in items]``, in ``workers`` processes (0: one per core up to 16 when there are at least
  64 items); the order and the results are those of the serial loop."""
  import os

  if workers <= 0:
    workers = min(os.cpu_count() or 1, 16) if len(items) >= 64 else 1
  if workers <= 1:
    return [fn(x) for x in items]
  import multiprocessing
  from concurrent.futures import ProcessPoolExecutor

  with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as ex:
    return list(ex.map(fn, items, chunksize=max(1, len(items) // (4 * workers))))


def spawn_pool(layout: MazeLayout, count: int, clearance_m: float, rng: np.random.Generator, lidar_xy=(-0.032, 0.0)) -> np.ndarray:
  """``count`` poses (world frame) whose lidar centre keeps ``clearance_m`` from every obstacle."""
  from aslam.sim.spawn import SpawnError

  ox, oy = layout.arena[0] / 2, layout.arena[1] / 2
  polys, circ = obstacles_2d(layout, ox, oy)
  regions = np.asarray(layout.spawn_regions or [(layout.border, layout.border, layout.arena[0] - layout.border, layout.arena[1] - layout.border)])
  regions = regions - [ox, oy, ox, oy]
  area = np.prod(regions[:, 2:] - regions[:, :2], axis=1)
  out = []
  for _ in range(50):
    m = 4 * count
    k = rng.choice(len(regions), size=m, p=area / area.sum())
    r = regions[k]
    pose = np.stack([rng.uniform(r[:, 0], r[:, 2]), rng.uniform(r[:, 1], r[:, 3]), rng.uniform(-np.pi, np.pi, m)], axis=1)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    lid = np.stack([pose[:, 0] + c * lidar_xy[0] - s * lidar_xy[1], pose[:, 1] + s * lidar_xy[0] + c * lidar_xy[1]], axis=1)
    ok = obstacle_clearance(lid, polys, circ) >= clearance_m
    out += list(pose[ok])
    if len(out) >= count:
      return np.asarray(out[:count])
  raise SpawnError(f"layout {layout.name}: found only {len(out)} of {count} spawn poses with {clearance_m} m clearance")
