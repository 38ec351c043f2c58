"""The validation checks, as functions that return numbers (used by tests/test_validate.py and by
``aslam validate``'s report).

- ``compare_windows``: Warp's converged window solve against gtsam's rebuild (``rebuild.solve``):
  newest-pose covariance (relative Frobenius error, reference gtsam) and optimized poses.
- ``wrong_convention``: the same comparison with a deliberately wrong convention, which must fail.
- ``fixed_lag_check``: marginalize mode against gtsam's fixed-lag smoother (``fixed_lag``).
- ``nees``: normalized estimation error squared of a trace against the ground truth.
- ``ate``: RMS position error.

Relative Frobenius error: ``||C_warp - C_gtsam||_F / ||C_gtsam||_F``. Pose error: max over the
window of max(|dx|, |dy|, |wrap(dtheta)|).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from aslam.slam import SlamConfig
from aslam.slam import reference as R
from aslam.validate.rebuild import solve

if TYPE_CHECKING:
  from aslam.validate.rollout import Trace

__all__ = [
  "COV_TOL",
  "POSE_TOL",
  "FIXED_LAG_TOL",
  "CALIBRATED",
  "WindowComparison",
  "rel_frobenius",
  "pose_error",
  "random_windows",
  "warp_solve",
  "compare_windows",
  "world_frame",
  "wrong_convention",
  "nees",
  "ate",
  "recorded_windows",
]

COV_TOL = 1e-4
"""Max relative Frobenius error of the newest-pose covariance, window rebuild (issue 4)."""
POSE_TOL = 1e-4
"""Max |optimized pose difference| (m, rad), window rebuild."""
FIXED_LAG_TOL = 1e-3
"""Max relative Frobenius error, marginalize mode against gtsam's fixed-lag smoother (docs/validation.md)."""

CALIBRATED = SlamConfig(odom_sd=(0.001, 0.02, 0.001, 0.02), sd_xy=(0.017, 0.1), sd_th=(0.033, 0.18))
"""A noise-calibrated Warp SLAM: odometry sd = BatchSim's real odometry noise (SimConfig.odom_noise),
scan-match sd = the paper's / 6 (one scale factor, fitted so that NEES ~ 3 on a 2-env, 300-step env1
rollout with seed 1; the report evaluates it on other seeds)."""

_ANGLES = -math.pi / 2 + np.arange(128) * math.pi / 127
_MOUNT = (-0.032, 0.0, 0.182)


def rel_frobenius(a: np.ndarray, ref: np.ndarray) -> float:
  """||a - ref||_F / ||ref||_F."""
  return float(np.linalg.norm(np.asarray(a) - np.asarray(ref)) / np.linalg.norm(ref))


def pose_error(a: np.ndarray, b: np.ndarray) -> float:
  """max |a - b| over (n, 3) poses, theta wrapped."""
  d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
  d = d.reshape(-1, 3)
  d[:, 2] = R.wrap(d[:, 2])
  return float(np.abs(d).max())


def random_windows(count: int, seed: int = 0, modes: tuple[str, ...] = ("anchor", "marginalize"), max_poses: int = 15) -> list[dict]:
  """``count`` windows per mode from ``aslam.slam.reference.random_window``, sizes uniform in 1..max_poses."""
  rng = np.random.default_rng(seed)
  return [R.random_window(rng, int(rng.integers(1, max_poses + 1)), mode) for mode in modes for _ in range(count)]


def warp_solve(windows: list[dict], iterations: int = 20) -> list[tuple[np.ndarray, np.ndarray]]:
  """Warp's answer for each window: imported into a ``WarpSlam`` (CPU, one env per window,
  ``damping=0``), ``optimize(iterations)`` undamped Gauss-Newton steps, then the window poses and
  the float64 newest-pose covariance at the final estimate. Returns [(poses (n, 3), cov (3, 3))]."""
  from aslam.slam import WarpSlam

  out: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(windows)
  for mode in ("anchor", "marginalize"):
    idx = [i for i, w in enumerate(windows) if w["mode"] == mode]
    if not idx:
      continue
    L = max(15, max(len(windows[i]["poses"]) for i in idx))
    cfg = SlamConfig(window=L, mode=mode, damping=0.0, gn_iterations=1, grid_size=(8, 8))
    slam = WarpSlam(cfg, len(idx), _ANGLES, _MOUNT, device="cpu")
    for e, i in enumerate(idx):
      slam.import_window(e, windows[i])
    slam.optimize(iterations)
    for e, i in enumerate(idx):
      out[i] = (slam.window_poses(e), slam.newest_covariance(e))
  return out  # type: ignore[return-value]


