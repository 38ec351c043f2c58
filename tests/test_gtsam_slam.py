"""Tests of the gtsam external SLAM (aslam/gtsam_backend): ICP, the iSAM2 graph against batch
gtsam, loop closure, the SlamBackend protocol over worker processes, and worker faults.

Scans come from the synthetic ray-cast world (aslam/gtsam_backend/synthetic.py) with the
lidar's reading conventions, so the tests run on CPU in seconds; expected values come from
ground truth or from gtsam's batch solvers, never from the code under test.
"""

from __future__ import annotations

import math
import os
import signal
import time

import gtsam
import numpy as np
import pytest
import torch

from aslam import se2
from aslam.gtsam_backend import synthetic
from aslam.gtsam_backend.config import GtsamSlamConfig
from aslam.gtsam_backend.graph import EnvGraph, key
from aslam.gtsam_backend.icp import IcpConfig, icp, scan_to_points
from aslam.gtsam_backend.slam import LIDAR_MOUNT, GtsamSlam, GtsamTimeout, GtsamWorkerError, default_beam_angles
from aslam.slam.protocol import SlamBackend

ANGLES = default_beam_angles()
MOUNT = np.array(LIDAR_MOUNT)
START = np.array([0.0, -1.9, 0.0])


def _pose2(p: np.ndarray) -> gtsam.Pose2:
  return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def _vec(p: gtsam.Pose2) -> np.ndarray:
  return np.array([p.x(), p.y(), p.theta()])


@pytest.fixture(scope="module")
def room() -> synthetic.SegmentWorld:
  return synthetic.pillar_room()


@pytest.fixture(scope="module")
def lap(room) -> synthetic.SyntheticRun:
  """1.15 laps around the pillar: the robot returns to where it started and goes on."""
  return synthetic.rollout(room, START, synthetic.ROOM_LOOP, ANGLES, MOUNT, laps=1.15, seed=3)


def _run(ro: synthetic.SyntheticRun, cfg: GtsamSlamConfig) -> tuple[EnvGraph, np.ndarray, np.ndarray, np.ndarray]:
  g = EnvGraph(cfg, ANGLES, MOUNT)
  g.reset(ro.poses[0])
  out = [g.step(ro.scans[t], ro.odom[t]) for t in range(len(ro.scans))]
  poses = np.array([o[0] for o in out])
  covs = np.array([o[1] for o in out])
  loops = np.array([o[3] for o in out])
  return g, poses, covs, loops


@pytest.fixture(scope="module")
def runs(lap):
  return {"loop": _run(lap, GtsamSlamConfig()), "noloop": _run(lap, GtsamSlamConfig(loop_closure=False))}


# --- SE(2) helpers and ICP ----------------------------------------------------------------------


def test_se2_helpers_match_gtsam():
  rng = np.random.default_rng(0)
  for _ in range(20):
    a, b = rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3)
    a[2], b[2] = se2.wrap(a[2]), se2.wrap(b[2])
    np.testing.assert_allclose(se2.compose(a, b), _vec(_pose2(a).compose(_pose2(b))), atol=1e-12)
    np.testing.assert_allclose(se2.between(a, b), _vec(_pose2(a).between(_pose2(b))), atol=1e-12)
    np.testing.assert_allclose(se2.adjoint(a), _pose2(a).AdjointMap(), atol=1e-12)
    xi = rng.uniform(-1, 1, 3)
    np.testing.assert_allclose(se2.exp(xi), _vec(gtsam.Pose2.Expmap(xi)), atol=1e-12)
    np.testing.assert_allclose(se2.log(a), gtsam.Pose2.Logmap(_pose2(a)), atol=1e-9)


