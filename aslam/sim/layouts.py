"""A different layout in every world of ONE MJWarp model: a pool of wall geoms posed per world.

The scene ``procedural`` (or ``procedural:test``, docs/generalization.md) is a floor plus a pool of
static geoms of the world body: ``Kb`` boxes, ``Kc`` cylinders and, per triangle prototype of
``aslam.scenes.procedural.TRI_PROTOTYPES``, a few triangular mesh prisms. A **bank** of L layouts
(``LayoutBank``, built once on the host from seeded procedural layouts) holds, per layout and pool
slot, the slot's pose and size (or "unused") and a pool of collision-free spawn poses.

Each world shows one bank layout. A reset of world w copies its next layout into the world's slots
on the device (``WorldLayouts.apply``, one kernel inside the sim's reset graph):

- physics: ``Data.geom_xpos`` / ``geom_xmat`` of the slot geoms (MJWarp computes static geoms' poses
  only once, in ``make_data``, and never again), and the per-world ``Model.geom_size``,
  ``geom_aabb``, ``geom_rbound`` (``put_model(batch_sizes=...)`` gives them a leading nworld
  dimension, read as ``[worldid % shape[0]]`` by MJWarp's kernels); unused slots are parked 10 km
  away and 100 m below the floor, where the broadphase drops them;
- lidar: the world's primitive records (``WorldLayouts.lidar_scene``: aslam.lidar's analytic 2D ray
  cast against the world's used boxes, circles and triangles, no BVH), which are the same numbers
  the physics got.

Which layout comes next is drawn on the device (``draw``: uniform over a window of the bank, the
curriculum, or ``cycle``), and spawn poses come from that layout's own pool, so automatic resets
need no host synchronization.

Frame: a layout's point (x, y) is at (x - width/2, y - height/2), as ``layout_to_mjcf`` writes it.
Spawn poses keep ``clearance`` (2D) between the lidar centre and every obstacle, at least the
robot's footprint radius around the lidar plus ``margin``.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import mujoco
import numpy as np
import torch
import warp as wp

from aslam.lidar.lidar import WorldPrimitiveGrid, WorldPrimitives
from aslam.lidar.primitives import PRIM_BOX, PRIM_CIRCLE, PRIM_TRIANGLE, vec6f
from aslam.scenes.maze import MazeLayout, rect_poly, rough_bumps
from aslam.scenes.procedural import TRI_PROTOTYPES, ProceduralConfig, heldout_specs, match_prototype, train_specs
from aslam.scenes.registry import RobotIndex, compose_scene
from aslam.sim.layout_jobs import build_job, obstacles_2d, parallel_map, spawn_job

__all__ = [
  "LayoutPoolConfig",
  "LayoutBank",
  "WorldLayouts",
  "is_procedural",
  "parse_procedural",
  "build_bank",
  "footprint_radius",
  "spawn_pools",
  "bank_from_scene",
]

PROTOS = tuple(sorted(TRI_PROTOTYPES))
"""Triangle prototypes in slot-group order."""
KIND_BOX, KIND_CYL, KIND_TRI0 = PRIM_BOX, PRIM_CIRCLE, PRIM_TRIANGLE
"""Slot kinds: the lidar's primitive kinds (aslam.lidar.primitives); triangle prototype p is kind KIND_TRI0 + p."""
PARK = 1.0e4
"""Unused slots sit at (PARK + 2 k, PARK, -100) m."""


