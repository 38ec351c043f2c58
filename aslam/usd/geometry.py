"""Geometry helpers: affine decomposition, polygon triangulation, convexity, tessellation, boxes.

Matrices are 4x4 float64 in the column-vector convention (``p_world = A @ p + t``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
  "Rigid",
  "axis_frame",
  "orthogonal_scale",
  "polar",
  "triangulate",
  "clean_triangles",
  "is_convex",
  "oriented_box",
  "tessellate_frustum",
  "tessellate_capsule",
  "box_mesh",
  "mat_to_quat",
]

_REL = 1e-9


@dataclass(frozen=True)
class Rigid:
  """A rotation (proper, 3x3) and a translation."""

  rot: np.ndarray
  pos: np.ndarray

  def apply(self, p: np.ndarray) -> np.ndarray:
    return p @ self.rot.T + self.pos

  def compose(self, other: Rigid) -> Rigid:
    """self ∘ other (other applied first)."""
    return Rigid(self.rot @ other.rot, self.rot @ other.pos + self.pos)


def axis_frame(axis: str) -> np.ndarray:
  """A proper rotation taking local +z onto the USD ``axis`` ('X', 'Y' or 'Z')."""
  if axis == "X":
    return np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
  if axis == "Y":
    return np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
  return np.eye(3)


def orthogonal_scale(a: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
  """``a = R @ diag(s)`` with R a proper rotation and s > 0, or None when a shears.

  Reflections are folded into R by negating one column when the shape is symmetric under
  it; callers use this only for primitives that are (boxes, ellipsoids, cylinders, capsules).
  """
  s = np.linalg.norm(a, axis=0)
  if np.any(s <= 0):
    return None
  g = a.T @ a
  off = np.abs(g - np.diag(np.diag(g)))
  if np.any(off > _REL * 10 * np.outer(s, s)):
    return None
  r = a / s
  if np.linalg.det(r) < 0:
    r = r.copy()
    r[:, 0] = -r[:, 0]
  return r, s


def polar(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """``a = R @ L`` with R the proper rotation closest to a and L = R^T a (scale, shear, mirror)."""
  u, _, vt = np.linalg.svd(a)
  d = np.ones(3)
  d[2] = np.sign(np.linalg.det(u @ vt)) or 1.0
  r = u @ np.diag(d) @ vt
  return r, r.T @ a


def mat_to_quat(r: np.ndarray) -> np.ndarray:
  """A unit quaternion (w, x, y, z) with w >= 0 of a proper rotation matrix."""
  m = r
  tr = np.trace(m)
  if tr > 0:
    s = 2.0 * np.sqrt(tr + 1.0)
    q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
  elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
    s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
    q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
  elif m[1, 1] > m[2, 2]:
    s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
    q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
  else:
    s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
    q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
  q = q / np.linalg.norm(q)
  return -q if q[0] < 0 else q


# --- triangulation ----------------------------------------------------------------------


def _newell(pts: np.ndarray) -> np.ndarray:
  """Newell's normal of a polygon (its direction follows the winding; length 2 * area)."""
  nxt = np.roll(pts, -1, axis=0)
  return np.array(
    [
      np.sum((pts[:, 1] - nxt[:, 1]) * (pts[:, 2] + nxt[:, 2])),
      np.sum((pts[:, 2] - nxt[:, 2]) * (pts[:, 0] + nxt[:, 0])),
      np.sum((pts[:, 0] - nxt[:, 0]) * (pts[:, 1] + nxt[:, 1])),
    ]
  )


def _ear_clip(poly2: np.ndarray) -> list[tuple[int, int, int]]:
  """Triangles (indices into poly2) of a simple polygon in the plane, any winding."""
  n = len(poly2)
  x, y = poly2[:, 0], poly2[:, 1]
  area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
  idx = list(range(n)) if area >= 0 else list(range(n))[::-1]
  tris: list[tuple[int, int, int]] = []

  def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

  guard = 0
  while len(idx) > 3 and guard < 10 * n * n:
    guard += 1
    m = len(idx)
    for k in range(m):
      i0, i1, i2 = idx[(k - 1) % m], idx[k], idx[(k + 1) % m]
      a, b, c = poly2[i0], poly2[i1], poly2[i2]
      if cross(a, b, c) <= 0:
        continue  # reflex or flat corner
      inside = False
      for j in idx:
        if j in (i0, i1, i2):
          continue
        p = poly2[j]
        if cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0:
          inside = True
          break
      if not inside:
        tris.append((i0, i1, i2) if area >= 0 else (i0, i2, i1))
        idx.pop(k)
        break
    else:
      break  # no ear: self-intersecting or degenerate polygon; fan the rest
  if len(idx) >= 3:
    rest = idx if area >= 0 else idx[::-1]
    tris += [(rest[0], rest[k], rest[k + 1]) for k in range(1, len(rest) - 1)]
  return tris