@pytest.mark.parametrize("rough, noise_sd, tol_xy, tol_th", [(False, 0.0, 1e-3, 1e-3), (True, 0.0, 6e-3, 6e-3), (True, 0.01, 1e-2, 6e-3)])
def test_icp_recovers_known_transform(rough, noise_sd, tol_xy, tol_th):
  """Two scans from poses a and b = a * rel: ICP from the identity must return rel (the
  target.between(source) convention). Exact scans of smooth walls: to 1 mm (the local lines
  fitted across corners bias it by a fraction of a mm); env1-like
  rough walls (0.1 m bumps, sparse 128-beam sampling: the local lines are biased) and 1 cm
  range noise: to the few-mm level the covariance claims."""
  room = synthetic.pillar_room(rough=rough)
  rng = np.random.default_rng(1)
  res_q = 0.01 if noise_sd else 0.0
  for a, rel in [
    (np.array([-1.5, -2.0, 0.3]), np.array([0.15, -0.08, 0.10])),
    (np.array([2.0, 0.5, 1.6]), np.array([-0.12, 0.05, -0.25])),
    (np.array([0.5, 2.0, math.pi]), np.array([0.20, 0.02, 0.05])),
  ]:
    b = se2.compose(a, rel)
    pa = scan_to_points(synthetic.scan(room, a, ANGLES, MOUNT, rng, noise_sd=noise_sd, resolution=res_q), ANGLES, MOUNT, 0.1, 10.0)
    pb = scan_to_points(synthetic.scan(room, b, ANGLES, MOUNT, rng, noise_sd=noise_sd, resolution=res_q), ANGLES, MOUNT, 0.1, 10.0)
    res = icp(pa, pb, np.zeros(3), IcpConfig())
    assert res.ok, res.message
    err = se2.between(rel, res.pose)
    assert math.hypot(err[0], err[1]) < tol_xy and abs(err[2]) < tol_th, (rel, res.pose)
    assert res.fitness > 0.8
    evals = np.linalg.eigvalsh(res.cov)
    assert evals.min() > 0 and np.sqrt(evals.max()) < 0.05


def test_icp_scan_conventions():
  """No return (>= max_range) and too close (<= min_range) readings are dropped; a beam's
  point is mount + r (cos a, sin a) in the robot frame."""
  r = np.full(128, 10.0)
  r[0], r[64], r[127] = 2.0, 0.1, 3.0
  pts = scan_to_points(r, ANGLES, MOUNT, 0.1, 10.0)
  np.testing.assert_allclose(pts, [[-0.032, -2.0], [-0.032, 3.0]], atol=1e-12)


# --- the iSAM2 graph against batch gtsam ---------------------------------------------------------


def test_odometry_only_covariance_matches_batch_chain():
  """Without usable scans the graph is odometry only; its covariance at every step (keyframe
  marginals and the propagation in between) must equal gtsam.Marginals on an independent
  per-step chain: prior + one BetweenFactorPose2 per step with sd = a + b |increment|."""
  cfg = GtsamSlamConfig(keyframe_max_steps=7, keyframe_distance=1e9, keyframe_rotation=1e9)
  g = EnvGraph(cfg, ANGLES, MOUNT)
  start = np.array([0.5, -0.2, 0.4])
  g.reset(start)
  rng = np.random.default_rng(2)
  a, b, c, d = cfg.odom_sigma
  chain, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
  ps = cfg.prior_sigma
  chain.add(gtsam.PriorFactorPose2(0, _pose2(start), gtsam.noiseModel.Diagonal.Sigmas(np.array([ps[0], ps[0], ps[1]]))))
  values.insert(0, _pose2(start))
  pose = start
  empty = np.full(128, 10.0)
  for t in range(1, 30):
    u = np.array([0.03 + 0.01 * rng.standard_normal(), 0.002 * rng.standard_normal(), 0.2 * rng.standard_normal()])
    sxy, sth = a + b * math.hypot(u[0], u[1]), c + d * abs(u[2])
    chain.add(gtsam.BetweenFactorPose2(t - 1, t, _pose2(u), gtsam.noiseModel.Diagonal.Sigmas(np.array([sxy, sxy, sth]))))
    pose = _vec(_pose2(pose).compose(_pose2(u)))
    values.insert(t, _pose2(pose))
    p, cov, _, _ = g.step(empty, u)
    expected = gtsam.Marginals(chain, values).marginalCovariance(t)
    np.testing.assert_allclose(p, pose, atol=1e-10)
    np.testing.assert_allclose(cov, expected, rtol=1e-8, atol=1e-14)


