"""Marginalize mode against gtsam's fixed-lag smoothers over a whole recorded sequence.

Recording. ``WarpSlam`` in ``marginalize`` mode (iterated to convergence each step) is
exported after the reset and after every step (``Trace.windows``). The new factors of step k
are reconstructed from the successive exports: the newest odometry factor is the last entry of
``odometry`` (it ends at the newest pose, index n - 1) and the newest scan factor, if the
match produced one, is the ``scans`` entry on index n - 1. ``sequence_from_windows`` checks
that every older factor of window k equals the one of window k - 1 shifted by the pose that
left (bit for bit), so the reconstruction is exact, not assumed.

Replay. Global pose k is key ``x<k>`` with timestamp k. After the reset: the gauge, which
``marginalize`` mode treats as a linear container (``rebuild.marginal_factor``), on x0. Step k:
``BetweenFactorPose2(x_{k-1}, x_k, u_k, cov)``, the scan ``PriorFactorPose2`` if any, and the
initial value x_{k-1} * u_k (Warp's prediction). The window of L poses maps exactly onto a lag
of L - 1 + 1/2: after the update of step k the smoother drops keys with timestamp
< k - (L - 1/2), i.e. x_{k-L} and older, and keeps x_{k-L+1} .. x_k, the L poses of Warp's
window after step k. x_{k-L} is marginalized right after the first iSAM2 update of step k, at
the linearization point of the end of step k - 1, which is where Warp's ``advance`` of step k
marginalizes it (its estimates after step k - 1). Then extra empty ``update`` calls iterate
iSAM2 to convergence (full relinearization: threshold 0, skip 1, wildfire 0).

What remains (measured in docs/validation.md):

- gtsam's Jacobians. ``PriorFactorPose2`` and ``BetweenFactorPose2`` differentiate through
  ``Pose2::LogmapDerivative``, which for residual angles |a| > 1e-5 computes the third column
  as ``v/a - v * 0.5 sin(a) / (1 - cos(a))``: two terms of size |v|/a that cancel, with the
  rounding of ``1 - cos(a)`` amplified to ~eps |v| / a^3 (7e-4 absolute at a = 1.1e-5,
  |v| = 1 cm; below 1e-5 it switches to a first-order series, error ~a/2). Such residual angles
  are common in env1: a scan match that lands on the predicted pose leaves residuals near
  zero. Warp's closed-form Jr^-1 is accurate to ~1e-8 there (``report.jacobian_precision``).
  ``replay(..., jacobians="closed-form")`` swaps in closed-form Jacobians. With the paper's
  noise models this is the dominant term on the newest pose (up to ~4e-4; ~1e-7 without it).
- the linearization policy. ``ISAM2::marginalizeLeaves`` adds the keys of every marginal
  factor to ``fixedVariables_`` (``BatchFixedLagSmoother`` does the same with
  ``enforceConsistency``), so the oldest pose keeps the linearization point it had when the
  pose before it was dropped, for the one step it stays the oldest; its scan and odometry
  factors are linearized there and it is marginalized there, where Warp uses the current
  estimate. First-order equal; the difference scales with that pose's move during the step
  (``oldest_offset``): ~1e-4 on the oldest pose with the paper's noise models, up to ~5e-3 with
  stiff (calibrated) odometry. ``replay(..., smoother="relinearized")`` builds a fixed-lag window
  from gtsam parts with Warp's policy; with closed-form Jacobians as well it matches Warp to ~1e-8.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from aslam.slam import reference as R
from aslam.validate.rebuild import between_factor, key, marginal_factor, pose2, prior_factor, vec

__all__ = ["FixedLagSequence", "SmootherTrace", "sequence_from_windows", "replay", "compare", "forgetful_covariances", "SMOOTHERS"]

SMOOTHERS = ("incremental", "batch", "relinearized")


@dataclass
class FixedLagSequence:
  """The factor stream of one env in ``marginalize`` mode, with Warp's answers."""

  window: int
  """L, poses in Warp's window."""
  start_pose: np.ndarray
  start_prior: dict
  """The gauge after the reset: {"mean", "info", "grad"} (a linear container in marginalize mode)."""
  odometry: list[tuple[np.ndarray, np.ndarray]]
  """T entries: step k's (u_k, cov) between x_{k-1} and x_k (list index k - 1)."""
  scans: list[tuple[np.ndarray, np.ndarray] | None]
  """T entries: step k's scan factor (z, cov) on x_k, or None."""
  warp_poses: np.ndarray
  """(T + 1, 3) Warp's newest pose after the reset and after each step."""
  warp_covs: np.ndarray
  """(T + 1, 3, 3) Warp's newest-pose covariance."""
  warp_newton_step: np.ndarray
  """(T + 1,) max |Gauss-Newton step| (tangent components) of the float64 NumPy reference at Warp's
  window estimate (how converged Warp was: ~0 when iterated to convergence)."""
  warp_oldest_covs: np.ndarray
  """(T + 1, 3, 3) the oldest window pose's marginal covariance of Warp's exported window: the first
  3x3 block of the dense float64 H^-1 (NumPy reference) at Warp's estimate, with Warp's marginal
  prior. Warp itself computes only the newest block; this one depends directly on the marginal
  prior, so it tests the marginalization (the newest pose barely feels it with the paper's
  odometry noise)."""

  @property
  def steps(self) -> int:
    return len(self.odometry)


