"""Ground-truth free-space raster of a scene at the lidar's height, for the explored-% metric.

Construction (``build_raster``):

1. slice: the static triangles the lidar sees (``aslam.lidar.static_scene_triangles``, geom
   group 0) are cut by the horizontal plane z = lidar height (0.182 m for the TurtleBot3):
   every triangle with vertices on both sides gives one 2D segment, so each closed geom gives
   closed outlines of its cross-section;
2. fill: per geom, a cell is *occupied* when its centre lies inside the geom's cross-section
   (scanline even-odd rule on the geom's own segments, so overlapping geoms do not cancel);
3. barrier: the cells that any outline passes through are marked too (dense sampling along
   each segment), so a wall thinner than a cell still separates its two sides;
4. reachable free space: flood fill (4-connected) of the cells that are neither occupied nor on
   a barrier, seeded by the cells of the scene's spawn regions (box sites ``spawn*``) that lie at
   least ``seed_clearance`` from any obstacle, then grown by one cell (8-neighbourhood) into the
   barrier cells whose centre is free. Free space outside the arena, or inside closed pockets, is
   not counted.

``free`` (H, W) is the result: the denominator of explored %. Cell (i, j) (row i along y,
column j along x) covers [origin + (j, i) * res, origin + (j + 1, i + 1) * res), the SLAM
grid's convention; the origin is a multiple of the resolution.

Caching: ``scene_raster`` stores the raster as .npz under ``~/.cache/aslam/raster`` (or
``$ASLAM_CACHE_DIR/raster``, or ``RasterConfig.cache_dir``), keyed by a SHA-256 of the scene
file's content, of every file it references (``file="..."``: meshes, includes), of the robot
file (the lidar height) and of the raster parameters; a changed scene gets a new key.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import mujoco
import numpy as np
from scipy import ndimage

from aslam.lidar import static_scene_triangles
from aslam.scenes.registry import compose_scene, obstacle_extent, resolve_scene, robot_index, robot_path, spawn_regions

__all__ = ["RasterConfig", "FreeSpaceRaster", "slice_triangles", "fill_cross_sections", "build_raster", "scene_raster", "scene_key", "cache_dir"]

RASTER_VERSION = 1
"""Bumped whenever the construction changes, so stale cache files are never read."""


@dataclass(frozen=True)
class RasterConfig:
  """How the ground-truth free-space raster is made."""

  resolution: float = 0.05
  """Cell size (m)."""
  z: float | None = None
  """Slicing height (m); None takes the robot's lidar height (site ``lidar``, 0.182 m)."""
  margin: float = 0.5
  """Raster border around the scene's cross-section (m)."""
  seed_clearance: float = 0.105
  """Flood seeds: free cells inside the spawn regions at least this far from any obstacle (m):
  places the robot's footprint (radius about 0.105 m) fits."""
  groups: tuple[int, ...] = (0,)
  """Geom groups that make the cross-section (the lidar's: group 0)."""
  cache: bool = True
  """Read and write the cache."""
  cache_dir: str | None = None
  """Cache folder; None uses $ASLAM_CACHE_DIR/raster or ~/.cache/aslam/raster."""


@dataclass
class FreeSpaceRaster:
  """A scene's free-space raster (see the module docstring)."""

  free: np.ndarray
  """(H, W) bool: reachable free cells (the explored-% denominator)."""
  occupied: np.ndarray
  """(H, W) bool: cells whose centre is inside an obstacle's cross-section."""
  origin: tuple[float, float]
  """World (x, y) of the lower-left corner of cell (0, 0)."""
  resolution: float
  """Cell size (m)."""
  z: float
  """Slicing height (m)."""
  segments: np.ndarray
  """(S, 4) cross-section outline segments [x0, y0, x1, y1] (for figures)."""
  key: str = ""
  """Cache key (empty when not cached)."""

  @property
  def shape(self) -> tuple[int, int]:
    return tuple(self.free.shape)  # type: ignore[return-value]

  @property
  def extent(self) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) for plotting."""
    h, w = self.free.shape
    x0, y0 = self.origin
    return (x0, x0 + w * self.resolution, y0, y0 + h * self.resolution)

  @property
  def free_area(self) -> float:
    """Reachable free area (m^2)."""
    return float(self.free.sum()) * self.resolution**2

  def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of world points (..., 2) (not clipped to the raster)."""
    xy = np.asarray(xy, dtype=np.float64)
    col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(np.int64)
    row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(np.int64)
    return row, col


# --- slicing and filling ---------------------------------------------------------------------