@dataclass(frozen=True)
class LayoutPoolConfig:
  """The bank of layouts of a ``procedural`` scene (SimConfig.layouts)."""

  count: int = 256
  """Layouts in the bank (training split; the test split has its own count, default 100)."""
  start: int = 0
  """Index of the first layout in its split (aslam.scenes.procedural.layout_seed)."""
  difficulty: tuple[float, float] = (0.0, 1.0)
  """Difficulty range of the training bank, spread evenly and sorted easy to hard."""
  generator: ProceduralConfig = field(default_factory=ProceduralConfig)
  """Layout generator settings."""
  spawn_per_layout: int = 128
  """Collision-free spawn poses kept per layout."""
  clearance: float = 0.35
  """Smallest 2D distance (m) between the lidar centre and any obstacle at spawn (at least the footprint radius plus margin)."""
  file: str | None = None
  """A layout file (the paper_mazes.json schema, e.g. from ``aslam procgen``) whose scenes make the
  bank instead of generated ones, in file order; a scene's ``difficulty`` key (default 0) orders
  the curriculum. Triangles must be copies of TRI_PROTOTYPES."""
  lidar_grid: float = 0.0
  """Cell size (m) of a per-layout uniform grid of primitive lists that the pool lidar walks along each
  beam (testing only the primitives of the cells it crosses, stopping at the first cell that holds a
  hit); 0: test every used primitive of the world (the default). Same readings either way (tested)."""
  workers: int = 0
  """Processes that generate the bank's layouts and spawn pools (results do not depend on it); 0: one per
  CPU core up to 16 for banks of 64 layouts or more, else 1."""
  redraw: Literal["random", "cycle"] = "random"
  """How a reset picks the world's next layout: 'random' (uniform over the curriculum window of the
  bank) or 'cycle' (world i starts with layout i mod L and steps by N)."""


def is_procedural(scene: str) -> bool:
  return str(scene).split(":")[0] == "procedural"


def parse_procedural(scene: str, cfg: LayoutPoolConfig) -> tuple[str, int, int]:
  """'procedural[:train|:test[:COUNT]]' -> (split, count, start)."""
  parts = str(scene).split(":")
  if parts[0] != "procedural" or len(parts) > 3:
    raise ValueError(f"procedural scene must be 'procedural', 'procedural:train[:N]' or 'procedural:test[:N]', got {scene!r}")
  split = parts[1] if len(parts) > 1 else "train"
  if split not in ("train", "test"):
    raise ValueError(f"procedural scene split must be 'train' or 'test', got {split!r} in {scene!r}")
  default = cfg.count if split == "train" else 100
  try:
    count = int(parts[2]) if len(parts) > 2 else default
  except ValueError:
    raise ValueError(f"procedural scene layout count must be an integer, got {parts[2]!r} in {scene!r}") from None
  if count < 1:
    raise ValueError(f"procedural scene needs at least 1 layout, got {count} in {scene!r}")
  return split, count, (cfg.start if split == "train" else 0)


# --- host: the bank --------------------------------------------------------------------------


def footprint_radius(mjm: mujoco.MjModel, robot: RobotIndex) -> float:
  """Largest 2D distance from the lidar centre to a point of the robot's collision geoms."""
  lx, ly = robot.lidar_pos[:2]
  r = 0.0
  for g in robot.collision_geoms:
    px, py = mjm.geom_pos[g, :2]
    s = mjm.geom_size[g]
    t = int(mjm.geom_type[g])
    half = (
      math.hypot(s[0], s[1]) if t == mujoco.mjtGeom.mjGEOM_BOX else float(s[0]) if t == mujoco.mjtGeom.mjGEOM_CYLINDER else float(mjm.geom_rbound[g])
    )
    r = max(r, math.hypot(px - lx, py - ly) + half)
  return r


def _box_record(poly: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, ...]]:
  """(pose (cx, cy, yaw), record (cx, cy, cos, sin, hx, hy)) of a rectangle polygon (4x2)."""
  c = poly.mean(0)
  e0, e1 = poly[1] - poly[0], poly[3] - poly[0]
  yaw = math.atan2(e0[1], e0[0])
  hx, hy = np.linalg.norm(e0) / 2, np.linalg.norm(e1) / 2
  return (c[0], c[1], yaw), (c[0], c[1], math.cos(yaw), math.sin(yaw), hx, hy)


def _tri_pose(tri, proto: str) -> tuple[float, float, float]:
  """(cx, cy, yaw) with R(yaw) v_i + c = w_i for the centred prototype vertices v (some vertex order)."""
  w = np.asarray(tri, dtype=np.float64).reshape(3, 2)
  v = np.asarray(TRI_PROTOTYPES[proto], dtype=np.float64)
  v = v - v.mean(0)
  c = w.mean(0)
  for order in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    ww = w[list(order)] - c
    yaw = math.atan2(ww[0, 1], ww[0, 0]) - math.atan2(v[0, 1], v[0, 0])
    cs, sn = math.cos(yaw), math.sin(yaw)
    if np.allclose(v @ np.array([[cs, sn], [-sn, cs]]), ww, atol=1e-4):
      return float(c[0]), float(c[1]), yaw
  raise ValueError(f"triangle {tuple(tri)} is a mirror image of prototype {proto!r}: the pool holds only rotated copies")


