"""Reading a composed USD stage into shapes: world placement (metres, Z-up), kind, colour, roles.

Composition (references, payloads, sublayers, inherits, variants, instanceable prims) is
USD's own: the stage is opened with every payload loaded and traversed through instance
proxies, so instanced prims are converted like any other. Local-to-world transforms come
from ``UsdGeom.XformCache`` (any xformOp stack, ``!resetXformStack!`` included), then the
stage's ``metersPerUnit`` and ``upAxis`` map them to metres, Z up.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Tf, Usd, UsdGeom, UsdPhysics, UsdShade

from aslam.usd.config import ConvertConfig, Diagnostics, UsdConversionError
from aslam.usd.geometry import axis_frame, clean_triangles, tessellate_frustum, triangulate

__all__ = ["Shape", "StageScene", "read_stage", "USD_SUFFIXES", "SPAWN_ATTR"]

USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
SPAWN_ATTR = "aslam:spawn"
DEFAULT_RGBA = (0.7, 0.7, 0.7, 1.0)
_APPROX = {"convexHull": "hull", "boundingCube": "obb", "boundingSphere": "sphere", "convexDecomposition": "decompose"}


@dataclass
class Shape:
  """One gprim, placed in the output frame.

  ``xform`` maps the canonical local shape to the output frame (4x4, metres, Z up):
  box: half sizes ``size`` about the origin; sphere: radius ``size[0]``; cylinder and
  capsule: radius ``size[0]`` and half length ``size[1]`` along +z; mesh: ``points`` and
  ``tris`` as given.
  """

  path: str
  kind: str
  xform: np.ndarray
  size: tuple[float, ...] = ()
  points: np.ndarray | None = None
  tris: np.ndarray | None = None
  convex: bool = False
  """Known convex by construction (a tessellated cone)."""
  rgba: tuple[float, float, float, float] = DEFAULT_RGBA
  seen: bool = True
  """The lidar sees it (geom group 0)."""
  collide: bool = True
  approximation: str | None = None
  """Collision approximation asked by PhysicsMeshCollisionAPI: hull, obb, sphere or decompose."""
  source: str = ""
  """Layer file name and path of the prim's defining spec ('pallet.usda:/Pallet/Mesh'); names shared mesh assets."""


@dataclass
class StageScene:
  shapes: list[Shape]
  spawns: list[tuple[str, tuple[float, float, float, float]]]
  meters_per_unit: float
  up_axis: str
  hidden_skipped: int


def _first_line(e: Exception) -> str:
  lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
  msgs = [ln.split(" : ", 1)[-1].strip("'") for ln in lines]
  return "; ".join(msgs) or type(e).__name__


def open_stage(path: Path, cfg: ConvertConfig, diag: Diagnostics) -> Usd.Stage:
  """Opens and composes a stage; missing or unreadable layers raise UsdConversionError."""
  if not path.exists():
    raise UsdConversionError(f"USD file not found: {path}")
  if path.is_dir():
    raise UsdConversionError(f"USD input is a folder, not a file: {path}")
  if path.suffix.lower() not in USD_SUFFIXES:
    raise UsdConversionError(f"{path}: not a USD file (expected {', '.join(USD_SUFFIXES)})")
  try:
    stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
  except Tf.ErrorException as e:
    raise UsdConversionError(f"cannot read USD layer {path}: {_first_line(e)}") from None
  if stage is None:
    raise UsdConversionError(f"cannot read USD layer {path}")
  errors = [" ".join(str(e).split()) for e in stage.GetCompositionErrors()]
  if errors and not cfg.allow_missing_layers:
    raise UsdConversionError(f"{path}: {len(errors)} composition error(s): " + " | ".join(errors) + " (allow_missing_layers converts without them)")
  for err in errors:
    diag.warn(f"{path}: composition error: {err}")
  _check_layer_units(stage, diag)
  for key, fallback, opt in (
    ("metersPerUnit", "0.01 (centimetres)", cfg.meters_per_unit),
    ("upAxis", "'Y'", None if cfg.up_axis == "auto" else cfg.up_axis),
  ):
    if opt is None and not stage.HasAuthoredMetadata(key):
      diag.warn(f"{path}: the stage declares no {key}; using USD's fallback {fallback} (override it in the options if that is wrong)")
  return stage


