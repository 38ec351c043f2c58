"""Shapes to MJCF geoms and mesh assets, following aslam's scene conventions.

Geom classes (defaults in the generated file):

- ``usd_solid``: group 0, contype 1, conaffinity 2: the lidar sees it and the robot touches
  it (primitives, convex meshes, meshes collided by their hull);
- ``usd_visual``: group 0, no contacts: the exact triangles of a non-convex mesh, seen by the
  lidar; its collision is separate;
- ``usd_collision``: group 3, contype 1, conaffinity 2: collision-only geometry (convex
  decomposition parts, fitted boxes, colliders from hidden prims), ignored by the lidar;
- ``usd_ground``: group 2, no contacts: ground prims and the added floor plane.
"""

from __future__ import annotations

import hashlib
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from aslam.safety import one_line_text, xml_comment_text
from aslam.usd.config import ConvertConfig, Diagnostics
from aslam.usd.geometry import (
  Rigid,
  box_mesh,
  is_convex,
  mat_to_quat,
  oriented_box,
  orthogonal_scale,
  polar,
  tessellate_capsule,
  tessellate_frustum,
)
from aslam.usd.stage import Shape

__all__ = ["Geom", "MeshAsset", "SceneBuilder", "build_xml", "obj_text", "GEOM_CLASSES"]

GEOM_CLASSES = {
  "usd_solid": {"group": "0", "contype": "1", "conaffinity": "2", "condim": "1"},
  "usd_visual": {"group": "0", "contype": "0", "conaffinity": "0"},
  "usd_collision": {"group": "3", "contype": "1", "conaffinity": "2", "condim": "1"},
  "usd_ground": {"group": "2", "contype": "0", "conaffinity": "0"},
}
_THIN = 0.005
"""Half thickness (m) of the box that collides for a flat mesh."""
_EQ = 1e-9


@dataclass
class MeshAsset:
  name: str
  points: np.ndarray
  tris: np.ndarray
  source: str

  @property
  def file(self) -> str:
    return f"{self.name}.obj"


@dataclass
class Geom:
  name: str
  cls: str
  type: str
  pos: np.ndarray
  rot: np.ndarray | None = None
  size: np.ndarray | None = None
  mesh: str | None = None
  rgba: tuple[float, float, float, float] | None = None


def _support(shape: Shape, d: np.ndarray) -> float:
  """max over the shape of d . x (output frame)."""
  a, t = shape.xform[:3, :3], shape.xform[:3, 3]
  dl = a.T @ d
  if shape.kind == "mesh":
    return float(np.max(shape.points @ dl)) + float(d @ t)
  s = shape.size
  if shape.kind == "box":
    h = float(np.abs(dl) @ np.asarray(s))
  elif shape.kind == "sphere":
    h = s[0] * float(np.linalg.norm(dl))
  elif shape.kind == "cylinder":
    h = s[1] * abs(dl[2]) + s[0] * float(np.hypot(dl[0], dl[1]))
  else:  # capsule
    h = s[1] * abs(dl[2]) + s[0] * float(np.linalg.norm(dl))
  return h + float(d @ t)


