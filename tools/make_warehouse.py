#!/usr/bin/env python3
"""Authors the warehouse test scene (the paper's env4) as USD with usd-core, like a real asset set.

  python tools/make_warehouse.py                       # writes assets/usd_import/
  python tools/make_warehouse.py --convert             # ... and assets/mjcf/warehouse.xml (+ meshes)
  python tools/make_warehouse.py --out-dir /tmp/wh     # somewhere else

Layers: ``warehouse.usda`` (the hall: walls with doorways, dock recesses, columns, office,
rack rows, pallet loads, bollards, spawn regions) references ``parts/rack.usda`` (a rack
frame and two bay types), ``parts/loads.usda`` (pallet loads, which reference
``parts/pallet.usda``, a block-pallet mesh) and ``parts/guard.usda`` (a U-shaped, non-convex
end-of-row guard mesh). Rack frames, bays, loads and guards are instanceable references;
bollards are a PointInstancer. Every obstacle prim carries PhysicsCollisionAPI; the pallet
asks for a bounding-box collider, the guard for a convex decomposition.

Frame: metres, Z up, origin at the hall's centre. The hall's interior is 19.6 x 14.6 m
(outer walls 0.2 m thick: 20 x 15 m), plus two dock recesses (south) and a vestibule (west).
Rack rows run along x; bays are 2.2 m wide and 1.1 m deep. ``RackBayLow`` has its first
beam pair at 0.13-0.23 m (the lidar plane, 0.182 m, hits it; the robot cannot pass),
``RackBayHigh`` at 0.60-0.70 m (the lidar and the robot pass under it). Frames have a
horizontal brace at 0.16-0.21 m. The script is deterministic: the same run writes the same files.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, Vt

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

W_BAY = 2.2
"""Bay width along the row (m)."""
DEPTH = 1.1
"""Rack depth (m)."""
RACK_H = 3.0
UPRIGHT = (0.08, 0.06)
"""Upright section: along the row, across it (m)."""
BEAM_D, BEAM_H = 0.05, 0.10
BAY_LEVELS = {"RackBayLow": (0.13, 1.25, 2.35), "RackBayHigh": (0.60, 1.70)}
"""Bottom heights of the beam pairs of each bay type (m)."""
X0, X1 = -8.6, 4.6
"""Rack rows span x in [X0, X1]: 6 bays."""
ROWS = {
  # name: (origin x, front y, faces north, bay types L/H)
  "RowA": (X0, 6.1, False, "LHLLHL"),
  "RowB_north": (X1, 3.3, True, "HLHHLH"),
  "RowB_south": (X0, 0.9, False, "LHHLHL"),
  "RowC_north": (X1, -1.9, True, "HHLHLL"),
  "RowC_south": (X0, -4.3, False, "LLHHLH"),
}
EMPTY_SLOTS = {("RowA", 1, 0, 0)}
"""(row, bay, level, slot) kept empty on purpose (a test looks through it)."""
COLORS = {
  "upright": (0.13, 0.3, 0.62),
  "beam": (0.93, 0.45, 0.1),
  "brace": (0.35, 0.5, 0.75),
  "wall": (0.78, 0.78, 0.75),
  "floor": (0.55, 0.55, 0.53),
  "column": (0.66, 0.66, 0.64),
  "wood": (0.72, 0.56, 0.36),
  "carton": (0.76, 0.6, 0.42),
  "wrap": (0.55, 0.7, 0.8),
  "yellow": (0.95, 0.78, 0.1),
  "door": (0.45, 0.47, 0.5),
  "desk": (0.6, 0.45, 0.3),
  "metal": (0.5, 0.5, 0.52),
}


# --- authoring helpers ------------------------------------------------------------------


def new_stage(path: Path, default_prim: str | None = None) -> Usd.Stage:
  """A new layer: metres, Z up."""
  if path.exists():
    path.unlink()
  stage = Usd.Stage.CreateNew(str(path))
  UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
  UsdGeom.SetStageMetersPerUnit(stage, 1.0)
  if default_prim:
    stage.SetDefaultPrim(stage.DefinePrim(f"/{default_prim}", "Xform"))
  return stage


def _color(gprim: UsdGeom.Gprim, rgb: tuple[float, float, float]) -> None:
  gprim.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*rgb)]))


def box(
  stage: Usd.Stage, path: str, lo: tuple[float, float, float], hi: tuple[float, float, float], color: str, collide: bool = True
) -> UsdGeom.Cube:
  """An axis-aligned box from its corners: a unit Cube with translate and scale ops."""
  c = UsdGeom.Cube.Define(stage, path)
  c.CreateSizeAttr(1.0)
  c.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-0.5, -0.5, -0.5), Gf.Vec3f(0.5, 0.5, 0.5)]))
  centre = [(a + b) / 2 for a, b in zip(lo, hi)]
  size = [b - a for a, b in zip(lo, hi)]
  c.AddTranslateOp().Set(Gf.Vec3d(*centre))
  c.AddScaleOp().Set(Gf.Vec3f(*size))
  _color(c, COLORS[color])
  if collide:
    UsdPhysics.CollisionAPI.Apply(c.GetPrim())
  return c


def cylinder(stage: Usd.Stage, path: str, x: float, y: float, radius: float, height: float, color: str) -> UsdGeom.Cylinder:
  c = UsdGeom.Cylinder.Define(stage, path)
  c.CreateRadiusAttr(radius)
  c.CreateHeightAttr(height)
  c.CreateAxisAttr(UsdGeom.Tokens.z)
  c.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-radius, -radius, -height / 2), Gf.Vec3f(radius, radius, height / 2)]))
  c.AddTranslateOp().Set(Gf.Vec3d(x, y, height / 2))
  _color(c, COLORS[color])
  UsdPhysics.CollisionAPI.Apply(c.GetPrim())
  return c


def instance(stage: Usd.Stage, path: str, layer: str, target: str, pos: tuple[float, float, float], yaw_deg: float = 0.0) -> Usd.Prim:
  """An instanceable reference placed by translate (+ rotateZ)."""
  x = UsdGeom.Xform.Define(stage, path)
  prim = x.GetPrim()
  prim.GetReferences().AddReference(layer, Sdf.Path(target))
  prim.SetInstanceable(True)
  x.AddTranslateOp().Set(Gf.Vec3d(*pos))
  if yaw_deg:
    x.AddRotateZOp().Set(float(yaw_deg))
  return prim


def box_polys(lo: np.ndarray, hi: np.ndarray, base: int) -> tuple[list[tuple[float, float, float]], list[list[int]]]:
  """The 8 corners and 6 outward quads of a box (for building polygon meshes)."""
  pts = [(x, y, z) for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])]
  quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
  return pts, [[base + i for i in q] for q in quads]


def polymesh(stage: Usd.Stage, path: str, points: list, faces: list[list[int]], color: str, approximation: str) -> UsdGeom.Mesh:
  m = UsdGeom.Mesh.Define(stage, path)
  m.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in points]))
  m.CreateFaceVertexCountsAttr(Vt.IntArray([len(f) for f in faces]))
  m.CreateFaceVertexIndicesAttr(Vt.IntArray([i for f in faces for i in f]))
  m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
  pts = np.asarray(points)
  m.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*pts.min(axis=0)), Gf.Vec3f(*pts.max(axis=0))]))
  _color(m, COLORS[color])
  UsdPhysics.CollisionAPI.Apply(m.GetPrim())
  UsdPhysics.MeshCollisionAPI.Apply(m.GetPrim()).CreateApproximationAttr(approximation)
  return m


# --- part layers ------------------------------------------------------------------------


def author_rack(path: Path) -> None:
  """RackFrame (uprights and bracing in the plane x = 0) and the two bay types (beams)."""
  st = new_stage(path)
  ux, uy = UPRIGHT
  frame = "/RackFrame"
  UsdGeom.Xform.Define(st, frame)
  for name, y0 in (("UprightFront", 0.0), ("UprightBack", DEPTH - uy)):
    box(st, f"{frame}/{name}", (-ux / 2, y0, 0.0), (ux / 2, y0 + uy, RACK_H), "upright")
  box(st, f"{frame}/BraceLow", (-0.015, uy, 0.16), (0.015, DEPTH - uy, 0.21), "brace")
  box(st, f"{frame}/BraceTop", (-0.015, uy, RACK_H - 0.15), (0.015, DEPTH - uy, RACK_H - 0.1), "brace")
  zs = np.linspace(0.21, RACK_H - 0.15, 5)
  span = DEPTH - 2 * uy
  for k, (za, zb) in enumerate(zip(zs[:-1], zs[1:])):
    length = math.hypot(span, zb - za)
    angle = math.degrees(math.atan2(zb - za, span)) * (1 if k % 2 == 0 else -1)
    c = UsdGeom.Cube.Define(st, f"{frame}/Diagonal_{k}")
    c.CreateSizeAttr(1.0)
    c.AddTranslateOp().Set(Gf.Vec3d(0.0, DEPTH / 2, (za + zb) / 2))
    c.AddRotateXOp().Set(angle)
    c.AddScaleOp().Set(Gf.Vec3f(0.025, length, 0.025))
    _color(c, COLORS["brace"])
    UsdPhysics.CollisionAPI.Apply(c.GetPrim())
  for bay, levels in BAY_LEVELS.items():
    UsdGeom.Xform.Define(st, f"/{bay}")
    for k, z0 in enumerate(levels):
      for side, y0 in (("Front", 0.0), ("Back", DEPTH - BEAM_D)):
        box(st, f"/{bay}/Beam{side}_{k}", (ux / 2, y0, z0), (W_BAY - ux / 2, y0 + BEAM_D, z0 + BEAM_H), "beam")
  st.SetDefaultPrim(st.GetPrimAtPath("/RackFrame"))
  st.GetRootLayer().Save()


def author_pallet(path: Path) -> None:
  """A block pallet (0.8 x 1.2 x 0.144 m, long side along y) as one polygon mesh of 20 boxes."""
  st = new_stage(path)
  boards = []
  for x in (-0.35, 0.0, 0.35):  # bottom boards
    boards.append(((x - 0.05, -0.6, 0.0), (x + 0.05, 0.6, 0.022)))
  for x in (-0.3275, 0.0, 0.3275):  # blocks
    for y in (-0.5275, 0.0, 0.5275):
      boards.append(((x - 0.0725, y - 0.0725, 0.022), (x + 0.0725, y + 0.0725, 0.1)))
  for y in (-0.5275, 0.0, 0.5275):  # stringer boards
    boards.append(((-0.4, y - 0.0725, 0.1), (0.4, y + 0.0725, 0.122)))
  for x in (-0.345, -0.1725, 0.0, 0.1725, 0.345):  # top deck
    boards.append(((x - 0.055, -0.6, 0.122), (x + 0.055, 0.6, 0.144)))
  points, faces = [], []
  for lo, hi in boards:
    p, f = box_polys(np.array(lo), np.array(hi), len(points))
    points += p
    faces += f
  UsdGeom.Xform.Define(st, "/Pallet")
  polymesh(st, "/Pallet/Mesh", points, faces, "wood", UsdPhysics.Tokens.boundingCube)
  st.SetDefaultPrim(st.GetPrimAtPath("/Pallet"))
  st.GetRootLayer().Save()


LOADS = {
  # name: list of (lo, hi, colour) boxes on the pallet deck (z from 0.144)
  "LoadCartons": [
    ((-0.39, -0.59, 0.0), (-0.01, -0.01, 0.42), "carton"),
    ((0.01, -0.59, 0.0), (0.39, -0.01, 0.42), "carton"),
    ((-0.39, 0.01, 0.0), (-0.01, 0.59, 0.42), "carton"),
    ((0.01, 0.01, 0.0), (0.39, 0.59, 0.42), "carton"),
  ],
  "LoadWrapped": [((-0.39, -0.59, 0.0), (0.39, 0.59, 0.8), "wrap")],
  "LoadStepped": [((-0.39, -0.59, 0.0), (0.39, 0.59, 0.45), "carton"), ((-0.3, -0.5, 0.45), (0.3, 0.1, 0.8), "carton")],
}
PALLET_H = 0.144
"""Pallet height (m): below the lidar plane, so every load's lowest box covers its whole pallet
(no obstacle the robot can touch is invisible to the lidar)."""


def author_loads(path: Path) -> None:
  """Pallet loads (each references the pallet layer) and a stack of three empty pallets."""
  st = new_stage(path)
  for name, boxes in LOADS.items():
    UsdGeom.Xform.Define(st, f"/{name}")
    ref = UsdGeom.Xform.Define(st, f"/{name}/Pallet").GetPrim()
    ref.GetReferences().AddReference("./pallet.usda", Sdf.Path("/Pallet"))
    for k, (lo, hi, color) in enumerate(boxes):
      box(st, f"/{name}/Box_{k}", (lo[0], lo[1], lo[2] + PALLET_H), (hi[0], hi[1], hi[2] + PALLET_H), color)
  UsdGeom.Xform.Define(st, "/PalletStack")
  for k in range(3):
    x = UsdGeom.Xform.Define(st, f"/PalletStack/Pallet_{k}")
    x.GetPrim().GetReferences().AddReference("./pallet.usda", Sdf.Path("/Pallet"))
    x.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, k * PALLET_H))
  st.SetDefaultPrim(st.GetPrimAtPath("/LoadCartons"))
  st.GetRootLayer().Save()


GUARD = {"inner_half": 1.3, "thickness": 0.08, "leg": 0.5, "height": 0.35}
"""U guard: wraps a double row end (2.4 m wide) with 0.1 m clearance; opening towards +x; inner face of the base at x = 0."""


def guard_outline() -> list[tuple[float, float]]:
  """The U's outline in the plane, counter-clockwise (seen from +z)."""
  h, t, leg = GUARD["inner_half"], GUARD["thickness"], GUARD["leg"]
  return [(-t, -h - t), (leg, -h - t), (leg, -h), (0.0, -h), (0.0, h), (leg, h), (leg, h + t), (-t, h + t)]


