"""Procedural layouts: seeded, pure generation of mazes, building floors and open halls.

``generate_layout(seed, difficulty, cfg)`` returns a ``MazeLayout`` in the ``paper_mazes.json``
schema (docs/scenes.md), so ``aslam maze2mjcf`` turns it into an MJCF scene and any layout can be
reproduced from its seed and difficulty. The same (seed, difficulty, cfg) always gives the same
layout (NumPy's PCG64 from the seed; no global state).

Kinds (drawn from the seed among ``ProceduralConfig.kinds``):

- ``maze``: a perfect maze (depth-first spanning tree: dead ends) on a grid of corridors of one
  width, with a share of its inner walls removed to make loops; wall segments along one line are
  merged into one rectangle.
- ``rooms``: a building floor: the interior is split recursively (binary space partition) into
  rooms; every split wall has a door (a second one with the loop probability), and no later wall
  ends in a door. Rooms get a few scattered obstacles.
- ``hall``: an open hall with a few wall stubs from the border and scattered obstacles.

Scattered obstacles are axis-aligned boxes, round columns (``circles``) and triangles (one of
``TRI_PROTOTYPES``, rotated): each keeps ``gap`` (at least 0.8 m) from every wall and from every
other obstacle, measured between bounding circles, so free space stays connected.

Difficulty d in [0, 1] is the knob: the arena grows from ``min_size`` towards ``max_size``,
corridors narrow from ``corridor[1]`` to ``corridor[0]``, loops get rarer (more dead ends),
obstacles denser, doors narrower and rough walls likelier.

Seed sets (disjoint by construction, ``layout_seed``): training layouts use seeds in
``TRAIN_SEEDS`` = [0, 10^9); the held-out test layouts are ``TEST_SEEDS`` = [10^9, 10^9 + 1000),
of which ``heldout_layouts(n)`` takes the first n (``procedural:test`` is the first 100), test layout i
at difficulty ``heldout_difficulty(i)`` (golden-ratio sequence: any prefix spreads over [0, 1)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aslam.scenes.maze import MazeLayout, RoughWalls

__all__ = [
  "ProceduralConfig",
  "TEST_SEEDS",
  "TRAIN_SEEDS",
  "TRI_PROTOTYPES",
  "generate_layout",
  "layout_seed",
  "LayoutSpec",
  "heldout_layouts",
  "heldout_specs",
  "train_specs",
  "layout_kind",
  "layouts_to_json",
  "heldout_difficulty",
  "train_layouts",
  "layout_counts",
]

MAX_ARENA = 200.0
"""Largest arena side (m) of a generated layout (the paper's scenes are about 10 m; default at most 30 m)."""
MAX_COUNT = 10_000
"""Most layouts one ``aslam procgen`` writes (about 10 kB of JSON each)."""

TRAIN_SEEDS = range(0, 1_000_000_000)
"""Seeds of training layouts."""
TEST_SEEDS = range(1_000_000_000, 1_000_001_000)
"""Seeds of held-out test layouts (never used in training: ``layout_seed`` maps a split's index into its own range)."""

TRI_PROTOTYPES: dict[str, tuple[tuple[float, float], ...]] = {
  "right": ((0.0, 0.0), (1.0, 0.0), (0.0, 0.6)),
  "equilateral": ((0.0, 0.0), (0.8, 0.0), (0.4, 0.4 * math.sqrt(3.0))),
  "wedge": ((0.0, 0.0), (1.4, 0.0), (0.7, 0.4)),
}
"""Triangle obstacle shapes (m): a layout's triangles are these, rotated and moved (the per-world
pool of aslam.sim.layouts holds one mesh per prototype)."""


@dataclass(frozen=True)
class ProceduralConfig:
  """What the layout generator may draw."""

  min_size: tuple[float, float] = (8.0, 8.0)
  """Smallest arena (width, height) in m, border included."""
  max_size: tuple[float, float] = (30.0, 20.0)
  """Largest arena (width, height) in m."""
  corridor: tuple[float, float] = (0.8, 2.5)
  """Corridor (maze) width range (m): wide at difficulty 0, narrow at 1."""
  wall_thickness: tuple[float, float] = (0.1, 0.26)
  """Inner wall thickness range (m)."""
  border: float = 0.2
  """Border wall thickness (m)."""
  wall_height: float = 0.5
  """Height of every wall (m); must exceed the lidar's 0.182 m."""
  kinds: tuple[str, ...] = ("maze", "rooms", "hall")
  """Layout kinds to draw from."""
  rough_probability: float = 0.4
  """Chance that a layout of difficulty 1 has rough walls (scaled by the difficulty)."""
  max_boxes: int = 200
  """Most boxes (border, walls and rough-wall bumps) in one layout: a larger draw loses its bumps,
  then shrinks. Bounds the per-world pool (and the lidar's work per beam)."""
  max_circles: int = 16
  """Most round columns in one layout."""
  max_tris: int = 6
  """Most triangles of each prototype in one layout."""

  def __post_init__(self) -> None:
    for name in ("min_size", "max_size", "corridor", "wall_thickness", "border", "wall_height", "rough_probability"):
      v = getattr(self, name)
      if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in (v if isinstance(v, tuple) else (v,))):
        raise ValueError(f"ProceduralConfig.{name} must be finite numbers, got {v}")
    if max(self.max_size) > MAX_ARENA:
      raise ValueError(
        f"ProceduralConfig.max_size must be at most {MAX_ARENA:g} m per side (the generator's work grows with the area), got {self.max_size}"
      )
    if self.corridor[1] > 50 or self.wall_thickness[1] > 5 or self.wall_height > 100:
      raise ValueError(
        f"ProceduralConfig: corridor <= 50 m, wall_thickness <= 5 m, wall_height <= 100 m, got {self.corridor}, {self.wall_thickness}, {self.wall_height}"
      )
    if self.max_boxes > 100_000 or self.max_circles > 10_000 or self.max_tris > 10_000:
      raise ValueError(
        f"ProceduralConfig: max_boxes <= 100000, max_circles and max_tris <= 10000, got {self.max_boxes}, {self.max_circles}, {self.max_tris}"
      )
    for name in ("corridor", "wall_thickness"):
      lo, hi = getattr(self, name)
      if not 0 < lo <= hi:
        raise ValueError(f"ProceduralConfig.{name} must be (lo, hi) with 0 < lo <= hi, got {(lo, hi)}")
    if self.min_size[1] > self.max_size[1] or self.min_size[0] > self.max_size[0]:
      raise ValueError(f"ProceduralConfig.min_size {self.min_size} exceeds max_size {self.max_size}")
    if min(self.min_size) < 4.0:
      raise ValueError(f"ProceduralConfig.min_size must be at least 4 m per side, got {self.min_size}")
    if self.corridor[0] < 0.6:
      raise ValueError(f"ProceduralConfig.corridor must be at least 0.6 m (the robot is 0.21 m wide), got {self.corridor}")
    if self.wall_height <= 0.2:
      raise ValueError(f"ProceduralConfig.wall_height must exceed the lidar height 0.182 m (use > 0.2), got {self.wall_height}")
    if not 0 < self.border < 1:
      raise ValueError(f"ProceduralConfig.border must be in (0, 1) m, got {self.border}")
    bad = [k for k in self.kinds if k not in _KINDS]
    if bad or not self.kinds:
      raise ValueError(f"ProceduralConfig.kinds must be a non-empty subset of {sorted(_KINDS)}, got {self.kinds}")
    if not 0 <= self.rough_probability <= 1:
      raise ValueError(f"ProceduralConfig.rough_probability must be in [0, 1], got {self.rough_probability}")
    if self.max_boxes < 16 or self.max_circles < 0 or self.max_tris < 0:
      raise ValueError(
        f"ProceduralConfig: need max_boxes >= 16, max_circles >= 0, max_tris >= 0, got {self.max_boxes}, {self.max_circles}, {self.max_tris}"
      )