def slice_triangles(verts: np.ndarray, faces: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
  """Cuts triangles by the plane at height ``z``.

  A vertex counts as above when its z > ``z`` (so one exactly on the plane is below, and every
  crossing triangle has exactly two crossing edges). Returns the segments (S, 4) [x0, y0, x1, y1]
  and the index of the face each comes from (S,).
  """
  if len(faces) == 0:
    return np.zeros((0, 4)), np.zeros(0, dtype=np.int64)
  tri = np.asarray(verts, dtype=np.float64)[np.asarray(faces)]  # (F, 3, 3)
  above = tri[:, :, 2] > z
  n_above = above.sum(1)
  keep = np.nonzero((n_above == 1) | (n_above == 2))[0]
  tri, above = tri[keep], above[keep]
  crosses, points = [], []
  for a, b in ((0, 1), (1, 2), (2, 0)):
    pa, pb = tri[:, a], tri[:, b]
    c = above[:, a] != above[:, b]
    dz = pb[:, 2] - pa[:, 2]
    t = (z - pa[:, 2]) / np.where(c, dz, 1.0)
    crosses.append(c)
    points.append(pa[:, :2] + t[:, None] * (pb[:, :2] - pa[:, :2]))
  crosses_a, points_a = np.stack(crosses, 1), np.stack(points, 1)  # (F, 3), (F, 3, 2)
  first_two = np.argsort(~crosses_a, axis=1, kind="stable")[:, :2]  # the two crossing edges
  rows = np.arange(len(tri))
  p0, p1 = points_a[rows, first_two[:, 0]], points_a[rows, first_two[:, 1]]
  return np.concatenate([p0, p1], axis=1), keep


def _fill_one(seg: np.ndarray, origin: tuple[float, float], res: float, shape: tuple[int, int], out: np.ndarray) -> bool:
  """Sets ``out`` where a cell centre is inside the closed outline ``seg`` (S, 4) (even-odd rule).

  Returns False (and fills nothing) when some scanline crosses the outline an odd number of
  times (an open outline, e.g. a non-closed mesh).
  """
  h, w = shape
  x0, y0 = origin
  xa, ya, xb, yb = seg.T
  r0 = max(0, int(np.floor((min(ya.min(), yb.min()) - y0) / res - 0.5)))
  r1 = min(h - 1, int(np.ceil((max(ya.max(), yb.max()) - y0) / res - 0.5)))
  c0 = max(0, int(np.floor((min(xa.min(), xb.min()) - x0) / res - 0.5)))
  c1 = min(w - 1, int(np.ceil((max(xa.max(), xb.max()) - x0) / res - 0.5)))
  if r1 < r0 or c1 < c0:
    return True
  rows = np.arange(r0, r1 + 1)
  yc = y0 + (rows + 0.5) * res
  cross = (ya[None] <= yc[:, None]) != (yb[None] <= yc[:, None])  # (R, S): half-open rule
  if np.any(cross.sum(1) % 2):
    return False
  t = (yc[:, None] - ya[None]) / np.where(yb != ya, yb - ya, 1.0)[None]
  xi = xa[None] + t * (xb - xa)[None]
  lo = min(xa.min(), xb.min())
  span = max(xa.max(), xb.max()) - lo + 4.0
  u = np.where(cross, xi - lo + 1.0, span - 0.5)  # intercepts as positive offsets; no crossing -> past every centre
  u.sort(axis=1)
  ridx = np.arange(len(rows))
  keys = (u + ridx[:, None] * span).ravel()  # rows stacked in disjoint ranges: globally sorted
  cols = np.arange(c0, c1 + 1)
  xc = x0 + (cols + 0.5) * res
  q = (xc - lo + 1.0)[None] + ridx[:, None] * span
  count = np.searchsorted(keys, q.ravel()).reshape(q.shape) - ridx[:, None] * u.shape[1]  # intercepts left of each centre
  out[r0 : r1 + 1, c0 : c1 + 1] |= (count % 2) == 1
  return True


def fill_cross_sections(segments: np.ndarray, owner: np.ndarray, origin: tuple[float, float], res: float, shape: tuple[int, int]) -> np.ndarray:
  """(H, W) bool: cell centres inside any cross-section; ``owner`` (S,) groups the segments into
  closed outlines (one geom each). An open outline is skipped with a warning (its cells are
  still caught by the barrier of ``mark_segments``)."""
  out = np.zeros(shape, dtype=bool)
  if len(segments) == 0:
    return out
  order = np.argsort(owner, kind="stable")
  seg, own = segments[order], owner[order]
  cuts = np.nonzero(np.diff(own))[0] + 1
  open_ids = []
  for part, ids in zip(np.split(seg, cuts), np.split(own, cuts)):
    if not _fill_one(part, origin, res, shape, out):
      open_ids.append(int(ids[0]))
  if open_ids:
    warnings.warn(f"raster: {len(open_ids)} geoms have open cross-sections at this height (not filled, outlines kept): {open_ids[:8]}", stacklevel=2)
  return out


def mark_segments(segments: np.ndarray, origin: tuple[float, float], res: float, shape: tuple[int, int]) -> np.ndarray:
  """(H, W) bool: the cells the segments pass through (points every res / 4 along each)."""
  out = np.zeros(shape, dtype=bool)
  if len(segments) == 0:
    return out
  a, b = segments[:, :2], segments[:, 2:]
  n = np.ceil(np.linalg.norm(b - a, axis=1) / (0.25 * res)).astype(np.int64) + 1
  seg_id = np.repeat(np.arange(len(segments)), n)
  start = np.cumsum(n) - n
  t = (np.arange(n.sum()) - start[seg_id]) / np.maximum(n[seg_id] - 1, 1)
  p = a[seg_id] + t[:, None] * (b - a)[seg_id]
  col = np.floor((p[:, 0] - origin[0]) / res).astype(np.int64)
  row = np.floor((p[:, 1] - origin[1]) / res).astype(np.int64)
  ok = (row >= 0) & (row < shape[0]) & (col >= 0) & (col < shape[1])
  out[row[ok], col[ok]] = True
  return out


_FOUR = ndimage.generate_binary_structure(2, 1)
_EIGHT = ndimage.generate_binary_structure(2, 2)


def build_raster(model: mujoco.MjModel, cfg: RasterConfig = RasterConfig(), z: float | None = None) -> FreeSpaceRaster:
  """The free-space raster of a compiled scene (with or without the robot attached)."""
  res = float(cfg.resolution)
  if res <= 0:
    raise ValueError(f"raster resolution must be > 0, got {res}")
  robot_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "robot/base")
  if z is None:
    z = cfg.z
  if z is None:
    z = robot_index(model).lidar_pos[2] if robot_body >= 0 else 0.182
  verts, faces, geom_of_face = static_scene_triangles(model, groups=cfg.groups, exclude_body=robot_body if robot_body >= 0 else None)
  segs, face_idx = slice_triangles(verts, faces, z)
  if len(segs) == 0:
    raise ValueError(f"raster: no scene geometry in groups {cfg.groups} crosses the lidar plane z = {z:.3f} m")
  owner = geom_of_face[face_idx]
  regions = spawn_regions(model)
  pts = np.concatenate([segs[:, :2], segs[:, 2:], regions[:, :2], regions[:, 2:]]) if len(regions) else np.concatenate([segs[:, :2], segs[:, 2:]])
  lo = np.floor((pts.min(0) - cfg.margin) / res) * res
  hi = np.ceil((pts.max(0) + cfg.margin) / res) * res
  w, h = (np.round((hi - lo) / res).astype(int) + 0).tolist()
  origin = (float(lo[0]), float(lo[1]))
  occupied = fill_cross_sections(segs, owner, origin, res, (h, w))
  barrier = mark_segments(segs, origin, res, (h, w))
  passable = ~occupied & ~barrier
  # seeds: passable cells in the spawn regions with room for the robot
  clear = ndimage.distance_transform_edt(passable) * res
  rows, cols = np.mgrid[0:h, 0:w]
  xc, yc = origin[0] + (cols + 0.5) * res, origin[1] + (rows + 0.5) * res
  seeds = np.zeros((h, w), dtype=bool)
  for x_lo, y_lo, x_hi, y_hi in regions:
    seeds |= (xc >= x_lo) & (xc <= x_hi) & (yc >= y_lo) & (yc <= y_hi)
  if len(regions) == 0:
    warnings.warn("raster: the scene has no spawn regions: seeding the flood with every enclosed free area", stacklevel=2)
    seeds[:] = True
  seeds &= passable & (clear >= cfg.seed_clearance)
  labels, _ = ndimage.label(passable, structure=_FOUR)
  border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
  seed_labels = np.unique(labels[seeds])
  seed_labels = seed_labels[seed_labels > 0]
  if len(regions) == 0:
    seed_labels = np.setdiff1d(seed_labels, border)
    ext = obstacle_extent(model, robot_body)
    if len(seed_labels) == 0 and ext is not None:  # an open scene: the free space within the obstacles' extent, as the sim spawns there
      x_lo, y_lo, x_hi, y_hi = ext
      inside = (xc >= x_lo) & (xc <= x_hi) & (yc >= y_lo) & (yc <= y_hi) & passable & (clear >= cfg.seed_clearance)
      seed_labels = np.unique(labels[inside])
      seed_labels = seed_labels[seed_labels > 0]
  if len(seed_labels) == 0:
    raise ValueError("raster: no free space found to seed the flood fill (spawn regions inside obstacles?)")
  core = np.isin(labels, seed_labels)
  if np.isin(seed_labels, border[border > 0]).any():
    warnings.warn(
      "raster: the free space reachable from the spawn regions touches the raster border (an open scene): explored % counts the area up to it",
      stacklevel=2,
    )
  free = ~occupied & ndimage.binary_dilation(core, structure=_EIGHT)
  return FreeSpaceRaster(free=free, occupied=occupied, origin=origin, resolution=res, z=float(z), segments=segs)