def _same(a: tuple, b: tuple) -> bool:
  return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b))


def sequence_from_windows(windows: list[dict], covs: np.ndarray, window: int) -> FixedLagSequence:
  """Reconstructs the per-step new factors from successive ``export_window`` dicts.

  Args:
    windows: T + 1 exports of one env: after the reset, then after each step.
    covs: (T + 1, 3, 3) Warp's newest-pose covariance after each of them.
    window: L (``SlamConfig.window``).
  Raises ValueError if the exports are not one consistent marginalize-mode stream.
  """
  w0 = windows[0]
  if w0["mode"] != "marginalize" or len(w0["poses"]) != 1:
    raise ValueError("the first window must be a marginalize-mode window of one pose (right after a reset)")
  odometry, scans, newton = [], [], [0.0]
  oldest = [np.linalg.inv(R.hessian(w0)[0])[:3, :3]]

  def gn_step_and_oldest(w: dict) -> tuple[float, np.ndarray]:
    """max |undamped GN step| (tangent) and the oldest pose's block of H^-1, both from one dense H."""
    h, g, _ = R.hessian(w)
    hinv = np.linalg.inv(h)
    return float(np.abs(hinv @ g).max()), hinv[:3, :3]

  for k in range(1, len(windows)):
    prev, cur = windows[k - 1], windows[k]
    n_p, n_c = len(prev["poses"]), len(cur["poses"])
    shift = n_p + 1 - n_c  # 1 when the oldest pose left the window, else 0
    if n_c != min(k + 1, window) or shift not in (0, 1):
      raise ValueError(f"step {k}: window of {n_c} poses after {n_p}; expected {min(k + 1, window)}")
    i0, i1, u, cov = cur["odometry"][-1]
    if (i0, i1) != (n_c - 2, n_c - 1):
      raise ValueError(f"step {k}: the last odometry factor is ({i0}, {i1}), expected ({n_c - 2}, {n_c - 1})")
    # every older factor is the previous window's, shifted by the pose that left
    old_odo = {(a - shift, b - shift): (m, c) for a, b, m, c in prev["odometry"] if a - shift >= 0}
    for a, b, m, c in cur["odometry"][:-1]:
      if (a, b) not in old_odo or not _same((m, c), old_odo[(a, b)]):
        raise ValueError(f"step {k}: odometry factor ({a}, {b}) does not match the previous window")
    old_scan = {i - shift: (z, c) for i, z, c in prev["scans"] if i - shift >= 0}
    newest = None
    for i, z, c in cur["scans"]:
      if i == n_c - 1:
        newest = (np.array(z, dtype=np.float64), np.array(c, dtype=np.float64))
      elif i not in old_scan or not _same((z, c), old_scan[i]):
        raise ValueError(f"step {k}: scan factor on pose {i} does not match the previous window")
    if len(old_scan) != len(cur["scans"]) - (newest is not None):
      raise ValueError(f"step {k}: a scan factor of the previous window disappeared")
    odometry.append((np.array(u, dtype=np.float64), np.array(cov, dtype=np.float64)))
    scans.append(newest)
    step, old_cov = gn_step_and_oldest(cur)
    newton.append(step)
    oldest.append(old_cov)
  return FixedLagSequence(
    window=window,
    start_pose=np.array(w0["poses"][0], dtype=np.float64),
    start_prior={kk: np.array(v, dtype=np.float64) for kk, v in w0["prior"].items()},
    odometry=odometry,
    scans=scans,
    warp_poses=np.array([w["poses"][-1] for w in windows], dtype=np.float64),
    warp_covs=np.asarray(covs, dtype=np.float64),
    warp_newton_step=np.array(newton),
    warp_oldest_covs=np.array(oldest),
  )


