"""USD -> MJCF converter: synthetic stages with analytic answers, bad input, third-party files.

Expected poses are composed here from the authored xformOp values with plain numpy
(column vectors: xformOpOrder [a, b, c] gives M = A @ B @ C), independent of USD's and the
converter's transform code; lidar distances are analytic ray-polygon intersections.
"""

from __future__ import annotations

import math
import subprocess
import sys
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, Vt

from aslam.usd import ConvertConfig, UsdConversionError, UsdConversionWarning, convert_usd

REPO = Path(__file__).resolve().parent.parent

# --- analytic transforms ----------------------------------------------------------------


def T(x: float, y: float, z: float) -> np.ndarray:
  m = np.eye(4)
  m[:3, 3] = (x, y, z)
  return m


def S(x: float, y: float, z: float) -> np.ndarray:
  return np.diag([x, y, z, 1.0])


def R(axis: str, deg: float) -> np.ndarray:
  c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
  i, j = {"X": (1, 2), "Y": (2, 0), "Z": (0, 1)}[axis]
  m = np.eye(4)
  m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
  return m


def Q(w: float, x: float, y: float, z: float) -> np.ndarray:
  m = np.eye(4)
  m[:3, :3] = [
    [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ]
  return m


Y_UP = R("X", 90)
"""Y-up stage coordinates to Z-up: +90 deg about x."""


def add_ops(xf: UsdGeom.Xformable, ops: list[tuple[str, tuple]]) -> np.ndarray:
  """Authors xformOps in order and returns the analytic local matrix."""
  m = np.eye(4)
  for kind, v in ops:
    if kind == "translate":
      xf.AddTranslateOp().Set(Gf.Vec3d(*v))
      m = m @ T(*v)
    elif kind == "scale":
      xf.AddScaleOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*v))
      m = m @ S(*v)
    elif kind in ("rotateX", "rotateY", "rotateZ"):
      getattr(xf, f"Add{kind[0].upper()}{kind[1:]}Op")(UsdGeom.XformOp.PrecisionDouble).Set(float(v[0]))
      m = m @ R(kind[-1], v[0])
    elif kind.startswith("rotate"):  # rotateXYZ etc.: the first letter's axis is applied first
      order = kind[len("rotate") :]
      getattr(xf, f"AddRotate{order}Op")(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*v))
      angles = dict(zip("XYZ", v))
      r = np.eye(4)
      for axis in order:
        r = R(axis, angles[axis]) @ r
      m = m @ r
    elif kind == "orient":
      xf.AddOrientOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Quatd(v[0], Gf.Vec3d(*v[1:])))
      m = m @ Q(*v)
    elif kind == "matrix":
      a = np.asarray(v, dtype=np.float64)
      xf.AddTransformOp().Set(Gf.Matrix4d(a.T.tolist()))  # USD stores row-vector matrices
      m = m @ a
    else:
      raise ValueError(kind)
  return m


def new_stage(path: Path, up: str = "Z", mpu: float = 1.0) -> Usd.Stage:
  st = Usd.Stage.CreateNew(str(path))
  UsdGeom.SetStageUpAxis(st, up)
  UsdGeom.SetStageMetersPerUnit(st, mpu)
  return st


def stage_frame(up: str, mpu: float) -> np.ndarray:
  return S(mpu, mpu, mpu) @ (Y_UP if up == "Y" else np.eye(4))


def load(xml: Path) -> tuple[mujoco.MjModel, mujoco.MjData]:
  m = mujoco.MjModel.from_xml_path(str(xml))
  d = mujoco.MjData(m)
  mujoco.mj_kinematics(m, d)
  return m, d


def geom(m: mujoco.MjModel, name: str) -> int:
  g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
  assert g >= 0, f"no geom {name}; have {[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(m.ngeom)]}"
  return g


def mesh_world_vertices(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> np.ndarray:
  mid = m.geom_dataid[g]
  v = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + m.mesh_vertnum[mid]].astype(np.float64)
  return v @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]


def assert_box(m, d, name: str, world: np.ndarray, half: float | np.ndarray, tol: float = 1e-6) -> None:
  """The geom is the box world @ [-half, half]^3 (columns compared up to sign)."""
  g = geom(m, name)
  assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
  np.testing.assert_allclose(d.geom_xpos[g], world[:3, 3], atol=tol)
  got = d.geom_xmat[g].reshape(3, 3) * m.geom_size[g]
  want = world[:3, :3] * np.broadcast_to(np.asarray(half, dtype=np.float64), (3,))
  for j in range(3):
    err = min(np.abs(got[:, j] - want[:, j]).max(), np.abs(got[:, j] + want[:, j]).max())
    assert err < tol, f"{name} axis {j}: got {got[:, j]}, want +-{want[:, j]}"


def assert_round(m, d, name: str, world: np.ndarray, kind: int, radius: float, half_len: float, axis: int = 2, tol: float = 1e-6) -> None:
  """A cylinder or capsule: its centre, axis (world column `axis`), radius and half length."""
  g = geom(m, name)
  assert m.geom_type[g] == kind
  np.testing.assert_allclose(d.geom_xpos[g], world[:3, 3], atol=tol)
  a = world[:3, axis] / np.linalg.norm(world[:3, axis])
  z = d.geom_xmat[g].reshape(3, 3)[:, 2]
  assert min(np.abs(z - a).max(), np.abs(z + a).max()) < tol
  np.testing.assert_allclose(m.geom_size[g, :2], [radius, half_len], atol=tol)


def cube(st: Usd.Stage, path: str, size: float, ops: list, color=None) -> np.ndarray:
  c = UsdGeom.Cube.Define(st, path)
  c.CreateSizeAttr(size)
  if color is not None:
    c.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*color)]))
  return add_ops(c, ops)


def l_points(a: float = 2.0, w: float = 0.5, h: float = 0.5) -> tuple[list, list[list[int]]]:
  """An L prism: legs of length a and width w along +x and +y, height h (caps are 6-gons)."""
  ring = [(0, 0), (a, 0), (a, w), (w, w), (w, a), (0, a)]
  n = len(ring)
  pts = [(x, y, 0.0) for x, y in ring] + [(x, y, h) for x, y in ring]
  faces = [list(range(n))[::-1], list(range(n, 2 * n))] + [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
  return pts, faces


def mesh_prim(st: Usd.Stage, path: str, pts: list, faces: list[list[int]], ops: list) -> np.ndarray:
  m = UsdGeom.Mesh.Define(st, path)
  m.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in pts]))
  m.CreateFaceVertexCountsAttr(Vt.IntArray([len(f) for f in faces]))
  m.CreateFaceVertexIndicesAttr(Vt.IntArray([i for f in faces for i in f]))
  return add_ops(m, ops)


def convert(src: Path, out: Path, **kw) -> Path:
  """Converts with the given ConvertConfig options and returns the output path."""
  convert_usd(src, out, ConvertConfig(**kw))
  return out


# --- transforms -------------------------------------------------------------------------