def _check_layer_units(stage: Usd.Stage, diag: Diagnostics) -> None:
  """Warns when a used layer declares other units or up axis than the stage: USD does not rescale them."""
  root = stage.GetRootLayer()
  mine = {k: root.pseudoRoot.GetInfo(k) if root.pseudoRoot.HasInfo(k) else None for k in ("metersPerUnit", "upAxis")}
  for layer in stage.GetUsedLayers():
    if layer == root or layer.anonymous:
      continue
    for key, value in mine.items():
      if layer.pseudoRoot.HasInfo(key):
        theirs = layer.pseudoRoot.GetInfo(key)
        ours = value if value is not None else (0.01 if key == "metersPerUnit" else "Y")
        if theirs != ours:
          diag.warn(
            f"layer {layer.identifier} has {key} {theirs!r} but the stage has {ours!r}: USD composes it unscaled, so it is converted in the stage's {key}"
          )


def stage_frame(stage: Usd.Stage, cfg: ConvertConfig) -> tuple[np.ndarray, float, str]:
  """The 4x4 map from stage coordinates to metres, Z up; and the units and up axis used."""
  mpu = cfg.meters_per_unit or float(UsdGeom.GetStageMetersPerUnit(stage))
  up = cfg.up_axis if cfg.up_axis != "auto" else str(UsdGeom.GetStageUpAxis(stage))
  c = np.diag([mpu, mpu, mpu, 1.0])
  if up == "Y":  # +90 deg about x: y -> z, z -> -y
    c = c @ np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
  return c, mpu, up


# Transforms of gprims are computed in USD's row-vector convention (p' = p M); `Place`
# post-multiplies a prim's local-to-world matrix (used for point-instanced prototypes).
Place = Callable[[Gf.Matrix4d], Gf.Matrix4d]