def layout_seed(split: str, index: int) -> int:
  """The seed of layout ``index`` of a split ('train' or 'test'): train -> TRAIN_SEEDS[index],
  test -> TEST_SEEDS[index]; an index outside the split's range is refused, so the two sets never meet."""
  seeds = {"train": TRAIN_SEEDS, "test": TEST_SEEDS}.get(split)
  if seeds is None:
    raise ValueError(f"unknown layout split {split!r}: use 'train' or 'test'")
  if not 0 <= index < len(seeds):
    raise ValueError(f"{split} layout index must be in [0, {len(seeds)}), got {index}")
  return seeds[index]


def _lerp(a: float, b: float, t: float) -> float:
  return a + (b - a) * t


# --- obstacle helpers ------------------------------------------------------------------------


def _rect_point_dist(r: tuple[float, float, float, float], p: np.ndarray) -> float:
  x, y, w, h = r
  dx = max(x - p[0], 0.0, p[0] - (x + w))
  dy = max(y - p[1], 0.0, p[1] - (y + h))
  return math.hypot(dx, dy)


def _tri_vertices(proto: str, cx: float, cy: float, yaw: float) -> tuple[float, ...]:
  v = np.asarray(TRI_PROTOTYPES[proto], dtype=np.float64)
  v = v - v.mean(0)
  c, s = math.cos(yaw), math.sin(yaw)
  w = v @ np.array([[c, s], [-s, c]]) + [cx, cy]
  return tuple(round(float(a), 6) for a in w.ravel())