def author_guard(path: Path) -> None:
  """The end-of-row guard: a U prism whose caps are non-convex octagons (n-gons)."""
  st = new_stage(path)
  ring = guard_outline()
  n = len(ring)
  z = GUARD["height"]
  points = [(x, y, 0.0) for x, y in ring] + [(x, y, z) for x, y in ring]
  faces = [list(range(n))[::-1], list(range(n, 2 * n))]
  faces += [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
  UsdGeom.Xform.Define(st, "/EndGuard")
  polymesh(st, "/EndGuard/Mesh", points, faces, "yellow", UsdPhysics.Tokens.convexDecomposition)
  st.SetDefaultPrim(st.GetPrimAtPath("/EndGuard"))
  st.GetRootLayer().Save()


# --- the hall ---------------------------------------------------------------------------

IN_X, IN_Y = 9.8, 7.3
"""Half extents of the hall's interior (m)."""
WALL_T, WALL_H = 0.2, 4.0
DOCKS = ((-6.0, -4.0), (0.0, 2.0))
"""South-wall doorways (x ranges), each opening into a closed dock recess 1.2 m deep."""
WEST_DOOR = (-6.6, -5.6)
"""West-wall doorway (y range) into a vestibule."""
OFFICE_X, OFFICE_Y = 6.4, 1.5
"""The office occupies x > OFFICE_X, y > OFFICE_Y (partition walls 0.1 m thick)."""
OFFICE_DOOR = (4.0, 5.0)
"""Doorway in the office's west partition (y range)."""
COLUMNS = ((-3.1, -5.9), (3.2, -5.9), (8.1, -2.9))
STAGING = (  # (x, y, yaw deg, load)
  (-8.2, -6.0, 90, "LoadWrapped"),
  (-1.8, -6.1, 0, "LoadCartons"),
  (-0.4, -6.1, 0, "LoadStepped"),
  (4.6, -6.3, 90, "PalletStack"),
  (5.3, -5.1, 15, "LoadCartons"),
  (7.3, -5.9, 0, "LoadWrapped"),
  (8.8, -5.9, 0, "PalletStack"),
  (7.2, -1.2, 90, "LoadStepped"),
  (8.8, -0.4, 0, "LoadCartons"),
)
BOLLARDS = ((-6.3, -7.0), (-3.7, -7.0), (-0.3, -7.0), (2.3, -7.0), (6.15, 3.75), (6.15, 5.25))
SPAWN = {  # name: (x0, y0, x1, y1)
  "spawn_aisle1": (-8.4, 3.55, 4.4, 5.85),
  "spawn_aisle2": (-8.4, -1.65, 4.4, 0.65),
  "spawn_cross_east": (4.9, -4.0, 6.15, 5.9),
  "spawn_cross_west": (-9.6, -4.0, -8.95, 5.9),
  "spawn_staging": (-9.6, -7.1, 9.6, -4.55),
  "spawn_east": (6.6, -4.5, 9.6, 1.3),
  "spawn_office": (6.6, 1.75, 9.6, 7.1),
}


def _walls(st: Usd.Stage) -> None:
  b = "/World/Building/Walls"
  UsdGeom.Xform.Define(st, b)
  ox, oy, t, h = IN_X + WALL_T, IN_Y + WALL_T, WALL_T, WALL_H
  box(st, f"{b}/North", (-ox, IN_Y, 0), (ox, oy, h), "wall")
  box(st, f"{b}/East", (IN_X, -IN_Y, 0), (ox, IN_Y, h), "wall")
  xs = [-ox] + [v for d in DOCKS for v in d] + [ox]
  for k in range(0, len(xs), 2):
    box(st, f"{b}/South_{k // 2}", (xs[k], -oy, 0), (xs[k + 1], -IN_Y, h), "wall")
  for k, (a, c) in enumerate(DOCKS):
    box(st, f"{b}/DockLintel_{k}", (a, -oy, 2.6), (c, -IN_Y, h), "wall")
    d = f"/World/Building/Dock_{k}"
    UsdGeom.Xform.Define(st, d)
    box(st, f"{d}/SideWest", (a - t, -oy - 1.2, 0), (a, -oy, 3.0), "wall")
    box(st, f"{d}/SideEast", (c, -oy - 1.2, 0), (c + t, -oy, 3.0), "wall")
    box(st, f"{d}/RollerDoor", (a - t, -oy - 1.2 - t, 0), (c + t, -oy - 1.2, 3.0), "door")
  y0, y1 = WEST_DOOR
  box(st, f"{b}/West_0", (-ox, -IN_Y, 0), (-IN_X, y0, h), "wall")
  box(st, f"{b}/West_1", (-ox, y1, 0), (-IN_X, IN_Y, h), "wall")
  box(st, f"{b}/WestLintel", (-ox, y0, 2.2), (-IN_X, y1, h), "wall")
  v = "/World/Building/Vestibule"
  UsdGeom.Xform.Define(st, v)
  box(st, f"{v}/South", (-ox - 1.3, y0 - 0.1, 0), (-ox, y0, 3.0), "wall")
  box(st, f"{v}/North", (-ox - 1.3, y1, 0), (-ox, y1 + 0.1, 3.0), "wall")
  box(st, f"{v}/Door", (-ox - 1.4, y0 - 0.1, 0), (-ox - 1.3, y1 + 0.1, 3.0), "door")
  o = "/World/Building/Office"
  UsdGeom.Xform.Define(st, o)
  d0, d1 = OFFICE_DOOR
  box(st, f"{o}/WallWest_0", (OFFICE_X - 0.05, OFFICE_Y - 0.05, 0), (OFFICE_X + 0.05, d0, 2.5), "wall")
  box(st, f"{o}/WallWest_1", (OFFICE_X - 0.05, d1, 0), (OFFICE_X + 0.05, IN_Y, 2.5), "wall")
  box(st, f"{o}/WallSouth", (OFFICE_X + 0.05, OFFICE_Y - 0.05, 0), (IN_X, OFFICE_Y + 0.05, 2.5), "wall")
  box(st, f"{o}/Cabinet", (IN_X - 0.5, 5.7, 0), (IN_X, 6.9, 1.8), "metal")
  table = f"{o}/Table"
  x = UsdGeom.Xform.Define(st, table)
  x.AddTranslateOp().Set(Gf.Vec3d(8.2, 4.4, 0.0))
  x.AddRotateZOp().Set(20.0)
  box(st, f"{table}/Top", (-0.8, -0.4, 0.72), (0.8, 0.4, 0.76), "desk")
  for k, (lx, ly) in enumerate(((-0.75, -0.35), (0.75, -0.35), (0.75, 0.35), (-0.75, 0.35))):
    cylinder(st, f"{table}/Leg_{k}", lx, ly, 0.025, 0.72, "metal")
  UsdGeom.Xform.Define(st, "/World/Building/Columns")
  for k, (cx, cy) in enumerate(COLUMNS):
    cylinder(st, f"/World/Building/Columns/Column_{k}", cx, cy, 0.2, WALL_H, "column")


def _bay_slots(row: str, bay: int, kind: str, rng: np.random.Generator) -> list[tuple[int, int, float, float]]:
  """(level, slot, deck height, clear height above the deck) of the pallet positions that hold a load."""
  beams = BAY_LEVELS[kind]
  levels = [(0.0, beams[0])] if kind == "RackBayHigh" else []
  levels += [(z0 + BEAM_H, beams[k + 1] if k + 1 < len(beams) else RACK_H + 1.0) for k, z0 in enumerate(beams)]
  out = []
  for lev, (z, ceiling) in enumerate(levels):
    for slot in (0, 1):
      if (row, bay, lev, slot) in EMPTY_SLOTS:
        continue
      if rng.random() < (0.8 if z == 0.0 else 0.65):
        out.append((lev, slot, z, ceiling - z))
  return out


def load_height(name: str) -> float:
  """Height of a load from the floor of its pallet to its top (m)."""
  return PALLET_H * 3 if name == "PalletStack" else PALLET_H + max(hi[2] for _, hi, _ in LOADS[name])


def _racks(st: Usd.Stage, rng: np.random.Generator) -> None:
  UsdGeom.Xform.Define(st, "/World/Racks")
  names = [*LOADS, "PalletStack"]
  for row, (ox, fy, north, kinds) in ROWS.items():
    r = UsdGeom.Xform.Define(st, f"/World/Racks/{row}")
    r.AddTranslateOp().Set(Gf.Vec3d(ox, fy, 0.0))
    if north:  # turned 180 deg about z: the front faces +y, bays run towards -x
      r.AddOrientOp().Set(Gf.Quatf(0.0, Gf.Vec3f(0.0, 0.0, 1.0)))
    base = f"/World/Racks/{row}"
    for k in range(len(kinds) + 1):
      instance(st, f"{base}/Frame_{k}", "./parts/rack.usda", "/RackFrame", (k * W_BAY, 0.0, 0.0))
    for k, c in enumerate(kinds):
      kind = "RackBayLow" if c == "L" else "RackBayHigh"
      instance(st, f"{base}/Bay_{k}", "./parts/rack.usda", f"/{kind}", (k * W_BAY, 0.0, 0.0))
      for lev, slot, z, clear in _bay_slots(row, k, kind, rng):
        fits = [n for n in names if load_height(n) < clear - 0.03]
        load = fits[int(rng.integers(len(fits)))]
        x = (k + 0.25 + 0.5 * slot) * W_BAY
        instance(st, f"{base}/Load_{k}_{lev}_{slot}", "./parts/loads.usda", f"/{load}", (x, DEPTH / 2, z))


def _guards(st: Usd.Stage) -> None:
  UsdGeom.Xform.Define(st, "/World/Guards")
  for row, (y0, y1) in (("B", (0.9, 3.3)), ("C", (-4.3, -1.9))):
    yc = (y0 + y1) / 2
    instance(st, f"/World/Guards/Guard{row}_west", "./parts/guard.usda", "/EndGuard", (X0 - 0.05, yc, 0.0))
    instance(st, f"/World/Guards/Guard{row}_east", "./parts/guard.usda", "/EndGuard", (X1 + 0.05, yc, 0.0), yaw_deg=180.0)


def _staging(st: Usd.Stage) -> None:
  UsdGeom.Xform.Define(st, "/World/Staging")
  for k, (x, y, yaw, load) in enumerate(STAGING):
    instance(st, f"/World/Staging/{load}_{k}", "./parts/loads.usda", f"/{load}", (x, y, 0.0), yaw_deg=yaw)


def _bollards(st: Usd.Stage) -> None:
  pi = UsdGeom.PointInstancer.Define(st, "/World/Bollards")
  proto = cylinder(st, "/World/Bollards/Prototypes/Bollard", 0.0, 0.0, 0.06, 1.0, "yellow")
  pi.CreatePrototypesRel().SetTargets([proto.GetPath()])
  pi.CreateProtoIndicesAttr(Vt.IntArray([0] * len(BOLLARDS)))
  pi.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(x, y, 0.0) for x, y in BOLLARDS]))


