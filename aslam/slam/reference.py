"""float64 NumPy reference of the window problem (dense, no Warp): the oracle for the Warp
Gauss-Newton kernels and a readable statement of the maths.

A window is the dict of ``WarpSlam.export_window``. The Hessian is assembled densely
(3n x 3n) from each factor's residual r and Jacobians J (gtsam conventions, see
``aslam.slam.se2``; the SE(2) maths is ``aslam.se2``'s): H = sum J' W J, g = sum J' W r; a Gauss-Newton step solves
(H + damping I) delta = -g and retracts x_i <- x_i Exp(delta_i).
"""

from __future__ import annotations

import numpy as np

from aslam.se2 import adjoint, between, compose, inverse, right_jacobian, wrap
from aslam.se2 import exp as expmap
from aslam.se2 import log as logmap

__all__ = [
  "wrap",
  "compose",
  "between",
  "inverse",
  "expmap",
  "logmap",
  "right_jacobian",
  "adjoint",
  "hessian",
  "gn_step",
  "newest_covariance",
  "random_window",
]


def hessian(window: dict, poses: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
  """Dense H (3n, 3n), g (3n,) and the cost 1/2 sum r' W r at ``poses`` (default: the window's)."""
  x = np.asarray(window["poses"] if poses is None else poses, dtype=np.float64)
  n = len(x)
  H = np.zeros((3 * n, 3 * n))
  g = np.zeros(3 * n)
  cost = 0.0

  def add(blocks, r, w):
    nonlocal cost
    for i, ji in blocks:
      for k, jk in blocks:
        H[3 * i : 3 * i + 3, 3 * k : 3 * k + 3] += ji.T @ w @ jk
      g[3 * i : 3 * i + 3] += ji.T @ w @ r
    cost += 0.5 * r @ w @ r

  pr = window["prior"]
  if window["mode"] == "anchor":
    r = logmap(between(pr["mean"], x[0]))
    add([(0, np.linalg.inv(right_jacobian(r)))], r, pr["info"])
  else:  # linear container: 1/2 d' L d + grad' d, d = Log(mean^-1 x0), constant Jacobian
    d = logmap(between(pr["mean"], x[0]))
    H[:3, :3] += pr["info"]
    g[:3] += pr["info"] @ d + pr["grad"]
    cost += 0.5 * d @ pr["info"] @ d + pr["grad"] @ d
  for i, z, cov in window["scans"]:
    r = logmap(between(z, x[i]))
    add([(i, np.linalg.inv(right_jacobian(r)))], r, np.linalg.inv(cov))
  for i0, i1, u, cov in window["odometry"]:
    d = between(x[i0], x[i1])
    r = logmap(between(u, d))
    jb = np.linalg.inv(right_jacobian(r))
    add([(i0, -jb @ adjoint(inverse(d))), (i1, jb)], r, np.linalg.inv(cov))
  return H, g, cost


def gn_step(window: dict, damping: float = 0.0, poses: np.ndarray | None = None) -> np.ndarray:
  """One (damped) Gauss-Newton step from ``poses``; returns the new poses (n, 3)."""
  x = np.asarray(window["poses"] if poses is None else poses, dtype=np.float64)
  H, g, _ = hessian(window, x)
  delta = np.linalg.solve(H + damping * np.eye(len(g)), -g).reshape(-1, 3)
  return np.array([compose(x[i], expmap(delta[i])) for i in range(len(x))])


def newest_covariance(window: dict, poses: np.ndarray | None = None) -> np.ndarray:
  """The newest pose's 3x3 block of H^-1."""
  H, _, _ = hessian(window, poses)
  return np.linalg.inv(H)[-3:, -3:]


def random_window(rng: np.random.Generator, n: int, mode: str = "anchor", scan_prob: float = 0.7) -> dict:
  """A random but realistic window: a wandering trajectory, noisy odometry and scan factors,
  estimates perturbed from the truth (so residuals and Jacobians are far from trivial)."""
  truth = [np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi)])]
  for _ in range(n - 1):
    truth.append(compose(truth[-1], np.array([rng.uniform(0, 0.05), rng.normal(0, 0.005), rng.normal(0, 0.1)])))
  truth = np.array(truth)

  def rand_cov(sd_xy, sd_th):
    a = rng.normal(size=(3, 3)) * 0.3
    base = np.diag([sd_xy**2, sd_xy**2, sd_th**2])
    return base + np.diag(np.sqrt(np.diag(base))) @ (a @ a.T) @ np.diag(np.sqrt(np.diag(base))) * 0.5

  odometry = []
  for i in range(1, n):
    u = between(truth[i - 1], truth[i])
    cov = rand_cov(0.1 + 0.3 * np.hypot(u[0], u[1]), 0.1 + 0.3 * abs(u[2]))
    odometry.append((i - 1, i, compose(u, rng.normal(0, 0.01, 3)), cov))
  scans = []
  for i in range(n):
    if rng.random() < scan_prob:
      cov = rand_cov(rng.uniform(0.1, 0.6), rng.uniform(0.2, 1.1))
      scans.append((i, compose(truth[i], rng.normal(0, [0.05, 0.05, 0.05])), cov))
  poses = np.array([compose(t, rng.normal(0, [0.05, 0.05, 0.05])) for t in truth])
  prior_mean = compose(truth[0], rng.normal(0, [0.03, 0.03, 0.03]))
  info = np.linalg.inv(rand_cov(0.15, 0.25))
  grad = rng.normal(0, 1.0, 3) if mode == "marginalize" else np.zeros(3)
  return {
    "mode": mode,
    "poses": poses,
    "prior": {"mean": prior_mean, "info": info, "grad": grad},
    "odometry": odometry,
    "scans": scans,
    "truth": truth,
  }