def shape_bounds(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
  """The axis-aligned bounds of a shape in the output frame."""
  e = np.eye(3)
  return np.array([-_support(shape, -e[i]) for i in range(3)]), np.array([_support(shape, e[i]) for i in range(3)])


def _sanitize(name: str) -> str:
  s = re.sub(r"[^A-Za-z0-9_.-]", "_", name).strip("._") or "mesh"
  return s[:60]


def _key(*arrays: np.ndarray) -> str:
  h = hashlib.sha1()
  for a in arrays:
    a = np.ascontiguousarray(a)
    h.update(str(a.shape).encode())
    h.update(a.tobytes())
  return h.hexdigest()


class SceneBuilder:
  """Turns shapes into geoms (and mesh assets, shared between identical instances)."""

  def __init__(self, cfg: ConvertConfig, diag: Diagnostics):
    self.cfg, self.diag = cfg, diag
    self.geoms: list[Geom] = []
    self.meshes: dict[str, MeshAsset] = {}
    self.ground = 0
    self.skipped_high = 0
    self.lo = np.full(3, np.inf)
    self.hi = np.full(3, -np.inf)
    self._geom_names: set[str] = set()
    self._mesh_names: set[str] = set()
    self._convex: dict[str, bool | None] = {}
    self._parts: dict[str, list] = {}

  # --- naming ---------------------------------------------------------------------------

  def _geom_name(self, base: str) -> str:
    name, k = base, 1
    while name in self._geom_names:
      name = f"{base}~{k}"
      k += 1
    self._geom_names.add(name)
    return name

  def _mesh_asset(self, key: str, hint: str, points: np.ndarray, tris: np.ndarray, source: str) -> MeshAsset:
    if key in self.meshes:
      return self.meshes[key]
    base = _sanitize(hint)
    name, k = base, 1
    while name.lower() in self._mesh_names:
      name = f"{base}_{k}"
      k += 1
    self._mesh_names.add(name.lower())
    asset = MeshAsset(name, points, tris, source)
    self.meshes[key] = asset
    return asset

  # --- shapes ---------------------------------------------------------------------------

  def add(self, shape: Shape) -> None:
    """Adds the geoms of one shape (see the module docstring for the classes)."""
    lo, hi = shape_bounds(shape)
    ground = self.cfg.ground_height >= 0 and hi[2] <= self.cfg.ground_height
    collide = shape.collide and not ground
    if collide and self.cfg.collide_below is not None and lo[2] > self.cfg.collide_below:
      collide = False
      self.skipped_high += 1
    seen = shape.seen
    if not (seen or collide):
      return
    self.lo, self.hi = np.minimum(self.lo, lo), np.maximum(self.hi, hi)
    if ground:
      self.ground += 1
      cls = "usd_ground"
    else:
      cls = "usd_solid" if seen and collide else ("usd_visual" if seen else "usd_collision")
    name = self._geom_name(shape.path.lstrip("/") or "root")
    if shape.kind == "mesh":
      self._mesh(shape, name, seen or ground, collide, ground)
    elif not self._primitive(shape, name, cls):
      self._mesh(self._as_mesh(shape), name, seen or ground, collide, ground)

  def _primitive(self, shape: Shape, name: str, cls: str) -> bool:
    """Emits a MuJoCo primitive; False when the transform (shear, non-uniform scale) needs a mesh."""
    a, t = shape.xform[:3, :3], shape.xform[:3, 3]
    s = np.asarray(shape.size, dtype=np.float64)
    rgba = shape.rgba
    if shape.kind == "sphere":
      u, sv, _ = np.linalg.svd(a)
      if np.ptp(sv) <= _EQ * sv.max():
        self.geoms.append(Geom(name, cls, "sphere", t, None, np.array([s[0] * sv.mean()]), rgba=rgba))
      else:
        if np.linalg.det(u) < 0:
          u[:, 0] = -u[:, 0]
        self.geoms.append(Geom(name, cls, "ellipsoid", t, u, s[0] * sv, rgba=rgba))
      return True
    os_ = orthogonal_scale(a)
    if os_ is None:
      return False
    r, sc = os_
    if shape.kind == "box":
      self.geoms.append(Geom(name, cls, "box", t, r, s * sc, rgba=rgba))
      return True
    round_xy = abs(sc[0] - sc[1]) <= _EQ * sc.max()
    if shape.kind == "cylinder" and round_xy:
      self.geoms.append(Geom(name, cls, "cylinder", t, r, np.array([s[0] * sc[0], s[1] * sc[2]]), rgba=rgba))
      return True
    if shape.kind == "capsule" and round_xy and abs(sc[2] - sc[0]) <= _EQ * sc.max():
      self.geoms.append(Geom(name, cls, "capsule", t, r, np.array([s[0] * sc[0], s[1] * sc[2]]), rgba=rgba))
      return True
    return False

  def _as_mesh(self, shape: Shape) -> Shape:
    """A convex mesh of a primitive (for transforms MuJoCo's primitives cannot express)."""
    s, n = shape.size, self.cfg.segments
    if shape.kind == "box":
      v, f = box_mesh(np.asarray(s))
    elif shape.kind == "cylinder":
      v, f = tessellate_frustum(s[0], s[0], 2 * s[1], n)
    else:
      v, f = tessellate_capsule(s[0], s[1], n)
    return Shape(
      shape.path, "mesh", shape.xform, points=v, tris=f, convex=True, rgba=shape.rgba, seen=shape.seen, collide=shape.collide, source=shape.source
    )

  def _mesh(self, shape: Shape, name: str, seen: bool, collide: bool, ground: bool) -> None:
    a, t = shape.xform[:3, :3], shape.xform[:3, 3]
    r, lin = polar(a)
    key = _key(shape.points, shape.tris, np.round(lin, 10) + 0.0)  # + 0.0: no -0.0 in the key
    v = shape.points @ lin.T
    tris = shape.tris if np.linalg.det(lin) > 0 else shape.tris[:, ::-1].copy()
    centre = (v.min(axis=0) + v.max(axis=0)) / 2
    frame = Rigid(r, t + r @ centre)
    hint = "_".join((shape.source or shape.path).rsplit(":", 1)[-1].split("/")[-2:])
    asset = self._mesh_asset(key, hint, v - centre, tris, shape.source or shape.path)
    rgba = shape.rgba
    if ground or not collide:
      self.geoms.append(Geom(name, "usd_ground" if ground else "usd_visual", "mesh", frame.pos, frame.rot, mesh=asset.name, rgba=rgba))
      return
    mode = self._collision_mode(shape, key, asset)
    if mode == "hull":
      self.geoms.append(Geom(name, "usd_solid" if seen else "usd_collision", "mesh", frame.pos, frame.rot, mesh=asset.name, rgba=rgba))
      return
    if seen:
      self.geoms.append(Geom(name, "usd_visual", "mesh", frame.pos, frame.rot, mesh=asset.name, rgba=rgba))
    for k, part in enumerate(self._collision_parts(mode, key, asset)):
      pname = self._geom_name(f"{name}#c{k}")
      if isinstance(part, MeshAsset):
        self.geoms.append(Geom(pname, "usd_collision", "mesh", frame.pos, frame.rot, mesh=part.name, rgba=rgba))
      else:
        kind, local, size = part
        w = frame.compose(local)
        self.geoms.append(Geom(pname, "usd_collision", kind, w.pos, w.rot, np.asarray(size), rgba=rgba))

  def _collision_mode(self, shape: Shape, key: str, asset: MeshAsset) -> str:
    """hull (the mesh itself collides), obb, sphere, coacd or boxes."""
    mode = shape.approximation
    if mode == "decompose":
      return self.cfg.collision if self.cfg.collision != "hull" else "coacd"
    if mode:
      return mode
    if key not in self._convex:
      self._convex[key] = True if shape.convex else is_convex(asset.points, asset.tris)
    convex = self._convex[key]
    if convex is None:
      return "obb"
    return "hull" if convex else self.cfg.collision

  def _collision_parts(self, mode: str, key: str, asset: MeshAsset) -> list:
    """Collision parts in the mesh frame: MeshAssets, or (type, Rigid, size) primitives."""
    ck = f"{key}:{mode}"
    if ck in self._parts:
      return self._parts[ck]
    pts = asset.points
    if mode == "obb":
      frame, half = oriented_box(pts, min_half=_THIN)
      parts: list = [("box", frame, half)]
    elif mode == "sphere":
      c = (pts.min(axis=0) + pts.max(axis=0)) / 2
      parts = [("sphere", Rigid(np.eye(3), c), [float(np.linalg.norm(pts - c, axis=1).max())])]
    else:
      hulls = self._decompose(asset)
      if mode == "boxes":
        parts = []
        for hv, _ in hulls:
          frame, half = oriented_box(hv, min_half=_THIN)
          parts.append(("box", frame, half))
      else:
        parts = [
          self._mesh_asset(_key(hv, hf), f"{asset.name}_c{k}", hv, hf, f"{asset.source} (convex part {k})") for k, (hv, hf) in enumerate(hulls)
        ]
    self._parts[ck] = parts
    return parts

  def _decompose(self, asset: MeshAsset) -> list[tuple[np.ndarray, np.ndarray]]:
    """CoACD's convex parts of a mesh (each part as its own convex hull)."""
    import coacd

    coacd.set_log_level("error")
    cfg = self.cfg
    parts = coacd.run_coacd(
      coacd.Mesh(asset.points, asset.tris),
      threshold=cfg.coacd_threshold,
      max_convex_hull=cfg.coacd_max_parts,
      max_ch_vertex=cfg.max_hull_vertices,
      decimate=True,
      seed=cfg.coacd_seed,
    )
    out = [(np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)) for v, f in parts if len(f) >= 4]
    if not out:
      self.diag.warn(f"{asset.source}: convex decomposition returned no parts; colliding with the convex hull instead")
      return [(asset.points, asset.tris)]
    return out

  def add_floor_if_missing(self) -> None:
    """A ground plane under the scene's extent when the stage has no ground prim."""
    if not self.cfg.floor or self.ground or not np.all(np.isfinite(self.lo)):
      return
    c = (self.lo[:2] + self.hi[:2]) / 2
    half = (self.hi[:2] - self.lo[:2]) / 2 + 1.0
    g = Geom(
      self._geom_name("floor"),
      "usd_ground",
      "plane",
      np.array([c[0], c[1], 0.0]),
      None,
      np.array([half[0], half[1], 0.1]),
      rgba=(0.8, 0.8, 0.78, 1.0),
    )
    self.geoms.insert(0, g)