# --- cache -------------------------------------------------------------------------------------

_FILE_ATTR = re.compile(rb'\bfile\s*=\s*"([^"]+)"')
_DIR_ATTR = re.compile(rb'\b(meshdir|assetdir|texturedir)\s*=\s*"([^"]+)"')


def cache_dir(cfg: RasterConfig = RasterConfig()) -> Path:
  """Where raster .npz files are cached."""
  if cfg.cache_dir:
    return Path(cfg.cache_dir).expanduser()
  env = os.environ.get("ASLAM_CACHE_DIR")
  return (Path(env).expanduser() if env else Path.home() / ".cache" / "aslam") / "raster"


def _referenced_files(path: Path, seen: set[Path]) -> list[Path]:
  """The scene file and the files it references (file="..."), recursively through includes."""
  path = path.resolve()
  if path in seen or not path.is_file():
    return []
  seen.add(path)
  out = [path]
  text = path.read_bytes()
  dirs = [path.parent] + [path.parent / m.group(2).decode() for m in _DIR_ATTR.finditer(text)]
  for m in _FILE_ATTR.finditer(text):
    name = m.group(1).decode()
    for d in dirs:
      cand = d / name
      if cand.is_file():
        out += _referenced_files(cand, seen) if cand.suffix.lower() == ".xml" else ([cand.resolve()] if cand.resolve() not in seen else [])
        seen.add(cand.resolve())
        break
  return out