def test_nested_rotated_scaled_xforms(tmp_path: Path) -> None:
  st = new_stage(tmp_path / "nested.usda")
  parent = add_ops(
    UsdGeom.Xform.Define(st, "/World"), [("translate", (1.0, -2.0, 0.5)), ("rotateXYZ", (10.0, 20.0, 30.0)), ("scale", (2.0, 2.0, 2.0))]
  )
  mid = parent @ add_ops(
    UsdGeom.Xform.Define(st, "/World/Mid"), [("orient", (0.5, 0.5, 0.5, 0.5)), ("translate", (0.3, 0.0, -0.2)), ("rotateZ", (45.0,))]
  )
  w_box = mid @ cube(st, "/World/Mid/Box", 0.4, [("rotateZYX", (5.0, -15.0, 25.0)), ("scale", (1.0, 3.0, 0.5))])
  ball = UsdGeom.Sphere.Define(st, "/World/Mid/Ball")
  ball.CreateRadiusAttr(0.1)
  w_sph = mid @ add_ops(ball, [("translate", (0.5, 0.5, 0.5))])
  w_ell = mid @ add_ops(
    UsdGeom.Sphere.Define(st, "/World/Mid/Egg"), [("translate", (-0.5, 0.5, 0.0)), ("rotateY", (30.0,)), ("scale", (1.0, 2.0, 0.5))]
  )
  cyl = UsdGeom.Cylinder.Define(st, "/World/Mid/Pipe")
  cyl.CreateRadiusAttr(0.05)
  cyl.CreateHeightAttr(0.6)
  cyl.CreateAxisAttr("X")
  w_cyl = mid @ add_ops(cyl, [("translate", (0.0, -0.4, 0.1)), ("rotateYXZ", (15.0, 25.0, -40.0)), ("scale", (3.0, 0.5, 0.5))])
  cap = UsdGeom.Capsule.Define(st, "/World/Mid/Pill")
  cap.CreateRadiusAttr(0.04)
  cap.CreateHeightAttr(0.2)
  cap.CreateAxisAttr("Y")
  w_cap = mid @ add_ops(cap, [("translate", (0.2, 0.2, 0.3)), ("rotateX", (70.0,))])
  cone = UsdGeom.Cone.Define(st, "/World/Mid/Cone")
  cone.CreateRadiusAttr(0.1)
  cone.CreateHeightAttr(0.3)
  w_cone = mid @ add_ops(cone, [("translate", (-0.3, -0.3, 0.0)), ("rotateY", (90.0,))])
  mat = T(0.1, 0.2, 0.3) @ R("Z", 60) @ S(1.5, 1.5, 1.5)
  w_mat = mid @ cube(st, "/World/Mid/MatrixBox", 0.2, [("matrix", mat)])
  w_shear = parent @ add_ops(UsdGeom.Xform.Define(st, "/World/Skew"), [("scale", (1.0, 2.0, 1.0))])
  w_shear = w_shear @ cube(st, "/World/Skew/Sheared", 0.3, [("rotateZ", (45.0,))])
  st.GetRootLayer().Save()
  m, d = load(convert(tmp_path / "nested.usda", tmp_path / "nested.xml"))

  assert_box(m, d, "World/Mid/Box", w_box, 0.2)
  assert_box(m, d, "World/Mid/MatrixBox", w_mat, 0.1)
  g = geom(m, "World/Mid/Ball")
  np.testing.assert_allclose(d.geom_xpos[g], w_sph[:3, 3], atol=1e-6)
  np.testing.assert_allclose(m.geom_size[g, 0], 0.1 * np.linalg.norm(w_sph[:3, 0]), atol=1e-6)
  g = geom(m, "World/Mid/Egg")  # a sphere under a non-uniform scale: an ellipsoid
  assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_ELLIPSOID
  np.testing.assert_allclose(d.geom_xpos[g], w_ell[:3, 3], atol=1e-6)
  got = d.geom_xmat[g].reshape(3, 3) @ np.diag(m.geom_size[g])
  np.testing.assert_allclose(got @ got.T, w_ell[:3, :3] @ w_ell[:3, :3].T, atol=1e-6)  # same quadric
  # cylinder axis X: the USD x axis of the prim is the MuJoCo z axis; radius scales by y (=z) scale
  assert_round(
    m, d, "World/Mid/Pipe", w_cyl, mujoco.mjtGeom.mjGEOM_CYLINDER, 0.05 * np.linalg.norm(w_cyl[:3, 1]), 0.3 * np.linalg.norm(w_cyl[:3, 0]), axis=0
  )
  s = np.linalg.norm(w_cap[:3, 0])
  assert_round(m, d, "World/Mid/Pill", w_cap, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.04 * s, 0.1 * s, axis=1)
  # cone: a convex mesh whose vertices map back onto the cone's apex, base centre and rim
  g = geom(m, "World/Mid/Cone")
  assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and m.geom_contype[g] == 1 and m.geom_group[g] == 0
  local = (np.linalg.inv(w_cone) @ np.c_[mesh_world_vertices(m, d, g), np.ones(m.mesh_vertnum[m.geom_dataid[g]])].T).T[:, :3]
  r = np.hypot(local[:, 0], local[:, 1])
  top = np.abs(local[:, 2] - 0.15) < 1e-5
  bottom = np.abs(local[:, 2] + 0.15) < 1e-5
  assert np.all(top | bottom) and np.all(r[top] < 1e-5)
  assert np.all((np.abs(r[bottom] - 0.1) < 1e-5) | (r[bottom] < 1e-5)) and np.sum(np.abs(r[bottom] - 0.1) < 1e-5) >= 16
  # a sheared cube (non-uniform parent scale, rotated child) is exact as a mesh, never a wrong box
  g = geom(m, "World/Skew/Sheared")
  assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
  corners = np.array([[x, y, z, 1.0] for x in (-0.15, 0.15) for y in (-0.15, 0.15) for z in (-0.15, 0.15)]) @ w_shear.T
  got = mesh_world_vertices(m, d, g)
  assert len(got) == 8
  dist = np.linalg.norm(got[:, None, :] - corners[None, :, :3], axis=2)
  assert dist.min(axis=1).max() < 1e-5 and dist.min(axis=0).max() < 1e-5


def test_y_up_and_centimetres(tmp_path: Path) -> None:
  st = new_stage(tmp_path / "yup.usda", up="Y", mpu=0.01)
  w = stage_frame("Y", 0.01) @ cube(st, "/Box", 50.0, [("translate", (100.0, 25.0, -200.0)), ("rotateY", (30.0,))])
  cyl = UsdGeom.Cylinder.Define(st, "/Post")
  cyl.CreateRadiusAttr(10.0)
  cyl.CreateHeightAttr(120.0)
  cyl.CreateAxisAttr("Y")
  wc = stage_frame("Y", 0.01) @ add_ops(cyl, [("translate", (-50.0, 60.0, 30.0))])
  st.GetRootLayer().Save()
  m, d = load(convert(tmp_path / "yup.usda", tmp_path / "yup.xml"))
  assert_box(m, d, "Box", w, 25.0)
  # the numbers, stated plainly: 1 m east, 2 m north (-z in Y-up), 0.25 m up, yawed 30 deg
  np.testing.assert_allclose(d.geom_xpos[geom(m, "Box")], [1.0, 2.0, 0.25], atol=1e-9)
  np.testing.assert_allclose(m.geom_size[geom(m, "Box")], [0.25] * 3, atol=1e-9)
  assert_round(m, d, "Post", wc, mujoco.mjtGeom.mjGEOM_CYLINDER, 0.1, 0.6, axis=1)
  np.testing.assert_allclose(d.geom_xmat[geom(m, "Post")].reshape(3, 3)[:, 2], [0, 0, 1], atol=1e-9)


