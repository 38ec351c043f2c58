"""SE(2) in float64 for Warp kernels, with gtsam Pose2's conventions.

A pose is a ``vec3d`` (x, y, theta). Tangent vectors xi = (v_x, v_y, omega) live in the
body frame and perturb on the right: p * Exp(xi). Residuals are Log maps, so a factor's
error is exactly gtsam's (``PriorFactorPose2``: Log(z^-1 x); ``BetweenFactorPose2``:
Log(m^-1 (x1^-1 x2))), and Jacobians are gtsam's:

- d Log(z^-1 x) / d xi_x              = Jr^-1(e)           (LogmapDerivative)
- d Log(m^-1 x1^-1 x2) / d xi_x1      = -Jr^-1(e) Ad(d^-1)  with d = x1^-1 x2
- d Log(m^-1 x1^-1 x2) / d xi_x2      =  Jr^-1(e)

Right Jacobian (gtsam ``Pose2::ExpmapDerivative``, checked in the tests) for xi = (r1, r2, t):

    Jr = [[ s/t,      (1-c)/t,  (t r1 - r2 + r2 c - r1 s)/t^2 ],
          [ (c-1)/t,  s/t,      (r1 + t r2 - r1 c - r2 s)/t^2 ],
          [ 0,        0,        1                             ]]

Adjoint (gtsam ``Pose2::AdjointMap``): Ad(p) = [[c, -s, y], [s, c, -x], [0, 0, 1]].
"""

from __future__ import annotations

import warp as wp

PI64 = wp.constant(wp.float64(3.14159265358979323846))
_TWO = wp.constant(wp.float64(2.0))
_ONE = wp.constant(wp.float64(1.0))
_ZERO = wp.constant(wp.float64(0.0))
_HALF = wp.constant(wp.float64(0.5))
_SMALL = wp.constant(wp.float64(1.0e-9))


@wp.func
def wrap64(a: wp.float64) -> wp.float64:
  """Angle wrapped to [-pi, pi)."""
  return a - _TWO * PI64 * wp.floor((a + PI64) / (_TWO * PI64))


@wp.func
def compose(a: wp.vec3d, b: wp.vec3d) -> wp.vec3d:
  """a * b."""
  c = wp.cos(a[2])
  s = wp.sin(a[2])
  return wp.vec3d(a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap64(a[2] + b[2]))


@wp.func
def inverse(a: wp.vec3d) -> wp.vec3d:
  c = wp.cos(a[2])
  s = wp.sin(a[2])
  return wp.vec3d(-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap64(-a[2]))


@wp.func
def between(a: wp.vec3d, b: wp.vec3d) -> wp.vec3d:
  """a^-1 * b."""
  c = wp.cos(a[2])
  s = wp.sin(a[2])
  dx = b[0] - a[0]
  dy = b[1] - a[1]
  return wp.vec3d(c * dx + s * dy, -s * dx + c * dy, wrap64(b[2] - a[2]))


@wp.func
def expmap(xi: wp.vec3d) -> wp.vec3d:
  """Exp(xi) = (V(t) v, t), V(t) = [[s/t, -(1-c)/t], [(1-c)/t, s/t]]."""
  t = xi[2]
  if wp.abs(t) < _SMALL:
    return wp.vec3d(xi[0] - _HALF * t * xi[1], xi[1] + _HALF * t * xi[0], t)
  s = wp.sin(t)
  c = wp.cos(t)
  a = s / t
  b = (_ONE - c) / t
  return wp.vec3d(a * xi[0] - b * xi[1], b * xi[0] + a * xi[1], wrap64(t))


@wp.func
def logmap(p: wp.vec3d) -> wp.vec3d:
  """Log(p) = (V(t)^-1 t, t), V^-1 = (t/2) [[cot(t/2), 1], [-1, cot(t/2)]]."""
  t = wrap64(p[2])
  if wp.abs(t) < _SMALL:
    return wp.vec3d(p[0] + _HALF * t * p[1], p[1] - _HALF * t * p[0], t)
  ht = _HALF * t
  a = ht * wp.cos(ht) / wp.sin(ht)
  return wp.vec3d(a * p[0] + ht * p[1], -ht * p[0] + a * p[1], t)


@wp.func
def right_jacobian(xi: wp.vec3d) -> wp.mat33d:
  r1 = xi[0]
  r2 = xi[1]
  t = xi[2]
  if wp.abs(t) < wp.float64(1.0e-6):
    return wp.mat33d(_ONE, _HALF * t, -_HALF * r2, -_HALF * t, _ONE, _HALF * r1, _ZERO, _ZERO, _ONE)
  s = wp.sin(t)
  c = wp.cos(t)
  t2 = t * t
  return wp.mat33d(
    s / t, (_ONE - c) / t, (t * r1 - r2 + r2 * c - r1 * s) / t2,
    (c - _ONE) / t, s / t, (r1 + t * r2 - r1 * c - r2 * s) / t2,
    _ZERO, _ZERO, _ONE,
  )  # fmt: skip


@wp.func
def right_jacobian_inv(xi: wp.vec3d) -> wp.mat33d:
  return wp.inverse(right_jacobian(xi))


@wp.func
def adjoint(p: wp.vec3d) -> wp.mat33d:
  c = wp.cos(p[2])
  s = wp.sin(p[2])
  return wp.mat33d(c, -s, p[1], s, c, -p[0], _ZERO, _ZERO, _ONE)
