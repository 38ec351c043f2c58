"""The static scene as one triangle mesh, for ray casting with a Warp BVH.

Every world holds the same static scene, so one BVH serves all worlds: a ray of world w
only needs the robot's pose of world w. Primitives are triangulated (boxes and meshes
exactly; cylinders, spheres, capsules and ellipsoids as polygons with ``segments``
vertices per circle, whose radial error is at most r * (1 - cos(pi / segments)), 0.12 % of
r at 64). Height fields become their triangulated surface plus vertical skirts down to their
base. Planes: one facing up (a floor, within 8 deg) is skipped, as the horizontal lidar never
hits it; any other plane (a wall) becomes a rectangle of its size, an infinite one
``INFINITE_PLANE`` m on a side. Only SDF geoms (user plugins) are skipped, with a warning.
"""

from __future__ import annotations

import warnings

import mujoco
import numpy as np

__all__ = ["static_scene_triangles", "INFINITE_PLANE"]

INFINITE_PLANE = 100.0
"""Side (m) of the square that stands for an infinite plane (MJCF size 0): far beyond the lidar's range."""

_BOX_FACES = np.array(
  [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]],
  dtype=np.int64,
)


def _box(size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
  # order: index = 4*ix + 2*iy + iz
  return corners * size[:3], _BOX_FACES.copy()


def _revolve(profile: list[tuple[float, float]], segments: int) -> tuple[np.ndarray, np.ndarray]:
  """A closed surface of revolution about z from (radius, z) profile points, bottom to top."""
  ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
  verts, rings = [], []
  for r, z in profile:
    if r <= 1e-12:
      rings.append([len(verts)])
      verts.append((0.0, 0.0, z))
    else:
      rings.append(list(range(len(verts), len(verts) + segments)))
      verts.extend((r * np.cos(a), r * np.sin(a), z) for a in ang)
  faces = []
  for lo, hi in zip(rings[:-1], rings[1:]):
    for k in range(segments):
      k1 = (k + 1) % segments
      if len(lo) == 1 and len(hi) == 1:
        continue
      if len(lo) == 1:
        faces.append((lo[0], hi[k1], hi[k]))
      elif len(hi) == 1:
        faces.append((lo[k], lo[k1], hi[0]))
      else:
        faces.append((lo[k], lo[k1], hi[k1]))
        faces.append((lo[k], hi[k1], hi[k]))
  return np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def _cylinder(size: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
  r, h = size[0], size[1]
  return _revolve([(0.0, -h), (r, -h), (r, h), (0.0, h)], segments)


def _sphere_profile(r: float, z0: float, lo: float, hi: float, n: int) -> list[tuple[float, float]]:
  phi = np.linspace(lo, hi, n)
  return [(r * np.cos(p), z0 + r * np.sin(p)) for p in phi]


def _sphere(size: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
  prof = _sphere_profile(size[0], 0.0, -np.pi / 2, np.pi / 2, segments // 2 + 1)
  return _revolve(prof, segments)


def _capsule(size: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
  r, h = size[0], size[1]
  n = segments // 4 + 1
  prof = _sphere_profile(r, -h, -np.pi / 2, 0.0, n) + _sphere_profile(r, h, 0.0, np.pi / 2, n)
  return _revolve(prof, segments)


def _plane(size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  hx = size[0] if size[0] > 0 else INFINITE_PLANE / 2
  hy = size[1] if size[1] > 0 else INFINITE_PLANE / 2
  v = np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])
  return v, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64)


def _hfield(model: mujoco.MjModel, hid: int) -> tuple[np.ndarray, np.ndarray]:
  """Surface of a height field (nrow x ncol samples over [-rx, rx] x [-ry, ry], heights
  elevation * data) and its four side skirts down to -base (MuJoCo's hfield geometry)."""
  rx, ry, top, base = (float(x) for x in model.hfield_size[hid])
  nr, nc = int(model.hfield_nrow[hid]), int(model.hfield_ncol[hid])
  adr = int(model.hfield_adr[hid])
  z = model.hfield_data[adr : adr + nr * nc].reshape(nr, nc).astype(np.float64) * top
  xs, ys = np.linspace(-rx, rx, nc), np.linspace(-ry, ry, nr)
  gx, gy = np.meshgrid(xs, ys)
  verts = [np.stack([gx.ravel(), gy.ravel(), z.ravel()], axis=1)]
  i, j = np.mgrid[0 : nr - 1, 0 : nc - 1]
  a, b, c, d = i * nc + j, i * nc + j + 1, (i + 1) * nc + j, (i + 1) * nc + j + 1
  faces = [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
  n = nr * nc
  border = (
    list(range(nc))
    + [r * nc + nc - 1 for r in range(1, nr)]
    + [(nr - 1) * nc + k for k in range(nc - 2, -1, -1)]
    + [r * nc for r in range(nr - 2, 0, -1)]
  )
  top_v = verts[0][border]
  low = top_v.copy()
  low[:, 2] = -base
  verts.append(low)
  k = len(border)
  for m in range(k):
    t0, t1, l0, l1 = border[m], border[(m + 1) % k], n + m, n + (m + 1) % k
    faces.append(np.array([[t0, l0, l1], [t0, l1, t1]]))
  return np.concatenate(verts), np.concatenate(faces).astype(np.int64)


def _mesh(model: mujoco.MjModel, mesh_id: int) -> tuple[np.ndarray, np.ndarray]:
  va, nv = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
  fa, nf = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
  return model.mesh_vert[va : va + nv].astype(np.float64), model.mesh_face[fa : fa + nf].astype(np.int64)


def static_scene_triangles(
  model: mujoco.MjModel,
  groups: tuple[int, ...] = (0,),
  collision_only: bool = False,
  segments: int = 64,
  exclude_body: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Triangles of the static geoms in ``groups`` (world frame).

  Args:
    model: compiled model.
    groups: geom groups to include.
    collision_only: keep only geoms that make contacts (contype or conaffinity set).
    segments: vertices per circle for round primitives.
    exclude_body: a body whose geoms are left out (the robot).

  Returns:
    vertices (V, 3) float64, faces (F, 3) int32, and the geom id of each face (F,).
  """
  data = mujoco.MjData(model)
  mujoco.mj_kinematics(model, data)
  all_v, all_f, all_g = [], [], []
  nv = 0
  skipped: dict[str, list[str]] = {}
  for g in range(model.ngeom):
    body = int(model.geom_bodyid[g])
    if body == exclude_body or model.body_weldid[body] != 0:
      continue
    if int(model.geom_group[g]) not in groups:
      continue
    if collision_only and not (model.geom_contype[g] or model.geom_conaffinity[g]):
      continue
    t = int(model.geom_type[g])
    size = model.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
      v, f = _box(size)
    elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
      v, f = _cylinder(size, segments)
    elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
      v, f = _sphere(np.array([size[0]] * 3), segments)
    elif t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
      v, f = _sphere(np.array([1.0, 1.0, 1.0]), segments)
      v = v * size[:3]
    elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
      v, f = _capsule(size, segments)
    elif t == mujoco.mjtGeom.mjGEOM_MESH:
      v, f = _mesh(model, int(model.geom_dataid[g]))
    elif t == mujoco.mjtGeom.mjGEOM_HFIELD:
      v, f = _hfield(model, int(model.geom_dataid[g]))
    elif t == mujoco.mjtGeom.mjGEOM_PLANE and data.geom_xmat[g].reshape(3, 3)[2, 2] < 0.99:
      v, f = _plane(size)
    else:
      name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom {g}"
      skipped.setdefault(mujoco.mjtGeom(t).name, []).append(name)
      continue
    xmat = data.geom_xmat[g].reshape(3, 3)
    all_v.append(v @ xmat.T + data.geom_xpos[g])
    all_f.append(f + nv)
    all_g.append(np.full(len(f), g, dtype=np.int32))
    nv += len(v)
  for kind, names in skipped.items():
    if kind != "mjGEOM_PLANE":  # a floor
      warnings.warn(f"lidar: {len(names)} static {kind} geoms are not ray-cast (unsupported type): {names[:5]}", stacklevel=2)
  if not all_v:
    return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32), np.zeros(0, dtype=np.int32)
  return np.concatenate(all_v), np.concatenate(all_f).astype(np.int32), np.concatenate(all_g)