def test_cylinder_1_frustum_and_capsule_1(tmp_path: Path) -> None:
  st = new_stage(tmp_path / "c1.usda")
  f = UsdGeom.Cylinder_1.Define(st, "/Frustum")
  f.CreateRadiusBottomAttr(0.5)
  f.CreateRadiusTopAttr(0.2)
  f.CreateHeightAttr(1.0)
  wf = add_ops(f, [("translate", (0.0, 0.0, 0.5)), ("rotateX", (30.0,))])
  c = UsdGeom.Cylinder_1.Define(st, "/Round")
  c.CreateRadiusBottomAttr(0.3)
  c.CreateRadiusTopAttr(0.3)
  c.CreateHeightAttr(1.0)
  wc = add_ops(c, [("translate", (2.0, 0.0, 0.5))])
  k = UsdGeom.Capsule_1.Define(st, "/Pill")
  k.CreateRadiusBottomAttr(0.1)
  k.CreateRadiusTopAttr(0.1)
  k.CreateHeightAttr(0.4)
  wk = add_ops(k, [("translate", (-2.0, 0.0, 0.5))])
  st.GetRootLayer().Save()
  m, d = load(convert(tmp_path / "c1.usda", tmp_path / "c1.xml"))
  assert_round(m, d, "Round", wc, mujoco.mjtGeom.mjGEOM_CYLINDER, 0.3, 0.5)
  assert_round(m, d, "Pill", wk, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.1, 0.2)
  g = geom(m, "Frustum")
  local = (np.linalg.inv(wf) @ np.c_[mesh_world_vertices(m, d, g), np.ones(m.mesh_vertnum[m.geom_dataid[g]])].T).T[:, :3]
  r = np.hypot(local[:, 0], local[:, 1])
  rim_b = (np.abs(local[:, 2] + 0.5) < 1e-5) & (r > 1e-5)
  rim_t = (np.abs(local[:, 2] - 0.5) < 1e-5) & (r > 1e-5)
  assert rim_b.sum() >= 16 and rim_t.sum() >= 16 and rim_b.sum() + rim_t.sum() + np.sum(r < 1e-5) == len(r)
  np.testing.assert_allclose(r[rim_b], 0.5, atol=1e-5)
  np.testing.assert_allclose(r[rim_t], 0.2, atol=1e-5)


def test_instanced_references_payloads_and_point_instancer(tmp_path: Path) -> None:
  asset = new_stage(tmp_path / "crate.usda", up="Y", mpu=0.01)
  UsdGeom.Xform.Define(asset, "/Crate")
  body = cube(asset, "/Crate/Body", 40.0, [("translate", (0.0, 20.0, 0.0))])
  UsdPhysics.CollisionAPI.Apply(asset.GetPrimAtPath("/Crate/Body"))
  asset.SetDefaultPrim(asset.GetPrimAtPath("/Crate"))
  asset.GetRootLayer().Save()
  st = new_stage(tmp_path / "yard.usda", up="Y", mpu=0.01)
  UsdGeom.Xform.Define(st, "/Yard")
  want = {}
  for k, (x, z, yaw) in enumerate([(0.0, 0.0, 0.0), (150.0, -80.0, 90.0), (-120.0, 60.0, 33.0)]):
    xf = UsdGeom.Xform.Define(st, f"/Yard/Crate_{k}")
    xf.GetPrim().GetReferences().AddReference("./crate.usda")
    xf.GetPrim().SetInstanceable(True)
    want[f"Yard/Crate_{k}/Body"] = add_ops(xf, [("translate", (x, 0.0, z)), ("rotateY", (yaw,))]) @ body
  xf = UsdGeom.Xform.Define(st, "/Yard/Loaded")
  xf.GetPrim().GetPayloads().AddPayload("./crate.usda")
  want["Yard/Loaded/Body"] = add_ops(xf, [("translate", (0.0, 100.0, 0.0))]) @ body
  pi = UsdGeom.PointInstancer.Define(st, "/Yard/Stack")
  proto_root = add_ops(UsdGeom.Xform.Define(st, "/Yard/Stack/Protos/P"), [("translate", (10.0, 0.0, 0.0))])
  proto_child = cube(st, "/Yard/Stack/Protos/P/Cube", 20.0, [("translate", (0.0, 10.0, 0.0))])
  pi.CreatePrototypesRel().SetTargets([Sdf.Path("/Yard/Stack/Protos/P")])
  pi.CreateProtoIndicesAttr(Vt.IntArray([0, 0, 0]))
  pos = [(300.0, 0.0, 0.0), (300.0, 0.0, 100.0), (300.0, 50.0, 200.0)]
  quats = [(1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.5, 0.5, 0.5, 0.5)]  # exact in half precision
  scales = [(1.0, 1.0, 1.0), (2.0, 1.0, 1.0), (1.0, 1.0, 0.5)]
  pi.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in pos]))
  pi.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(q[0], Gf.Vec3h(*q[1:])) for q in quats]))
  pi.CreateScalesAttr(Vt.Vec3fArray([Gf.Vec3f(*s) for s in scales]))
  pi.DeactivateId(1)  # masked out: not converted
  st.GetRootLayer().Save()
  m, d = load(convert(tmp_path / "yard.usda", tmp_path / "yard.xml"))
  frame = stage_frame("Y", 0.01)
  for name, w in want.items():
    assert_box(m, d, name, frame @ w, 20.0)
    assert m.geom_contype[geom(m, name)] == 1
  for i in (0, 2):
    w = frame @ T(*pos[i]) @ Q(*quats[i]) @ S(*scales[i]) @ proto_root @ proto_child
    assert_box(m, d, f"Yard/Stack[{i}]/P/Cube", w, 10.0)
  names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)]
  assert "Yard/Stack[1]/P/Cube" not in names
  assert not any(n.startswith("Yard/Stack/Protos") for n in names)  # prototypes are not drawn in place


def test_usdc_and_usdz_inputs(tmp_path: Path) -> None:
  """The same referencing stage as text (.usda), binary crate (.usdc) and a zip package (.usdz)."""
  from pxr import UsdUtils

  part = new_stage(tmp_path / "part.usda")
  UsdGeom.Xform.Define(part, "/Part")
  local = cube(part, "/Part/Box", 0.5, [("translate", (0.0, 0.0, 0.25)), ("rotateZ", (20.0,))])
  part.SetDefaultPrim(part.GetPrimAtPath("/Part"))
  part.GetRootLayer().Save()
  st = new_stage(tmp_path / "root.usda")
  xf = UsdGeom.Xform.Define(st, "/World/A")
  xf.GetPrim().GetReferences().AddReference("./part.usda")
  w = add_ops(xf, [("translate", (1.0, 2.0, 0.0))]) @ local
  st.GetRootLayer().Save()
  st.GetRootLayer().Export(str(tmp_path / "root.usdc"))
  assert (tmp_path / "root.usdc").read_bytes()[:8] == b"PXR-USDC"
  assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(tmp_path / "root.usda")), str(tmp_path / "root.usdz"))
  m, d = load(convert(tmp_path / "root.usdc", tmp_path / "usdc.xml"))
  assert_box(m, d, "World/A/Box", w, 0.25)
  (tmp_path / "part.usda").unlink()  # the package carries its own copy of the referenced layer
  m, d = load(convert(tmp_path / "root.usdz", tmp_path / "usdz.xml"))
  assert_box(m, d, "World/A/Box", w, 0.25)


# --- meshes -----------------------------------------------------------------------------