def _tri_radius(proto: str) -> float:
  v = np.asarray(TRI_PROTOTYPES[proto], dtype=np.float64)
  return float(np.linalg.norm(v - v.mean(0), axis=1).max())


def _scatter(
  rng: np.random.Generator,
  region: tuple[float, float, float, float],
  count: int,
  walls: list[tuple[float, float, float, float]],
  placed: list[tuple[np.ndarray, float]],
  gap: float,
  cfg: ProceduralConfig,
  out: dict,
) -> None:
  """Places up to ``count`` obstacles in ``region`` (x0, y0, x1, y1), each ``gap`` from walls and others."""
  x0, y0, x1, y1 = region
  for _ in range(count):
    for _try in range(30):
      kind = rng.choice(["box", "box", "column", "tri"])
      if kind == "box":
        w, h = rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.2)
        rad = 0.5 * math.hypot(w, h)
      elif kind == "column":
        if len(out["circles"]) >= cfg.max_circles:
          continue
        rad = rng.uniform(0.1, 0.3)
      else:
        proto = str(rng.choice(sorted(TRI_PROTOTYPES)))
        if sum(1 for p in out["tri_protos"] if p == proto) >= cfg.max_tris:
          continue
        rad = _tri_radius(proto)
      lo_x, hi_x, lo_y, hi_y = x0 + rad + gap, x1 - rad - gap, y0 + rad + gap, y1 - rad - gap
      if lo_x >= hi_x or lo_y >= hi_y:
        continue
      p = np.array([rng.uniform(lo_x, hi_x), rng.uniform(lo_y, hi_y)])
      if any(_rect_point_dist(r, p) < rad + gap for r in walls):
        continue
      if any(np.linalg.norm(p - q) < rad + rq + gap for q, rq in placed):
        continue
      placed.append((p, rad))
      if kind == "box":
        out["rects"].append((round(p[0] - w / 2, 6), round(p[1] - h / 2, 6), round(w, 6), round(h, 6)))
      elif kind == "column":
        out["circles"].append((round(float(p[0]), 6), round(float(p[1]), 6), round(rad, 6)))
      else:
        out["tris"].append(_tri_vertices(proto, p[0], p[1], rng.uniform(-math.pi, math.pi)))
        out["tri_protos"].append(proto)
      break


# --- kinds -----------------------------------------------------------------------------------