class _Reader:
  def __init__(self, stage: Usd.Stage, cfg: ConvertConfig, diag: Diagnostics):
    self.stage, self.cfg, self.diag = stage, cfg, diag
    self.time = Usd.TimeCode(cfg.time) if cfg.time is not None else Usd.TimeCode.EarliestTime()
    self.xcache = UsdGeom.XformCache(self.time)
    self.frame, self.mpu, self.up = stage_frame(stage, cfg)
    self.predicate = Usd.TraverseInstanceProxies(Usd.PrimIsActive & Usd.PrimIsDefined & Usd.PrimIsLoaded & ~Usd.PrimIsAbstract)
    self.uses_api = cfg.use_collision_api and any(p.HasAPI(UsdPhysics.CollisionAPI) for p in Usd.PrimRange(stage.GetPseudoRoot(), self.predicate))
    self.shapes: list[Shape] = []
    self.spawns: list[tuple[str, tuple[float, float, float, float]]] = []
    self.hidden_skipped = 0
    self.prims = self.instances = self.total_vertices = 0
    """Counters of the size limits (ConvertConfig.max_*)."""

  def _limit(self, count: int, name: str, what: str, path: str) -> None:
    """UsdConversionError when ``count`` exceeds ``cfg.<name>``, naming the prim and the option."""
    limit = getattr(self.cfg, name)
    if count > limit:
      flag = "--" + name.replace("_", "-")
      raise UsdConversionError(
        f"{path}: {what} {count:,} exceeds {name}={limit:,} (a size limit against hostile or runaway stages; raise it with {flag})"
      )

  # --- traversal ------------------------------------------------------------------------

  def run(self) -> StageScene:
    self.walk(self.stage.GetPseudoRoot(), None, lambda p: p)
    return StageScene(self.shapes, self.spawns, self.mpu, self.up, self.hidden_skipped)

  def walk(self, start: Usd.Prim, place: Place | None, rename: Callable[[str], str]) -> None:
    it = iter(Usd.PrimRange(start, self.predicate))
    for prim in it:
      if prim.IsPseudoRoot():
        continue
      path = str(prim.GetPath())
      self.prims += 1
      self._limit(self.prims, "max_prims", "prims traversed", rename(path))
      if self.cfg.exclude and any(fnmatch.fnmatchcase(path, pat) for pat in self.cfg.exclude):
        it.PruneChildren()
        continue
      attr = prim.GetAttribute(SPAWN_ATTR)
      if attr and attr.Get(self.time):
        self.spawn(prim, place, rename(path))
        it.PruneChildren()
      elif prim.IsA(UsdGeom.PointInstancer):
        self.instancer(prim, place, rename)
        it.PruneChildren()
      elif prim.IsA(UsdGeom.Gprim):
        self.gprim(prim, place, rename(path))

  def world(self, prim: Usd.Prim, place: Place | None) -> Gf.Matrix4d:
    m = self.xcache.GetLocalToWorldTransform(prim)
    return place(m) if place else m

  def to_output(self, m: Gf.Matrix4d) -> np.ndarray:
    return self.frame @ np.array(m, dtype=np.float64).T

  def instancer(self, prim: Usd.Prim, place: Place | None, rename: Callable[[str], str]) -> None:
    pi = UsdGeom.PointInstancer(prim)
    path = rename(str(prim.GetPath()))
    targets = pi.GetPrototypesRel().GetTargets()
    indices = pi.GetProtoIndicesAttr().Get(self.time)
    if not targets or indices is None or len(indices) == 0:
      self.diag.warn(f"{path}: PointInstancer without prototypes or protoIndices; skipped")
      return
    self.instances += len(indices)
    self._limit(self.instances, "max_instances", "point instances (all PointInstancers so far)", path)
    xforms = pi.ComputeInstanceTransformsAtTime(self.time, self.time, UsdGeom.PointInstancer.IncludeProtoXform, UsdGeom.PointInstancer.IgnoreMask)
    if len(xforms) != len(indices):
      raise UsdConversionError(f"{path}: PointInstancer attributes disagree ({len(indices)} protoIndices, {len(xforms)} transforms)")
    mask = list(pi.ComputeMaskAtTime(self.time)) or [True] * len(indices)
    base = self.world(prim, place)
    for i, (k, x) in enumerate(zip(indices, xforms)):
      if not mask[i]:
        continue
      if not 0 <= k < len(targets):
        raise UsdConversionError(f"{path}: protoIndices[{i}] = {k} but there are {len(targets)} prototypes")
      proto = self.stage.GetPrimAtPath(targets[k])
      if not proto:
        raise UsdConversionError(f"{path}: prototype {targets[k]} does not exist")
      self.walk(proto, _instance_place(self.xcache.GetLocalToWorldTransform(proto).GetInverse(), x, base), _instance_rename(proto, f"{path}[{i}]"))

  def spawn(self, prim: Usd.Prim, place: Place | None, path: str) -> None:
    if not prim.IsA(UsdGeom.Boundable):
      raise UsdConversionError(f"{path}: '{SPAWN_ATTR}' is set on a {prim.GetTypeName() or 'typeless'} prim; mark a Cube (or other boundable)")
    purposes = [UsdGeom.Tokens.default_, UsdGeom.Tokens.render, UsdGeom.Tokens.proxy, UsdGeom.Tokens.guide]
    box = UsdGeom.BBoxCache(self.time, purposes, useExtentsHint=False).ComputeUntransformedBound(prim).ComputeAlignedRange()
    if box.IsEmpty():
      raise UsdConversionError(f"{path}: spawn prim has an empty extent")
    lo, hi = np.array(box.GetMin()), np.array(box.GetMax())
    corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    w = corners @ self.to_output(self.world(prim, place)).T
    x0, y0 = w[:, :2].min(axis=0)
    x1, y1 = w[:, :2].max(axis=0)
    if x1 - x0 <= 0 or y1 - y0 <= 0:
      raise UsdConversionError(f"{path}: spawn region has no area in the ground plane")
    self.spawns.append((path, (float(x0), float(y0), float(x1), float(y1))))

  # --- gprims ---------------------------------------------------------------------------

  def gprim(self, prim: Usd.Prim, place: Place | None, path: str) -> None:
    img = UsdGeom.Imageable(prim)
    purpose = str(img.ComputePurpose())
    invisible = img.ComputeVisibility(self.time) == UsdGeom.Tokens.invisible
    hidden = (invisible and not self.cfg.include_invisible) or purpose not in self.cfg.purposes
    api = self.collision_api(prim) if self.uses_api else None
    seen, collide = True, api if self.uses_api else True
    if hidden:
      if not (self.cfg.hidden_colliders and api):
        self.hidden_skipped += 1
        return
      seen, collide = False, True
    kind = prim.GetTypeName()
    xf = self.to_output(self.world(prim, place))
    a = xf[:3, :3]
    det = float(np.linalg.det(a))
    if not np.all(np.isfinite(xf)):
      raise UsdConversionError(f"{path}: non-finite transform {xf[:3].tolist()}")
    if abs(det) <= 1e-12 * max(float(np.abs(a).max()), 1e-300) ** 3:
      raise UsdConversionError(f"{path}: zero scale (its transform collapses it: det {det:.3g}); fix or deactivate the prim")
    if det < 0:
      self.diag.warn(f"{path}: negative scale mirrors the prim; converted as its exact mirror image")
    shape = self.make_shape(prim, kind, path, xf)
    if shape is None:
      return
    self._limit(len(self.shapes) + 1, "max_geoms", "shapes", path)
    shape.rgba = self.rgba(prim)
    stack = prim.GetPrimStack()
    shape.source = f"{Path(stack[-1].layer.identifier).name}:{stack[-1].path}" if stack else path
    shape.seen, shape.collide = seen, bool(collide)
    if kind == "Mesh" and prim.HasAPI(UsdPhysics.MeshCollisionAPI):
      token = UsdPhysics.MeshCollisionAPI(prim).GetApproximationAttr().Get(self.time)
      shape.approximation = _APPROX.get(str(token)) if token else None
    self.shapes.append(shape)

  def collision_api(self, prim: Usd.Prim) -> bool | None:
    """The collisionEnabled value of the nearest CollisionAPI on the prim or an ancestor; None if none."""
    p = prim
    while p and not p.IsPseudoRoot():
      if p.HasAPI(UsdPhysics.CollisionAPI):
        v = UsdPhysics.CollisionAPI(p).GetCollisionEnabledAttr().Get(self.time)
        return True if v is None else bool(v)
      p = p.GetParent()
    return None

  def _attr(self, prim: Usd.Prim, name: str, path: str) -> float:
    v = prim.GetAttribute(name).Get(self.time)
    if v is None or not np.isfinite(v):
      raise UsdConversionError(f"{path}: attribute {name} has no usable value ({v!r})")
    return float(v)

  def _axis(self, prim: Usd.Prim, path: str) -> np.ndarray:
    axis = str(prim.GetAttribute("axis").Get(self.time) or "Z")
    if axis not in ("X", "Y", "Z"):
      raise UsdConversionError(f"{path}: axis must be X, Y or Z, got {axis!r}")
    r = np.eye(4)
    r[:3, :3] = axis_frame(axis)
    return r

  def _positive(self, path: str, **vals: float) -> bool:
    bad = {k: v for k, v in vals.items() if not v > 0}
    if bad:
      self.diag.warn(f"{path}: degenerate prim ({', '.join(f'{k} {v:g}' for k, v in bad.items())}); skipped")
    return not bad

  def make_shape(self, prim: Usd.Prim, kind: str, path: str, xf: np.ndarray) -> Shape | None:
    """The canonical shape of a supported gprim type; warns and returns None for the rest."""
    if kind == "Cube":
      size = self._attr(prim, "size", path)
      return Shape(path, "box", xf, (size / 2,) * 3) if self._positive(path, size=size) else None
    if kind == "Sphere":
      r = self._attr(prim, "radius", path)
      return Shape(path, "sphere", xf, (r,)) if self._positive(path, radius=r) else None
    if kind in ("Cylinder", "Capsule", "Cone", "Cylinder_1", "Capsule_1"):
      return self.round_shape(prim, kind, path, xf @ self._axis(prim, path))
    if kind == "Mesh":
      mesh = self.mesh(prim, path)
      return Shape(path, "mesh", xf, points=mesh[0], tris=mesh[1]) if mesh else None
    self.diag.warn(f"{path}: unsupported prim type {kind or '(typeless gprim)'}; skipped")
    return None

  def round_shape(self, prim: Usd.Prim, kind: str, path: str, xf: np.ndarray) -> Shape | None:
    h = self._attr(prim, "height", path)
    if kind.endswith("_1"):
      r0, r1 = self._attr(prim, "radiusBottom", path), self._attr(prim, "radiusTop", path)
    else:
      r0 = r1 = self._attr(prim, "radius", path)
    if kind == "Cone":
      if not self._positive(path, radius=r0, height=h):
        return None
      v, f = tessellate_frustum(r0, 0.0, h, self.cfg.segments)
      return Shape(path, "mesh", xf, points=v, tris=f, convex=True)
    if kind.startswith("Capsule"):
      if abs(r0 - r1) > 1e-9 * max(r0, r1):
        self.diag.warn(f"{path}: capsule with unequal radii ({r0:g}, {r1:g}) is not supported; skipped")
        return None
      return Shape(path, "capsule", xf, (r0, h / 2)) if self._positive(path, radius=r0, height=h) else None
    if abs(r0 - r1) > 1e-9 * max(r0, r1):  # a frustum
      if not self._positive(path, radius=max(r0, r1), height=h) or min(r0, r1) < 0:
        return None
      v, f = tessellate_frustum(r0, r1, h, self.cfg.segments)
      return Shape(path, "mesh", xf, points=v, tris=f, convex=True)
    return Shape(path, "cylinder", xf, (r0, h / 2)) if self._positive(path, radius=r0, height=h) else None

  def mesh(self, prim: Usd.Prim, path: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Points and triangles of a Mesh prim; malformed topology raises, degenerate faces warn."""
    m = UsdGeom.Mesh(prim)
    pts = m.GetPointsAttr().Get(self.time)
    counts = m.GetFaceVertexCountsAttr().Get(self.time)
    idx = m.GetFaceVertexIndicesAttr().Get(self.time)
    if pts is None or len(pts) == 0 or counts is None or len(counts) == 0 or idx is None or len(idx) == 0:
      self.diag.warn(f"{path}: degenerate mesh (no points or no faces); skipped")
      return None
    self._limit(len(pts), "max_mesh_vertices", "mesh points", path)
    self._limit(len(counts), "max_mesh_faces", "mesh faces", path)
    self.total_vertices += len(pts)
    self._limit(self.total_vertices, "max_total_vertices", "mesh points over the stage", path)
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(counts, dtype=np.int64)
    idx = np.asarray(idx, dtype=np.int64)
    if not np.all(np.isfinite(pts)):
      raise UsdConversionError(f"{path}: mesh points contain NaN or infinity")
    if np.any(counts < 0) or int(counts.sum()) != len(idx):
      raise UsdConversionError(f"{path}: malformed mesh: faceVertexCounts sum to {int(counts.sum())} but faceVertexIndices has {len(idx)} entries")
    if idx.min() < 0 or idx.max() >= len(pts):
      raise UsdConversionError(f"{path}: malformed mesh: faceVertexIndices range [{idx.min()}, {idx.max()}] but there are {len(pts)} points")
    holes = {int(i) for i in (m.GetHoleIndicesAttr().Get(self.time) or [])}
    tris, short = triangulate(pts, counts, idx, holes)
    if str(m.GetOrientationAttr().Get(self.time)) == UsdGeom.Tokens.leftHanded:
      tris = tris[:, ::-1].copy()
    pts, tris, dropped = clean_triangles(pts, tris)
    if len(tris) == 0:
      self.diag.warn(f"{path}: degenerate mesh (no face with positive area); skipped")
      return None
    if short or dropped:
      self.diag.warn(f"{path}: dropped {short} faces with fewer than 3 vertices and {dropped} zero-area triangles")
    return pts, tris

  def rgba(self, prim: Usd.Prim) -> tuple[float, float, float, float]:
    """displayColor (+ displayOpacity), inherited; else the bound UsdPreviewSurface's diffuseColor."""
    api = UsdGeom.PrimvarsAPI(prim)
    color = self._primvar_mean(api, "displayColor")
    opacity = self._primvar_mean(api, "displayOpacity")
    if color is None:
      color, mat_opacity = self._material_color(prim)
      opacity = opacity if opacity is not None else mat_opacity
    rgb = color if color is not None else DEFAULT_RGBA[:3]
    alpha = float(opacity[0]) if opacity is not None else 1.0
    return (*[float(np.clip(c, 0, 1)) for c in rgb[:3]], float(np.clip(alpha, 0, 1)))

  def _primvar_mean(self, api: UsdGeom.PrimvarsAPI, name: str) -> np.ndarray | None:
    pv = api.FindPrimvarWithInheritance(name)
    if not pv or not pv.HasAuthoredValue():
      return None
    vals = pv.ComputeFlattened(self.time)
    if vals is None or len(vals) == 0:
      return None
    return np.atleast_1d(np.asarray(vals, dtype=np.float64).reshape(len(vals), -1).mean(axis=0))

  def _material_color(self, prim: Usd.Prim) -> tuple[np.ndarray | None, np.ndarray | None]:
    mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if not mat:
      return None, None
    shader = mat.ComputeSurfaceSource()[0]
    if not shader:
      return None, None
    out = []
    for name in ("diffuseColor", "opacity"):
      inp = shader.GetInput(name)
      v = inp.Get(self.time) if inp and not inp.HasConnectedSource() else None
      out.append(None if v is None else np.atleast_1d(np.asarray(v, dtype=np.float64)))
    return out[0], out[1]


def _instance_place(inv_root: Gf.Matrix4d, instance: Gf.Matrix4d, instancer: Gf.Matrix4d) -> Place:
  """World matrix of a prim under a point-instanced prototype: its placement relative to the
  prototype root, then the instance transform (which includes the root's own xform), then the instancer."""
  return lambda m: m * inv_root * instance * instancer


def _instance_rename(proto: Usd.Prim, prefix: str) -> Callable[[str], str]:
  root = str(proto.GetPath())
  name = proto.GetName()
  return lambda p: f"{prefix}/{name}{p[len(root) :]}"


def read_stage(path: Path, cfg: ConvertConfig, diag: Diagnostics) -> StageScene:
  """Opens ``path`` and returns its shapes and spawn regions in metres, Z up."""
  stage = open_stage(path, cfg, diag)
  return _Reader(stage, cfg, diag).run()