def _ray(m: mujoco.MjModel, d: mujoco.MjData, p, v, groups=(0,)) -> float:
  mask = np.zeros(6, dtype=np.uint8)
  mask[list(groups)] = 1
  gid = np.zeros(1, dtype=np.int32)
  return float(mujoco.mj_ray(m, d, np.asarray(p, float), np.asarray(v, float) / np.linalg.norm(v), mask, 1, -1, gid))


def _robot_contacts(scene: Path, x: float, y: float, yaw: float = 0.0) -> int:
  from aslam.scenes import compose_scene

  model, robot = compose_scene(scene)
  data = mujoco.MjData(model)
  data.qpos[list(robot.qpos_adr)] = (x, y, yaw)
  mujoco.mj_kinematics(model, data)
  mujoco.mj_collision(model, data)
  return int(data.ncon)


@pytest.fixture(scope="module")
def l_stage(tmp_path_factory) -> Path:
  """An L prism (legs 2 m x 0.5 m, 0.5 m tall) with its outer corner at (-1, -1)."""
  tmp = tmp_path_factory.mktemp("l")
  st = new_stage(tmp / "l.usda")
  pts, faces = l_points()
  mesh_prim(st, "/L", pts, faces, [("translate", (-1.0, -1.0, 0.0))])
  st.GetRootLayer().Save()
  return tmp / "l.usda"


def test_l_mesh_notch_seen_and_collision_uses_decomposition(l_stage: Path, tmp_path: Path) -> None:
  xml = convert(l_stage, tmp_path / "l.xml")
  m, d = load(xml)
  g = geom(m, "L")
  assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and m.geom_group[g] == 0
  assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0  # exact triangles: for the lidar only
  parts = [i for i in range(m.ngeom) if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "").startswith("L#c")]
  assert len(parts) >= 2
  for i in parts:
    assert (m.geom_group[i], m.geom_contype[i], m.geom_conaffinity[i]) == (3, 1, 2)
  # the L occupies x in [-1, 1] x [-1, -0.5] and [-1, -0.5] x [-1, 1]; the notch is the rest of [-1, 1]^2
  z = 0.182
  assert _ray(m, d, [2.0, 0.2, z], [-1, 0, 0]) == pytest.approx(2.5, abs=1e-5)  # into the notch, onto the inner face x = -0.5
  assert _ray(m, d, [0.2, 2.0, z], [0, -1, 0]) == pytest.approx(2.5, abs=1e-5)
  assert _ray(m, d, [2.0, -0.75, z], [-1, 0, 0]) == pytest.approx(1.0, abs=1e-5)  # the leg's end face x = 1
  assert _ray(m, d, [2.0, 0.2, z], [-1, 0, 0], groups=(3,)) > 2.0  # the collision parts leave the notch open too
  # the 6-gon caps are triangulated without covering the notch: a vertical ray passes through it
  for x, y in ((0.0, -0.2), (0.2, 0.2), (-0.3, 0.5), (0.5, -0.3)):  # mj_ray sees front faces only: cast both ways
    assert _ray(m, d, [x, y, 5.0], [0, 0, -1]) < 0 and _ray(m, d, [x, y, -5.0], [0, 0, 1]) < 0, (x, y)
  assert _ray(m, d, [0.5, -0.75, 5.0], [0, 0, -1]) == pytest.approx(4.5, abs=1e-5)  # the top cap over a leg
  # the robot fits in the notch without contact, and touches the leg when it overlaps it
  assert _robot_contacts(xml, 0.3, 0.3) == 0
  assert _robot_contacts(xml, 0.3, -0.5) > 0
  # the convex hull fills the notch: the same pose collides (that is why it is not the default)
  hull = convert(l_stage, tmp_path / "l_hull.xml", collision="hull")
  assert _robot_contacts(hull, 0.3, 0.3) > 0
  boxes = convert(l_stage, tmp_path / "l_boxes.xml", collision="boxes")
  mb, _ = load(boxes)
  kinds = {int(mb.geom_type[i]) for i in range(mb.ngeom) if (mujoco.mj_id2name(mb, mujoco.mjtObj.mjOBJ_GEOM, i) or "").startswith("L#c")}
  assert kinds == {int(mujoco.mjtGeom.mjGEOM_BOX)}
  assert _robot_contacts(boxes, 0.3, 0.3) == 0 and _robot_contacts(boxes, 0.3, -0.5) > 0


def test_mesh_vertices_quads_ngons_and_mirror(tmp_path: Path) -> None:
  st = new_stage(tmp_path / "m.usda")
  pts, faces = l_points(1.0, 0.3, 0.4)
  w = mesh_prim(st, "/Rot", pts, faces, [("translate", (2.0, 1.0, 0.0)), ("rotateZ", (37.0,)), ("scale", (1.5, 0.5, 1.0))])
  wm = mesh_prim(st, "/Mirror", pts, faces, [("translate", (-2.0, 0.0, 0.0)), ("scale", (-1.0, 1.0, 1.0))])
  left = UsdGeom.Mesh.Define(st, "/LeftHanded")
  quad = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
  left.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in quad]))
  cube_quads = [[0, 1, 2, 3], [4, 7, 6, 5], [0, 4, 5, 1], [1, 5, 6, 2], [2, 6, 7, 3], [3, 7, 4, 0]]  # inward for right-handed
  left.CreateFaceVertexCountsAttr(Vt.IntArray([4] * 6))
  left.CreateFaceVertexIndicesAttr(Vt.IntArray([i for f in cube_quads for i in f]))
  left.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
  add_ops(left, [("translate", (0.0, -3.0, 0.0))])
  st.GetRootLayer().Save()
  with pytest.warns(UsdConversionWarning, match="/Mirror: negative scale"):
    m, d = load(convert(tmp_path / "m.usda", tmp_path / "m.xml"))
  for name, wmat in (("Rot", w), ("Mirror", wm)):
    want = (np.c_[np.array(pts), np.ones(len(pts))] @ wmat.T)[:, :3]
    got = mesh_world_vertices(m, d, geom(m, name))
    dist = np.linalg.norm(got[:, None] - want[None], axis=2)
    assert dist.min(axis=1).max() < 1e-5 and dist.min(axis=0).max() < 1e-5, name
  # quads and 6-gon caps triangulated: 2 * 4 + 6 * 2 = 20 triangles; ray into the notch hits the inner face
  g = geom(m, "Mirror")
  assert m.mesh_facenum[m.geom_dataid[g]] == 20
  # mirrored about x = -2: the notch (x in [0.3, 1] local) is at world x in [-3, -2.3], y in [0.3, 1]
  assert _ray(m, d, [-2.6, 2.0, 0.2], [0, -1, 0]) == pytest.approx(1.7, abs=1e-5)
  # left-handed orientation: the winding is flipped so the closed cube has outward faces (positive volume)
  g = geom(m, "LeftHanded")
  mid = m.geom_dataid[g]
  v = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + m.mesh_vertnum[mid]].astype(np.float64)
  f = m.mesh_face[m.mesh_faceadr[mid] : m.mesh_faceadr[mid] + m.mesh_facenum[mid]]
  vol = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
  assert vol == pytest.approx(1.0, rel=1e-5)


# --- purpose, visibility, physics, colour -----------------------------------------------


