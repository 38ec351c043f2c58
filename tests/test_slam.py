"""Warp fixed-lag SLAM: Gauss-Newton parity with the NumPy reference, SE(2) conventions
against gtsam, tracking on env1, covariance behaviour, isolation, degenerate scans."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
import torch
import warp as wp

from aslam.agents import wander
from aslam.sim import BatchSim, SimConfig
from aslam.slam import SlamConfig, WarpSlam
from aslam.slam import reference as R
from aslam.uncertainty import u_fixed

ANGLES = -math.pi / 2 + np.arange(128) * math.pi / 127
MOUNT = (-0.032, 0.0, 0.182)


def _vec(p: gtsam.Pose2) -> np.ndarray:
  return np.array([p.x(), p.y(), p.theta()])


def _slam(n: int, **kw) -> WarpSlam:
  return WarpSlam(SlamConfig(**kw), n, ANGLES, MOUNT, device="cpu")


# --- conventions ---------------------------------------------------------------------------


def test_reference_se2_matches_gtsam():
  """The NumPy reference (the oracle of the Warp kernels) uses gtsam Pose2's conventions."""
  rng = np.random.default_rng(3)
  for _ in range(50):
    xi = rng.normal(0, [0.5, 0.5, 1.0])
    a, b = rng.normal(0, [2, 2, 2]), rng.normal(0, [2, 2, 2])
    pa, pb = gtsam.Pose2(*a), gtsam.Pose2(*b)
    np.testing.assert_allclose(R.expmap(xi), _vec(gtsam.Pose2.Expmap(xi)), atol=1e-12)
    np.testing.assert_allclose(R.logmap(a), gtsam.Pose2.Logmap(pa), atol=1e-10)
    np.testing.assert_allclose(R.between(a, b), _vec(pa.between(pb)), atol=1e-12)
    np.testing.assert_allclose(R.right_jacobian(xi), gtsam.Pose2.ExpmapDerivative(xi), atol=1e-12)
    np.testing.assert_allclose(np.linalg.inv(R.right_jacobian(R.logmap(a))), gtsam.Pose2.LogmapDerivative(pa), atol=1e-10)
    np.testing.assert_allclose(R.adjoint(a), pa.AdjointMap(), atol=1e-12)


@pytest.mark.parametrize("mode", ["anchor", "marginalize"])
def test_gauss_newton_step_matches_numpy(mode):
  """One damped GN step and the newest covariance of the Warp kernels equal the float64
  NumPy reference on random windows of every length (relative error <= 1e-4)."""
  rng = np.random.default_rng(11 if mode == "anchor" else 12)
  sizes = [15, 15, 9, 4, 2, 1]
  slam = _slam(len(sizes), mode=mode)
  wins = [R.random_window(rng, n, mode) for n in sizes]
  for e, w in enumerate(wins):
    slam.import_window(e, w)
  with wp.ScopedDevice("cpu"):
    slam._linearize()
    slam._solve(1e-3, True)
  for e, w in enumerate(wins):
    ref = R.gn_step(w, damping=1e-3)
    got = slam.window_poses(e)
    assert np.abs(got - ref).max() <= 1e-4 * max(1.0, np.abs(ref).max())
    # the step is not trivial: poses moved
    assert np.abs(got - w["poses"]).max() > 1e-3
  with wp.ScopedDevice("cpu"):
    slam._linearize()
    slam._solve(0.0, False)
  for e, _ in enumerate(wins):
    ref = R.newest_covariance(wins[e], slam.window_poses(e))
    got = slam.newest_covariance(e)
    assert np.linalg.norm(got - ref) <= 1e-4 * np.linalg.norm(ref)


def test_export_import_roundtrip():
  rng = np.random.default_rng(5)
  a, b = _slam(2), _slam(2)
  w = R.random_window(rng, 15)
  a.import_window(1, w)
  b.import_window(0, a.export_window(1))
  a.optimize(3)
  b.optimize(3)
  # export stores covariances, import inverts them again: equal up to rounding
  np.testing.assert_allclose(a.window_poses(1), b.window_poses(0), rtol=0, atol=1e-12)
  np.testing.assert_allclose(a.newest_covariance(1), b.newest_covariance(0), rtol=1e-10)


# --- behaviour on the simulator -------------------------------------------------------------


@pytest.fixture(scope="module")
def env1_run():
  """600 steps of a wandering robot in env1 with the paper's lidar noise (2 worlds) and an
  odometry noisy enough that dead reckoning drifts (0.3 % heading noise per step)."""
  n = 2
  sim = BatchSim(SimConfig(scene="env1", num_envs=n, device="cpu", seed=4, spawn_margin=0.3, odom_noise=(0.002, 0.05, 0.003, 0.05)))
  slam = WarpSlam(SlamConfig(), n, sim.lidar.angles_np, sim.robot.lidar_pos, device="cpu")
  slam.reset(torch.arange(n), sim.pose.clone())
  err, odo_err, coll = [], [], []
  dead = sim.pose.clone().double().numpy()
  for k in range(600):
    v, w = wander(sim.ranges, k)
    sim.step(v, w)
    pose, _ = slam.step(sim.ranges, sim.odom)
    err.append((pose[:, :2] - sim.pose[:, :2]).norm(dim=1).numpy())
    dead = np.array([R.compose(dead[i], sim.odom[i].double().numpy()) for i in range(n)])
    odo_err.append(np.linalg.norm(dead[:, :2] - sim.pose[:, :2].double().numpy(), axis=1))
    coll.append(sim.collided.numpy().copy())
  return np.array(err), np.array(odo_err), np.array(coll)