def _triangulate_polygon(points: np.ndarray, loop: np.ndarray) -> list[tuple[int, int, int]]:
  pts = points[loop]
  n = _newell(pts)
  norm = np.linalg.norm(n)
  if norm <= 0:
    return [(int(loop[0]), int(loop[k]), int(loop[k + 1])) for k in range(1, len(loop) - 1)]
  n = n / norm
  u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
  u /= np.linalg.norm(u)
  v = np.cross(n, u)
  p2 = np.stack([pts @ u, pts @ v], axis=1)  # (u, v, n) is right-handed: CCW here = the winding's normal
  return [(int(loop[a]), int(loop[b]), int(loop[c])) for a, b, c in _ear_clip(p2)]


def triangulate(points: np.ndarray, counts: np.ndarray, indices: np.ndarray, skip: set[int] | None = None) -> tuple[np.ndarray, int]:
  """Triangles of a polygon mesh (winding kept), and the number of faces with < 3 vertices.

  Quads are split along the diagonal that keeps both halves facing like the quad (so concave
  quads come out right); larger polygons are ear-clipped in their best-fit plane.
  """
  starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
  keep = np.ones(len(counts), dtype=bool)
  if skip:
    keep[[i for i in skip if 0 <= i < len(counts)]] = False
  short = int(np.sum((counts < 3) & keep))
  out = []
  tri = keep & (counts == 3)
  if tri.any():
    s = starts[tri]
    out.append(np.stack([indices[s], indices[s + 1], indices[s + 2]], axis=1))
  quad = keep & (counts == 4)
  if quad.any():
    s = starts[quad]
    q = np.stack([indices[s + k] for k in range(4)], axis=1)
    p = points[q]
    nq = np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1])
    n1 = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n2 = np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])
    ok = (np.sum(n1 * nq, axis=1) >= 0) & (np.sum(n2 * nq, axis=1) >= 0)
    ac = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    bd = np.concatenate([q[:, [1, 2, 3]], q[:, [1, 3, 0]]])
    out.append(np.where(np.concatenate([ok, ok])[:, None], ac, bd))
  for f in np.nonzero(keep & (counts > 4))[0]:
    loop = indices[starts[f] : starts[f] + counts[f]]
    out.append(np.asarray(_triangulate_polygon(points, loop), dtype=np.int64).reshape(-1, 3))
  if not out:
    return np.zeros((0, 3), dtype=np.int64), short
  return np.concatenate(out).astype(np.int64), short


def clean_triangles(points: np.ndarray, tris: np.ndarray, rel_area: float = 1e-12) -> tuple[np.ndarray, np.ndarray, int]:
  """Drops zero-area triangles and unused points. Returns (points, triangles, dropped count)."""
  if len(tris) == 0:
    return points[:0], tris, 0
  p = points[tris]
  area2 = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
  scale = float(np.ptp(points[np.unique(tris)], axis=0).max()) if len(points) else 0.0
  good = area2 > rel_area * max(scale, 1e-300) ** 2
  tris = tris[good]
  used, inv = np.unique(tris.ravel(), return_inverse=True)
  return points[used], inv.reshape(-1, 3).astype(np.int64), int(np.sum(~good))


# --- convexity --------------------------------------------------------------------------


def is_convex(points: np.ndarray, tris: np.ndarray, rel_tol: float = 1e-6) -> bool | None:
  """True when the triangle surface is the boundary of its convex hull; None when the hull is
  degenerate (flat or collinear geometry).

  Every triangle must lie in the hull's boundary (its centroid on a hull plane) and the
  triangles must cover the hull's area (so a pair of parallel plates is not convex).
  """
  from scipy.spatial import ConvexHull, QhullError

  try:
    hull = ConvexHull(points)
  except (QhullError, ValueError):
    return None
  diag = float(np.linalg.norm(np.ptp(points, axis=0)))
  tol = rel_tol * diag
  if hull.volume <= tol * diag * diag:
    return None
  c = points[tris].mean(axis=1)
  eq = hull.equations  # n . x + d <= 0 inside
  dist = c @ eq[:, :3].T + eq[:, 3]
  if np.any(dist.max(axis=1) < -tol):
    return False
  p = points[tris]
  area = 0.5 * float(np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())
  return abs(area - hull.area) <= 1e-4 * hull.area