def test_purpose_visibility_collision_api_and_colour(tmp_path: Path) -> None:
  st = new_stage(tmp_path / "p.usda")
  for k, name in enumerate(["Render", "Guide", "Proxy", "Hidden", "HiddenCollider", "Visual", "Solid"]):
    cube(st, f"/{name}", 0.5, [("translate", (2.0 * k, 0.0, 0.5))], color=(0.1 * k, 0.5, 1.0))
  UsdGeom.Imageable(st.GetPrimAtPath("/Render")).CreatePurposeAttr("render")
  UsdGeom.Imageable(st.GetPrimAtPath("/Guide")).CreatePurposeAttr("guide")
  UsdGeom.Imageable(st.GetPrimAtPath("/Proxy")).CreatePurposeAttr("proxy")
  UsdGeom.Imageable(st.GetPrimAtPath("/Hidden")).MakeInvisible()
  UsdGeom.Imageable(st.GetPrimAtPath("/HiddenCollider")).MakeInvisible()
  for name in ("Render", "HiddenCollider", "Solid"):
    UsdPhysics.CollisionAPI.Apply(st.GetPrimAtPath(f"/{name}"))
  UsdGeom.Cube(st.GetPrimAtPath("/Solid")).CreateDisplayOpacityAttr(Vt.FloatArray([0.25]))
  st.GetRootLayer().Save()
  m, _ = load(convert(tmp_path / "p.usda", tmp_path / "p.xml"))
  names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g): g for g in range(m.ngeom)}
  assert {"Guide", "Proxy", "Hidden"}.isdisjoint(names)
  flags = {n: (int(m.geom_group[g]), int(m.geom_contype[g]), int(m.geom_conaffinity[g])) for n, g in names.items() if n != "floor"}
  assert flags == {"Render": (0, 1, 2), "HiddenCollider": (3, 1, 2), "Visual": (0, 0, 0), "Solid": (0, 1, 2)}
  np.testing.assert_allclose(m.geom_rgba[names["Solid"]], [0.6, 0.5, 1.0, 0.25], atol=1e-4)
  np.testing.assert_allclose(m.geom_rgba[names["Visual"]], [0.5, 0.5, 1.0, 1.0], atol=1e-4)
  assert m.geom_group[names["floor"]] == 2 and m.geom_contype[names["floor"]] == 0
  m2, _ = load(
    convert(tmp_path / "p.usda", tmp_path / "p2.xml", purposes=("default", "render", "guide"), include_invisible=True, use_collision_api=False)
  )
  names2 = {mujoco.mj_id2name(m2, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m2.ngeom)}
  assert {"Guide", "Hidden", "HiddenCollider"} <= names2 and "Proxy" not in names2
  assert all(m2.geom_contype[g] == 1 for g in range(m2.ngeom) if m2.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX)


def test_ground_rule_spawn_prims_and_mesh_collision_approximation(tmp_path: Path) -> None:
  st = new_stage(tmp_path / "g.usda")
  cube(st, "/Floor", 1.0, [("translate", (0.0, 0.0, -0.05)), ("scale", (10.0, 10.0, 0.1))])
  spawn = cube(st, "/SpawnArea", 1.0, [("translate", (1.0, 2.0, 0.0)), ("rotateZ", (90.0,)), ("scale", (2.0, 1.0, 0.01))])
  st.GetPrimAtPath("/SpawnArea").CreateAttribute("aslam:spawn", Sdf.ValueTypeNames.Bool, custom=True).Set(True)
  pts, faces = l_points()
  mesh_prim(st, "/Crate", pts, faces, [("translate", (3.0, 0.0, 0.0))])
  UsdPhysics.CollisionAPI.Apply(st.GetPrimAtPath("/Crate"))
  UsdPhysics.MeshCollisionAPI.Apply(st.GetPrimAtPath("/Crate")).CreateApproximationAttr("boundingCube")
  UsdPhysics.CollisionAPI.Apply(st.GetPrimAtPath("/Floor"))
  st.GetRootLayer().Save()
  xml = convert(tmp_path / "g.usda", tmp_path / "g.xml", spawn=((-3.0, -3.0, -2.0, -1.0),))
  m, d = load(xml)
  floor = geom(m, "Floor")
  assert (m.geom_group[floor], m.geom_contype[floor], m.geom_conaffinity[floor]) == (2, 0, 0)
  assert "floor" not in {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)}  # no extra plane
  box = geom(m, "Crate#c0")
  assert m.geom_type[box] == mujoco.mjtGeom.mjGEOM_BOX and m.geom_group[box] == 3
  np.testing.assert_allclose(np.sort(m.geom_size[box]), [0.25, 1.0, 1.0], atol=1e-6)
  np.testing.assert_allclose(d.geom_xpos[box], [4.0, 1.0, 0.25], atol=1e-6)
  from aslam.scenes.registry import spawn_regions

  half = np.abs(spawn[:2, :2]) @ [0.5, 0.5]
  want = sorted([[1.0 - half[0], 2.0 - half[1], 1.0 + half[0], 2.0 + half[1]], [-3.0, -3.0, -2.0, -1.0]])
  np.testing.assert_allclose(sorted(spawn_regions(m).tolist()), want, atol=1e-6)


# --- lidar in MJWarp ---------------------------------------------------------------------


def _ray_polygon(o: np.ndarray, u: np.ndarray, poly: np.ndarray) -> float:
  best = np.inf
  for a, b in zip(poly, np.roll(poly, -1, axis=0)):
    e = b - a
    den = u[0] * -e[1] - u[1] * -e[0]
    if abs(den) < 1e-12:
      continue
    w = a - o
    t = (w[0] * -e[1] - w[1] * -e[0]) / den
    s = (u[0] * w[1] - u[1] * w[0]) / den
    if t > 0 and 0 <= s <= 1:
      best = min(best, t)
  return best


def _ray_circle(o: np.ndarray, u: np.ndarray, c: np.ndarray, r: float) -> float:
  w = o - c
  b = w @ u
  disc = b * b - (w @ w - r * r)
  if disc < 0:
    return np.inf
  t = -b - math.sqrt(disc)
  return t if t > 0 else np.inf