def scene_key(scene: str | Path, cfg: RasterConfig = RasterConfig(), z: float | None = None) -> str:
  """SHA-256 (hex) of the scene's files, the robot file and the raster parameters."""
  path = resolve_scene(scene)
  h = hashlib.sha256()
  params = {k: v for k, v in asdict(cfg).items() if k not in ("cache", "cache_dir")}
  h.update(json.dumps({"version": RASTER_VERSION, "z": z, **params}, sort_keys=True).encode())
  for f in _referenced_files(path, set()) + [robot_path().resolve()]:
    h.update(f.name.encode())
    h.update(hashlib.sha256(f.read_bytes()).digest())
  return h.hexdigest()


def scene_raster(
  scene: str | Path, cfg: RasterConfig = RasterConfig(), model: mujoco.MjModel | None = None, z: float | None = None
) -> FreeSpaceRaster:
  """The raster of a scene (built-in name or MJCF path), from the cache when present.

  ``model`` (the scene compiled with the robot, e.g. ``BatchSim.mjm``) saves a compilation on a
  cache miss.
  """
  key = scene_key(scene, cfg, z)
  path = cache_dir(cfg) / f"{Path(resolve_scene(scene)).stem}_{key[:20]}.npz"
  if cfg.cache and path.is_file():
    try:
      d = np.load(path, allow_pickle=False)  # a cache file is data: never unpickle objects from it
      return FreeSpaceRaster(
        free=d["free"],
        occupied=d["occupied"],
        origin=tuple(d["origin"].tolist()),
        resolution=float(d["resolution"]),
        z=float(d["z"]),
        segments=d["segments"],
        key=key,
      )
    except Exception as e:  # a truncated or foreign file: rebuild it
      warnings.warn(f"raster cache {path} unreadable ({e}); rebuilding", stacklevel=2)
  if model is None:
    model, _ = compose_scene(scene)
  r = build_raster(model, cfg, z)
  r.key = key
  if cfg.cache:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, free=r.free, occupied=r.occupied, origin=np.array(r.origin), resolution=r.resolution, z=r.z, segments=r.segments)
    os.replace(tmp, path)
  return r