def _maze(rng: np.random.Generator, W: float, H: float, d: float, cfg: ProceduralConfig) -> tuple[float, float, dict]:
  b = cfg.border
  c = float(np.clip(_lerp(cfg.corridor[1], cfg.corridor[0], d) * rng.uniform(0.85, 1.15), *cfg.corridor))
  t = rng.uniform(*cfg.wall_thickness)
  p = c + t

  def cells(L: float, lo: float, hi: float) -> int:
    n = int(math.floor((L - 2 * b + t) / p))
    n_lo, n_hi = int(math.ceil((lo - 2 * b + t) / p)), int(math.floor((hi - 2 * b + t) / p))
    return max(2, min(max(n, n_lo), max(n_hi, 2)))

  nx, ny = cells(W, cfg.min_size[0], cfg.max_size[0]), cells(H, cfg.min_size[1], cfg.max_size[1])
  W, H = 2 * b + nx * c + (nx - 1) * t, 2 * b + ny * c + (ny - 1) * t
  # walls: v[i, j] between cells (i, j) and (i + 1, j); h[i, j] between (i, j) and (i, j + 1)
  v = np.ones((nx - 1, ny), dtype=bool)
  h = np.ones((nx, ny - 1), dtype=bool)
  seen = np.zeros((nx, ny), dtype=bool)
  start = (int(rng.integers(nx)), int(rng.integers(ny)))
  stack = [start]
  seen[start] = True
  while stack:
    i, j = stack[-1]
    nbrs = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)) if 0 <= i + di < nx and 0 <= j + dj < ny and not seen[i + di, j + dj]]
    if not nbrs:
      stack.pop()
      continue
    ni, nj = nbrs[int(rng.integers(len(nbrs)))]
    if ni != i:
      v[min(i, ni), j] = False
    else:
      h[i, min(j, nj)] = False
    seen[ni, nj] = True
    stack.append((ni, nj))
  loops = _lerp(0.3, 0.04, d)
  v &= rng.random(v.shape) >= loops
  h &= rng.random(h.shape) >= loops
  rects = []
  for i in range(nx - 1):  # vertical runs along line i
    j = 0
    while j < ny:
      if not v[i, j]:
        j += 1
        continue
      j0 = j
      while j + 1 < ny and v[i, j + 1]:
        j += 1
      y0 = b + j0 * p - (t if j0 > 0 else 0.0)
      y1 = b + j * p + c + (t if j < ny - 1 else 0.0)
      rects.append((b + i * p + c, y0, t, y1 - y0))
      j += 1
  for j in range(ny - 1):  # horizontal runs along line j
    i = 0
    while i < nx:
      if not h[i, j]:
        i += 1
        continue
      i0 = i
      while i + 1 < nx and h[i + 1, j]:
        i += 1
      x0 = b + i0 * p - (t if i0 > 0 else 0.0)
      x1 = b + i * p + c + (t if i < nx - 1 else 0.0)
      rects.append((x0, b + j * p + c, x1 - x0, t))
      i += 1
  return W, H, {"rects": [tuple(round(float(a), 6) for a in r) for r in rects], "tris": [], "circles": [], "tri_protos": []}