@pytest.mark.slow
def test_lidar_distances_y_up_cm_rotated_instanced(tmp_path: Path) -> None:
  """A room authored Y-up in centimetres, yawed and shifted, with instanced walls, an L mesh and a
  column: MJWarp's lidar (BatchSim.true_dist) matches analytic ray casts within 1 cm."""
  from aslam.sim import BatchSim, SimConfig

  wall = new_stage(tmp_path / "wall.usda", up="Y", mpu=0.01)
  UsdGeom.Xform.Define(wall, "/Wall")
  wall_local = cube(wall, "/Wall/Panel", 1.0, [("translate", (0.0, 50.0, 0.0)), ("scale", (100.0, 100.0, 10.0))])
  wall.SetDefaultPrim(wall.GetPrimAtPath("/Wall"))
  wall.GetRootLayer().Save()
  st = new_stage(tmp_path / "room.usda", up="Y", mpu=0.01)
  room = add_ops(UsdGeom.Xform.Define(st, "/Room"), [("translate", (40.0, 0.0, -25.0)), ("rotateY", (28.0,))])
  polys = []
  # walls (scaled in x to length) around a 4 m x 3 m room; in Y-up the floor plane is x-z
  for k, (x, z, yaw, length) in enumerate([(0, 150, 0, 4.1), (0, -150, 0, 4.1), (200, 0, 90, 3.1), (-200, 0, 90, 3.1)]):
    xf = UsdGeom.Xform.Define(st, f"/Room/Wall_{k}")
    xf.GetPrim().GetReferences().AddReference("./wall.usda")
    xf.GetPrim().SetInstanceable(True)
    w = stage_frame("Y", 0.01) @ room @ add_ops(xf, [("translate", (x, 0.0, z)), ("rotateY", (yaw,)), ("scale", (length, 1.0, 1.0))]) @ wall_local
    polys.append(np.array([w @ [sx, -0.5, sz, 1.0] for sx, sz in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5))])[:, :2])
  pts, faces = l_points(120.0, 40.0, 60.0)
  pts = [(x, z, -y) for x, y, z in pts]  # the L prism with its height along +Y
  wl = stage_frame("Y", 0.01) @ room @ mesh_prim(st, "/Room/L", pts, faces, [("translate", (30.0, 0.0, 30.0))])
  ring = [(0, 0), (120, 0), (120, 40), (40, 40), (40, 120), (0, 120)]
  polys.append(np.array([wl @ [x, 0.0, -y, 1.0] for x, y in ring])[:, :2])
  col = UsdGeom.Cylinder.Define(st, "/Room/Column")
  col.CreateRadiusAttr(15.0)
  col.CreateHeightAttr(200.0)
  col.CreateAxisAttr("Y")
  wcol = stage_frame("Y", 0.01) @ room @ add_ops(col, [("translate", (-120.0, 100.0, -80.0))])
  cube(st, "/Room/Floor", 1.0, [("translate", (0.0, -5.0, 0.0)), ("scale", (500.0, 10.0, 400.0))])
  st.GetRootLayer().Save()
  xml = tmp_path / "room.xml"
  report = convert_usd(tmp_path / "room.usda", xml, ConvertConfig(verify_mjwarp=True, spawn=((-0.5, -0.5, 0.5, 0.5),)))
  assert report.geoms["usd_ground"] == 1 and report.meters_per_unit == 0.01 and report.up_axis == "Y"

  sim = BatchSim(SimConfig(scene=str(xml), num_envs=2, device="cpu"))
  poses = np.array([[0.2, -0.3, 0.5], [-0.4, 0.4, -2.0]])
  import torch

  sim.reset(torch.tensor([0, 1]), torch.tensor(poses, dtype=torch.float32))
  got = sim.true_dist.cpu().numpy()
  mount = np.array(sim.robot.lidar_pos[:2])
  for w, (x, y, yaw) in enumerate(poses):
    c, s = math.cos(yaw), math.sin(yaw)
    o = np.array([x + c * mount[0] - s * mount[1], y + s * mount[0] + c * mount[1]])
    for b, a in enumerate(sim.lidar.angles_np.astype(np.float64)):
      u = np.array([math.cos(yaw + a), math.sin(yaw + a)])
      want = min([_ray_polygon(o, u, p) for p in polys] + [_ray_circle(o, u, wcol[:2, 3], 0.15)])
      assert abs(got[w, b] - want) < 0.01, f"world {w} beam {b}: lidar {got[w, b]:.4f} m, analytic {want:.4f} m"


# --- bad input --------------------------------------------------------------------------


def _files(folder: Path) -> set[str]:
  return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def test_missing_unreadable_and_wrong_files(tmp_path: Path) -> None:
  out = tmp_path / "out" / "x.xml"
  with pytest.raises(UsdConversionError, match="USD file not found: .*nope.usda"):
    convert_usd(tmp_path / "nope.usda", out)
  bad = tmp_path / "bad.usda"
  bad.write_text("this is not usda\n")
  with pytest.raises(UsdConversionError, match="cannot read USD layer .*bad.usda"):
    convert_usd(bad, out)
  (tmp_path / "mesh.obj").write_text("v 0 0 0\n")
  with pytest.raises(UsdConversionError, match="not a USD file"):
    convert_usd(tmp_path / "mesh.obj", out)
  with pytest.raises(UsdConversionError, match="must be an .xml"):
    convert_usd(bad, tmp_path / "x.mjcf")
  assert not out.parent.exists()


def test_missing_reference_names_prim(tmp_path: Path) -> None:
  st = new_stage(tmp_path / "r.usda")
  cube(st, "/Kept", 1.0, [("translate", (0.0, 0.0, 0.5))])
  st.DefinePrim("/World/Shelf").GetReferences().AddReference("./gone.usda")
  st.GetRootLayer().Save()
  with pytest.raises(UsdConversionError, match=r"gone\.usda.*</World/Shelf>"):
    convert_usd(tmp_path / "r.usda", tmp_path / "r.xml")
  assert not (tmp_path / "r.xml").exists()
  with pytest.warns(UsdConversionWarning, match=r"gone\.usda.*</World/Shelf>"):
    convert_usd(tmp_path / "r.usda", tmp_path / "r.xml", ConvertConfig(allow_missing_layers=True))
  m, _ = load(tmp_path / "r.xml")
  assert geom(m, "Kept") >= 0


def test_zero_scale_fails_and_leaves_previous_output(tmp_path: Path) -> None:
  st = new_stage(tmp_path / "z.usda")
  pts, faces = l_points()
  mesh_prim(st, "/Ok", pts, faces, [])
  cube(st, "/World/Flat", 1.0, [("translate", (0.0, 0.0, 1.0)), ("scale", (1.0, 0.0, 1.0))])
  st.GetRootLayer().Save()
  out = tmp_path / "out" / "scene.xml"
  out.parent.mkdir()
  out.write_text("<mujoco/>\n")
  before = _files(out.parent)
  with pytest.raises(UsdConversionError, match="/World/Flat: zero scale"):
    convert_usd(tmp_path / "z.usda", out)
  assert out.read_text() == "<mujoco/>\n" and _files(out.parent) == before


def test_failure_while_writing_leaves_nothing_half_written(tmp_path: Path, monkeypatch) -> None:
  import aslam.usd.convert as conv

  st = new_stage(tmp_path / "w.usda")
  pts, faces = l_points()
  mesh_prim(st, "/L", pts, faces, [])
  st.GetRootLayer().Save()
  out = tmp_path / "out" / "scene.xml"
  convert_usd(tmp_path / "w.usda", out, ConvertConfig(collision="hull"))
  first = {p: (out.parent / p).read_bytes() for p in _files(out.parent) if (out.parent / p).is_file()}
  assert "scene_assets/L.obj" in first

  def boom(xml: Path, mjwarp: bool) -> None:
    assert xml.exists() and xml.parent != out.parent  # staged in a temporary folder
    raise UsdConversionError("simulated failure after writing")

  monkeypatch.setattr(conv, "_verify", boom)
  with pytest.raises(UsdConversionError, match="simulated"):
    convert_usd(tmp_path / "w.usda", out, ConvertConfig(collision="coacd"))
  now = {p: (out.parent / p).read_bytes() for p in _files(out.parent) if (out.parent / p).is_file()}
  assert now == first and _files(out.parent) == set(first) | {"scene_assets"}
  with pytest.raises(UsdConversionError, match="simulated"):
    convert_usd(tmp_path / "w.usda", tmp_path / "new" / "deeper" / "scene.xml")
  assert not (tmp_path / "new").exists()  # folders made for the output are removed again
  # a folder that the converter did not write is never replaced
  (tmp_path / "out" / "other_assets").mkdir()
  with pytest.raises(UsdConversionError, match="other_assets exists and was not written by usd2mjcf"):
    convert_usd(tmp_path / "w.usda", tmp_path / "out" / "other.xml")