# --- text -------------------------------------------------------------------------------


def _fmt(v) -> str:
  out = []
  for x in np.atleast_1d(np.asarray(v, dtype=np.float64)):
    s = f"{x:.12g}"
    out.append("0" if s in ("-0", "0") else s)
  return " ".join(out)


def _is_identity(r: np.ndarray | None) -> bool:
  return r is None or np.allclose(r, np.eye(3), atol=1e-15, rtol=0)


def build_xml(
  model: str,
  source: str,
  geoms: list[Geom],
  meshes: list[MeshAsset],
  spawns: list[tuple[str, tuple[float, float, float, float]]],
  meshdir: str | None,
) -> str:
  """The MJCF text of a converted scene."""
  root = ET.Element("mujoco", model=model)
  root.append(ET.Comment(f" generated by aslam usd2mjcf from {xml_comment_text(source)}; do not edit by hand "))
  comp = ET.SubElement(root, "compiler", angle="radian")
  if meshdir:
    comp.set("meshdir", meshdir)
  ET.SubElement(ET.SubElement(root, "visual"), "global", offwidth="1280", offheight="960")
  default = ET.SubElement(root, "default")
  ET.SubElement(default, "mesh", inertia="shell")
  for cls, attrs in GEOM_CLASSES.items():
    ET.SubElement(ET.SubElement(default, "default", {"class": cls}), "geom", attrs)
  if meshes:
    asset = ET.SubElement(root, "asset")
    for m in meshes:
      ET.SubElement(asset, "mesh", name=m.name, file=m.file)
  world = ET.SubElement(root, "worldbody")
  ET.SubElement(world, "light", pos="0 0 8", dir="0 0 -1", directional="true", diffuse="0.8 0.8 0.8")
  for g in geoms:
    e = ET.SubElement(world, "geom", name=g.name)
    e.set("class", g.cls)
    e.set("type", g.type)
    if g.mesh:
      e.set("mesh", g.mesh)
    if g.size is not None:
      e.set("size", _fmt(g.size))
    e.set("pos", _fmt(g.pos))
    if not _is_identity(g.rot):
      e.set("quat", _fmt(mat_to_quat(g.rot)))
    if g.rgba is not None:
      e.set("rgba", _fmt(np.round(g.rgba, 4)))
  used: set[str] = set()
  for path, (x0, y0, x1, y1) in spawns:
    base = path.rsplit("]", 1)[-1].rsplit("/", 1)[-1]
    base = base if base.startswith("spawn") else f"spawn_{base}"  # aslam.scenes: site names starting 'spawn'

    name, k = base, 1
    while name in used:
      name, k = f"{base}_{k}", k + 1
    used.add(name)
    ET.SubElement(
      world,
      "site",
      name=name,
      type="box",
      pos=_fmt([(x0 + x1) / 2, (y0 + y1) / 2, 0.005]),
      size=_fmt([(x1 - x0) / 2, (y1 - y0) / 2, 0.005]),
      group="5",
      rgba="0.2 0.8 0.2 0.15",
    )
  ET.indent(root, space="  ")
  return ET.tostring(root, encoding="unicode") + "\n"


def obj_text(asset: MeshAsset) -> str:
  """A Wavefront OBJ of one mesh asset (float32-exact vertices, 1-based faces)."""
  head = f"# aslam usd2mjcf: {one_line_text(asset.source)}\n# {len(asset.points)} vertices, {len(asset.tris)} triangles\n"
  v = "\n".join(f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in asset.points)
  f = "\n".join(f"f {a} {b} {c}" for a, b, c in (asset.tris + 1))
  return head + v + "\n" + f + "\n"
