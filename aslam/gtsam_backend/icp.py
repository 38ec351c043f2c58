"""2D point-to-line ICP on lidar scans, with a Hessian-based covariance and a fitness score.

Problem. Find the pose T = (x, y, theta) of the *source* scan's frame in the *target* scan's
frame (T = target.between(source), the BetweenFactorPose2 measurement) that minimizes

    sum_i rho( n_i . (T p_i - q_i) )

over correspondences (p_i in the source frame, q_i its nearest target point, n_i the unit
normal of the target's local line at q_i from a PCA of q_i's nearest neighbours), rho a
Huber loss. (A point-to-point fallback for target points without a clean line fit was
tried and dropped: on 128-beam scans with 1 cm noise it tripled the error, because sparse
targets bias point-to-point residuals by up to half the point spacing.)

Linearization (gtsam's right perturbation T <- T * Exp(xi), xi = (v_x, v_y, omega)):

    T Exp(xi) p  ~  R (p + v + omega * perp(p)) + t,      perp(p) = (-p_y, p_x)
    r_i(xi)      ~  r_i + J_i xi,     J_i = [ m_x, m_y, m . perp(p_i) ],   m = R^T n_i

so each Gauss-Newton step solves (J^T W J) xi = -J^T W r (W the Huber weights) and applies
T <- T * Exp(xi). The correspondence gate shrinks geometrically from ``gate_start`` to
``gate_end`` so large initial errors are captured and outliers are cut late.

Covariance. At convergence, with H = J^T W J and the residual variance
s^2 = max(sum w r^2 / (n - 3), sigma_floor^2), the measurement covariance in the tangent
coordinates of T is

    Sigma = cov_scale * (H / s^2 + diag(1 / ceil_sd^2))^-1 + diag(floor_sd^2).

The diag(1/ceil^2) term is a weak prior that keeps a degenerate geometry (a straight
corridor: H singular along it) finite, at most ceil_sd; the floor accounts for what the
Hessian ignores (correspondence errors, quantization, time skew), so the matcher is never
trusted beyond floor_sd. ``cov_scale`` inflates the Hessian part (the classic Hessian
covariance of ICP is optimistic: it assumes correct, independent correspondences).

Fitness: the share of source points whose point-to-line distance to a gated correspondence
is below ``inlier_dist``; ``rmse`` is the point-to-line RMS over those inliers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from aslam import se2

__all__ = ["IcpConfig", "IcpResult", "LineModel", "scan_to_points", "icp"]


@dataclass(frozen=True)
class IcpConfig:
  max_iterations: int = 40
  """Gauss-Newton iterations at most."""
  gate_start: float = 0.5
  """Correspondence distance gate of the first iteration (m): the capture range."""
  gate_end: float = 0.15
  """Final correspondence gate (m)."""
  gate_decay: float = 0.7
  """Factor applied to the gate per iteration until it reaches gate_end."""
  normal_neighbors: int = 5
  """Target points (itself included) used to fit the local line at each target point."""
  normal_radius: float = 0.4
  """Neighbours farther than this (m) do not enter the line fit."""
  max_line_ratio: float = 0.5
  """A local fit is a line when sqrt(lambda_min / lambda_max) of its scatter is below this.
  Measured on 128-beam scans of env1-like rough walls with 1 cm noise: 0.5 gives 3 mm / 2.7 mrad
  RMS pairwise error; 0.2 rejects most noisy close-range fits and doubles it (exact scans of
  smooth walls would prefer 0.2: corner points then never enter, and ICP is exact)."""
  huber: float = 0.03
  """Huber threshold on the point-to-line residual (m)."""
  tol_translation: float = 1e-4
  """Convergence: step below this (m) ..."""
  tol_rotation: float = 1e-4
  """... and below this (rad), once the gate has reached gate_end."""
  accept_step: float = 1e-3
  """A match that hit max_iterations still counts as converged when its last step (m and
  rad) was below this: nearest-neighbour ICP can cycle between correspondence sets."""
  inlier_dist: float = 0.05
  """Point-to-line distance (m) under which a source point counts for the fitness."""
  min_correspondences: int = 20
  """Fewer gated correspondences than this is a failed match."""
  sigma_floor: float = 0.01
  """Lower bound of the residual sd s used for the covariance (m): the lidar's range noise."""
  cov_scale: float = 1.0
  """Inflation of the Hessian covariance (variance factor)."""
  floor_sd: tuple[float, float] = (0.002, 0.001)
  """Covariance floor added on the diagonal: sd (m) for x and y, sd (rad) for theta."""
  ceil_sd: tuple[float, float] = (2.0, 1.0)
  """Weak-prior bound on a degenerate direction: sd (m) for x, y and (rad) for theta."""


