"""One env's full-history iSAM2 pose graph over lidar keyframes.

Variables: x_0 (the reset pose, a prior, no scan) and one Pose2 x_k per keyframe k >= 1.

Factors:
- PriorFactorPose2 on x_0 with the known reset pose (sd ``prior_sigma``);
- odometry BetweenFactorPose2(x_{k-1}, x_k): the composed increments since the last
  keyframe, Delta = u_1 * ... * u_m, with covariance propagated step by step (se2.propagate)
  from the per-step model sd_xy = a + b |t_i|, sd_yaw = c + d |theta_i|:
      Sigma_0 = 0,   Sigma_i = Ad_{u_i^-1} Sigma_{i-1} Ad_{u_i^-1}^T + diag(sd_xy^2, sd_xy^2, sd_yaw^2);
- sequential scan match BetweenFactorPose2(x_{k-1}, x_k): ICP of keyframe k's scan against
  keyframe k-1's (or a submap of the last ``seq_submap`` keyframes in x_{k-1}'s frame),
  started at Delta, covariance from the ICP Hessian (icp.py); accepted when its fitness
  reaches ``seq_min_fitness`` and it agrees with odometry:
      e = Log(z^-1 Delta),  e^T (Sigma_z + Sigma_Delta)^-1 e <= seq_chi2_gate;
- loop closure BetweenFactorPose2(x_c, x_k): after each keyframe, the older keyframes near the
  new estimate (distance, heading, and far back along the path) are candidates; the nearest
  ``loop_max_checks`` are verified by ICP against a submap around x_c; the first that passes
  (fitness, RMS, size of the correction, well-conditioned covariance) becomes a factor.

Between keyframes the returned pose is x_k * Delta and its covariance
Ad_{Delta^-1} Sigma_k Ad_{Delta^-1}^T + Sigma_Delta: exactly the marginal the graph would give
a new variable joined to x_k by the odometry factor alone, so a keyframe step never raises
the covariance above what the odometry-only prediction gave.

Cost per keyframe: one iSAM2 update (constant for a chain; a loop closure re-eliminates the
cliques on the path to the root), at most 1 + loop_max_checks ICPs, the newest key's estimate
and marginal (it sits in the root clique), an O(K) vectorized distance test over cached
keyframe positions, and after an accepted closure an O(K) refresh of that cache.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from aslam import se2
from aslam.gtsam_backend.config import GtsamSlamConfig
from aslam.gtsam_backend.icp import IcpResult, LineModel, icp, scan_to_points

__all__ = ["EnvGraph", "GraphStats", "key"]


def key(i: int) -> int:
  """gtsam key of keyframe i."""
  return gtsam.symbol("x", i)


@dataclass
class GraphStats:
  steps: int = 0
  keyframes: int = 1
  seq_matches: int = 0
  """Sequential scan matches accepted."""
  seq_rejected: int = 0
  loop_checks: int = 0
  """ICP verifications of loop-closure candidates."""
  loop_closures: int = 0
  """Loop closures accepted."""


class EnvGraph:
  """iSAM2 pose graph of one env (see the module docstring). ``step`` per control step."""

  def __init__(self, cfg: GtsamSlamConfig, beam_angles: np.ndarray, mount: np.ndarray):
    self.cfg = cfg
    self.angles = np.asarray(beam_angles, dtype=np.float64).reshape(-1)
    self.mount = np.asarray(mount, dtype=np.float64).reshape(2)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(cfg.relinearize_threshold)
    params.relinearizeSkip = cfg.relinearize_skip
    self._params = params
    self.reset(np.zeros(3))

  # --- episode -------------------------------------------------------------------------------

  def reset(self, pose: np.ndarray, cov: np.ndarray | None = None) -> None:
    """New trajectory at ``pose``; the prior's covariance is ``cov`` (3, 3) or prior_sigma."""
    pose = np.asarray(pose, dtype=np.float64).reshape(3).copy()
    pose[2] = se2.wrap(pose[2])
    floor = np.diag(np.array([self.cfg.prior_sigma[0], self.cfg.prior_sigma[0], self.cfg.prior_sigma[1]]) ** 2)
    prior_cov = floor if cov is None else 0.5 * (cov + cov.T) + floor
    self.isam = gtsam.ISAM2(self._params)
    self.factors = gtsam.NonlinearFactorGraph()
    self.stats = GraphStats()
    self._points: list[np.ndarray | None] = [None]
    self._steps = [0]
    # per-keyframe arrays for the vectorized loop-candidate test (capacity doubles as needed)
    self._est = np.zeros((64, 3))
    """Cached keyframe estimates (refreshed for the new key, and for all after a closure)."""
    self._travel = np.zeros(64)
    """Path length travelled when each keyframe was taken (m)."""
    self._has_scan = np.zeros(64, dtype=bool)
    self._est[0] = pose
    self._seq_model: tuple[int, LineModel] | None = None
    self._last_loop = -(10**9)
    self.loops: list[tuple[int, int, np.ndarray, np.ndarray]] = []
    """Accepted loop closures (c, k, measured x_c^-1 x_k, covariance)."""
    self.profile: list[tuple[float, float, float, float]] = []
    """Per keyframe k >= 1, seconds spent in: sequential ICP, iSAM2 update of the new key
    (plus its estimate), loop search/verification/update, newest marginal."""
    self.travel = 0.0
    self._delta, self._delta_cov, self._delta_steps = np.zeros(3), np.zeros((3, 3)), 0
    f = gtsam.NonlinearFactorGraph()
    f.add(gtsam.PriorFactorPose2(key(0), gtsam.Pose2(*pose), gtsam.noiseModel.Gaussian.Covariance(prior_cov)))
    v = gtsam.Values()
    v.insert(key(0), gtsam.Pose2(*pose))
    self._update(f, v)
    self.pose, self.cov = pose, prior_cov.copy()

  @property
  def num_keyframes(self) -> int:
    return len(self._points)

  # --- one control step ------------------------------------------------------------------------

  def step(self, ranges: np.ndarray, odom: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, int]:
    """Integrates one step's odometry increment (dx, dy, dtheta) and scan. Returns the newest
    pose (3,), its covariance (3, 3), whether a keyframe was added, and loop closures accepted."""
    odom = np.asarray(odom, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(odom)):
      raise ValueError(f"non-finite odometry {odom}")
    self.stats.steps += 1
    self._accumulate(odom)
    keyframe, loops = False, 0
    if self._keyframe_due():
      loops = self._add_keyframe(scan_to_points(ranges, self.angles, self.mount, self.cfg.min_range, self.cfg.max_range))
      keyframe = True
    pose, cov = self.current()
    return pose, cov, keyframe, loops

  def current(self) -> tuple[np.ndarray, np.ndarray]:
    """x_k * Delta and Ad_{Delta^-1} Sigma_k Ad_{Delta^-1}^T + Sigma_Delta (module docstring)."""
    return se2.compose(self.pose, self._delta), se2.propagate(self.cov, self._delta, self._delta_cov)

  def _accumulate(self, u: np.ndarray) -> None:
    """Delta <- Delta * u and its covariance (module docstring)."""
    a, b, c, d = self.cfg.odom_sigma
    sxy = a + b * math.hypot(u[0], u[1])
    sth = c + d * abs(u[2])
    self._delta_cov = se2.propagate(self._delta_cov, u, np.diag([sxy * sxy, sxy * sxy, sth * sth]))
    self._delta = se2.compose(self._delta, u)
    self._delta_steps += 1
    self.travel += math.hypot(u[0], u[1])

  def _keyframe_due(self) -> bool:
    cfg = self.cfg
    if self._points[-1] is None:  # the reset pose has no scan yet
      return True
    if cfg.keyframe_max_steps and self._delta_steps >= cfg.keyframe_max_steps:
      return True
    return math.hypot(self._delta[0], self._delta[1]) >= cfg.keyframe_distance or abs(self._delta[2]) >= cfg.keyframe_rotation

  # --- keyframes -----------------------------------------------------------------------------

  def _add_keyframe(self, pts: np.ndarray) -> int:
    """Adds x_k with its odometry and scan-match factors, searches loop closures, refreshes
    the newest estimate and marginal. Returns the number of loop closures accepted."""
    k, prev = len(self._points), len(self._points) - 1
    t0 = time.perf_counter()
    f = gtsam.NonlinearFactorGraph()
    f.add(gtsam.BetweenFactorPose2(key(prev), key(k), gtsam.Pose2(*self._delta), gtsam.noiseModel.Gaussian.Covariance(self._delta_cov)))
    guess = se2.compose(self._est[prev], self._delta)
    match = self._match_sequential(pts)
    if match is not None:
      f.add(gtsam.BetweenFactorPose2(key(prev), key(k), gtsam.Pose2(*match.pose), gtsam.noiseModel.Gaussian.Covariance(match.cov)))
      guess = se2.compose(self._est[prev], match.pose)
    v = gtsam.Values()
    v.insert(key(k), gtsam.Pose2(*guess))
    t1 = time.perf_counter()
    self._update(f, v)
    self._append(k, pts)
    t2 = time.perf_counter()
    loops = self._close_loops(k)
    t3 = time.perf_counter()
    self.pose = self._est[k].copy()
    self.cov = self.isam.marginalCovariance(key(k))
    t4 = time.perf_counter()
    self._delta, self._delta_cov, self._delta_steps = np.zeros(3), np.zeros((3, 3)), 0
    self.stats.keyframes = len(self._points)
    self.profile.append((t1 - t0, t2 - t1, t3 - t2, t4 - t3))
    return loops

  def _append(self, k: int, pts: np.ndarray) -> None:
    self._points.append(pts)
    self._steps.append(self.stats.steps)
    if k >= len(self._est):
      self._est = np.concatenate([self._est, np.zeros_like(self._est)])
      self._travel = np.concatenate([self._travel, np.zeros_like(self._travel)])
      self._has_scan = np.concatenate([self._has_scan, np.zeros_like(self._has_scan)])
    self._travel[k] = self.travel
    self._has_scan[k] = len(pts) > 0
    est = self.isam.calculateEstimatePose2(key(k))
    self._est[k] = (est.x(), est.y(), est.theta())

  def _update(self, f: gtsam.NonlinearFactorGraph, v: gtsam.Values) -> None:
    self.isam.update(f, v)
    if self.cfg.keep_graph:
      self.factors.push_back(f)

  def _submap(self, centre: int, lo: int, hi: int) -> np.ndarray:
    """Scans of keyframes lo..hi (inclusive, those with scans) in x_centre's frame, stacked."""
    clouds = []
    for j in range(max(lo, 0), min(hi, len(self._points) - 1) + 1):
      pts = self._points[j]
      if pts is not None and len(pts):
        clouds.append(pts if j == centre else se2.transform_points(se2.between(self._est[centre], self._est[j]), pts))
    return np.concatenate(clouds) if clouds else np.zeros((0, 2))

  def _match_sequential(self, pts: np.ndarray) -> IcpResult | None:
    """ICP of the new scan against the previous keyframe(s), gated by fitness and odometry."""
    cfg, prev = self.cfg, len(self._points) - 1
    if self._points[prev] is None:
      return None
    if self._seq_model is not None and self._seq_model[0] == prev:
      model = self._seq_model[1]
    else:
      model = LineModel(self._submap(prev, prev - cfg.seq_submap + 1, prev), cfg.icp)
    res = icp(model, pts, self._delta, cfg.icp)
    self._seq_model = None
    if cfg.seq_submap == 1:
      self._seq_model = (prev + 1, LineModel(pts, cfg.icp))  # the next keyframe's target
    if not res.ok or res.fitness < cfg.seq_min_fitness:
      self.stats.seq_rejected += 1
      return None
    e = se2.log(se2.between(res.pose, self._delta))
    if float(e @ np.linalg.solve(res.cov + self._delta_cov, e)) > cfg.seq_chi2_gate:
      self.stats.seq_rejected += 1
      return None
    self.stats.seq_matches += 1
    return res

  # --- loop closure ----------------------------------------------------------------------------

  def loop_candidates(self, k: int) -> np.ndarray:
    """Older keyframes that may overlap keyframe k, nearest first (module docstring)."""
    cfg = self.cfg
    est, ek = self._est[:k], self._est[k]
    travel, has_scan = self._travel[:k], self._has_scan[:k]
    dist = np.hypot(est[:, 0] - ek[0], est[:, 1] - ek[1])
    dh = np.abs(se2.wrap(est[:, 2] - ek[2]))
    ok = has_scan & (travel <= self._travel[k] - cfg.loop_min_travel) & (dist <= cfg.loop_radius) & (dh <= cfg.loop_max_heading)
    idx = np.nonzero(ok)[0]
    return idx[np.argsort(dist[idx], kind="stable")]

  def _close_loops(self, k: int) -> int:
    cfg = self.cfg
    if not cfg.loop_closure or k - self._last_loop < cfg.loop_cooldown or not len(self._points[k]):
      return 0
    for c in self.loop_candidates(k)[: cfg.loop_max_checks]:
      res = self._verify_loop(int(c), k)
      if res is None:
        continue
      f = gtsam.NonlinearFactorGraph()
      cov = cfg.loop_cov_scale * res.cov
      f.add(gtsam.BetweenFactorPose2(key(int(c)), key(k), gtsam.Pose2(*res.pose), gtsam.noiseModel.Gaussian.Covariance(cov)))
      self._update(f, gtsam.Values())
      for _ in range(cfg.loop_extra_updates):
        self.isam.update()
      self._est[: k + 1] = gtsam.utilities.extractPose2(self.isam.calculateEstimate())
      self._last_loop = k
      self.loops.append((int(c), k, res.pose.copy(), cov))
      self.stats.loop_closures += 1
      return 1
    return 0

  def _verify_loop(self, c: int, k: int) -> IcpResult | None:
    """ICP of keyframe k's scan against a submap around keyframe c; None unless it passes
    fitness, RMS, correction size and conditioning checks."""
    cfg = self.cfg
    self.stats.loop_checks += 1
    target = self._submap(c, c - cfg.loop_submap, c + cfg.loop_submap)
    guess = se2.between(self._est[c], self._est[k])
    res = icp(target, self._points[k], guess, cfg.icp)
    if not res.ok or res.fitness < cfg.loop_min_fitness or res.rmse > cfg.loop_max_rmse:
      return None
    corr = se2.between(guess, res.pose)
    if math.hypot(corr[0], corr[1]) > cfg.loop_max_correction[0] or abs(corr[2]) > cfg.loop_max_correction[1]:
      return None
    if np.linalg.eigvalsh(res.cov[:2, :2]).max() > cfg.loop_max_sd[0] ** 2 or res.cov[2, 2] > cfg.loop_max_sd[1] ** 2:
      return None
    return res

  # --- export ----------------------------------------------------------------------------------

  @property
  def keyframe_steps(self) -> np.ndarray:
    """(K,) the step count at which each keyframe was taken (0 for the reset pose)."""
    return np.asarray(self._steps)

  def keyframe_estimates(self) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) current estimates of all keyframes and (K,) the step index each was taken at."""
    est = gtsam.utilities.extractPose2(self.isam.calculateEstimate())
    return est, np.asarray(self._steps)