@dataclass
class SmootherTrace:
  """gtsam's fixed-lag smoother over a sequence."""

  smoother: str
  poses: np.ndarray
  """(T + 1, 3) newest-pose estimate."""
  covs: np.ndarray
  """(T + 1, 3, 3) newest-pose marginal covariance."""
  oldest_covs: np.ndarray
  """(T + 1, 3, 3) marginal covariance of the oldest pose in the smoother (Warp's oldest window pose)."""
  oldest_offset: np.ndarray
  """(T + 1,) max |local coordinates| between the oldest window pose's linearization point and its
  estimate (the frozen linearization of marginal-factor keys; module docstring)."""
  updates: np.ndarray
  """(T + 1,) ``update`` calls per step."""


def _isam2_params(relinearize_threshold: float, relinearize_skip: int, wildfire: float) -> gtsam.ISAM2Params:
  p = gtsam.ISAM2Params()
  p.setRelinearizeThreshold(relinearize_threshold)
  p.relinearizeSkip = relinearize_skip
  gn = gtsam.ISAM2GaussNewtonParams()
  gn.setWildfireThreshold(wildfire)
  p.setOptimizationParams(gn)
  return p


def _batch_marginals(smoother: gtsam.BatchFixedLagSmoother, ks: list[int]) -> list[np.ndarray]:
  """``gtsam.Marginals`` of the smoother's current factors (marginal containers included) at its
  estimate (the Python wrapper of BatchFixedLagSmoother has no ``marginalCovariance``)."""
  factors, graph = smoother.getFactors(), gtsam.NonlinearFactorGraph()
  for i in range(factors.size()):
    f = factors.at(i)
    if f is not None:  # removed (marginalized) slots are null
      graph.add(f)
  m = gtsam.Marginals(graph, smoother.calculateEstimate())
  return [np.asarray(m.marginalCovariance(key(k))) for k in ks]


