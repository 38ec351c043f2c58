"""Evaluation on per-world procedural layouts (``aslam eval --scenes procedural:test``).

World i shows layout i of the scene's bank (the held-out test layouts for ``procedural:test``: one
run per layout, in one batched environment) and starts from a pose of that layout's own spawn pool.
Explored % of world i is measured against the free-space raster of layout i: each layout is written
as MJCF (``layout_to_mjcf``, cached by content under the raster cache's ``procedural/`` folder) and
rastered by ``aslam.eval.raster.scene_raster`` like any scene; the rasters are embedded in one grid
(``PerWorldRaster``: ``free`` is (N, H, W)).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from aslam.eval.raster import FreeSpaceRaster, RasterConfig, cache_dir, scene_raster
from aslam.scenes.maze import MazeLayout, layout_to_mjcf

_RASTER = RasterConfig()

__all__ = ["PerWorldRaster", "layout_scene_file", "layout_raster", "procedural_rasters", "procedural_starts"]


@dataclass
class PerWorldRaster:
  """Free-space rasters of N worlds on one grid (duck-types ``FreeSpaceRaster`` for the evaluation)."""

  free: np.ndarray
  """(N, H, W) bool: world i's reachable free cells."""
  origin: tuple[float, float]
  resolution: float
  z: float
  names: list[str] = field(default_factory=list)
  segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
  """Outline segments of world 0 (figures)."""

  @property
  def shape(self) -> tuple[int, int]:
    return tuple(self.free.shape[1:])  # type: ignore[return-value]

  @property
  def extent(self) -> tuple[float, float, float, float]:
    h, w = self.shape
    x0, y0 = self.origin
    return (x0, x0 + w * self.resolution, y0, y0 + h * self.resolution)

  @property
  def free_area(self) -> float:
    """Mean reachable free area per world (m^2)."""
    return float(self.free.sum((1, 2)).mean()) * self.resolution**2


def layout_scene_file(layout: MazeLayout, cfg: RasterConfig = _RASTER) -> Path:
  """The layout's MJCF in the cache, named by the hash of its text (written once, atomically)."""
  text = layout_to_mjcf(layout, source="aslam.scenes.procedural")
  key = hashlib.sha256(text.encode()).hexdigest()[:16]
  path = cache_dir(cfg).parent / "procedural" / f"{layout.name}_{key}.xml"
  if not path.is_file():
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
  return path


def layout_raster(layout: MazeLayout, cfg: RasterConfig = _RASTER) -> FreeSpaceRaster:
  return scene_raster(layout_scene_file(layout, cfg), cfg)


def procedural_rasters(layouts: list[MazeLayout], cfg: RasterConfig = _RASTER) -> PerWorldRaster:
  """The rasters of ``layouts`` (world i = layout i) embedded in one grid."""
  rs = [layout_raster(L, cfg) for L in layouts]
  res = rs[0].resolution
  x0 = min(r.origin[0] for r in rs)
  y0 = min(r.origin[1] for r in rs)
  x1 = max(r.extent[1] for r in rs)
  y1 = max(r.extent[3] for r in rs)
  w, h = int(round((x1 - x0) / res)), int(round((y1 - y0) / res))
  free = np.zeros((len(rs), h, w), dtype=bool)
  for i, r in enumerate(rs):
    c, row = int(round((r.origin[0] - x0) / res)), int(round((r.origin[1] - y0) / res))
    hh, ww = r.free.shape
    free[i, row : row + hh, c : c + ww] = r.free
  return PerWorldRaster(free=free, origin=(x0, y0), resolution=res, z=rs[0].z, names=[L.name for L in layouts], segments=rs[0].segments)


def scene_segments(scene: str, cfg: RasterConfig = _RASTER) -> np.ndarray:
  """Wall outline segments for figures: the scene's raster outlines, or for a procedural scene those of
  its first layout (world 0)."""
  from aslam.sim.layouts import LayoutPoolConfig, bank_from_scene, is_procedural

  if is_procedural(scene):
    return layout_raster(bank_from_scene(scene, LayoutPoolConfig()).layouts[0], cfg).segments
  return scene_raster(scene, cfg).segments


def procedural_starts(env, seed: int) -> np.ndarray:
  """Shows layout i % L in world i (next reset) and returns (N, 3) starts from each layout's own pool."""
  lay = env.sim.layouts
  n, nl = env.num_envs, lay.num_layouts
  ids = torch.arange(n, device=lay.torch_device) % nl
  lay.assign(ids)
  pools = lay.bank.spawn
  rng = np.random.default_rng(seed)
  return np.stack([pools[i % nl][rng.integers(pools.shape[1])] for i in range(n)]).astype(np.float64)