def layout_boxes(bank: LayoutBank) -> list[np.ndarray]:
  """Per layout of ``bank``, the (G, 4) xy bounding boxes (x0, y0, x1, y1) of its obstacles in the world frame
  (what ``aslam.sim.contacts.budget`` counts: the slots move per world)."""
  out = []
  for L in bank.layouts:
    polys, circ = obstacles_2d(L, L.arena[0] / 2, L.arena[1] / 2)
    b = [np.concatenate([p.min(0), p.max(0)]) for p in polys]
    b += [np.array([x - r, y - r, x + r, y + r]) for x, y, r in circ]
    out.append(np.asarray(b, dtype=np.float64).reshape(-1, 4))
  return out


@dataclass
class LayoutBank:
  """Host arrays of L layouts in pool form (see the module docstring)."""

  names: list[str]
  layouts: list[MazeLayout]
  difficulty: np.ndarray
  """(L,) difficulty of each layout (the bank is sorted by it for the curriculum)."""
  group_kind: np.ndarray
  """(G,) slot kind per group: 0 box, 1 cylinder, 2 + p triangle prototype p."""
  group_start: np.ndarray
  """(G,) first slot of each group; group g holds slots [start, start + cap)."""
  group_cap: np.ndarray
  count: np.ndarray
  """(L, G) used slots per group (used slots come first in their group)."""
  pose: np.ndarray
  """(L, K, 3) slot pose (x, y, yaw) in the world frame."""
  rec: np.ndarray
  """(L, K, 6) lidar record: box (cx, cy, cos, sin, hx, hy), circle (cx, cy, r, ...), triangle (x0, y0, x1, y1, x2, y2)."""
  used: np.ndarray
  """(L, K) int32 1 for a used slot."""
  spawn: np.ndarray
  """(L, S, 3) collision-free spawn poses per layout."""
  wall_height: float
  half_extent: tuple[float, float]
  """Largest arena half-width and half-height over the bank (m): every layout lies inside +-these."""

  @property
  def num_slots(self) -> int:
    return int(self.group_cap.sum())


def build_bank(layouts: list[MazeLayout], difficulty: list[float], min_caps: dict | None = None) -> LayoutBank:
  """Pool form of ``layouts``: slot groups sized for the largest layout (``spawn`` is left empty:
  ``spawn_pools`` fills it once the robot is known)."""
  if not layouts:
    raise ValueError("a layout bank needs at least one layout")
  heights = {L.wall_height for L in layouts}
  if len(heights) != 1:
    raise ValueError(f"every layout of a bank needs the same wall height, got {sorted(heights)}")
  boxes, cyls, tris = [], [], []
  for L in layouts:
    ox, oy = L.arena[0] / 2, L.arena[1] / 2
    w, h, b = L.arena[0], L.arena[1], L.border
    polys = [rect_poly(0, 0, w, b), rect_poly(0, h - b, w, b), rect_poly(0, b, b, h - 2 * b), rect_poly(w - b, b, b, h - 2 * b)]
    polys += [rect_poly(*r) for r in L.rects] + rough_bumps(L)
    boxes.append([_box_record(p - [ox, oy]) for p in polys])
    cyls.append([((x - ox, y - oy, 0.0), (x - ox, y - oy, r, 0.0, 0.0, 0.0)) for x, y, r in L.circles])
    per = {p: [] for p in PROTOS}
    for t in L.tris:
      name = match_prototype(t)
      if name is None:
        raise ValueError(f"layout {L.name}: triangle {tuple(t)} matches no prototype of TRI_PROTOTYPES; the per-world pool holds only those")
      cx, cy, yaw = _tri_pose(t, name)
      verts = np.asarray(t, dtype=np.float64).reshape(3, 2) - [ox, oy]
      per[name].append(((cx - ox, cy - oy, yaw), tuple(verts.ravel())))
    tris.append(per)
  min_caps = min_caps or {}
  caps = [max(max(len(x) for x in boxes), min_caps.get("boxes", 0)), max(max(len(x) for x in cyls), min_caps.get("circles", 0), 1)]
  caps += [max(max(len(x[p]) for x in tris), min_caps.get(f"tri:{p}", 0), 1) for p in PROTOS]
  kinds = [KIND_BOX, KIND_CYL] + [KIND_TRI0 + i for i in range(len(PROTOS))]
  starts = np.concatenate([[0], np.cumsum(caps)[:-1]]).astype(np.int32)
  K, nl = int(sum(caps)), len(layouts)
  pose = np.zeros((nl, K, 3))
  rec = np.zeros((nl, K, 6))
  used = np.zeros((nl, K), dtype=np.int32)
  count = np.zeros((nl, len(caps)), dtype=np.int32)
  for i in range(nl):
    groups = [boxes[i], cyls[i]] + [tris[i][p] for p in PROTOS]
    for g, items in enumerate(groups):
      count[i, g] = len(items)
      for j, (ps, rc) in enumerate(items):
        k = starts[g] + j
        pose[i, k], rec[i, k], used[i, k] = ps, rc, 1
  spawn = np.zeros((nl, 0, 3))
  half = (max(L.arena[0] for L in layouts) / 2, max(L.arena[1] for L in layouts) / 2)
  return LayoutBank(
    names=[L.name for L in layouts],
    layouts=list(layouts),
    difficulty=np.asarray(difficulty, dtype=np.float64),
    group_kind=np.asarray(kinds, dtype=np.int32),
    group_start=starts,
    group_cap=np.asarray(caps, dtype=np.int32),
    count=count,
    pose=pose,
    rec=rec,
    used=used,
    spawn=spawn,
    wall_height=float(layouts[0].wall_height),
    half_extent=half,
  )