def test_degenerate_and_malformed_meshes(tmp_path: Path) -> None:
  st = new_stage(tmp_path / "d.usda")
  cube(st, "/Good", 1.0, [("translate", (3.0, 0.0, 0.5))])
  mesh_prim(st, "/Line", [(0, 0, 0), (1, 0, 0), (2, 0, 0)], [[0, 1, 2]], [])
  mesh_prim(st, "/Empty", [], [], [])
  UsdGeom.Sphere.Define(st, "/Dot").CreateRadiusAttr(0.0)
  pts, faces = l_points()
  mesh_prim(st, "/Partial", pts + [(5, 5, 5)], faces + [[0, 0, 1], [3, 4]], [("translate", (-3.0, 0.0, 0.0))])
  curves = UsdGeom.BasisCurves.Define(st, "/Cable")
  curves.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0), Gf.Vec3f(1, 1, 1), Gf.Vec3f(2, 0, 0), Gf.Vec3f(3, 1, 1)]))
  curves.CreateCurveVertexCountsAttr(Vt.IntArray([4]))
  UsdGeom.Points.Define(st, "/Cloud").CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0)]))
  st.GetRootLayer().Save()
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    report = convert_usd(tmp_path / "d.usda", tmp_path / "d.xml")
  msgs = [str(w.message) for w in caught if issubclass(w.category, UsdConversionWarning)]
  assert msgs == report.warnings
  for pat in (
    "/Line: degenerate mesh (no face with positive area); skipped",
    "/Empty: degenerate mesh (no points or no faces); skipped",
    "/Dot: degenerate prim (radius 0); skipped",
    "/Partial: dropped 1 faces with fewer than 3 vertices and 1 zero-area triangles",
    "/Cable: unsupported prim type BasisCurves; skipped",
    "/Cloud: unsupported prim type Points; skipped",
  ):
    assert any(pat in msg for msg in msgs), (pat, msgs)
  m, _ = load(tmp_path / "d.xml")
  names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)}
  assert {"Good", "Partial"} <= names and not {"Line", "Empty", "Dot", "Cable", "Cloud"} & names
  with pytest.raises(UsdConversionError, match="/Cable: unsupported prim type BasisCurves; skipped \\(strict mode\\)"):
    convert_usd(tmp_path / "d.usda", tmp_path / "strict.xml", ConvertConfig(strict=True, exclude=("/Line", "/Empty", "/Dot", "/Partial")))
  assert not (tmp_path / "strict.xml").exists()

  st2 = new_stage(tmp_path / "bad_index.usda")
  mesh_prim(st2, "/World/Broken", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [[0, 1, 7]], [])
  st2.GetRootLayer().Save()
  with pytest.raises(UsdConversionError, match=r"/World/Broken: malformed mesh: faceVertexIndices range \[0, 7\] but there are 3 points"):
    convert_usd(tmp_path / "bad_index.usda", tmp_path / "b.xml")
  st3 = new_stage(tmp_path / "bad_counts.usda")
  m3 = UsdGeom.Mesh.Define(st3, "/World/Short")
  m3.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0), Gf.Vec3f(1, 0, 0), Gf.Vec3f(0, 1, 0)]))
  m3.CreateFaceVertexCountsAttr(Vt.IntArray([3, 3]))
  m3.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2]))
  st3.GetRootLayer().Save()
  with pytest.raises(UsdConversionError, match="/World/Short: malformed mesh: faceVertexCounts sum to 6 but faceVertexIndices has 3 entries"):
    convert_usd(tmp_path / "bad_counts.usda", tmp_path / "b.xml")
  assert not (tmp_path / "b.xml").exists()


def test_layer_units_mismatch_warns(tmp_path: Path) -> None:
  part = new_stage(tmp_path / "part.usda", mpu=0.01)
  UsdGeom.Xform.Define(part, "/P")
  cube(part, "/P/Box", 1.0, [])
  part.SetDefaultPrim(part.GetPrimAtPath("/P"))
  part.GetRootLayer().Save()
  st = new_stage(tmp_path / "root.usda", mpu=1.0)
  st.DefinePrim("/A", "Xform").GetReferences().AddReference("./part.usda")
  st.GetRootLayer().Save()
  with pytest.warns(UsdConversionWarning, match="part.usda has metersPerUnit 0.01 but the stage has 1.0"):
    convert_usd(tmp_path / "root.usda", tmp_path / "root.xml")
  bare = Usd.Stage.CreateNew(str(tmp_path / "bare.usda"))
  cube(bare, "/B", 100.0, [("translate", (0.0, 50.0, 0.0))])
  bare.GetRootLayer().Save()
  with pytest.warns(UsdConversionWarning) as record:
    convert_usd(tmp_path / "bare.usda", tmp_path / "bare.xml")
  msgs = " ".join(str(w.message) for w in record)
  assert "declares no metersPerUnit; using USD's fallback 0.01" in msgs and "declares no upAxis; using USD's fallback 'Y'" in msgs
  m, d = load(tmp_path / "bare.xml")  # centimetres, Y up: a 1 m cube standing on the ground
  np.testing.assert_allclose(d.geom_xpos[geom(m, "B")], [0.0, 0.0, 0.5], atol=1e-9)


# --- CLI and third-party files ----------------------------------------------------------