def _rooms(rng: np.random.Generator, W: float, H: float, d: float, cfg: ProceduralConfig) -> dict:
  b = cfg.border
  t = rng.uniform(*cfg.wall_thickness)
  min_room = _lerp(4.0, 2.2, d) * rng.uniform(0.9, 1.1)
  door = max(0.8, _lerp(1.5, 0.85, d) * rng.uniform(0.9, 1.1))
  loops = _lerp(0.5, 0.1, d)
  rects: list[tuple[float, float, float, float]] = []
  leaves = []
  # region: (x0, y0, x1, y1, doors) with doors a list of (axis, lo, hi): axis 0 = an x-interval on the
  # region's bottom or top side, axis 1 = a y-interval on its left or right side
  todo = [(b, b, W - b, H - b, [])]
  while todo:
    x0, y0, x1, y1, doors = todo.pop()
    w, hh = x1 - x0, y1 - y0
    axis = 0 if w >= hh else 1  # 0: a vertical wall at x = s
    span = w if axis == 0 else hh
    if span < 2 * min_room + t or rng.random() < 0.15 * (1 - d) and len(leaves) > 1:
      leaves.append((x0, y0, x1, y1))
      continue
    lo, hi = (x0, x1) if axis == 0 else (y0, y1)
    blocked = [(a0 - t / 2 - 0.3, a1 + t / 2 + 0.3) for ax, a0, a1 in doors if ax == axis]
    s = None
    for _ in range(20):
      cand = rng.uniform(lo + min_room, hi - min_room)
      if not any(a0 <= cand <= a1 for a0, a1 in blocked):
        s = cand
        break
    if s is None:
      leaves.append((x0, y0, x1, y1))
      continue
    wlo, whi = (y0, y1) if axis == 0 else (x0, x1)  # the wall runs along this interval
    n_doors = 2 if rng.random() < loops and whi - wlo > 3 * door + 1.0 else 1
    gaps = []
    for _ in range(n_doors):
      for _try in range(20):
        g0 = rng.uniform(wlo + t + 0.1, whi - t - 0.1 - door)
        if all(g0 + door + 0.3 < a or g0 > bb + 0.3 for a, bb in gaps):
          gaps.append((g0, g0 + door))
          break
    gaps.sort()
    cur = wlo
    for g0, g1 in [*gaps, (whi, whi)]:
      if g0 - cur > 1e-6:
        rects.append((s - t / 2, cur, t, g0 - cur) if axis == 0 else (cur, s - t / 2, g0 - cur, t))
      cur = g1
    new = [(1 - axis, g0, g1) for g0, g1 in gaps]  # door intervals along the new wall
    if axis == 0:
      keep_l = [dd for dd in doors if dd[0] == 1 or dd[2] <= s]
      keep_r = [dd for dd in doors if dd[0] == 1 or dd[1] >= s]
      todo.append((x0, y0, s - t / 2, y1, keep_l + new))
      todo.append((s + t / 2, y0, x1, y1, keep_r + new))
    else:
      keep_b = [dd for dd in doors if dd[0] == 0 or dd[2] <= s]
      keep_t = [dd for dd in doors if dd[0] == 0 or dd[1] >= s]
      todo.append((x0, y0, x1, s - t / 2, keep_b + new))
      todo.append((x0, s + t / 2, x1, y1, keep_t + new))
  out = {"rects": [tuple(round(float(a), 6) for a in r) for r in rects], "tris": [], "circles": [], "tri_protos": []}
  gap = _lerp(1.2, 0.8, d)
  walls = out["rects"] + _border_rects(W, H, b)
  placed: list[tuple[np.ndarray, float]] = []
  for x0, y0, x1, y1 in leaves:
    area = (x1 - x0) * (y1 - y0)
    n = int(rng.poisson(area * _lerp(0.01, 0.05, d)))
    _scatter(rng, (x0, y0, x1, y1), n, walls, placed, gap, cfg, out)
  return out


def _hall(rng: np.random.Generator, W: float, H: float, d: float, cfg: ProceduralConfig) -> dict:
  b = cfg.border
  t = rng.uniform(*cfg.wall_thickness)
  rects = []
  for _ in range(int(rng.integers(0, 4))):  # wall stubs from the border
    side = int(rng.integers(4))
    length = rng.uniform(1.0, 0.35 * (W if side < 2 else H))
    if side < 2:  # from the bottom / top, vertical
      x = rng.uniform(b + 1.5, W - b - 1.5 - t)
      rects.append((x, b if side == 0 else H - b - length, t, length))
    else:
      y = rng.uniform(b + 1.5, H - b - 1.5 - t)
      rects.append((b if side == 2 else W - b - length, y, length, t))
  out = {"rects": [tuple(round(float(a), 6) for a in r) for r in rects], "tris": [], "circles": [], "tri_protos": []}
  gap = _lerp(1.3, 0.8, d)
  n = int(rng.poisson((W - 2 * b) * (H - 2 * b) * _lerp(0.02, 0.07, d)))
  _scatter(rng, (b, b, W - b, H - b), n, out["rects"] + _border_rects(W, H, b), [], gap, cfg, out)
  return out


