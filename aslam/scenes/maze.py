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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["MazeLayout", "RoughWalls", "layout_to_dict", "load_layouts", "layout_to_mjcf", "write_scenes"]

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


def _num_list(obj, n: int, what: str) -> tuple[float, ...]:
  if not isinstance(obj, (list, tuple)) or len(obj) != n:
    raise LayoutError(f"{what}: expected a list of {n} numbers, got {obj!r}")
  try:
    vals = tuple(float(v) for v in obj)
  except (TypeError, ValueError) as e:
    raise LayoutError(f"{what}: expected numbers, got {obj!r}") from e
  if not all(math.isfinite(v) for v in vals):
    raise LayoutError(f"{what}: non-finite value in {obj!r}")
  return vals


def _num(obj, what: str) -> float:
  try:
    val = float(obj)
  except (TypeError, ValueError):
    raise LayoutError(f"{what}: expected a number, got {obj!r}") from None
  if not math.isfinite(val):
    raise LayoutError(f"{what}: non-finite value {obj!r}")
  return val


def _list_entry(scene: dict, key: str, name: str) -> list:
  val = scene.get(key, [])
  if not isinstance(val, list):
    raise LayoutError(f"{name}.{key}: expected a list, got {val!r}")
  return val


def load_layouts(path: str | Path) -> dict[str, MazeLayout]:
  """Reads every scene of a layout file. Raises LayoutError naming the bad entry."""
  path = Path(path)
  try:
    raw = json.loads(path.read_text())
  except FileNotFoundError:
    raise LayoutError(f"layout file not found: {path}") from None
  except json.JSONDecodeError as e:
    raise LayoutError(f"{path}: not valid JSON ({e})") from None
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
    layouts[name] = MazeLayout(name, arena, border, height, rects, tris, rough, spawn, circles)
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


# --- 2D geometry -------------------------------------------------------------------------


def _signed_area(poly: np.ndarray) -> float:
  x, y = poly[:, 0], poly[:, 1]
  return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _ccw(poly: np.ndarray) -> np.ndarray:
  return poly if _signed_area(poly) > 0 else poly[::-1].copy()


def _rect_poly(x: float, y: float, w: float, h: float) -> np.ndarray:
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


def _obstacle_polys(layout: MazeLayout) -> list[np.ndarray]:
  w, h = layout.arena
  b = layout.border
  border = [_rect_poly(0, 0, w, b), _rect_poly(0, h - b, w, b), _rect_poly(0, b, b, h - 2 * b), _rect_poly(w - b, b, b, h - 2 * b)]
  rects = [_rect_poly(*r) for r in layout.rects]
  tris = [_ccw(np.array(t, dtype=np.float64).reshape(3, 2)) for t in layout.tris]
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
  obstacles = _obstacle_polys(layout)
  arena = _rect_poly(0, 0, *layout.arena)
  # AABB pre-filter (exact: polygons whose AABBs are apart are apart, which the SAT test also finds)
  olo = np.array([o.min(0) for o in obstacles])
  ohi = np.array([o.max(0) for o in obstacles])
  bumps: list[np.ndarray] = []
  blo: list[np.ndarray] = []
  bhi: list[np.ndarray] = []

  def near(box: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    if len(lo) == 0:
      return np.zeros(0, dtype=int)
    a, b = box.min(0), box.max(0)
    return np.nonzero(np.all((lo < b) & (hi > a), axis=1))[0]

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
        if not inside or any(_overlap(box, obstacles[j]) for j in near(box, olo, ohi)):
          continue
        if not any(_overlap(box, bumps[j]) for j in near(box, np.array(blo).reshape(-1, 2), np.array(bhi).reshape(-1, 2))):
          bumps.append(box)
          blo.append(box.min(0))
          bhi.append(box.max(0))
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
    f'<mujoco model="{layout.name}">',
    f"  <!-- generated by tools/maze2mjcf.py from {source or 'a layout file'}; do not edit by hand -->",
    '  <compiler angle="radian"/>',
    '  <visual><global offwidth="1280" offheight="960"/></visual>',
    "  <asset>",
    '    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.80" rgb2="0.74 0.74 0.72" width="512" height="512"/>',
    '    <material name="floor" texture="grid" texrepeat="10 10" reflectance="0"/>',
  ]
  for i, t in enumerate(layout.tris):
    p = _ccw(np.array(t, dtype=np.float64).reshape(3, 2)) - [cx, cy]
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
    "border_south": _rect_poly(0, 0, w, b),
    "border_north": _rect_poly(0, h - b, w, b),
    "border_west": _rect_poly(0, b, b, h - 2 * b),
    "border_east": _rect_poly(w - b, b, b, h - 2 * b),
  }
  for name, poly in border.items():
    lines.append(_box_geom(name, poly, cx, cy, hz))
  for i, r in enumerate(layout.rects):
    lines.append(_box_geom(f"rect_{i}", _rect_poly(*r), cx, cy, hz))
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


def write_scenes(layout_file: str | Path, out_dir: str | Path, names: list[str] | None = None) -> list[Path]:
  """Writes ``<name>.xml`` for the chosen (default: all) scenes of a layout file.

  Each file is written to a temporary name and renamed, so a failure leaves no partial file.
  """
  layouts = load_layouts(layout_file)
  names = names or list(layouts)
  missing = [n for n in names if n not in layouts]
  if missing:
    raise LayoutError(f"{layout_file}: no scene named {missing}; it has {sorted(layouts)}")
  out_dir = Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  written = []
  for name in names:
    text = layout_to_mjcf(layouts[name], source=f"{Path(layout_file).name}:{name}")
    _check_compiles(text, name)
    target = out_dir / f"{name}.xml"
    tmp = target.with_suffix(".xml.tmp")
    tmp.write_text(text)
    tmp.replace(target)
    written.append(target)
  return written


def _check_compiles(text: str, name: str) -> None:
  import mujoco

  try:
    mujoco.MjModel.from_xml_string(text)
  except ValueError as e:
    raise LayoutError(f"scene {name}: generated MJCF does not compile: {e}") from None