@dataclass
class WindowComparison:
  """Per-window numbers of ``compare_windows`` (arrays of one entry per window)."""

  modes: np.ndarray
  sizes: np.ndarray
  cov_rel: np.ndarray
  """Relative Frobenius error of Warp's newest-pose covariance (reference: gtsam Marginals)."""
  pose_err: np.ndarray
  """max |pose difference| over the window (m / rad)."""
  gtsam_iterations: np.ndarray
  newton_warp: np.ndarray
  """max |Gauss-Newton step| of the float64 NumPy reference at Warp's result (convergence)."""
  newton_gtsam: np.ndarray
  """The same at gtsam's result."""
  cov_rel_cf: np.ndarray
  """``cov_rel`` against gtsam with closed-form Jacobians (``rebuild`` diagnostic; NaN if not computed)."""
  pose_err_cf: np.ndarray

  def summary(self) -> dict[str, float]:
    return {
      "max_cov_rel_closed_form": float(np.nanmax(self.cov_rel_cf)) if np.isfinite(self.cov_rel_cf).any() else float("nan"),
      "max_pose_err_closed_form": float(np.nanmax(self.pose_err_cf)) if np.isfinite(self.pose_err_cf).any() else float("nan"),
      "windows": int(len(self.cov_rel)),
      "max_cov_rel": float(self.cov_rel.max()),
      "median_cov_rel": float(np.median(self.cov_rel)),
      "max_pose_err": float(self.pose_err.max()),
      "max_newton_warp": float(self.newton_warp.max()),
      "max_newton_gtsam": float(self.newton_gtsam.max()),
      "max_gtsam_iterations": int(self.gtsam_iterations.max()),
    }


def compare_windows(windows: list[dict], iterations: int = 20, closed_form: bool = False) -> WindowComparison:
  """Both solvers iterated to convergence from each window's poses; Warp against gtsam. With
  ``closed_form`` also against gtsam with closed-form Jacobians (diagnostic)."""
  warp = warp_solve(windows, iterations)
  rows = []
  for w, (wp_poses, wp_cov) in zip(windows, warp):
    g = solve(w)
    cf = solve(w, jacobians="closed-form") if closed_form else None
    rows.append(
      (
        w["mode"],
        len(w["poses"]),
        rel_frobenius(wp_cov, g.cov),
        pose_error(wp_poses, g.poses),
        g.iterations,
        pose_error(R.gn_step(w, 0.0, wp_poses), wp_poses),
        pose_error(R.gn_step(w, 0.0, g.poses), g.poses),
        rel_frobenius(wp_cov, cf.cov) if cf else np.nan,
        pose_error(wp_poses, cf.poses) if cf else np.nan,
      )
    )
  cols = list(zip(*rows))
  return WindowComparison(*(np.array(c) for c in cols))


def world_frame(cov: np.ndarray, theta: float) -> np.ndarray:
  """A body-frame tangent covariance expressed in world (x, y, theta) coordinates to first order:
  A Sigma A^T with A = blkdiag(R(theta), 1) (x * Exp(xi) moves the position by R(theta) xi_v)."""
  c, s = math.cos(theta), math.sin(theta)
  a = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
  return a @ np.asarray(cov) @ a.T


def wrong_convention(windows: list[dict], iterations: int = 20) -> dict[str, np.ndarray]:
  """Relative covariance errors under two deliberately wrong conventions (each must fail the
  1e-4 check):

  - ``xytheta``: gtsam rebuilt with plain (x, y, theta) vectors and plain coordinate
    differences (``rebuild(parametrization="xytheta")``) against Warp's covariance;
  - ``world_frame``: Warp's covariance rotated to the world frame (``world_frame``) and reported
    as if body-frame, against gtsam's correct Pose2 Marginals.
  Also ``correct`` (the right comparison) for reference."""
  warp = warp_solve(windows, iterations)
  out: dict[str, list[float]] = {"correct": [], "xytheta": [], "world_frame": []}
  for w, (wp_poses, wp_cov) in zip(windows, warp):
    g = solve(w)
    out["correct"].append(rel_frobenius(wp_cov, g.cov))
    out["xytheta"].append(rel_frobenius(wp_cov, solve(w, parametrization="xytheta").cov))
    out["world_frame"].append(rel_frobenius(world_frame(wp_cov, float(wp_poses[-1, 2])), g.cov))
  return {k: np.array(v) for k, v in out.items()}


def nees(truth: np.ndarray, est: np.ndarray, covs: np.ndarray) -> np.ndarray:
  """NEES e' Sigma^-1 e with e = Log(est^-1 truth) (the body-frame tangent error, right
  perturbation: truth = est * Exp(e)), for arrays (..., 3), (..., 3), (..., 3, 3)."""
  t = np.asarray(truth, dtype=np.float64).reshape(-1, 3)
  x = np.asarray(est, dtype=np.float64).reshape(-1, 3)
  c = np.asarray(covs, dtype=np.float64).reshape(-1, 3, 3)
  e = np.array([R.logmap(R.between(xi, ti)) for xi, ti in zip(x, t)])
  out = np.einsum("ki,ki->k", e, np.linalg.solve(c, e[..., None])[..., 0])
  return out.reshape(np.asarray(truth).shape[:-1])


def ate(truth: np.ndarray, est: np.ndarray) -> float:
  """RMS position error (m), no alignment (``aslam.metrics.ate_rmse``)."""
  from aslam.metrics import ate_rmse

  return ate_rmse(truth, est)


def recorded_windows(trace: Trace, steps: list[int] | None = None) -> list[dict]:
  """Every env's window recorded at the given steps (default: all recorded ones, step 0 excluded)."""
  keys = sorted(k for k in trace.windows if k > 0) if steps is None else steps
  return [w for k in keys for w in trace.windows[k]]
