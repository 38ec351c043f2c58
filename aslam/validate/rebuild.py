"""Window rebuild: one env's Warp SLAM window (``WarpSlam.export_window``) as a gtsam problem.

The window dict holds the poses (oldest first), the gauge on pose 0, the scan-match unary
factors and the odometry factors, all float64, in gtsam Pose2 conventions (tangent vectors in
the body frame, right perturbation ``x * Exp(xi)``, residuals as Log maps). Pose ``i`` of the
window becomes gtsam key ``x<offset + i>``.

Factors (``parametrization="pose2"``, the correct one):

- gauge, ``anchor`` mode: ``PriorFactorPose2(mean, Gaussian.Covariance(info^-1))``, error
  ``Log(mean^-1 x0)``: exactly Warp's anchor prior (same residual, same Jacobian Jr^-1(r)).
- gauge, ``marginalize`` mode: the Warp cost is the linear container
  ``1/2 d' Lambda d + grad' d`` with ``d = Log(mean^-1 x0)`` and a constant Jacobian. gtsam's
  ``HessianFactor(j, G, g, f)`` has the error ``1/2 d' G d - d' g + 1/2 f``, so ``G = Lambda``,
  ``g = -grad``; we take ``f = grad' Lambda^-1 grad`` so that the error is
  ``1/2 (d + Lambda^-1 grad)' Lambda (d + Lambda^-1 grad) >= 0`` (Warp's cost plus a constant:
  the same minimizer, gradient and Hessian; a non-negative error keeps gtsam's relative
  convergence test meaningful). Wrapped in ``LinearContainerFactor`` at the linearization
  point ``mean``: gtsam re-linearizes it at ``x`` with ``d = mean.localCoordinates(x)`` =
  ``Log(mean^-1 x)`` (Pose2's chart is Expmap/Logmap; checked in the tests) and keeps ``G``.
- scan match: ``PriorFactorPose2(z, Gaussian.Covariance(cov))``.
- odometry: ``BetweenFactorPose2(x_{i-1}, x_i, u, Gaussian.Covariance(cov))``, error
  ``Log(u^-1 (x_{i-1}^-1 x_i))``.

``parametrization="xytheta"`` is a deliberately wrong model, kept to prove that the validation
catches a wrong convention: each pose is a plain vector (x, y, theta) with additive,
world-frame updates, and residuals are plain coordinate differences (prior ``x - z``;
odometry ``R_{i-1}^T (t_i - t_{i-1}) - u_t``, ``theta_i - theta_{i-1} - u_theta``), with the
same covariances. Its marginal covariances live in world (x, y, theta) coordinates.

``jacobians="closed-form"`` (a diagnostic) keeps the Pose2 model and gtsam's residuals but
replaces the factors' Jacobians, which gtsam takes from ``Pose2::LogmapDerivative``, by the
closed-form Jr^-1 of ``aslam.slam.reference`` (``CustomFactor``): gtsam's derivative loses
precision for residual angles around 1e-5..1e-4 (``report.jacobian_precision``), and this
option shows how much of a Warp-gtsam difference that accounts for.

``solve`` optimizes with Gauss-Newton to convergence (tight tolerances) and returns the
optimized poses and ``gtsam.Marginals(graph, result).marginalCovariance(newest)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from aslam.se2 import wrap

__all__ = [
  "key",
  "pose2",
  "vec",
  "gaussian",
  "marginal_factor",
  "prior_factor",
  "between_factor",
  "rebuild",
  "optimize",
  "solve",
  "GtsamSolution",
  "PARAMETRIZATIONS",
  "JACOBIANS",
]

PARAMETRIZATIONS = ("pose2", "xytheta")
JACOBIANS = ("gtsam", "closed-form")


def key(i: int) -> int:
  """gtsam key of global pose index ``i``: ``x<i>``."""
  return gtsam.symbol("x", int(i))


def pose2(v: np.ndarray) -> gtsam.Pose2:
  return gtsam.Pose2(float(v[0]), float(v[1]), float(v[2]))


def vec(p: gtsam.Pose2) -> np.ndarray:
  return np.array([p.x(), p.y(), p.theta()])


def gaussian(cov: np.ndarray) -> gtsam.noiseModel.Gaussian:
  """Full-covariance Gaussian noise model (symmetrized, float64)."""
  c = np.asarray(cov, dtype=np.float64)
  return gtsam.noiseModel.Gaussian.Covariance(0.5 * (c + c.T))


def marginal_factor(k: int, mean: np.ndarray | gtsam.Pose2, info: np.ndarray, grad: np.ndarray) -> gtsam.LinearContainerFactor:
  """Warp's marginal prior ``1/2 d' info d + grad' d`` (``d`` = local coordinates of the
  variable at ``mean``) as a gtsam ``LinearContainerFactor`` of a ``HessianFactor`` with
  ``G = info``, ``g = -grad``, ``f = grad' info^-1 grad`` (module docstring for the sign).
  ``mean``: the linearization point, a Pose2 or its (x, y, theta) array."""
  lam = np.asarray(info, dtype=np.float64)
  lam = 0.5 * (lam + lam.T)
  g = np.asarray(grad, dtype=np.float64).reshape(3)
  f = float(g @ np.linalg.solve(lam, g))
  lin = gtsam.Values()
  lin.insert(k, mean if isinstance(mean, gtsam.Pose2) else pose2(mean))
  return gtsam.LinearContainerFactor(gtsam.HessianFactor(k, lam, -g, f), lin)


def _marginal_factor_vector(k: int, mean: np.ndarray, info: np.ndarray, grad: np.ndarray) -> gtsam.LinearContainerFactor:
  """The same container at a plain-vector linearization point (``d = x - mean``)."""
  lam = np.asarray(info, dtype=np.float64)
  lam = 0.5 * (lam + lam.T)
  g = np.asarray(grad, dtype=np.float64).reshape(3)
  lin = gtsam.Values()
  lin.insert(k, np.asarray(mean, dtype=np.float64).copy())
  return gtsam.LinearContainerFactor(gtsam.HessianFactor(k, lam, -g, float(g @ np.linalg.solve(lam, g))), lin)


# --- the deliberately wrong (x, y, theta) model ------------------------------------------------


def _xyt_prior(k: int, z: np.ndarray, cov: np.ndarray) -> gtsam.CustomFactor:
  """Prior with the plain difference e = x - z (theta wrapped), J = I."""
  z = np.asarray(z, dtype=np.float64).copy()

  def error(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
    x = values.atVector(this.keys()[0])
    if jac is not None:
      jac[0] = np.eye(3)
    return np.array([x[0] - z[0], x[1] - z[1], wrap(x[2] - z[2])])

  return gtsam.CustomFactor(gaussian(cov), [k], error)


def _xyt_between(k0: int, k1: int, u: np.ndarray, cov: np.ndarray) -> gtsam.CustomFactor:
  """Odometry with plain differences: e_t = R(th0)^T (t1 - t0) - u_t, e_th = th1 - th0 - u_th.

  Jacobians in the additive (x, y, theta) coordinates: de_t/dt0 = -R0^T, de_t/dth0 =
  dR0^T/dth (t1 - t0) with dR^T/dth = [[-s, c], [-c, -s]], de_t/dt1 = R0^T; de_th/dth0 = -1,
  de_th/dth1 = 1."""
  u = np.asarray(u, dtype=np.float64).copy()

  def error(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
    a, b = values.atVector(this.keys()[0]), values.atVector(this.keys()[1])
    c, s = np.cos(a[2]), np.sin(a[2])
    rt = np.array([[c, s], [-s, c]])
    dt = b[:2] - a[:2]
    if jac is not None:
      j0 = np.zeros((3, 3))
      j0[:2, :2] = -rt
      j0[:2, 2] = np.array([[-s, c], [-c, -s]]) @ dt
      j0[2, 2] = -1.0
      j1 = np.zeros((3, 3))
      j1[:2, :2] = rt
      j1[2, 2] = 1.0
      jac[0], jac[1] = j0, j1
    et = rt @ dt - u[:2]
    return np.array([et[0], et[1], wrap(b[2] - a[2] - u[2])])

  return gtsam.CustomFactor(gaussian(cov), [k0, k1], error)


# --- Pose2 factors with closed-form Jacobians (diagnostic) -------------------------------------


def _jr_inv(e: np.ndarray) -> np.ndarray:
  """Jr^-1(e), the inverse right Jacobian of SE(2) (closed form of aslam.slam.reference)."""
  from aslam.slam import reference as R

  return np.linalg.inv(R.right_jacobian(np.asarray(e, dtype=np.float64)))


def _cf_prior(k: int, z: np.ndarray, cov: np.ndarray) -> gtsam.CustomFactor:
  """PriorFactorPose2's error Log(z^-1 x) with the Jacobian Jr^-1(e)."""
  zp = pose2(z)

  def error(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
    e = gtsam.Pose2.Logmap(zp.between(values.atPose2(this.keys()[0])))
    if jac is not None:
      jac[0] = _jr_inv(e)
    return e

  return gtsam.CustomFactor(gaussian(cov), [k], error)


def _cf_between(k0: int, k1: int, u: np.ndarray, cov: np.ndarray) -> gtsam.CustomFactor:
  """BetweenFactorPose2's error Log(u^-1 (x0^-1 x1)) with the Jacobians -Jr^-1(e) Ad(d^-1) and
  Jr^-1(e), d = x0^-1 x1."""
  up = pose2(u)

  def error(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> np.ndarray:
    d = values.atPose2(this.keys()[0]).between(values.atPose2(this.keys()[1]))
    e = gtsam.Pose2.Logmap(up.between(d))
    if jac is not None:
      j = _jr_inv(e)
      jac[0], jac[1] = -j @ d.inverse().AdjointMap(), j
    return e

  return gtsam.CustomFactor(gaussian(cov), [k0, k1], error)


def prior_factor(k: int, z: np.ndarray, cov: np.ndarray, jacobians: str = "gtsam") -> gtsam.NonlinearFactor:
  """``PriorFactorPose2(z, cov)`` (or its closed-form-Jacobian twin)."""
  return gtsam.PriorFactorPose2(k, pose2(z), gaussian(cov)) if jacobians == "gtsam" else _cf_prior(k, z, cov)


def between_factor(k0: int, k1: int, u: np.ndarray, cov: np.ndarray, jacobians: str = "gtsam") -> gtsam.NonlinearFactor:
  """``BetweenFactorPose2(u, cov)`` (or its closed-form-Jacobian twin)."""
  return gtsam.BetweenFactorPose2(k0, k1, pose2(u), gaussian(cov)) if jacobians == "gtsam" else _cf_between(k0, k1, u, cov)


# --- rebuild, optimize, marginals ---------------------------------------------------------------


def rebuild(
  window: dict, offset: int = 0, parametrization: str = "pose2", jacobians: str = "gtsam"
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
  """The window's factor graph and initial values (the window's current poses).

  Args:
    window: ``WarpSlam.export_window`` dict (or ``aslam.slam.reference.random_window``).
    offset: global index of the window's pose 0 (its gtsam key is ``x<offset>``).
    parametrization: ``"pose2"`` (gtsam's, correct) or ``"xytheta"`` (wrong on purpose).
    jacobians: ``"gtsam"`` (PriorFactorPose2 / BetweenFactorPose2) or ``"closed-form"`` (diagnostic).
  """
  if parametrization not in PARAMETRIZATIONS:
    raise ValueError(f"parametrization must be one of {PARAMETRIZATIONS}, got {parametrization!r}")
  if jacobians not in JACOBIANS:
    raise ValueError(f"jacobians must be one of {JACOBIANS}, got {jacobians!r}")
  poses = np.asarray(window["poses"], dtype=np.float64)
  n = len(poses)
  graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
  pr = window["prior"]
  k0 = key(offset)
  plain = parametrization == "xytheta"
  for i in range(n):
    values.insert(key(offset + i), poses[i].copy() if plain else pose2(poses[i]))
  if window["mode"] == "anchor":
    cov = np.linalg.inv(np.asarray(pr["info"], dtype=np.float64))
    graph.add(_xyt_prior(k0, pr["mean"], cov) if plain else prior_factor(k0, pr["mean"], cov, jacobians))
  elif window["mode"] == "marginalize":
    grad = pr.get("grad", np.zeros(3))
    graph.add(_marginal_factor_vector(k0, pr["mean"], pr["info"], grad) if plain else marginal_factor(k0, pr["mean"], pr["info"], grad))
  else:
    raise ValueError(f"window mode must be 'anchor' or 'marginalize', got {window['mode']!r}")
  for i, z, cov in window["scans"]:
    ki = key(offset + i)
    graph.add(_xyt_prior(ki, z, cov) if plain else prior_factor(ki, z, cov, jacobians))
  for i0, i1, u, cov in window["odometry"]:
    ka, kb = key(offset + i0), key(offset + i1)
    graph.add(_xyt_between(ka, kb, u, cov) if plain else between_factor(ka, kb, u, cov, jacobians))
  return graph, values


def _max_step(delta: gtsam.VectorValues) -> float:
  """max |delta_i| over every variable's tangent components."""
  v = delta.vector()
  return float(np.abs(v).max()) if v.size else 0.0


def optimize(
  graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, method: str = "gauss-newton", tol: float = 1e-10, max_iterations: int = 100
) -> tuple[gtsam.Values, int]:
  """Optimizes to convergence; returns (result, iterations).

  ``gauss-newton`` (default, as Warp: undamped): x <- x.retract(delta) with delta from gtsam's
  elimination of ``graph.linearize(x)``. Stops when max |delta| <= ``tol``, or at the numerical
  noise floor: a step below 1e-6 that is not at least 10x smaller than the previous one (Gauss-
  Newton near its fixed point shrinks the step quadratically; a step that stalls is rounding).
  The floor exists because gtsam's ``Pose2::LogmapDerivative`` loses precision for residual
  angles around 1e-5..1e-3 (0.5 sin a / (1 - cos a) cancels: an entry is off by 6e-6 at
  a = 6.5e-5, against an mpmath reference), which makes the steps wander at ~1e-8.
  The stop is on the step, not on the error: with the marginal container's constant Jacobian
  the Gauss-Newton fixed point (Warp's too) is not an exact stationary point of the error, so
  ``GaussNewtonOptimizer``'s "error increased" test would stop early.
  ``levenberg-marquardt``: gtsam's optimizer with tolerances 1e-15."""
  if method == "gauss-newton":
    x = gtsam.Values(values)
    prev = np.inf
    for it in range(1, max_iterations + 1):
      delta = graph.linearize(x).optimize()
      x = x.retract(delta)
      step = _max_step(delta)
      if step <= tol or (step < 1e-6 and step > 0.1 * prev):
        return x, it
      prev = step
    return x, max_iterations
  if method != "levenberg-marquardt":
    raise ValueError(f"method must be 'gauss-newton' or 'levenberg-marquardt', got {method!r}")
  params = gtsam.LevenbergMarquardtParams()
  params.setRelativeErrorTol(1e-15)
  params.setAbsoluteErrorTol(1e-15)
  params.setMaxIterations(max_iterations)
  opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
  return opt.optimize(), int(opt.iterations())


@dataclass
class GtsamSolution:
  """gtsam's answer for one window."""

  poses: np.ndarray
  """(n, 3) optimized poses (x, y, theta), oldest first."""
  cov: np.ndarray
  """(3, 3) newest-pose marginal covariance (Pose2: body-frame tangent; xytheta: world (x, y, theta))."""
  iterations: int
  error: float
  """Final graph error (Warp's cost plus the container constant)."""


def solve(window: dict, parametrization: str = "pose2", method: str = "gauss-newton", jacobians: str = "gtsam") -> GtsamSolution:
  """Rebuilds ``window``, optimizes to convergence, and computes the newest pose's
  ``gtsam.Marginals`` covariance at the optimum."""
  graph, values = rebuild(window, parametrization=parametrization, jacobians=jacobians)
  result, iters = optimize(graph, values, method)
  n = len(window["poses"])
  if parametrization == "xytheta":
    poses = np.array([result.atVector(key(i)) for i in range(n)])
  else:
    poses = np.array([vec(result.atPose2(key(i))) for i in range(n)])
  cov = gtsam.Marginals(graph, result).marginalCovariance(key(n - 1))
  return GtsamSolution(poses=poses, cov=np.asarray(cov, dtype=np.float64), iterations=iters, error=float(graph.error(result)))