def _border_rects(W: float, H: float, b: float) -> list[tuple[float, float, float, float]]:
  return [(0.0, 0.0, W, b), (0.0, H - b, W, b), (0.0, b, b, H - 2 * b), (W - b, b, b, H - 2 * b)]


_KINDS = {"maze": _maze, "rooms": _rooms, "hall": _hall}


def layout_counts(layout: MazeLayout) -> dict[str, int]:
  """Primitive counts of a layout as the per-world pool holds it: boxes (border, rects, rough-wall
  bumps), circles, and triangles per prototype (keys ``tri:<name>``; a triangle of another shape is ``tri:other``)."""
  from aslam.scenes.maze import rough_bumps

  out = {"boxes": 4 + len(layout.rects) + len(rough_bumps(layout)), "circles": len(layout.circles)}
  for name in TRI_PROTOTYPES:
    out[f"tri:{name}"] = 0
  for t in layout.tris:
    name = match_prototype(t)
    out[f"tri:{name or 'other'}"] = out.get(f"tri:{name or 'other'}", 0) + 1
  return out


def match_prototype(tri, tol: float = 1e-3) -> str | None:
  """The prototype a triangle (x0, y0, x1, y1, x2, y2) is a rotated and moved copy of, else None."""
  p = np.asarray(tri, dtype=np.float64).reshape(3, 2)
  sides = sorted(np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1))
  for name, v in TRI_PROTOTYPES.items():
    q = np.asarray(v)
    ref = sorted(np.linalg.norm(q - np.roll(q, -1, axis=0), axis=1))
    if np.allclose(sides, ref, atol=tol):
      return name
  return None


def generate_layout(seed: int, difficulty: float = 0.5, cfg: ProceduralConfig = ProceduralConfig(), name: str | None = None) -> MazeLayout:
  """The layout of ``seed`` at ``difficulty`` in [0, 1] (see the module docstring); pure and deterministic."""
  if not 0.0 <= difficulty <= 1.0:
    raise ValueError(f"difficulty must be in [0, 1], got {difficulty}")
  seed = int(seed)
  if seed < 0:
    raise ValueError(f"layout seed must be >= 0, got {seed}")
  rng = np.random.default_rng([seed, 0x9E3779B9])
  d = float(difficulty)
  kind = str(cfg.kinds[int(rng.integers(len(cfg.kinds)))])  # first draw: layout_kind() repeats it
  u = float(np.clip(d + rng.normal(0.0, 0.12), 0.0, 1.0))
  W = _lerp(cfg.min_size[0], cfg.max_size[0], u * rng.uniform(0.8, 1.0))
  H = _lerp(cfg.min_size[1], cfg.max_size[1], u * rng.uniform(0.8, 1.0))
  rough = None
  if rng.random() < cfg.rough_probability * d:
    rough = RoughWalls(depth=0.1, length=0.1, probability=round(_lerp(0.15, 0.35, d), 4), seed=int(rng.integers(2**31)))
  base = rng.bit_generator.state
  for _attempt in range(12):
    rng.bit_generator.state = base
    if kind == "maze":
      W, H, out = _maze(rng, W, H, d, cfg)
    else:
      W, H = round(W, 3), round(H, 3)
      out = (_rooms if kind == "rooms" else _hall)(rng, W, H, d, cfg)
    layout = MazeLayout(
      name=name or f"procedural_{seed}",
      arena=(round(float(W), 6), round(float(H), 6)),
      border=cfg.border,
      wall_height=cfg.wall_height,
      rects=[tuple(r) for r in out["rects"]],
      tris=[tuple(t) for t in out["tris"]],
      rough=rough,
      circles=[tuple(c) for c in out["circles"]],
    )
    if layout_counts(layout)["boxes"] <= cfg.max_boxes:
      return layout
    if rough is not None:
      rough = None  # drop the bumps first
      continue
    W, H = max(cfg.min_size[0], 0.85 * W), max(cfg.min_size[1], 0.85 * H)
  raise ValueError(f"layout seed {seed} at difficulty {d}: more than max_boxes={cfg.max_boxes} boxes even at the smallest size; raise max_boxes")