@pytest.mark.slow
def test_cli_both_entry_points(l_stage: Path, tmp_path: Path, capsys) -> None:
  from aslam.cli import main

  main(["usd2mjcf", str(l_stage), "-o", str(tmp_path / "a.xml"), "--collision", "hull"])
  assert "wrote" in capsys.readouterr().out
  assert load(tmp_path / "a.xml")[0].ngeom >= 2
  with pytest.raises(SystemExit) as e:
    main(["usd2mjcf", str(tmp_path / "none.usda"), "-o", str(tmp_path / "b.xml")])
  assert e.value.code == 2 and "usd2mjcf: error: USD file not found" in capsys.readouterr().err
  r = subprocess.run(
    [sys.executable, str(REPO / "tools" / "usd2mjcf.py"), str(l_stage), "--output", str(tmp_path / "c.xml"), "--collision", "boxes"],
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 0, r.stderr
  assert (tmp_path / "c.xml").exists()


def _third_party_usd() -> list[Path]:
  files = []
  for pkg in ("warp", "mujoco"):
    try:
      mod = __import__(pkg)
    except ImportError:
      continue
    root = Path(mod.__file__).parent
    files += sorted(p for ext in ("usd", "usda", "usdc", "usdz") for p in root.rglob(f"*.{ext}") if "pluginfo" not in p.parts)
  return files


THIRD_PARTY = _third_party_usd()


@pytest.mark.slow
@pytest.mark.skipif(not THIRD_PARTY, reason="no USD sample files shipped in installed packages (warp-lang, mujoco)")
@pytest.mark.parametrize("src", THIRD_PARTY, ids=[p.name for p in THIRD_PARTY])
def test_third_party_usd_smoke(src: Path, tmp_path: Path) -> None:
  """Converts sample files shipped in installed packages; the converted geometry has the stage's bounds."""
  out = tmp_path / (src.stem + ".xml")
  with warnings.catch_warnings():
    warnings.simplefilter("ignore", UsdConversionWarning)
    try:
      convert_usd(src, out, ConvertConfig(collision="hull", ground_height=-1.0, floor=False))
    except UsdConversionError as e:
      if "no convertible geometry" in str(e):
        pytest.skip(f"{src.name} holds no geometry: {e}")
      raise
  m, d = load(out)
  from aslam.lidar import static_scene_triangles

  verts, _, _ = static_scene_triangles(m, groups=(0, 1, 2, 3), segments=256)
  stage = Usd.Stage.Open(str(src))
  cache = UsdGeom.BBoxCache(Usd.TimeCode.EarliestTime(), [UsdGeom.Tokens.default_, UsdGeom.Tokens.render], useExtentsHint=False)
  corners = []
  for prim in stage.Traverse():  # the gprims' bounds (lights and cameras are boundable too, but not geometry)
    if prim.IsA(UsdGeom.Gprim) and UsdGeom.Imageable(prim).ComputeVisibility() != UsdGeom.Tokens.invisible:
      rng = cache.ComputeWorldBound(prim).ComputeAlignedRange()
      lo, hi = rng.GetMin(), rng.GetMax()
      corners += [[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
  up, mpu = UsdGeom.GetStageUpAxis(stage), UsdGeom.GetStageMetersPerUnit(stage)
  want = np.array(corners) @ stage_frame(up, mpu).T
  scale = float(np.ptp(want[:, :3], axis=0).max())
  np.testing.assert_allclose(verts.min(axis=0), want[:, :3].min(axis=0), atol=2e-3 * scale)
  np.testing.assert_allclose(verts.max(axis=0), want[:, :3].max(axis=0), atol=2e-3 * scale)


# --- hostile stages: size limits, foreign names, signals ----------------------------------


def test_size_limits_refuse_before_the_work(tmp_path: Path) -> None:
  import time

  st = new_stage(tmp_path / "many.usda")
  cube(st, "/World/Floor", 1.0, [("translate", (0.0, 0.0, 0.5))])
  pi = UsdGeom.PointInstancer.Define(st, "/World/Swarm")
  cube(st, "/World/Swarm/Protos/C", 0.1, [])
  pi.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Swarm/Protos/C")])
  n = 1_000_000
  pi.CreateProtoIndicesAttr(Vt.IntArray(n))
  pi.CreatePositionsAttr(Vt.Vec3fArray(n))
  st.GetRootLayer().Save()
  t0 = time.perf_counter()
  with pytest.raises(UsdConversionError, match=r"/World/Swarm: point instances .*1,000,000 exceeds max_instances=100,000.*--max-instances"):
    convert_usd(tmp_path / "many.usda", tmp_path / "many.xml")
  assert time.perf_counter() - t0 < 30 and not list(tmp_path.glob("many.xml*")) and not list(tmp_path.glob(".*"))
  # each limit is an option: lowered, a small stage trips it with the option's name
  small = new_stage(tmp_path / "small.usda")
  for k in range(5):
    cube(small, f"/World/C{k}", 0.5, [("translate", (float(k), 0.0, 0.25))])
  pts, faces = l_points()
  mesh_prim(small, "/World/L", pts, faces, [])
  small.GetRootLayer().Save()
  for opt, val, needle in [
    ("max_geoms", 3, "max_geoms=3"),
    ("max_prims", 4, "max_prims=4"),
    ("max_mesh_vertices", 8, "mesh points 12 exceeds max_mesh_vertices=8"),
    ("max_mesh_faces", 5, "mesh faces 8 exceeds max_mesh_faces=5"),
    ("max_total_vertices", 10, "max_total_vertices=10"),
  ]:
    with pytest.raises(UsdConversionError, match=needle):
      convert_usd(tmp_path / "small.usda", tmp_path / "small.xml", ConvertConfig(collision="hull", **{opt: val}))
  with pytest.raises(UsdConversionError, match="max_geoms must be >= 1"):
    convert_usd(tmp_path / "small.usda", tmp_path / "small.xml", ConvertConfig(max_geoms=0))
  convert_usd(tmp_path / "small.usda", tmp_path / "small.xml", ConvertConfig(collision="hull", max_instances=1))  # no instancer: fine


def test_layer_name_with_newline_and_comment_end_stays_inert(tmp_path: Path) -> None:
  """A layer file named with a newline, 'v' lines and '-->' cannot add geometry to the OBJ or break the XML."""
  import xml.etree.ElementTree as ET

  evil = "evil\nv 9 9 9\nf 1 2 3\n-->x.usda"
  try:
    st = new_stage(tmp_path / evil)
  except Exception:  # pragma: no cover - a file system that refuses the name
    pytest.skip("file system refuses newlines in names")
  pts, faces = l_points()
  mesh_prim(st, "/World/L", pts, faces, [])
  st.GetRootLayer().Save()
  out = tmp_path / "out.xml"
  convert_usd(tmp_path / evil, out, ConvertConfig(collision="hull"))
  root = ET.parse(out).getroot()  # well-formed
  assert [c.tag for c in root][:1] and root.find("worldbody") is not None
  objs = list((tmp_path / "out_assets").glob("*.obj"))
  assert objs
  for obj in objs:
    lines = obj.read_text().splitlines()
    header = [ln for ln in lines if ln.startswith("#")]
    assert len(header) == 2 and "\n" not in header[0]
    n_v = sum(ln.startswith("v ") for ln in lines)
    assert n_v == int(header[1].split()[1]) and not any("9 9 9" in ln for ln in lines if ln.startswith("v "))
  m = mujoco.MjModel.from_xml_path(str(out))
  assert m.nmesh >= 1


_SLOW_CONVERT = """
import sys, time
from pathlib import Path
import aslam.usd.convert as C
flag = Path(sys.argv[1])
orig = C._verify
def slow_verify(xml, mjwarp):  # the staging folder is written: signal the test, then hang
  orig(xml, mjwarp)
  flag.write_text(str(xml))
  time.sleep(60)
C._verify = slow_verify
from aslam.cli import main
main(["usd2mjcf", sys.argv[2], "-o", sys.argv[3], "--collision", "hull"])
"""


@pytest.mark.slow
def test_sigterm_and_sigkill_during_conversion(l_stage: Path, tmp_path: Path) -> None:
  import hashlib
  import signal
  import time

  out = tmp_path / "scene.xml"
  convert_usd(l_stage, out, ConvertConfig(collision="hull"))

  def snapshot() -> dict:
    return {
      str(p.relative_to(tmp_path)): hashlib.sha256(p.read_bytes()).hexdigest() for p in tmp_path.rglob("*") if p.is_file() and "flag" not in p.name
    }

  before = snapshot()

  def start() -> subprocess.Popen:
    flag = tmp_path / "staged.flag"
    flag.unlink(missing_ok=True)
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_CONVERT, str(flag), str(l_stage), str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0 = time.time()
    while not flag.exists():
      assert proc.poll() is None, proc.communicate()
      assert time.time() - t0 < 120
      time.sleep(0.05)
    assert [p for p in tmp_path.iterdir() if ".usd2mjcf." in p.name], "no staging folder"
    return proc

  proc = start()
  proc.send_signal(signal.SIGTERM)
  _, err = proc.communicate(timeout=60)
  assert proc.returncode == 143, err.decode()
  assert snapshot() == before and not [p for p in tmp_path.iterdir() if ".usd2mjcf." in p.name]
  proc = start()
  proc.kill()
  proc.wait(timeout=30)
  assert [p for p in tmp_path.iterdir() if ".usd2mjcf." in p.name], "SIGKILL should leave the staging folder"
  assert {k: v for k, v in snapshot().items() if ".usd2mjcf." not in k} == before
  convert_usd(l_stage, out, ConvertConfig(collision="hull"))  # the next run removes the stale staging
  assert not [p for p in tmp_path.iterdir() if ".usd2mjcf." in p.name]