@dataclass
class PrimitiveGrid:
  """Per-layout uniform grid of primitive (slot) lists over the bank's extent (``LayoutPoolConfig.lidar_grid``)."""

  origin: tuple[float, float]
  cell: float
  dims: tuple[int, int]
  """(nx, ny) cells."""
  count: np.ndarray
  """(L, nx * ny) slots listed per cell (cell index cy * nx + cx)."""
  items: np.ndarray
  """(L, nx * ny, M) slot ids."""


def primitive_grid(bank: LayoutBank, cell: float) -> PrimitiveGrid:
  """Lists, for every layout and cell, the used slots whose 2D bounding box overlaps the cell."""
  if not cell > 0:
    raise ValueError(f"lidar_grid cell size must be > 0, got {cell}")
  ex, ey = bank.half_extent
  ox, oy = -ex - cell, -ey - cell
  nx, ny = int(math.ceil((2 * ex + 2 * cell) / cell)), int(math.ceil((2 * ey + 2 * cell) / cell))
  kinds = np.repeat(bank.group_kind, bank.group_cap)
  lists: list[list[list[int]]] = []
  for i in range(len(bank.names)):
    cells: list[list[int]] = [[] for _ in range(nx * ny)]
    for k in np.nonzero(bank.used[i])[0]:
      r = bank.rec[i, k]
      if kinds[k] == KIND_BOX:
        hx = abs(r[2]) * r[4] + abs(r[3]) * r[5]
        hy = abs(r[3]) * r[4] + abs(r[2]) * r[5]
        lo, hi = (r[0] - hx, r[1] - hy), (r[0] + hx, r[1] + hy)
      elif kinds[k] == KIND_CYL:
        lo, hi = (r[0] - r[2], r[1] - r[2]), (r[0] + r[2], r[1] + r[2])
      else:
        v = r.reshape(3, 2)
        lo, hi = v.min(0), v.max(0)
      c0 = max(0, int(math.floor((lo[0] - ox) / cell))), max(0, int(math.floor((lo[1] - oy) / cell)))
      c1 = min(nx - 1, int(math.floor((hi[0] - ox) / cell))), min(ny - 1, int(math.floor((hi[1] - oy) / cell)))
      for cy in range(c0[1], c1[1] + 1):
        for cx in range(c0[0], c1[0] + 1):
          cells[cy * nx + cx].append(int(k))
    lists.append(cells)
  m = max(1, max(len(c) for cells in lists for c in cells))
  count = np.zeros((len(lists), nx * ny), dtype=np.int32)
  items = np.zeros((len(lists), nx * ny, m), dtype=np.int32)
  for i, cells in enumerate(lists):
    for c, ks in enumerate(cells):
      count[i, c] = len(ks)
      items[i, c, : len(ks)] = ks
  return PrimitiveGrid(origin=(ox, oy), cell=float(cell), dims=(nx, ny), count=count, items=items)


