"""Maze layouts (the JSON schema of ``paper_mazes.json``) to MJCF scenes.

Schema (all lengths in metres, layout frame: the arena's lower-left corner is (0, 0)):

- ``arena``: ``[width, height]``; ``border_thickness``; ``wall_height``.
- one object per scene (any key whose value holds ``rects``), with
  ``rects``: ``[[x_min, y_min, width, height], ...]``,
  ``tris``: ``[[x0, y0, x1, y1, x2, y2], ...]``,
  optional ``rough_walls``: ``{"bump_depth", "bump_length", "bump_probability", "seed"?}``,
  optional ``spawn_regions``: ``[[x_min, y_min, x_max, y_max], ...]`` (default: the whole
  interior inside the border),
  optional ``circles``: ``[[x_centre, y_centre, radius], ...]`` (round columns, as cylinders),
  optional ``arena``, ``border_thickness``, ``wall_height``: override the file's values for this
  scene (a file of procedural layouts holds arenas of different sizes).

The generated MJCF centres the arena on the world origin (the paper's spawn frame), so
layout point (x, y) lands at (x - width/2, y - height/2). Obstacles are static geoms of
class ``wall`` (group 0, contype 1, conaffinity 2: seen by the lidar and touched by the
robot), triangles become convex mesh prisms, spawn regions become box sites ``spawn_*``.

Rough walls: every obstacle edge (the border's inner edges included) is cut into
``bump_length`` segments from one end; each segment gets, with ``bump_probability``, a
box ``bump_length`` long protruding ``bump_depth`` into free space. A bump that would
overlap another obstacle or leave the arena is not placed, so shared edges stay flat.
The draw is seeded, so the same layout gives the same file.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from aslam.safety import xml_comment_text

__all__ = [
  "MazeLayout",
  "RoughWalls",
  "LayoutLimits",
  "LayoutWarning",
  "layout_to_dict",
  "load_layouts",
  "layout_to_mjcf",
  "write_scenes",
  "scene_file_name",
  "xml_comment_text",
]

_EPS = 1e-9


@dataclass(frozen=True)
class RoughWalls:
  depth: float = 0.1
  """How far a bump protrudes into free space (m)."""
  length: float = 0.1
  """Length of one edge segment and of one bump along the edge (m)."""
  probability: float = 0.35
  """Chance that a segment carries a bump."""
  seed: int = 0
  """Seed of the bump draw."""


@dataclass(frozen=True)
class MazeLayout:
  name: str
  arena: tuple[float, float]
  border: float
  wall_height: float
  rects: list[tuple[float, float, float, float]] = field(default_factory=list)
  tris: list[tuple[float, float, float, float, float, float]] = field(default_factory=list)
  rough: RoughWalls | None = None
  spawn_regions: list[tuple[float, float, float, float]] | None = None
  circles: list[tuple[float, float, float]] = field(default_factory=list)
  """Round columns ``(x_centre, y_centre, radius)``, written as cylinders."""


class LayoutError(ValueError):
  """A layout file that does not follow the schema."""


class LayoutWarning(UserWarning):
  """A layout that converts but is probably not what was meant (e.g. overlapping obstacles)."""


@dataclass(frozen=True)
class LayoutLimits:
  """Size limits of ``maze2mjcf`` (a layout file is untrusted input: these bound the work)."""

  max_arena: float = 1000.0
  """Largest arena width or height (m)."""
  max_obstacles: int = 100_000
  """Most rects + tris + circles of one scene."""
  max_geoms: int = 200_000
  """Most geoms of one generated scene: obstacles, border and the rough walls' bumps (counted
  before they are drawn, as edge segments x bump_probability)."""


_LIMITS = LayoutLimits()


def scene_file_name(name: str) -> str:
  """The file stem of a layout's scene: its name with every character outside [A-Za-z0-9_.-]
  replaced by '_' and leading dots removed, so a name never leaves the output folder."""
  stem = re.sub(r"[^A-Za-z0-9_.-]", "_", name).lstrip(".")
  return stem[:128] or "scene"


def _is_number(v) -> bool:
  """A JSON number: int or float, not a bool (``true``) and not a string (``"1"``), as the schema says."""
  return isinstance(v, (int, float)) and not isinstance(v, bool)


def _num_list(obj, n: int, what: str) -> tuple[float, ...]:
  if not isinstance(obj, (list, tuple)) or len(obj) != n:
    raise LayoutError(f"{what}: expected a list of {n} numbers, got {obj!r}")
  if not all(_is_number(v) for v in obj):
    raise LayoutError(f"{what}: expected numbers (not strings or true/false), got {obj!r}")
  vals = tuple(float(v) for v in obj)
  if not all(math.isfinite(v) for v in vals):
    raise LayoutError(f"{what}: non-finite value in {obj!r}")
  return vals


def _num(obj, what: str) -> float:
  if not _is_number(obj):
    raise LayoutError(f"{what}: expected a number (not a string or true/false), got {obj!r}")
  val = float(obj)
  if not math.isfinite(val):
    raise LayoutError(f"{what}: non-finite value {obj!r}")
  return val


def _list_entry(scene: dict, key: str, name: str) -> list:
  val = scene.get(key, [])
  if not isinstance(val, list):
    raise LayoutError(f"{name}.{key}: expected a list, got {val!r}")
  return val


def load_layouts(path: str | Path, limits: LayoutLimits = _LIMITS, limits_flag: str | None = "--limits") -> dict[str, MazeLayout]:
  """Reads every scene of a layout file. Raises LayoutError naming the bad entry.

  Obstacles must lie inside the arena, spawn regions inside its border with positive area, and
  the scene within ``limits``; obstacles that overlap each other only warn (LayoutWarning), except
  in files written by ``aslam procgen`` (a top-level ``generator`` entry), whose wall pieces
  overlap at their joints by construction. ``limits_flag``: the command's option prefix that
  raises the limits (``maze2mjcf``: '--limits'); None where the command has none.
  """

  def raise_hint(name: str) -> str:
    if limits_flag is None:
      return f"{name}, a fixed limit of this command; aslam maze2mjcf --limits.{name.replace('_', '-')} converts larger layouts"
    return f"{name}; raise it with {limits_flag}.{name.replace('_', '-')}"

  path = Path(path)
  try:
    raw = json.loads(path.read_text())
  except FileNotFoundError:
    raise LayoutError(f"layout file not found: {path}") from None
  except json.JSONDecodeError as e:
    raise LayoutError(f"{path}: not valid JSON ({e})") from None
  except RecursionError:
    raise LayoutError(f"{path}: not a layout file (nested too deeply)") from None
  if not isinstance(raw, dict):
    raise LayoutError(f"{path}: top level must be an object")
  arena0, border0, height0 = raw.get("arena"), raw.get("border_thickness"), raw.get("wall_height")
  if arena0 is not None:
    arena0 = _num_list(arena0, 2, f"{path}: arena")
  if border0 is not None:
    border0 = _num(border0, f"{path}: border_thickness")
  if height0 is not None:
    height0 = _num(height0, f"{path}: wall_height")
  if arena0 is not None and border0 is not None and height0 is not None and (min(arena0) <= 2 * border0 or border0 < 0 or height0 <= 0):
    raise LayoutError(f"{path}: arena {arena0}, border {border0}, wall height {height0} make no room")
  layouts = {}
  for name, scene in raw.items():
    if not (isinstance(scene, dict) and "rects" in scene):
      continue
    where = f"{path}: {name}" if any(k in scene for k in ("arena", "border_thickness", "wall_height")) else f"{path}:"
    for key in ("arena", "border_thickness", "wall_height"):
      if key not in scene and key not in raw:
        raise LayoutError(f"{path}: missing '{key}' (at the top level or in scene {name})")
    arena = _num_list(scene.get("arena", arena0), 2, f"{where} arena")
    border = _num(scene.get("border_thickness", border0), f"{where} border_thickness")
    height = _num(scene.get("wall_height", height0), f"{where} wall_height")
    if min(arena) <= 2 * border or border < 0 or height <= 0:
      raise LayoutError(f"{where} arena {list(arena)}, border {border}, wall height {height} make no room")
    if max(arena) > limits.max_arena:
      raise LayoutError(f"{where} arena {list(arena)} is larger than {limits.max_arena:g} m ({raise_hint('max_arena')})")
    n_obs = sum(len(_list_entry(scene, k, name)) for k in ("rects", "tris", "circles"))
    if n_obs > limits.max_obstacles:
      raise LayoutError(f"{name}: {n_obs} obstacles, more than {limits.max_obstacles} ({raise_hint('max_obstacles')})")
    rects = [_num_list(r, 4, f"{name}.rects[{i}]") for i, r in enumerate(_list_entry(scene, "rects", name))]
    for i, r in enumerate(rects):
      if r[2] <= 0 or r[3] <= 0:
        raise LayoutError(f"{name}.rects[{i}]: width and height must be positive, got {r}")
    tris = [_num_list(t, 6, f"{name}.tris[{i}]") for i, t in enumerate(_list_entry(scene, "tris", name))]
    for i, t in enumerate(tris):
      if abs(_signed_area(np.array(t).reshape(3, 2))) < 1e-6:
        raise LayoutError(f"{name}.tris[{i}]: degenerate triangle {t}")
    rough = None
    if scene.get("rough_walls"):
      rw = scene["rough_walls"]
      if not isinstance(rw, dict):
        raise LayoutError(f"{name}.rough_walls: expected an object, got {rw!r}")
      rough = RoughWalls(
        depth=_num(rw.get("bump_depth", 0.1), f"{name}.rough_walls.bump_depth"),
        length=_num(rw.get("bump_length", 0.1), f"{name}.rough_walls.bump_length"),
        probability=_num(rw.get("bump_probability", 0.35), f"{name}.rough_walls.bump_probability"),
        seed=int(_num(rw.get("seed", 0), f"{name}.rough_walls.seed")),
      )
      if rough.depth <= 0 or rough.length <= 0 or not 0 <= rough.probability <= 1:
        raise LayoutError(f"{name}.rough_walls: bad values {rw}")
    spawn = None
    if "spawn_regions" in scene:
      spawn = [_num_list(s, 4, f"{name}.spawn_regions[{i}]") for i, s in enumerate(_list_entry(scene, "spawn_regions", name))]
    circles = [_num_list(c, 3, f"{name}.circles[{i}]") for i, c in enumerate(_list_entry(scene, "circles", name))]
    for i, c in enumerate(circles):
      if c[2] <= 0:
        raise LayoutError(f"{name}.circles[{i}]: radius must be positive, got {c}")
    layout = MazeLayout(name, arena, border, height, rects, tris, rough, spawn, circles)
    _check_geometry(layout, warn_overlaps="generator" not in raw)
    _check_size(layout, limits)
    layouts[name] = layout
  if not layouts:
    raise LayoutError(f"{path}: no scene (an object with 'rects') found")
  return layouts


def layout_to_dict(layout: MazeLayout, **extra) -> dict:
  """One scene object of the schema, with its own ``arena``, ``border_thickness`` and ``wall_height``
  (``load_layouts`` reads it back to an equal MazeLayout); ``extra`` keys are added (e.g. a seed)."""
  d: dict = {
    **extra,
    "arena": [float(v) for v in layout.arena],
    "border_thickness": float(layout.border),
    "wall_height": float(layout.wall_height),
    "rects": [[float(v) for v in r] for r in layout.rects],
    "tris": [[float(v) for v in t] for t in layout.tris],
  }
  if layout.circles:
    d["circles"] = [[float(v) for v in c] for c in layout.circles]
  if layout.rough is not None:
    rw = layout.rough
    d["rough_walls"] = {"bump_depth": rw.depth, "bump_length": rw.length, "bump_probability": rw.probability, "seed": rw.seed}
  if layout.spawn_regions is not None:
    d["spawn_regions"] = [[float(v) for v in r] for r in layout.spawn_regions]
  return d


def _check_geometry(layout: MazeLayout, warn_overlaps: bool = True) -> None:
  """Obstacles inside the arena, spawn regions inside its border with positive area (LayoutError);
  obstacles that overlap each other warn."""
  w, h = layout.arena
  b, name = layout.border, layout.name
  tol = 1e-9
  circles = [np.array([[x - r, y - r], [x + r, y + r]]) for x, y, r in layout.circles]
  for kind, items in (
    ("rects", [rect_poly(*r) for r in layout.rects]),
    ("tris", [np.array(t).reshape(3, 2) for t in layout.tris]),
    ("circles", circles),
  ):
    for i, poly in enumerate(items):
      if poly.min() < -tol or poly[:, 0].max() > w + tol or poly[:, 1].max() > h + tol:
        raise LayoutError(f"{name}.{kind}[{i}]: reaches outside the arena [0, {w:g}] x [0, {h:g}] (layout frame: lower-left corner at 0, 0)")
  if layout.spawn_regions is not None and not layout.spawn_regions:
    raise LayoutError(f"{name}.spawn_regions: empty list (omit the key to spawn anywhere inside the border)")
  for i, (x0, y0, x1, y1) in enumerate(layout.spawn_regions or []):
    if not (x1 > x0 and y1 > y0):
      raise LayoutError(f"{name}.spawn_regions[{i}]: [x_min, y_min, x_max, y_max] needs x_max > x_min and y_max > y_min, got {[x0, y0, x1, y1]}")
    if x0 < b - tol or y0 < b - tol or x1 > w - b + tol or y1 > h - b + tol:
      raise LayoutError(
        f"{name}.spawn_regions[{i}]: {[x0, y0, x1, y1]} is not inside the arena's interior [{b:g}, {w - b:g}] x [{b:g}, {h - b:g}] "
        "(layout frame: lower-left corner at 0, 0)"
      )
  if not warn_overlaps:
    return
  polys = obstacle_polys(layout)[4:]
  labels = [f"rects[{i}]" for i in range(len(layout.rects))] + [f"tris[{i}]" for i in range(len(layout.tris))]
  labels += [f"circles[{i}]" for i in range(len(layout.circles))]
  grid = _PolyGrid(max(w, h) / 64)
  pairs = []
  for i, poly in enumerate(polys):
    pairs += [(j, i) for j in grid.overlapping(poly)]
    grid.add(poly)
  if pairs:
    shown = ", ".join(f"{labels[a]} and {labels[c]}" for a, c in pairs[:5]) + (f" (and {len(pairs) - 5} more)" if len(pairs) > 5 else "")
    warnings.warn(f"{name}: overlapping obstacles: {shown}", LayoutWarning, stacklevel=3)


def _check_size(layout: MazeLayout, limits: LayoutLimits) -> None:
  """The scene's geom count (obstacles, border, and the rough walls' expected bumps) is within ``limits.max_geoms``."""
  n = 4 + len(layout.rects) + len(layout.tris) + len(layout.circles)
  if layout.rough is not None:
    segments = 0
    polys = obstacle_polys(layout)
    for poly in polys[: len(polys) - len(layout.circles)]:
      edges = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)
      segments += int(np.floor(edges / layout.rough.length + 1e-6).sum())
    n += int(math.ceil(segments * layout.rough.probability))
  if n > limits.max_geoms:
    raise LayoutError(
      f"{layout.name}: would have about {n:,} geoms (rough walls: one bump per bump_length of wall with bump_probability), "
      f"more than {limits.max_geoms:,} (max_geoms): use a larger bump_length or raise the limit (aslam maze2mjcf --limits.max-geoms)"
    )


# --- 2D geometry -------------------------------------------------------------------------


class _PolyGrid:
  """A spatial hash of convex polygons: ``overlapping`` tests a polygon only against those whose
  bounding boxes share a grid cell with it (linear scans made the bump test quadratic)."""

  def __init__(self, cell: float):
    self.cell = float(cell)
    self.cells: dict[tuple[int, int], list[int]] = defaultdict(list)
    self.polys: list[np.ndarray] = []
    self.lo: list[np.ndarray] = []
    self.hi: list[np.ndarray] = []

  def _keys(self, lo: np.ndarray, hi: np.ndarray):
    i0, j0 = np.floor(lo / self.cell).astype(int)
    i1, j1 = np.floor(hi / self.cell).astype(int)
    return ((i, j) for i in range(i0, i1 + 1) for j in range(j0, j1 + 1))

  def add(self, poly: np.ndarray) -> None:
    k = len(self.polys)
    lo, hi = poly.min(0), poly.max(0)
    self.polys.append(poly)
    self.lo.append(lo)
    self.hi.append(hi)
    for key in self._keys(lo, hi):
      self.cells[key].append(k)

  def overlapping(self, poly: np.ndarray, first_only: bool = False) -> list[int]:
    """Indices of the stored polygons sharing positive area with ``poly`` (sorted; with
    ``first_only`` at most one)."""
    lo, hi = poly.min(0), poly.max(0)
    seen: set[int] = set()
    out = []
    for key in self._keys(lo, hi):
      for k in self.cells.get(key, ()):
        if k in seen:
          continue
        seen.add(k)
        if np.any(self.lo[k] >= hi) or np.any(self.hi[k] <= lo):
          continue
        if _overlap(poly, self.polys[k]):
          out.append(k)
          if first_only:
            return out
    return sorted(out)


def _signed_area(poly: np.ndarray) -> float:
  x, y = poly[:, 0], poly[:, 1]
  return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def ccw(poly: np.ndarray) -> np.ndarray:
  return poly if _signed_area(poly) > 0 else poly[::-1].copy()


def rect_poly(x: float, y: float, w: float, h: float) -> np.ndarray:
  return np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], dtype=np.float64)


def _overlap(a: np.ndarray, b: np.ndarray, tol: float = 1e-7) -> bool:
  """True when two convex polygons share positive area (separating axis theorem)."""
  for poly in (a, b):
    edges = np.roll(poly, -1, axis=0) - poly
    for ex, ey in edges:
      n = np.array([-ey, ex])
      pa, pb = a @ n, b @ n
      if pa.max() <= pb.min() + tol * np.linalg.norm(n) or pb.max() <= pa.min() + tol * np.linalg.norm(n):
        return False
  return True


def obstacle_polys(layout: MazeLayout) -> list[np.ndarray]:
  w, h = layout.arena
  b = layout.border
  border = [rect_poly(0, 0, w, b), rect_poly(0, h - b, w, b), rect_poly(0, b, b, h - 2 * b), rect_poly(w - b, b, b, h - 2 * b)]
  rects = [rect_poly(*r) for r in layout.rects]
  tris = [ccw(np.array(t, dtype=np.float64).reshape(3, 2)) for t in layout.tris]
  return border + rects + tris + [_circle_poly(*c) for c in layout.circles]


def _circle_poly(x: float, y: float, r: float, n: int = 16) -> np.ndarray:
  """A CCW n-gon circumscribing the circle (contains it), for overlap tests."""
  a = (np.arange(n) + 0.5) * 2 * np.pi / n
  rr = r / math.cos(math.pi / n)
  return np.stack([x + rr * np.cos(a), y + rr * np.sin(a)], axis=1)


def rough_bumps(layout: MazeLayout) -> list[np.ndarray]:
  """The bump boxes (as 4x2 CCW polygons in the layout frame) of a rough-walled layout."""
  if layout.rough is None:
    return []
  rw = layout.rough
  rng = np.random.default_rng(rw.seed)
  obstacles = obstacle_polys(layout)
  arena = rect_poly(0, 0, *layout.arena)
  # spatial hashes (exact: only polygons whose AABBs are apart are skipped, and those the SAT test
  # also finds apart): obstacles can be large (coarse cells), bumps are small (cells of a bump's size)
  obstacle_grid = _PolyGrid(max(max(layout.arena) / 128, rw.length + rw.depth))
  for o in obstacles:
    obstacle_grid.add(o)
  bump_grid = _PolyGrid(rw.length + rw.depth)
  bumps: list[np.ndarray] = []

  for poly in obstacles[: len(obstacles) - len(layout.circles)]:
    for i in range(len(poly)):
      a, b = poly[i], poly[(i + 1) % len(poly)]
      edge = b - a
      length = float(np.linalg.norm(edge))
      t = edge / length
      n = np.array([t[1], -t[0]])  # outward for a CCW polygon
      for k in range(int(math.floor(length / rw.length + 1e-6))):
        if rng.random() >= rw.probability:
          continue
        p0 = a + t * (k * rw.length)
        p1 = p0 + t * rw.length
        box = np.array([p0, p1, p1 + n * rw.depth, p0 + n * rw.depth])
        inside = np.all(box >= arena.min(0) - 1e-9) and np.all(box <= arena.max(0) + 1e-9)
        if inside and not obstacle_grid.overlapping(box, first_only=True) and not bump_grid.overlapping(box, first_only=True):
          bumps.append(box)
          bump_grid.add(box)
  return bumps


# --- MJCF --------------------------------------------------------------------------------


def _fmt(*v: float) -> str:
  return " ".join(f"{x:.6g}" for x in v)


def _box_geom(name: str, poly: np.ndarray, cx: float, cy: float, hz: float) -> str:
  """A box geom for a rectangle polygon (axis-aligned or rotated)."""
  c = poly.mean(0)
  e0 = poly[1] - poly[0]
  e1 = poly[3] - poly[0]
  yaw = math.atan2(e0[1], e0[0])
  hx, hy = np.linalg.norm(e0) / 2, np.linalg.norm(e1) / 2
  rot = "" if abs(yaw) < 1e-12 else f' euler="0 0 {yaw:.9g}"'
  return f'    <geom name="{name}" class="wall" pos="{_fmt(c[0] - cx, c[1] - cy, hz)}" size="{_fmt(hx, hy, hz)}"{rot}/>'


def layout_to_mjcf(layout: MazeLayout, source: str = "") -> str:
  """The MJCF text of one layout (see the module docstring for the conventions)."""
  w, h = layout.arena
  cx, cy = w / 2, h / 2
  hz = layout.wall_height / 2
  b = layout.border
  lines = [
    f"<mujoco model={quoteattr(layout.name)}>",
    f"  <!-- generated by tools/maze2mjcf.py from {xml_comment_text(source or 'a layout file')}; do not edit by hand -->",
    '  <compiler angle="radian"/>',
    '  <visual><global offwidth="1280" offheight="960"/></visual>',
    "  <asset>",
    '    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.80" rgb2="0.74 0.74 0.72" width="512" height="512"/>',
    '    <material name="floor" texture="grid" texrepeat="10 10" reflectance="0"/>',
  ]
  for i, t in enumerate(layout.tris):
    p = ccw(np.array(t, dtype=np.float64).reshape(3, 2)) - [cx, cy]
    verts = [(*q, 0.0) for q in p] + [(*q, layout.wall_height) for q in p]
    lines.append(f'    <mesh name="tri_{i}" vertex="{_fmt(*np.array(verts).ravel())}"/>')
  lines += [
    "  </asset>",
    "  <default>",
    '    <default class="wall"><geom type="box" contype="1" conaffinity="2" condim="1" group="0" rgba="0.55 0.57 0.62 1"/></default>',
    "  </default>",
    "  <worldbody>",
    '    <light pos="0 0 6" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8"/>',
    f'    <geom name="floor" type="plane" size="{_fmt(cx + 1, cy + 1, 0.1)}" material="floor" contype="0" conaffinity="0" group="2"/>',
  ]
  border = {
    "border_south": rect_poly(0, 0, w, b),
    "border_north": rect_poly(0, h - b, w, b),
    "border_west": rect_poly(0, b, b, h - 2 * b),
    "border_east": rect_poly(w - b, b, b, h - 2 * b),
  }
  for name, poly in border.items():
    lines.append(_box_geom(name, poly, cx, cy, hz))
  for i, r in enumerate(layout.rects):
    lines.append(_box_geom(f"rect_{i}", rect_poly(*r), cx, cy, hz))
  for i in range(len(layout.tris)):
    lines.append(f'    <geom name="tri_{i}" class="wall" type="mesh" mesh="tri_{i}"/>')
  for i, (x, y, r) in enumerate(layout.circles):
    lines.append(f'    <geom name="col_{i}" class="wall" type="cylinder" pos="{_fmt(x - cx, y - cy, hz)}" size="{_fmt(r, hz)}"/>')
  for i, poly in enumerate(rough_bumps(layout)):
    lines.append(_box_geom(f"bump_{i}", poly, cx, cy, hz))
  regions = layout.spawn_regions or [(b, b, w - b, h - b)]
  for i, (x0, y0, x1, y1) in enumerate(regions):
    lines.append(
      f'    <site name="spawn_{i}" type="box" pos="{_fmt((x0 + x1) / 2 - cx, (y0 + y1) / 2 - cy, 0.005)}" '
      f'size="{_fmt(abs(x1 - x0) / 2, abs(y1 - y0) / 2, 0.005)}" group="5" rgba="0.2 0.8 0.2 0.15"/>'
    )
  lines += ["  </worldbody>", "</mujoco>", ""]
  return "\n".join(lines)


def write_scenes(layout_file: str | Path, out_dir: str | Path, names: list[str] | None = None, limits: LayoutLimits = _LIMITS) -> list[Path]:
  """Writes ``<scene_file_name(name)>.xml`` in ``out_dir`` for the chosen (default: all) scenes of a layout file.

  A name never leads outside ``out_dir`` (``scene_file_name``); every scene is generated and
  compiled before the first file is written, and each file is written to a temporary name and
  renamed, so a failure leaves no partial file.
  """
  from aslam.safety import atomic_write_text, check_writable, clean_stale_tmp

  out_dir = check_writable(out_dir, "--out-dir")
  layouts = load_layouts(layout_file, limits)
  names = names or list(layouts)
  missing = [n for n in names if n not in layouts]
  if missing:
    raise LayoutError(f"{layout_file}: no scene named {missing}; it has {sorted(layouts)}")
  files: dict[str, str] = {}
  for name in names:
    stem = scene_file_name(name)
    if stem in files:
      raise LayoutError(f"{layout_file}: scenes {files[stem]!r} and {name!r} would both be written to {stem}.xml")
    files[stem] = name
  texts = {}
  for stem, name in files.items():
    texts[stem] = layout_to_mjcf(layouts[name], source=f"{Path(layout_file).name}:{name}")
    _check_compiles(texts[stem], name)
  out_dir.mkdir(parents=True, exist_ok=True)
  clean_stale_tmp(out_dir)
  written = []
  for stem, text in texts.items():
    target = out_dir / f"{stem}.xml"
    atomic_write_text(target, text)
    written.append(target)
  return written


def _check_compiles(text: str, name: str) -> None:
  import mujoco

  try:
    mujoco.MjModel.from_xml_string(text)
  except ValueError as e:
    raise LayoutError(f"scene {name}: generated MJCF does not compile: {e}") from None