def replay(
  seq: FixedLagSequence,
  smoother: str = "incremental",
  lag: float | None = None,
  relinearize_threshold: float = 0.0,
  relinearize_skip: int = 1,
  wildfire: float = 0.0,
  extra_updates: int = 20,
  jacobians: str = "gtsam",
) -> SmootherTrace:
  """Feeds the sequence to ``gtsam.IncrementalFixedLagSmoother`` ('incremental') or
  ``gtsam.BatchFixedLagSmoother`` ('batch', Levenberg-Marquardt to tolerance 1e-15) with lag
  ``L - 1 + 1/2`` (default) and records the newest pose and its marginal covariance each step.
  'relinearized' is the diagnostic of ``_replay_relinearized``: Warp's linearization policy
  built from gtsam parts.

  ``relinearize_threshold``, ``relinearize_skip``, ``wildfire`` (iSAM2 only) and
  ``extra_updates`` (empty updates after each step, until the newest estimate moves < 1e-13)
  default to "iterate to convergence"; iSAM2's own defaults are 0.1, 10, 0.001, 0. The extra
  updates stop early when the newest estimate moves < 1e-13, or moves < 1e-8 without shrinking
  10x (the rounding floor, see ``rebuild.optimize``). ``jacobians="closed-form"``: the
  diagnostic factors of ``rebuild`` instead of gtsam's Pose2 factors.
  """
  if smoother not in SMOOTHERS:
    raise ValueError(f"smoother must be one of {SMOOTHERS}, got {smoother!r}")
  if smoother == "relinearized":
    return _replay_relinearized(seq, jacobians)
  lag = seq.window - 0.5 if lag is None else float(lag)
  if smoother == "incremental":
    s = gtsam.IncrementalFixedLagSmoother(lag, _isam2_params(relinearize_threshold, relinearize_skip, wildfire))
  else:
    lm = gtsam.LevenbergMarquardtParams()
    lm.setRelativeErrorTol(1e-15)
    lm.setAbsoluteErrorTol(1e-15)
    lm.setMaxIterations(100)
    lm.setlambdaInitial(1e-9)
    s = gtsam.BatchFixedLagSmoother(lag, lm)
  T = seq.steps
  poses, covs, oldest_covs = np.zeros((T + 1, 3)), np.zeros((T + 1, 3, 3)), np.zeros((T + 1, 3, 3))
  offset, updates = np.zeros(T + 1), np.zeros(T + 1, dtype=int)
  graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
  pr = seq.start_prior
  graph.add(marginal_factor(key(0), pr["mean"], pr["info"], pr["grad"]))
  values.insert(key(0), pose2(seq.start_pose))
  for k in range(T + 1):
    if k > 0:
      graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
      u, cu = seq.odometry[k - 1]
      graph.add(between_factor(key(k - 1), key(k), u, cu, jacobians))
      if seq.scans[k - 1] is not None:
        z, cz = seq.scans[k - 1]
        graph.add(prior_factor(key(k), z, cz, jacobians))
      values.insert(key(k), s.calculateEstimatePose2(key(k - 1)).compose(pose2(u)))
    s.update(graph, values, {key(k): float(k)})
    updates[k] = 1
    oldest = max(0, math.ceil(k - lag))  # the smoother keeps timestamps >= k - lag
    if smoother == "incremental":
      last, prev_moved = vec(s.calculateEstimatePose2(key(k))), np.inf
      for _ in range(extra_updates):
        s.update()
        updates[k] += 1
        cur = vec(s.calculateEstimatePose2(key(k)))
        moved = float(np.abs(cur - last).max())
        last = cur
        if moved < 1e-13 or (moved < 1e-8 and moved > 0.1 * prev_moved):
          break
        prev_moved = moved
      covs[k] = np.asarray(s.marginalCovariance(key(k)))
      oldest_covs[k] = np.asarray(s.marginalCovariance(key(oldest)))
    else:
      covs[k], oldest_covs[k] = _batch_marginals(s, [k, oldest])
    poses[k] = vec(s.calculateEstimatePose2(key(k)))
    lin = s.getLinearizationPoint().atPose2(key(oldest))
    offset[k] = float(np.abs(lin.localCoordinates(s.calculateEstimatePose2(key(oldest)))).max())
  return SmootherTrace(smoother, poses, covs, oldest_covs, offset, updates)