def spawn_pools(layouts: list[MazeLayout], count: int, clearance_m: float, lidar_mount, seed: int = 0, workers: int = 0) -> np.ndarray:
  """(L, count, 3) spawn poses per layout (world frame): uniform over the spawn regions (default the
  interior), yaw uniform, kept when the lidar centre is at least ``clearance_m`` from every obstacle."""
  if count < 1:
    raise ValueError(f"spawn_per_layout must be >= 1, got {count}")
  jobs = [(L, count, clearance_m, int(seed), i, tuple(float(v) for v in lidar_mount[:2])) for i, L in enumerate(layouts)]
  return np.stack(parallel_map(spawn_job, jobs, workers))


def bank_from_scene(scene: str, cfg: LayoutPoolConfig) -> LayoutBank:
  """The bank of a ``procedural[:split[:N]]`` scene (without spawn pools)."""
  if cfg.file is not None:
    import json

    from aslam.scenes.maze import load_layouts

    layouts = list(load_layouts(cfg.file, limits_flag=None).values())  # train / eval have no --limits.* options
    raw = json.loads(Path(cfg.file).read_text())
    diff = [float(raw[L.name].get("difficulty", 0.0)) if isinstance(raw.get(L.name), dict) else 0.0 for L in layouts]
    order = np.argsort(diff, kind="stable")
    return build_bank([layouts[i] for i in order], [diff[i] for i in order])
  split, count, start = parse_procedural(scene, cfg)
  specs = heldout_specs(count, start) if split == "test" else train_specs(count, start, cfg.difficulty)
  layouts = parallel_map(build_job, [(sp, cfg.generator) for sp in specs], cfg.workers)
  return build_bank(layouts, [sp.difficulty for sp in specs])


# --- the pool scene --------------------------------------------------------------------------


def pool_scene_xml(bank: LayoutBank) -> str:
  """MJCF of the floor and the parked pool (slot k's geom is named ``slot_<k>``)."""
  hz = bank.wall_height / 2
  ex, ey = bank.half_extent
  lines = [
    '<mujoco model="procedural_pool">',
    "  <!-- aslam.sim.layouts: a pool of wall geoms posed per world on the device -->",
    '  <compiler angle="radian"/>',
    "  <asset>",
  ]
  for p in PROTOS:
    v = np.asarray(TRI_PROTOTYPES[p], dtype=np.float64)
    v = v - v.mean(0)
    verts = [(*q, 0.0) for q in v] + [(*q, bank.wall_height) for q in v]
    lines.append(f'    <mesh name="tri_{p}" vertex="{" ".join(f"{x:.9g}" for x in np.array(verts).ravel())}"/>')
  lines += [
    "  </asset>",
    "  <default>",
    '    <default class="wall"><geom type="box" contype="1" conaffinity="2" condim="1" group="0" rgba="0.55 0.57 0.62 1"/></default>',
    "  </default>",
    "  <worldbody>",
    f'    <geom name="floor" type="plane" size="{ex + 1:.6g} {ey + 1:.6g} 0.1" contype="0" conaffinity="0" group="2"/>',
  ]
  for g, kind in enumerate(bank.group_kind):
    for j in range(bank.group_cap[g]):
      k = int(bank.group_start[g]) + j
      pos = f"{PARK + 2 * k:.6g} {PARK:.6g} -100"
      if kind == KIND_BOX:
        lines.append(f'    <geom name="slot_{k}" class="wall" pos="{pos}" size="0.5 0.5 {hz:.6g}"/>')
      elif kind == KIND_CYL:
        lines.append(f'    <geom name="slot_{k}" class="wall" type="cylinder" pos="{pos}" size="0.2 {hz:.6g}"/>')
      else:
        lines.append(f'    <geom name="slot_{k}" class="wall" type="mesh" mesh="tri_{PROTOS[kind - KIND_TRI0]}" pos="{pos}"/>')
  sx, sy = ex - 0.3, ey - 0.3
  lines += [f'    <site name="spawn_0" type="box" pos="0 0 0.005" size="{sx:.6g} {sy:.6g} 0.005" group="5"/>', "  </worldbody>", "</mujoco>", ""]
  return "\n".join(lines)