def _spawn(st: Usd.Stage) -> None:
  UsdGeom.Scope.Define(st, "/World/Spawn")
  for name, (x0, y0, x1, y1) in SPAWN.items():
    c = box(st, f"/World/Spawn/{name}", (x0, y0, 0.0), (x1, y1, 0.01), "yellow", collide=False)
    UsdGeom.Imageable(c).CreatePurposeAttr(UsdGeom.Tokens.guide)
    c.GetPrim().CreateAttribute("aslam:spawn", Sdf.ValueTypeNames.Bool, custom=True).Set(True)


def author_hall(path: Path) -> None:
  st = new_stage(path, default_prim="World")
  st.GetRootLayer().documentation = "aslam warehouse test scene (env4), authored by tools/make_warehouse.py; do not edit by hand"
  box(st, "/World/Floor", (-IN_X - 2.0, -IN_Y - 2.0, -0.1), (IN_X + 2.0, IN_Y + 2.0, 0.0), "floor")
  _walls(st)
  _racks(st, np.random.default_rng(4))
  _guards(st)
  _staging(st)
  _bollards(st)
  _spawn(st)
  st.GetRootLayer().Save()


def build(out_dir: Path) -> list[Path]:
  """Writes all layers into out_dir (parts first, so the hall's references resolve)."""
  parts = out_dir / "parts"
  parts.mkdir(parents=True, exist_ok=True)
  files = [parts / "rack.usda", parts / "pallet.usda", parts / "loads.usda", parts / "guard.usda", out_dir / "warehouse.usda"]
  author_rack(files[0])
  author_pallet(files[1])
  author_loads(files[2])
  author_guard(files[3])
  author_hall(files[4])
  return files


CONVERT_OPTIONS = {"collision": "boxes", "collide_below": 0.3, "model_name": "warehouse"}
"""Converter options of the built-in scene: fitted boxes for the guards' decomposition (cheap
box-box contacts in MJWarp); nothing above 0.3 m collides (the robot is 0.19 m tall)."""


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--out-dir", type=Path, default=ROOT / "assets" / "usd_import")
  ap.add_argument("--convert", action="store_true", help="also convert to MJCF (see --mjcf)")
  ap.add_argument("--mjcf", type=Path, default=ROOT / "assets" / "mjcf" / "warehouse.xml")
  args = ap.parse_args()
  for f in build(args.out_dir):
    print(f"wrote {f}")
  if args.convert:
    from aslam.usd import ConvertConfig, convert_usd

    report = convert_usd(args.out_dir / "warehouse.usda", args.mjcf, ConvertConfig(**CONVERT_OPTIONS))
    print(report.summary())


if __name__ == "__main__":
  main()
