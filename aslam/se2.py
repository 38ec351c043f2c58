"""The numpy SE(2) helpers, in gtsam's Pose2 conventions (the gtsam backend's hot loops, where a
round trip through gtsam objects would cost more than the maths; the float64 references of the
Warp SLAM; dead reckoning in validation). ``wrap`` also takes torch tensors (``%`` is
``torch.remainder`` there). numpy only: the gtsam worker processes import it without torch.

A pose is an array (x, y, theta): the robot frame's origin and heading in the parent frame,
i.e. the transform p_parent = R(theta) p_body + t.

- compose(a, b) = a * b (gtsam ``a.compose(b)``): b expressed in a's frame, chained.
- between(a, b) = a^-1 * b (gtsam ``a.between(b)``): b seen from a; odometry increments and
  every BetweenFactorPose2 measurement use it.
- exp(xi): gtsam ``Pose2.Expmap`` of a tangent vector xi = (v_x, v_y, omega).
- adjoint(T): gtsam ``Pose2.AdjointMap``: T * Exp(xi) * T^-1 = Exp(Ad_T xi), and
  Ad_T = [[c, -s, y], [s, c, -x], [0, 0, 1]].

Covariances are over gtsam's right perturbation in the body frame: x_true = x * Exp(xi),
xi ~ N(0, Sigma). Composing x * u with independent errors gives
x Exp(a) u Exp(b) = x u Exp(Ad_{u^-1} a + b), so Sigma_{xu} = Ad_{u^-1} Sigma_x Ad_{u^-1}^T + Sigma_u
(see ``propagate``).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["wrap", "compose", "between", "inverse", "exp", "log", "right_jacobian", "adjoint", "propagate", "transform_points"]


def wrap(a):
  """Wraps angles (a float, numpy array or torch tensor) to [-pi, pi)."""
  return (a + math.pi) % (2.0 * math.pi) - math.pi


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """a * b: t = t_a + R_a t_b, theta = theta_a + theta_b (wrapped)."""
  c, s = math.cos(a[2]), math.sin(a[2])
  return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2])])


def inverse(a: np.ndarray) -> np.ndarray:
  """a^-1: t = -R_a^T t_a, theta = -theta_a."""
  c, s = math.cos(a[2]), math.sin(a[2])
  return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap(-a[2])])


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """a^-1 * b: t = R_a^T (t_b - t_a), theta = theta_b - theta_a (wrapped)."""
  c, s = math.cos(a[2]), math.sin(a[2])
  dx, dy = b[0] - a[0], b[1] - a[1]
  return np.array([c * dx + s * dy, -s * dx + c * dy, wrap(b[2] - a[2])])


def _v_matrix(w: float) -> np.ndarray:
  """V(w) with Exp(v, w).t = V(w) v: [[sin w / w, -(1 - cos w) / w], [(1 - cos w) / w, sin w / w]]."""
  if abs(w) < 1e-9:
    return np.array([[1.0, -0.5 * w], [0.5 * w, 1.0]])
  s, c = math.sin(w), math.cos(w)
  return np.array([[s / w, -(1.0 - c) / w], [(1.0 - c) / w, s / w]])


def exp(xi: np.ndarray) -> np.ndarray:
  """Pose2 Expmap of (v_x, v_y, omega): the pose reached by constant twist for unit time."""
  t = _v_matrix(float(xi[2])) @ np.asarray(xi[:2], dtype=np.float64)
  return np.array([t[0], t[1], wrap(float(xi[2]))])


def log(a: np.ndarray) -> np.ndarray:
  """Pose2 Logmap (inverse of ``exp``; theta wrapped first)."""
  w = float(wrap(float(a[2])))
  v = np.linalg.solve(_v_matrix(w), np.asarray(a[:2], dtype=np.float64))
  return np.array([v[0], v[1], w])


def right_jacobian(xi: np.ndarray) -> np.ndarray:
  """Jr(xi) of Exp (gtsam ``Pose2.ExpmapDerivative``): Exp(xi + d) = Exp(xi) Exp(Jr(xi) d) to first order."""
  r1, r2, t = (float(v) for v in xi)
  if abs(t) < 1e-6:
    return np.array([[1, 0.5 * t, -0.5 * r2], [-0.5 * t, 1, 0.5 * r1], [0, 0, 1]])
  s, c = math.sin(t), math.cos(t)
  return np.array(
    [[s / t, (1 - c) / t, (t * r1 - r2 + r2 * c - r1 * s) / t**2], [(c - 1) / t, s / t, (r1 + t * r2 - r1 * c - r2 * s) / t**2], [0, 0, 1]]
  )


def adjoint(a: np.ndarray) -> np.ndarray:
  """Ad_a = [[c, -s, y], [s, c, -x], [0, 0, 1]] (gtsam Pose2.AdjointMap)."""
  c, s = math.cos(a[2]), math.sin(a[2])
  return np.array([[c, -s, a[1]], [s, c, -a[0]], [0.0, 0.0, 1.0]])


def propagate(cov_x: np.ndarray, u: np.ndarray, cov_u: np.ndarray) -> np.ndarray:
  """Covariance of x * u (right perturbation) from independent Sigma_x and Sigma_u:
  Ad_{u^-1} Sigma_x Ad_{u^-1}^T + Sigma_u."""
  ad = adjoint(inverse(u))
  out = ad @ cov_x @ ad.T + cov_u
  return 0.5 * (out + out.T)


def transform_points(a: np.ndarray, pts: np.ndarray) -> np.ndarray:
  """Maps (M, 2) points from a's frame to its parent: R_a p + t_a."""
  c, s = math.cos(a[2]), math.sin(a[2])
  rot = np.array([[c, -s], [s, c]])
  return pts @ rot.T + np.asarray(a[:2])