def compose_pool_scene(bank: LayoutBank, **kwargs) -> tuple[mujoco.MjModel, RobotIndex, np.ndarray, np.ndarray, np.ndarray]:
  """The pool scene with the robot; returns (model, robot, slot geom ids (K,), and per prototype the
  compiled mesh geom's offset: position (P, 3) and rotation (P, 3, 3) from the prototype's frame)."""
  with tempfile.TemporaryDirectory(prefix="aslam_pool_") as tmp:
    path = Path(tmp) / "procedural_pool.xml"
    path.write_text(pool_scene_xml(bank))
    mjm, robot = compose_scene(path, **kwargs)
  ids = np.array([mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_GEOM, f"slot_{k}") for k in range(bank.num_slots)], dtype=np.int32)
  off_pos = np.zeros((len(PROTOS), 3))
  off_rot = np.tile(np.eye(3), (len(PROTOS), 1, 1))
  for i in range(len(PROTOS)):
    k = int(bank.group_start[KIND_TRI0 + i])
    g = ids[k]
    off_pos[i] = mjm.geom_pos[g] - [PARK + 2 * k, PARK, -100]
    m9 = np.zeros(9)
    mujoco.mju_quat2Mat(m9, mjm.geom_quat[g])
    off_rot[i] = m9.reshape(3, 3)
  return mjm, robot, ids, off_pos, off_rot


# --- device: per-world layouts ---------------------------------------------------------------