def _replay_relinearized(seq: FixedLagSequence, jacobians: str = "gtsam") -> SmootherTrace:
  """A gtsam fixed-lag window with Warp's linearization policy (diagnostic): the window's
  ``NonlinearFactorGraph`` (marginal container + factors), Gauss-Newton to convergence
  (``rebuild.optimize``), ``Marginals``; when the window is full, the oldest pose is marginalized
  at the *current* estimate: the factors touching it are linearized there, it is eliminated
  (``GaussianFactorGraph.eliminatePartialSequential``), and the remaining factor on the next pose
  becomes a ``LinearContainerFactor`` at that pose's estimate. No variable keeps a frozen
  linearization point, which is what separates this from gtsam's fixed-lag smoothers."""
  from aslam.validate.rebuild import optimize

  T, L = seq.steps, seq.window
  poses, covs, oldest_covs = np.zeros((T + 1, 3)), np.zeros((T + 1, 3, 3)), np.zeros((T + 1, 3, 3))
  pr = seq.start_prior
  factors: list[tuple[tuple[int, ...], gtsam.NonlinearFactor]] = [((key(0),), marginal_factor(key(0), pr["mean"], pr["info"], pr["grad"]))]
  values = gtsam.Values()
  values.insert(key(0), pose2(seq.start_pose))
  window = [key(0)]
  for k in range(T + 1):
    if k > 0:
      if len(window) == L:
        old, nxt = window.pop(0), window[0]
        touching = [f for keys, f in factors if old in keys]
        factors = [(keys, f) for keys, f in factors if old not in keys]
        lin = gtsam.GaussianFactorGraph()
        for f in touching:
          lin.push_back(f.linearize(values))
        ordering = gtsam.Ordering()
        ordering.push_back(old)
        _, remaining = lin.eliminatePartialSequential(ordering)
        point = gtsam.Values()
        point.insert(nxt, values.atPose2(nxt))
        factors.append(((nxt,), gtsam.LinearContainerFactor(gtsam.HessianFactor(remaining), point)))
        values.erase(old)
      u, cu = seq.odometry[k - 1]
      factors.append(((key(k - 1), key(k)), between_factor(key(k - 1), key(k), u, cu, jacobians)))
      if seq.scans[k - 1] is not None:
        z, cz = seq.scans[k - 1]
        factors.append(((key(k),), prior_factor(key(k), z, cz, jacobians)))
      values.insert(key(k), values.atPose2(key(k - 1)).compose(pose2(u)))
      window.append(key(k))
    graph = gtsam.NonlinearFactorGraph()
    for _, f in factors:
      graph.add(f)
    values, _ = optimize(graph, values)
    m = gtsam.Marginals(graph, values)
    covs[k], oldest_covs[k] = np.asarray(m.marginalCovariance(key(k))), np.asarray(m.marginalCovariance(window[0]))
    poses[k] = vec(values.atPose2(key(k)))
  return SmootherTrace("relinearized", poses, covs, oldest_covs, np.zeros(T + 1), np.ones(T + 1, dtype=int))


def _rel(a: np.ndarray, ref: np.ndarray) -> np.ndarray:
  return np.linalg.norm(a - ref, axis=(1, 2)) / np.linalg.norm(ref, axis=(1, 2))


def compare(seq: FixedLagSequence, trace: SmootherTrace) -> dict[str, np.ndarray]:
  """Per step (T + 1,): relative Frobenius error of Warp's newest-pose covariance against the
  smoother's (``cov_rel``, reference = gtsam), the same for the oldest window pose
  (``oldest_cov_rel``, Warp's side from ``warp_oldest_covs``; only meaningful when the lag
  matches the window), and max |pose difference| of the newest pose (``pose_err``, theta wrapped)."""
  d = seq.warp_poses - trace.poses
  d[:, 2] = R.wrap(d[:, 2])
  return {
    "cov_rel": _rel(seq.warp_covs, trace.covs),
    "oldest_cov_rel": _rel(seq.warp_oldest_covs, trace.oldest_covs),
    "pose_err": np.abs(d).max(axis=1),
  }


def forgetful_covariances(windows: list[dict], anchor_sd: tuple[float, float, float] = (0.15, 0.15, 0.25)) -> tuple[np.ndarray, np.ndarray]:
  """A deliberately wrong fixed-lag window, to show what the comparison detects: each exported
  window with its marginal prior replaced by the anchor prior (sd ``anchor_sd``) at the oldest
  pose's estimate, i.e. a window that forgets the poses that left it instead of marginalizing
  them. Rebuilt in gtsam and solved to convergence; returns the newest- and oldest-pose
  ``Marginals`` covariances, (T + 1, 3, 3) each."""
  from aslam.validate.rebuild import optimize, rebuild

  info = np.diag(1.0 / np.square(anchor_sd))
  newest, oldest = [], []
  for w in windows:
    wa = {**w, "mode": "anchor", "prior": {"mean": np.array(w["poses"][0], dtype=np.float64), "info": info, "grad": np.zeros(3)}}
    graph, values = rebuild(wa)
    result, _ = optimize(graph, values)
    m = gtsam.Marginals(graph, result)
    newest.append(np.asarray(m.marginalCovariance(key(len(w["poses"]) - 1))))
    oldest.append(np.asarray(m.marginalCovariance(key(0))))
  return np.array(newest), np.array(oldest)