@pytest.mark.slow
def test_isam2_marginal_equals_batch_marginals(runs):
  """iSAM2's marginal of the newest pose (and of older ones) equals gtsam.Marginals on the
  same graph (with its loop closures) at the same linearization point, within 1e-8."""
  g = runs["loop"][0]
  assert g.stats.loop_closures >= 1
  assert g.factors.size() == g.isam.getFactorsUnsafe().size()
  lin = g.isam.getLinearizationPoint()
  batch = gtsam.Marginals(g.factors, lin)
  newest = g.num_keyframes - 1
  for k in [newest, newest - 1, newest // 2, 1]:
    inc = g.isam.marginalCovariance(key(k))
    ref = batch.marginalCovariance(key(k))
    assert np.abs(inc - ref).max() <= 1e-8 * max(1.0, np.abs(ref).max())
    assert np.linalg.norm(inc - ref) <= 1e-8 * np.linalg.norm(ref)


@pytest.mark.slow
def test_keyframe_output_is_the_newest_marginal(lap):
  """At a keyframe step the returned covariance is iSAM2's marginal of that keyframe, and the
  pose its estimate; in between, the propagation equals batch Marginals of the graph plus
  one odometry factor to the current pose."""
  cfg = GtsamSlamConfig()
  g = EnvGraph(cfg, ANGLES, MOUNT)
  g.reset(lap.poses[0])
  checked = 0
  for t in range(150):
    p, cov, kf, _ = g.step(lap.scans[t], lap.odom[t])
    k = g.num_keyframes - 1
    if kf:
      np.testing.assert_allclose(cov, g.isam.marginalCovariance(key(k)), rtol=1e-12, atol=1e-15)
      np.testing.assert_allclose(p, _vec(g.isam.calculateEstimatePose2(key(k))), atol=1e-12)
    elif g._delta_steps >= 2 and checked < 5:
      # the current pose as an extra variable joined to x_k by the accumulated odometry factor
      graph = gtsam.NonlinearFactorGraph(g.factors)
      graph.add(gtsam.BetweenFactorPose2(key(k), 999, _pose2(g._delta), gtsam.noiseModel.Gaussian.Covariance(g._delta_cov)))
      values = gtsam.Values(g.isam.getLinearizationPoint())
      values.insert(999, _pose2(se2.compose(_vec(values.atPose2(key(k))), g._delta)))
      ref = gtsam.Marginals(graph, values).marginalCovariance(999)
      np.testing.assert_allclose(cov, ref, rtol=1e-8, atol=1e-14)
      checked += 1
  assert checked == 5


# --- loop closure --------------------------------------------------------------------------------


@pytest.mark.slow
def test_loop_closure_reduces_newest_covariance(lap, runs):
  """Returning to the start region closes a loop: the newest pose's covariance drops at the
  closure and ends far below the same run without loop closure; every accepted closure
  agrees with the ground-truth relative pose; the final error is consistent with the
  (smaller) covariance."""
  g, poses, covs, loops = runs["loop"]
  g0, poses0, covs0, loops0 = runs["noloop"]
  assert loops0.sum() == 0
  assert g.stats.loop_closures >= 1
  steps = g.keyframe_steps
  for c, k, z, _ in g.loops:
    gt_rel = se2.between(lap.poses[steps[c]], lap.poses[steps[k]])
    err = se2.between(gt_rel, z)
    assert math.hypot(err[0], err[1]) < 0.03 and abs(err[2]) < 0.01, (c, k, err)
  d = np.linalg.det(covs) ** (1 / 3)
  d0 = np.linalg.det(covs0) ** (1 / 3)
  t = int(np.nonzero(loops)[0][0])
  assert d[t] < 0.2 * d[t - 1], (d[t - 1], d[t])  # the step of the first closure
  assert d[-1] < 0.2 * d0[-1], (d[-1], d0[-1])
  assert np.trace(covs[-1][:2, :2]) < 0.2 * np.trace(covs0[-1][:2, :2])
  # the smaller covariance is honest: the error stays small and consistent with it
  e = np.array([se2.log(se2.between(p, q)) for p, q in zip(poses[-50:], lap.poses[-50:])])
  assert np.hypot(e[:, 0], e[:, 1]).mean() < 0.03
  assert np.mean([x @ np.linalg.solve(c, x) for x, c in zip(e, covs[-50:])]) < 7.81  # chi2(3) 95 %


# --- the protocol over worker processes ---------------------------------------------------------


def _inputs(ro: synthetic.SyntheticRun, t: int, n: int, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
  """Env e replays the rollout with its odometry scaled by (1 + 0.1 e): distinct per env."""
  s = torch.tensor(ro.scans[t], dtype=dtype).repeat(n, 1)
  u = torch.tensor(ro.odom[t], dtype=dtype).repeat(n, 1) * (1 + 0.1 * torch.arange(n, dtype=dtype))[:, None]
  return s, u


@pytest.mark.slow
def test_protocol_conformance_and_partial_reset(lap):
  n = 4
  ref = GtsamSlam(n, ANGLES, LIDAR_MOUNT, GtsamSlamConfig(num_workers=0))
  with GtsamSlam(n, ANGLES, LIDAR_MOUNT, GtsamSlamConfig(num_workers=2)) as slam:
    assert isinstance(slam, SlamBackend) and slam.num_envs == n and slam.num_workers == 2
    assert slam.worker_env_ids(0) == [0, 1] and slam.worker_env_ids(1) == [2, 3]
    start = torch.tensor(lap.poses[0], dtype=torch.float32).repeat(n, 1)
    for b in (slam, ref):
      b.reset(torch.arange(n), start)
    for t in range(40):
      p, c = slam.step(*_inputs(lap, t, n))
      pr, cr = ref.step(*_inputs(lap, t, n))
    assert p.shape == (n, 3) and c.shape == (n, 3, 3) and p.dtype == torch.float32 and c.dtype == torch.float32
    assert p.device == torch.device("cpu")
    torch.testing.assert_close(p, pr, rtol=0, atol=0)  # worker processes == in-process, bit for bit
    torch.testing.assert_close(c, cr, rtol=0, atol=0)
    assert torch.allclose(c, c.transpose(1, 2)) and (torch.linalg.eigvalsh(c.double()) > 0).all()
    assert len({tuple(np.round(x, 6)) for x in p.tolist()}) == n  # distinct odometry, distinct estimates
    # reset envs 1 and 2 (one on each worker) only; the reference keeps going untouched
    new = torch.tensor([[1.0, 1.0, 0.5], [-1.0, 2.0, -2.0]])
    slam.reset(torch.tensor([1, 2]), new)
    zero = torch.zeros(n, 3)
    p, c = slam.step(torch.tensor(lap.scans[40], dtype=torch.float32).repeat(n, 1), zero)
    pr, cr = ref.step(torch.tensor(lap.scans[40], dtype=torch.float32).repeat(n, 1), zero)
    torch.testing.assert_close(p[[0, 3]], pr[[0, 3]], rtol=0, atol=0)
    torch.testing.assert_close(c[[0, 3]], cr[[0, 3]], rtol=0, atol=0)
    torch.testing.assert_close(p[[1, 2]], new, atol=1e-6, rtol=0)  # reset pose (+ a zero increment)
    ps, (a, _, cc, _) = GtsamSlamConfig().prior_sigma, GtsamSlamConfig().odom_sigma
    sd = torch.sqrt(torch.diagonal(c[[1, 2]].double(), dim1=1, dim2=2))
    expected = torch.tensor([math.hypot(ps[0], a), math.hypot(ps[0], a), math.hypot(ps[1], cc)], dtype=torch.float64)
    torch.testing.assert_close(sd, expected.expand(2, 3), rtol=1e-5, atol=0)
    # float64 in, float64 out; shape errors are caught before any worker is touched
    p64, c64 = slam.step(*_inputs(lap, 41, n, torch.float64))
    assert p64.dtype == torch.float64 and c64.dtype == torch.float64
    with pytest.raises(ValueError, match="scans must have shape"):
      slam.step(torch.zeros(n, 10), zero)
    with pytest.raises(ValueError, match="non-finite odometry for env ids \\[2\\]"):
      bad = zero.clone()
      bad[2, 0] = float("nan")
      slam.step(torch.full((n, 128), 10.0), bad)
    kf, steps = slam.trajectory(3)
    assert kf.shape == (len(steps), 3) and steps[0] == 0
  ref.close()


# --- faults ----------------------------------------------------------------------------------------


@pytest.mark.slow
def test_crashed_worker_raises_clear_error_then_restarts(lap):
  n = 4
  with GtsamSlam(n, cfg=GtsamSlamConfig(num_workers=2, step_timeout_s=30.0)) as slam:
    slam.reset(torch.arange(n), torch.tensor(lap.poses[0], dtype=torch.float32).repeat(n, 1))
    for t in range(10):
      p_before, _ = slam.step(*_inputs(lap, t, n))
    pid = slam.worker_pids[1]
    os.kill(pid, signal.SIGKILL)
    t0 = time.monotonic()
    with pytest.raises(GtsamWorkerError) as e:
      slam.step(*_inputs(lap, 10, n))
    assert time.monotonic() - t0 < 5.0  # seen at once, not after the 30 s timeout
    msg = str(e.value)
    assert "worker 1" in msg and f"pid {pid}" in msg and "[2, 3]" in msg and "SIGKILL" in msg and "restart_worker(1)" in msg
    assert e.value.workers == [1] and e.value.env_ids == [2, 3]
    with pytest.raises(GtsamWorkerError, match="worker 1"):  # stays broken until restarted
      slam.step(*_inputs(lap, 10, n))
    slam.restart_worker(1)
    assert slam.worker_pids[1] != pid
    p, c = slam.step(*_inputs(lap, 10, n))
    # restarted envs continue from their last returned pose; env 0's worker never noticed
    u = _inputs(lap, 10, n)[1]
    for e_id in (2, 3):
      expect = se2.compose(p_before[e_id].double().numpy(), u[e_id].double().numpy())
      np.testing.assert_allclose(p[e_id].numpy(), expect, atol=1e-5)
    assert torch.isfinite(c).all()


@pytest.mark.slow
def test_worker_timeout_then_recovery(lap):
  n = 2
  with GtsamSlam(n, cfg=GtsamSlamConfig(num_workers=2)) as slam:
    slam.reset(torch.arange(n), torch.tensor(lap.poses[0], dtype=torch.float32).repeat(n, 1))
    slam.step(*_inputs(lap, 0, n))
    pid = slam.worker_pids[0]
    os.kill(pid, signal.SIGSTOP)
    try:
      t0 = time.monotonic()
      with pytest.raises(GtsamTimeout) as e:
        slam.step(*_inputs(lap, 1, n), timeout=0.5)
      assert 0.4 < time.monotonic() - t0 < 3.0
      assert e.value.workers == [0] and e.value.env_ids == [0] and isinstance(e.value, TimeoutError)
    finally:
      os.kill(pid, signal.SIGCONT)
    # the late reply is dropped; the timed-out step was still applied by the worker
    p, c = slam.step(*_inputs(lap, 2, n))
    ref = EnvGraph(GtsamSlamConfig(), ANGLES, MOUNT)
    ref.reset(lap.poses[0])
    for t in range(3):
      pr, cr, _, _ = ref.step(lap.scans[t], _inputs(lap, t, n)[1][0].double().numpy())
    np.testing.assert_allclose(p[0].numpy(), pr, atol=1e-5)


@pytest.mark.slow
def test_worker_exception_is_reported():
  with GtsamSlam(1, cfg=GtsamSlamConfig(num_workers=1)) as slam:
    with pytest.raises(GtsamWorkerError, match="unknown op 'bogus'"):
      slam._call({0: ("bogus", None)}, 10.0, "test")