@wp.kernel
def _apply_kernel(
  # Model:
  slot_kind: wp.array[int],
  slot_geom: wp.array[int],
  tri_off_pos: wp.array[wp.vec3],
  tri_off_rot: wp.array[wp.mat33],
  hz: float,
  bank_pose: wp.array2d[wp.vec3],
  bank_rec: wp.array2d[vec6f],
  bank_used: wp.array2d[int],
  bank_count: wp.array2d[int],
  # Data in:
  mask_in: wp.array[int],
  next_in: wp.array[int],
  # Data out:
  layout_out: wp.array[int],
  rec_out: wp.array2d[vec6f],
  count_out: wp.array2d[int],
  geom_xpos_out: wp.array2d[wp.vec3],
  geom_xmat_out: wp.array2d[wp.mat33],
  geom_size_out: wp.array2d[wp.vec3],
  geom_aabb_out: wp.array3d[wp.vec3],
  geom_rbound_out: wp.array2d[float],
):
  w, k = wp.tid()
  if mask_in[w] == 0:
    return
  lay = next_in[w]
  if k == 0:
    layout_out[w] = lay
  if k < count_out.shape[1]:
    count_out[w, k] = bank_count[lay, k]
  g = slot_geom[k]
  rec = bank_rec[lay, k]
  rec_out[w, k] = rec
  if bank_used[lay, k] == 0:
    geom_xpos_out[w, g] = wp.vec3(10000.0 + 2.0 * float(k), 10000.0, -100.0)
    return
  pose = bank_pose[lay, k]
  c = wp.cos(pose[2])
  s = wp.sin(pose[2])
  rz = wp.mat33(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
  kind = slot_kind[k]
  if kind == 0:
    size = wp.vec3(rec[4], rec[5], hz)
    geom_xpos_out[w, g] = wp.vec3(pose[0], pose[1], hz)
    geom_xmat_out[w, g] = rz
    geom_size_out[w, g] = size
    geom_aabb_out[w, g, 0] = wp.vec3(0.0, 0.0, 0.0)
    geom_aabb_out[w, g, 1] = size
    geom_rbound_out[w, g] = wp.length(size)
  elif kind == 1:
    r = rec[2]
    geom_xpos_out[w, g] = wp.vec3(pose[0], pose[1], hz)
    geom_xmat_out[w, g] = wp.identity(3, dtype=float)
    geom_size_out[w, g] = wp.vec3(r, hz, 0.0)
    geom_aabb_out[w, g, 0] = wp.vec3(0.0, 0.0, 0.0)
    geom_aabb_out[w, g, 1] = wp.vec3(r, r, hz)
    geom_rbound_out[w, g] = wp.sqrt(r * r + hz * hz)
  else:
    p = kind - 2
    geom_xpos_out[w, g] = wp.vec3(pose[0], pose[1], 0.0) + rz * tri_off_pos[p]
    geom_xmat_out[w, g] = rz * tri_off_rot[p]


class WorldLayouts:
  """Per-world layouts on the device (see the module docstring).

  Attributes: ``layout`` (N,) int32 torch view, the bank index each world shows; ``next_layout``
  (N,) what the next reset of each world applies; ``bank`` the host bank.
  """

  def __init__(self, bank: LayoutBank, cfg: LayoutPoolConfig, slot_geom: np.ndarray, off_pos, off_rot, m, d, nworld: int, device: str, seed: int = 0):
    self.bank, self.cfg, self.nworld, self.device = bank, cfg, nworld, device
    self.torch_device = torch.device("cuda", wp.get_device(device).ordinal) if wp.get_device(device).is_cuda else torch.device("cpu")
    K, G = bank.num_slots, len(bank.group_kind)
    self.num_slots, self.num_groups = K, G
    self.m, self.d = m, d
    dev = device
    self._slot_kind = wp.array(np.repeat(bank.group_kind, bank.group_cap).astype(np.int32), dtype=int, device=dev)
    self._slot_geom = wp.array(slot_geom.astype(np.int32), dtype=int, device=dev)
    self._off_pos = wp.array(off_pos.astype(np.float32), dtype=wp.vec3, device=dev)
    self._off_rot = wp.array(off_rot.astype(np.float32), dtype=wp.mat33, device=dev)
    self._bank_pose = wp.array(bank.pose.astype(np.float32), dtype=wp.vec3, device=dev)
    self._bank_rec = wp.array(bank.rec.astype(np.float32), dtype=vec6f, device=dev)
    self._bank_used = wp.array(bank.used, dtype=int, device=dev)
    self._bank_count = wp.array(bank.count, dtype=int, device=dev)
    self.group_start = wp.array(bank.group_start, dtype=int, device=dev)
    self.group_kind = wp.array(bank.group_kind, dtype=int, device=dev)
    self.rec = wp.zeros((nworld, K), dtype=vec6f, device=dev)
    self.count = wp.zeros((nworld, G), dtype=int, device=dev)
    self._layout = wp.zeros(nworld, dtype=int, device=dev)
    self._next = wp.zeros(nworld, dtype=int, device=dev)
    self.layout = wp.to_torch(self._layout)
    self.next_layout = wp.to_torch(self._next)
    self.spawn = torch.as_tensor(bank.spawn, dtype=torch.float32, device=self.torch_device)
    self._gen = torch.Generator(device=self.torch_device)
    self._gen.manual_seed(int(seed) + 104729)
    nl = len(bank.names)
    self._lo = torch.zeros((), dtype=torch.float32, device=self.torch_device)
    self._hi = torch.full((), float(nl), dtype=torch.float32, device=self.torch_device)
    self._draws = torch.zeros(nworld, dtype=torch.long, device=self.torch_device)
    self.next_layout.copy_(torch.arange(nworld, device=self.torch_device) % nl)
    self.grid = primitive_grid(bank, cfg.lidar_grid) if cfg.lidar_grid > 0 else None
    """The lidar's per-layout primitive grid (``LayoutPoolConfig.lidar_grid``), or None."""
    if self.grid is not None:
      self._cell_count = wp.array(self.grid.count, dtype=int, device=dev)
      self._cell_items = wp.array(self.grid.items, dtype=int, device=dev)

  @property
  def num_layouts(self) -> int:
    return len(self.bank.names)

  def set_window(self, lo: float, hi: float) -> None:
    """Restricts 'random' draws to the bank fraction [lo, hi) (the bank is sorted easy to hard):
    the curriculum. Device scalars are filled, no host sync."""
    if not 0.0 <= lo < hi <= 1.0:
      raise ValueError(f"layout window must satisfy 0 <= lo < hi <= 1, got ({lo}, {hi})")
    nl = self.num_layouts
    a = min(int(math.floor(lo * nl)), nl - 1)
    b = max(int(math.ceil(hi * nl)), a + 1)
    self._lo.fill_(float(a))
    self._hi.fill_(float(b))

  def draw(self, mask: torch.Tensor) -> None:
    """Picks the next layout of the worlds where ``mask`` (N,) is true (on the device)."""
    mask = torch.as_tensor(mask, device=self.torch_device).bool()
    if self.cfg.redraw == "cycle":
      new = (self.next_layout.long() + torch.where(self._draws > 0, self.nworld, 0)) % self.num_layouts
      self._draws += mask.long()
    else:
      u = torch.rand(self.nworld, generator=self._gen, device=self.torch_device)
      new = (self._lo + u * (self._hi - self._lo)).long().clamp(max=self.num_layouts - 1)
    self.next_layout.copy_(torch.where(mask, new.to(torch.int32), self.next_layout))

  def assign(self, layout_ids: torch.Tensor) -> None:
    """Sets every world's next layout: ``layout_ids`` (N,) bank indices."""
    ids = torch.as_tensor(layout_ids, device=self.torch_device).reshape(-1)
    if ids.numel() != self.nworld or int(ids.min()) < 0 or int(ids.max()) >= self.num_layouts:
      raise ValueError(f"assign needs {self.nworld} layout indices in [0, {self.num_layouts})")
    self.next_layout.copy_(ids.to(torch.int32))

  def sample_spawn(self) -> torch.Tensor:
    """(N, 3) spawn poses, each from the world's next layout's pool."""
    j = torch.randint(self.spawn.shape[1], (self.nworld,), generator=self._gen, device=self.torch_device)
    return self.spawn[self.next_layout.long(), j]

  def apply(self, mask: wp.array) -> None:
    """Writes the next layout of the masked worlds into their physics and lidar state (graph-capturable)."""
    m, d = self.m, self.d
    wp.launch(
      _apply_kernel,
      dim=(self.nworld, self.num_slots),
      inputs=[
        self._slot_kind,
        self._slot_geom,
        self._off_pos,
        self._off_rot,
        0.5 * self.bank.wall_height,
        self._bank_pose,
        self._bank_rec,
        self._bank_used,
        self._bank_count,
        mask,
        self._next,
      ],
      outputs=[self._layout, self.rec, self.count, d.geom_xpos, d.geom_xmat, m.geom_size, m.geom_aabb, m.geom_rbound],
    )

  def world_layouts(self) -> list[MazeLayout]:
    """The layout each world shows now (host read)."""
    return [self.bank.layouts[i] for i in self.layout.cpu().tolist()]

  def world_segments(self, world: int) -> np.ndarray:
    """(S, 4) outline segments [x0, y0, x1, y1] (world frame) of the layout world ``world`` shows now
    (circles as 32-gons), for figures."""
    L = self.bank.layouts[int(self.layout[world])]
    polys, circ = obstacles_2d(L, L.arena[0] / 2, L.arena[1] / 2)
    a = np.linspace(0, 2 * np.pi, 33)
    polys = polys + [np.stack([x + r * np.cos(a[:-1]), y + r * np.sin(a[:-1])], 1) for x, y, r in circ]
    return np.concatenate([np.concatenate([p, np.roll(p, -1, axis=0)], axis=1) for p in polys])

  def lidar_scene(self, lidar_height: float) -> WorldPrimitives | WorldPrimitiveGrid:
    """What the lidar casts against: the worlds' primitive records, through the primitive grid when
    ``LayoutPoolConfig.lidar_grid`` is set (the same readings either way). ``lidar_height`` (m) must be
    under the walls, which span the floor to ``wall_height``."""
    if lidar_height >= self.bank.wall_height:
      raise ValueError(f"lidar at {lidar_height} m sees over walls of {self.bank.wall_height} m")
    if self.grid is None:
      scene = WorldPrimitives()
      scene.group_start = self.group_start
      scene.group_kind = self.group_kind
      scene.rec = self.rec
      scene.count = self.count
      return scene
    g = self.grid
    scene = WorldPrimitiveGrid()
    scene.slot_kind = self._slot_kind
    scene.origin = wp.vec2(*g.origin)
    scene.cell = g.cell
    scene.nx, scene.ny = g.dims
    scene.cell_count = self._cell_count
    scene.cell_items = self._cell_items
    scene.layout = self._layout
    scene.rec = self.rec
    return scene


BATCHED_FIELDS = ("geom_size", "geom_aabb", "geom_rbound")
"""Model fields given a leading nworld dimension for per-world layouts."""