@dataclass
class IcpResult:
  pose: np.ndarray
  """(3,) x, y, theta of the source frame in the target frame (target.between(source))."""
  cov: np.ndarray
  """(3, 3) covariance of ``pose`` in gtsam Pose2 tangent coordinates (right perturbation)."""
  hessian: np.ndarray
  """(3, 3) J^T W J at convergence (no scaling by the residual variance)."""
  fitness: float
  """Share of source points that are inliers (point-to-line distance < inlier_dist)."""
  rmse: float
  """Point-to-line RMS (m) over the inliers."""
  n_correspondences: int
  iterations: int
  converged: bool
  ok: bool
  """Converged with at least min_correspondences correspondences."""
  message: str = field(default="")


def scan_to_points(ranges: np.ndarray, angles: np.ndarray, mount: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
  """Valid returns of one scan as (M, 2) points in the robot frame.

  Beam i leaves the lidar at ``mount`` (x, y in the robot frame) at angle ``angles[i]`` from
  the heading; a return is valid when min_range < r < max_range and finite (r >= max_range
  is "no return", r <= min_range is "too close to measure").
  """
  r = np.asarray(ranges, dtype=np.float64)
  ok = np.isfinite(r) & (r > min_range) & (r < max_range)
  a = angles[ok]
  return np.stack([mount[0] + r[ok] * np.cos(a), mount[1] + r[ok] * np.sin(a)], axis=1)


class LineModel:
  """A target point cloud ready for point-to-line matching: KD-tree plus per-point unit
  normals from a PCA of each point's neighbourhood (``valid`` marks line-like fits)."""

  def __init__(self, points: np.ndarray, cfg: IcpConfig):
    self.points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    self.tree = cKDTree(self.points) if len(self.points) else None
    self.normals, self.valid = self._fit_normals(cfg)

  def _fit_normals(self, cfg: IcpConfig) -> tuple[np.ndarray, np.ndarray]:
    m = len(self.points)
    if m < 3:
      return np.zeros((m, 2)), np.zeros(m, dtype=bool)
    k = min(cfg.normal_neighbors, m)
    dist, idx = self.tree.query(self.points, k=k)
    w = (dist <= cfg.normal_radius).astype(np.float64)  # (m, k), the point itself always in
    nb = self.points[idx]  # (m, k, 2)
    cnt = w.sum(1)
    mean = (nb * w[..., None]).sum(1) / cnt[:, None]
    d = (nb - mean[:, None, :]) * np.sqrt(w)[..., None]
    scatter = np.einsum("mki,mkj->mij", d, d) / cnt[:, None, None]
    evals, evecs = np.linalg.eigh(scatter)  # ascending: the normal is the first eigenvector
    normals = evecs[:, :, 0]
    ratio = np.sqrt(np.maximum(evals[:, 0], 0.0) / np.maximum(evals[:, 1], 1e-18))
    valid = (cnt >= 3) & (ratio < cfg.max_line_ratio) & (evals[:, 1] > 1e-12)
    return normals, valid


def _correspond(model: LineModel, src: np.ndarray, pose: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Gated nearest neighbours of the transformed source points whose target point has a line
  fit. Returns (source indices, unit normals n, residuals n . (T p - q))."""
  pw = se2.transform_points(pose, src)
  dist, j = model.tree.query(pw, k=1, distance_upper_bound=gate)
  hit = np.isfinite(dist)
  hit[hit] = model.valid[j[hit]]
  i = np.nonzero(hit)[0]
  n = model.normals[j[i]]
  r = np.sum(n * (pw[i] - model.points[j[i]]), axis=1)
  return i, n, r


def _normal_equations(src: np.ndarray, pose: np.ndarray, i: np.ndarray, u: np.ndarray, r: np.ndarray, huber: float):
  """J^T W J, J^T W r and the Huber weights, for residuals r = u . (T p - q) along unit
  normals u, with the right-perturbation Jacobian J = [m_x, m_y, m . perp(p)], m = R^T u."""
  c, s = math.cos(pose[2]), math.sin(pose[2])
  mx = c * u[:, 0] + s * u[:, 1]
  my = -s * u[:, 0] + c * u[:, 1]
  p = src[i]
  jac = np.stack([mx, my, -mx * p[:, 1] + my * p[:, 0]], axis=1)
  a = np.abs(r)
  w = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-12))
  jw = jac * w[:, None]
  return jw.T @ jac, jw.T @ r, w


def _covariance(h: np.ndarray, sigma2: float, cfg: IcpConfig) -> np.ndarray:
  """cov_scale * (H / s^2 + diag(1/ceil^2))^-1 + diag(floor^2) (module docstring)."""
  ceil = np.array([cfg.ceil_sd[0], cfg.ceil_sd[0], cfg.ceil_sd[1]])
  floor = np.array([cfg.floor_sd[0], cfg.floor_sd[0], cfg.floor_sd[1]])
  info = h / sigma2 + np.diag(1.0 / ceil**2)
  cov = cfg.cov_scale * np.linalg.inv(info) + np.diag(floor**2)
  return 0.5 * (cov + cov.T)


def _failed(pose: np.ndarray, it: int, n: int, msg: str) -> IcpResult:
  return IcpResult(pose, np.full((3, 3), np.nan), np.zeros((3, 3)), 0.0, float("inf"), n, it, False, False, msg)


def icp(target: LineModel | np.ndarray, source: np.ndarray, init: np.ndarray, cfg: IcpConfig) -> IcpResult:
  """Aligns ``source`` (M, 2) to ``target`` starting from ``init`` = target.between(source)
  guess. See the module docstring for the cost, the steps and the covariance."""
  model = target if isinstance(target, LineModel) else LineModel(target, cfg)
  src = np.asarray(source, dtype=np.float64).reshape(-1, 2)
  pose = np.asarray(init, dtype=np.float64).copy()
  if model.tree is None or len(src) < cfg.min_correspondences or model.valid.sum() < 3:
    return _failed(pose, 0, 0, "too few points")
  gate, converged, it, xi = cfg.gate_start, False, 0, np.full(3, np.inf)
  for it in range(1, cfg.max_iterations + 1):
    i, u, r = _correspond(model, src, pose, gate)
    if len(i) < cfg.min_correspondences:
      return _failed(pose, it, len(i), f"{len(i)} residual rows within {gate:.3f} m")
    h, g, _ = _normal_equations(src, pose, i, u, r, cfg.huber)
    try:
      xi = -np.linalg.solve(h + 1e-9 * np.trace(h) * np.eye(3), g)
    except np.linalg.LinAlgError:
      return _failed(pose, it, len(i), "singular normal equations")
    pose = se2.compose(pose, se2.exp(xi))
    at_end = gate <= cfg.gate_end
    if at_end and math.hypot(xi[0], xi[1]) < cfg.tol_translation and abs(xi[2]) < cfg.tol_rotation:
      converged = True
      break
    gate = max(cfg.gate_end, gate * cfg.gate_decay)
  if not converged and gate <= cfg.gate_end:
    converged = bool(math.hypot(xi[0], xi[1]) < cfg.accept_step and abs(xi[2]) < cfg.accept_step)
  return _finish(model, src, pose, it, converged, cfg)


def _finish(model: LineModel, src: np.ndarray, pose: np.ndarray, it: int, converged: bool, cfg: IcpConfig) -> IcpResult:
  """Scores and the covariance at the final pose."""
  i, u, r = _correspond(model, src, pose, cfg.gate_end)
  n = len(i)
  if n < cfg.min_correspondences:
    return _failed(pose, it, n, f"{n} residual rows at the final gate")
  h, _, w = _normal_equations(src, pose, i, u, r, cfg.huber)
  sigma2 = max(float(np.sum(w * r * r)) / max(n - 3, 1), cfg.sigma_floor**2)
  inl = np.abs(r) < cfg.inlier_dist
  fitness = float(inl.sum()) / len(src)
  rmse = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("inf")
  cov = _covariance(h, sigma2, cfg)
  return IcpResult(pose, cov, h, fitness, rmse, n, it, converged, converged, "" if converged else "not converged")