# --- boxes and tessellation -------------------------------------------------------------


def oriented_box(points: np.ndarray, min_half: float = 0.0) -> tuple[Rigid, np.ndarray]:
  """A tight oriented bounding box of a point set: (frame, half sizes).

  Candidate orientations: the axes of the points' principal components and of the
  world frame; the one with the smallest volume wins (exact for boxes in either frame).
  """
  centred = points - points.mean(axis=0)
  cands = [np.eye(3)]
  try:
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    r = vt.T.copy()
    if np.linalg.det(r) < 0:
      r[:, 2] = -r[:, 2]
    cands.append(r)
  except np.linalg.LinAlgError:
    pass
  best = None
  for r in cands:
    local = points @ r
    lo, hi = local.min(axis=0), local.max(axis=0)
    half = np.maximum((hi - lo) / 2, min_half)
    vol = float(np.prod(half))
    if best is None or vol < best[0] - 1e-12 * max(vol, 1e-30):
      best = (vol, Rigid(r, r @ ((lo + hi) / 2)), half)
  return best[1], best[2]


def box_mesh(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """A closed box of half sizes ``half`` centred on the origin (outward winding)."""
  v = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64) * half
  f = np.array(
    [[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4], [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]],
    dtype=np.int64,
  )
  return v, f


def tessellate_frustum(r_bottom: float, r_top: float, height: float, segments: int) -> tuple[np.ndarray, np.ndarray]:
  """A closed cone frustum about +z from -height/2 (radius r_bottom) to +height/2 (r_top)."""
  ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
  ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
  h = height / 2
  verts: list[np.ndarray] = []
  rings: list[list[int]] = []
  for r, z in ((r_bottom, -h), (r_top, h)):
    if r <= 0:
      rings.append([len(verts)])
      verts.append(np.array([0.0, 0.0, z]))
    else:
      rings.append(list(range(len(verts), len(verts) + segments)))
      verts.extend(np.array([r * c, r * s, z]) for c, s in ring)
  faces = []
  lo, hi = rings
  for k in range(segments):
    k1 = (k + 1) % segments
    if len(lo) > 1 and len(hi) > 1:
      faces += [(lo[k], lo[k1], hi[k1]), (lo[k], hi[k1], hi[k])]
    elif len(lo) > 1:
      faces.append((lo[k], lo[k1], hi[0]))
    elif len(hi) > 1:
      faces.append((lo[0], hi[k1], hi[k]))
  centres = []
  for z, ids, up in ((-h, lo, False), (h, hi, True)):
    if len(ids) > 1:
      c = len(verts) + len(centres)
      centres.append(np.array([0.0, 0.0, z]))
      for k in range(segments):
        k1 = (k + 1) % segments
        faces.append((c, ids[k], ids[k1]) if up else (c, ids[k1], ids[k]))
  v = np.array(verts + centres, dtype=np.float64)
  return v, np.asarray(faces, dtype=np.int64)


def tessellate_capsule(radius: float, half_length: float, segments: int) -> tuple[np.ndarray, np.ndarray]:
  """A closed capsule about +z: a cylinder of half length ``half_length`` with hemispherical caps."""
  n = max(2, segments // 4)
  phis = np.concatenate([np.linspace(-np.pi / 2, 0.0, n + 1), np.linspace(0.0, np.pi / 2, n + 1)])
  zoff = np.concatenate([np.full(n + 1, -half_length), np.full(n + 1, half_length)])
  ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
  verts = [np.array([0.0, 0.0, -half_length - radius])]
  rings = []
  for phi, z0 in zip(phis[1:-1], zoff[1:-1]):
    r = radius * np.cos(phi)
    z = z0 + radius * np.sin(phi)
    rings.append(list(range(len(verts), len(verts) + segments)))
    verts.extend(np.array([r * np.cos(a), r * np.sin(a), z]) for a in ang)
  top = len(verts)
  verts.append(np.array([0.0, 0.0, half_length + radius]))
  faces = []
  for k in range(segments):
    k1 = (k + 1) % segments
    faces.append((0, rings[0][k1], rings[0][k]))
    faces.append((top, rings[-1][k], rings[-1][k1]))
  for lo, hi in zip(rings[:-1], rings[1:]):
    for k in range(segments):
      k1 = (k + 1) % segments
      faces += [(lo[k], lo[k1], hi[k1]), (lo[k], hi[k1], hi[k])]
  return np.array(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64)