@pytest.mark.slow
def test_tracking_error_bounded_on_env1(env1_run):
  """ATE RMSE <= 0.10 m over 600 steps (measured 0.02-0.09 m per env), and clearly better than
  dead reckoning on the same odometry."""
  err, odo_err, coll = env1_run
  assert not coll.any(), "the scripted policy collided: the run does not test tracking"
  ate = np.sqrt(np.mean(err**2))
  assert ate <= 0.10
  assert np.max(err) < 0.3
  assert ate < 0.5 * np.sqrt(np.mean(odo_err**2))


@pytest.mark.slow
def test_covariance_grows_without_scans_and_shrinks_when_they_return():
  n = 1
  sim = BatchSim(SimConfig(scene="env1", num_envs=n, device="cpu", seed=2, spawn_margin=0.3))
  slam = WarpSlam(SlamConfig(), n, sim.lidar.angles_np, sim.robot.lidar_pos, device="cpu")
  slam.reset(torch.arange(n), sim.pose.clone())
  blind = torch.full_like(sim.ranges, sim.cfg.lidar.max_range)  # every beam: no return

  def run(k0, steps, scans):
    tr = []
    for k in range(k0, k0 + steps):
      v, w = wander(sim.ranges, k)
      sim.step(v, w)
      _, cov = slam.step(sim.ranges if scans else blind, sim.odom)
      tr.append(float(cov[0].diagonal().sum()))
    return np.array(tr)

  seen = run(0, 80, True)
  withheld = run(80, 15, False)
  back = run(95, 30, True)
  assert np.all(np.diff(withheld) > 0), "covariance must grow at every step without scans"
  assert withheld[-1] > 2.0 * seen[-1]
  assert back[-1] < 0.5 * withheld[-1]
  assert int(slam.degenerate[0]) == 15


def _corridor_scene(tmp_path):
  xml = """<mujoco model="corridor">
  <worldbody>
    <geom name="floor" type="plane" size="20 5 0.1" contype="0" conaffinity="0" group="2"/>
    <geom name="north" type="box" pos="0 0.875 0.25" size="15 0.125 0.25" contype="1" conaffinity="2" group="0"/>
    <geom name="south" type="box" pos="0 -0.875 0.25" size="15 0.125 0.25" contype="1" conaffinity="2" group="0"/>
    <site name="spawn_0" type="box" pos="0 0 0.005" size="0.5 0.2 0.005" group="5"/>
  </worldbody>
</mujoco>"""
  path = tmp_path / "corridor.xml"
  path.write_text(xml)
  return path


@pytest.mark.slow
def test_corridor_variance_is_larger_along_the_corridor(tmp_path):
  """A 30 m featureless corridor (ends beyond the lidar's 10 m): the newest pose is less certain
  along the corridor (x) than across it (y) (measured 1.5x; the estimate also lags the robot along
  the corridor there, docs/slam.md 'Limits')."""
  sim = BatchSim(SimConfig(scene=str(_corridor_scene(tmp_path)), num_envs=1, device="cpu", seed=0))
  sim.reset(torch.tensor([0]), torch.tensor([[-2.0, 0.0, 0.0]]))
  slam = WarpSlam(SlamConfig(grid_size=(64, 400), grid_origin=(-20.0, -3.2)), 1, sim.lidar.angles_np, sim.robot.lidar_pos, device="cpu")
  slam.reset(torch.tensor([0]), sim.pose.clone())
  for _ in range(40):
    sim.step(0.2, 0.0)
    _, cov = slam.step(sim.ranges, sim.odom)
  c = cov[0].double().numpy()
  assert abs(float(sim.pose[0, 2])) < 0.05  # still heading along the corridor
  assert c[0, 0] > 1.25 * c[1, 1], c


@pytest.mark.slow
def test_per_env_isolation_and_degenerate_scans():
  """Resetting env 1 and feeding degenerate scans to envs 2-4 leaves env 0 bit-identical to a
  twin; degenerate scans give finite poses, covariances and U, and are counted."""
  n = 5
  sim = BatchSim(SimConfig(scene="env2", num_envs=n, device="cpu", seed=1, spawn_margin=0.3))
  a = WarpSlam(SlamConfig(), n, sim.lidar.angles_np, sim.robot.lidar_pos, device="cpu")
  b = WarpSlam(SlamConfig(), n, sim.lidar.angles_np, sim.robot.lidar_pos, device="cpu")
  start = sim.pose.clone()
  a.reset(torch.arange(n), start)
  b.reset(torch.arange(n), start)
  for k in range(30):
    v, w = wander(sim.ranges, k)
    sim.step(v, w)
    scans = sim.ranges.clone()
    scans_b = scans.clone()
    scans_b[2] = sim.cfg.lidar.max_range  # all no return
    scans_b[3] = sim.cfg.lidar.min_range  # all at minimum range
    scans_b[4] = float("nan")
    a.step(scans, sim.odom)
    if k == 10:
      b.reset(torch.tensor([1]), sim.pose[1:2].clone())
    pb, cb = b.step(scans_b, sim.odom)
    assert torch.equal(a.pose[0], b.pose[0]) and torch.equal(a.cov[0], b.cov[0])
  assert torch.isfinite(pb).all() and torch.isfinite(cb).all()
  u = u_fixed(cb)
  assert torch.isfinite(u).all()
  assert (b.degenerate[2:] == 30).all() and b.degenerate[0] == 0
  assert (u[2:] > u[0]).all(), "blind envs must be more uncertain than a mapping one"
  assert torch.isfinite(b.logodds).all()


def test_bad_config():
  with pytest.raises(ValueError, match="mode"):
    _slam(1, mode="bogus")
  with pytest.raises(ValueError, match="num_envs"):
    WarpSlam(SlamConfig(), 0, ANGLES, MOUNT, device="cpu")
  with pytest.raises(ValueError, match="window"):
    _slam(1, window=1)
