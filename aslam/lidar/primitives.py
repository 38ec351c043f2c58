"""2D ray casts against primitive records, for worlds whose obstacles are per-world boxes, circles and triangles.

A primitive is one ``vec6f`` record whose meaning depends on its kind:

- ``PRIM_BOX`` (0): an oriented box (cx, cy, cos, sin, hx, hy);
- ``PRIM_CIRCLE`` (1): a circle (cx, cy, r, -, -, -);
- ``PRIM_TRIANGLE`` (2 and above): a triangle (x0, y0, x1, y1, x2, y2).

Every cast takes a ray origin (ox, oy) and unit direction (dx, dy) and returns the distance to the
first crossing, -1 for a miss and 0 from inside a box or circle. Walls span the floor to above the
beam plane, so the horizontal lidar's cast is 2D. ``aslam.lidar.lidar`` walks a world's records
with these (every record, or the cells of a uniform grid that a beam crosses).
"""

from __future__ import annotations

import warp as wp

__all__ = ["vec6f", "PRIM_BOX", "PRIM_CIRCLE", "PRIM_TRIANGLE", "ray_primitive", "first_cross"]

vec6f = wp.types.vector(length=6, dtype=wp.float32)
"""One primitive record (see the module docstring)."""
PRIM_BOX, PRIM_CIRCLE, PRIM_TRIANGLE = 0, 1, 2


@wp.func
def _slab(t0: float, t1: float, u: float, du: float, h: float):
  """Narrows the ray interval (t0, t1) to the slab |u + t du| <= h; an empty interval when the ray is
  parallel to the slab and outside it."""
  if wp.abs(du) < 1.0e-12:
    if wp.abs(u) > h:
      return float(1.0e30), float(-1.0e30)
    return t0, t1
  a = (-h - u) / du
  b = (h - u) / du
  return wp.max(t0, wp.min(a, b)), wp.min(t1, wp.max(a, b))


@wp.func
def _ray_box(ox: float, oy: float, dx: float, dy: float, r: vec6f) -> float:
  """Slab method in the box frame: distance to an oriented box record; -1 for a miss, 0 from inside."""
  px = ox - r[0]
  py = oy - r[1]
  lx = r[2] * px + r[3] * py
  ly = -r[3] * px + r[2] * py
  ldx = r[2] * dx + r[3] * dy
  ldy = -r[3] * dx + r[2] * dy
  t0, t1 = _slab(float(-1.0e30), float(1.0e30), lx, ldx, r[4])
  t0, t1 = _slab(t0, t1, ly, ldy, r[5])
  if t1 < wp.max(t0, 0.0):
    return -1.0
  return wp.max(t0, 0.0)


@wp.func
def _ray_circle(ox: float, oy: float, dx: float, dy: float, r: vec6f) -> float:
  """Distance to a circle record: the smaller root of |o + t d - c|^2 = r^2, 0 from inside."""
  fx = ox - r[0]
  fy = oy - r[1]
  b = fx * dx + fy * dy
  c = fx * fx + fy * fy - r[2] * r[2]
  disc = b * b - c
  if disc < 0.0:
    return -1.0
  sq = wp.sqrt(disc)
  t1 = -b + sq
  if t1 < 0.0:
    return -1.0
  return wp.max(-b - sq, 0.0)


@wp.func
def _ray_segment(ox: float, oy: float, dx: float, dy: float, ax: float, ay: float, bx: float, by: float) -> float:
  """Distance to the segment a-b: o + t d = a + u (b - a) with t >= 0, 0 <= u <= 1 (Cramer's rule)."""
  ex = bx - ax
  ey = by - ay
  den = dx * ey - dy * ex
  if wp.abs(den) < 1.0e-12:
    return -1.0
  qx = ax - ox
  qy = ay - oy
  t = (qx * ey - qy * ex) / den
  u = (qx * dy - qy * dx) / den
  if t < 0.0 or u < 0.0 or u > 1.0:
    return -1.0
  return t


@wp.func
def _ray_triangle(ox: float, oy: float, dx: float, dy: float, r: vec6f) -> float:
  """Distance to the nearest of a triangle record's three edges."""
  best = float(-1.0)
  for e in range(3):
    i = 2 * e
    j = 2 * ((e + 1) % 3)
    t = _ray_segment(ox, oy, dx, dy, r[i], r[i + 1], r[j], r[j + 1])
    if t >= 0.0 and (best < 0.0 or t < best):
      best = t
  return best


@wp.func
def ray_primitive(kind: int, ox: float, oy: float, dx: float, dy: float, r: vec6f) -> float:
  """Distance along the ray (o, d) to the primitive record ``r`` of ``kind``; -1 for a miss."""
  if kind == PRIM_BOX:
    return _ray_box(ox, oy, dx, dy, r)
  if kind == PRIM_CIRCLE:
    return _ray_circle(ox, oy, dx, dy, r)
  return _ray_triangle(ox, oy, dx, dy, r)


@wp.func
def first_cross(g: float, d: float) -> float:
  """Ray length (in cells) from grid coordinate g to the next cell boundary along direction d."""
  if d > 1.0e-9:
    return (wp.floor(g) + 1.0 - g) / d
  if d < -1.0e-9:
    return (g - wp.floor(g)) / (-d)
  return 1.0e30