def heldout_difficulty(index: int) -> float:
  """Difficulty of test layout ``index``: the golden-ratio sequence frac(index * 0.618...), so every
  prefix of the test set spreads over [0, 1) and a layout's difficulty never depends on how many are used."""
  return float((index * 0.6180339887498949) % 1.0)


def layout_kind(seed: int, cfg: ProceduralConfig = ProceduralConfig()) -> str:
  """The kind ('maze', 'rooms' or 'hall') ``generate_layout`` draws for ``seed`` (its first draw)."""
  rng = np.random.default_rng([int(seed), 0x9E3779B9])
  return str(cfg.kinds[int(rng.integers(len(cfg.kinds)))])


@dataclass(frozen=True)
class LayoutSpec:
  """What reproduces one layout: ``generate_layout(seed, difficulty, cfg, name)``."""

  name: str
  seed: int
  difficulty: float

  def build(self, cfg: ProceduralConfig = ProceduralConfig()) -> MazeLayout:
    return generate_layout(self.seed, self.difficulty, cfg, name=self.name)


def heldout_specs(count: int = 100, start: int = 0) -> list[LayoutSpec]:
  """Test layouts ``start`` .. ``start + count - 1``: TEST_SEEDS[i] at ``heldout_difficulty(i)``, named ``test_<i>``."""
  if not (count >= 1 and 0 <= start and start + count <= len(TEST_SEEDS)):
    raise ValueError(f"test layouts must lie in [0, {len(TEST_SEEDS)}), got start {start}, count {count}")
  return [LayoutSpec(f"test_{i:03d}", layout_seed("test", i), heldout_difficulty(i)) for i in range(start, start + count)]


def train_specs(count: int, start: int = 0, difficulty: tuple[float, float] = (0.0, 1.0)) -> list[LayoutSpec]:
  """``count`` training layouts TRAIN_SEEDS[start + j], difficulties spread evenly over ``difficulty``
  (j = 0 easiest), named ``train_<seed>``."""
  lo, hi = difficulty
  if not 0 <= lo <= hi <= 1:
    raise ValueError(f"difficulty range must satisfy 0 <= lo <= hi <= 1, got {difficulty}")
  if count < 1:
    raise ValueError(f"training layout count must be >= 1, got {count}")
  out = []
  for j in range(count):
    s = layout_seed("train", start + j)
    out.append(LayoutSpec(f"train_{s}", s, lo + (hi - lo) * (j / max(count - 1, 1))))
  return out


def heldout_layouts(count: int = 100, cfg: ProceduralConfig = ProceduralConfig(), start: int = 0) -> list[MazeLayout]:
  """The layouts of ``heldout_specs(count, start)``."""
  return [sp.build(cfg) for sp in heldout_specs(count, start)]


def train_layouts(
  count: int, start: int = 0, difficulty: tuple[float, float] = (0.0, 1.0), cfg: ProceduralConfig = ProceduralConfig()
) -> list[MazeLayout]:
  """The layouts of ``train_specs(count, start, difficulty)``."""
  return [sp.build(cfg) for sp in train_specs(count, start, difficulty)]


def layouts_to_json(specs: list[LayoutSpec], cfg: ProceduralConfig = ProceduralConfig(), meta: dict | None = None) -> dict:
  """A layout file (the paper_mazes.json schema, one scene per layout with its own arena) for
  ``aslam maze2mjcf``; each scene also records its seed, difficulty and kind when known."""
  import dataclasses

  from aslam.scenes.maze import layout_to_dict

  out: dict = {
    "units": "meters; rectangles [x_min, y_min, width, height], triangles [x0, y0, x1, y1, x2, y2], circles [x, y, r]; arena corner at (0, 0)",
    "generator": {"module": "aslam.scenes.procedural", "config": dataclasses.asdict(cfg), **(meta or {})},
  }
  for sp in specs:
    out[sp.name] = layout_to_dict(sp.build(cfg), seed=sp.seed, difficulty=sp.difficulty, kind=layout_kind(sp.seed, cfg))
  return out
