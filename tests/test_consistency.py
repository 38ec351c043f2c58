"""Covariance consistency (issue 15): the protocol's metrics, the gradient match covariance in a
featureless corridor, NEES on a CPU rollout, and legacy values for checkpoints that lack new fields."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from aslam.eval import consistency as C
from aslam.rl.config import from_dict, to_dict
from aslam.slam import SlamConfig, WarpSlam

wp.config.quiet = True

GRADIENT = SlamConfig(match_covariance="gradient", odom_sd=(0.0015, 0.03, 0.0015, 0.03))


def test_nees_and_band_of_sampled_errors():
  """Errors drawn from Sigma (body-frame tangent, right perturbation) give NEES 3 and ~95 % in the band."""
  rng = np.random.default_rng(0)
  n = 4000
  a = rng.normal(size=(n, 3, 3)) * np.array([0.05, 0.05, 0.02])[:, None]
  cov = a @ np.swapaxes(a, -1, -2) + np.diag([1e-4, 1e-4, 1e-5])
  est = np.stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-3, 3, n)], -1)
  xi = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(n, 3)))
  from aslam.slam import reference as R

  truth = np.stack([R.compose(est[k], R.expmap(xi[k])) for k in range(n)])
  np.testing.assert_allclose(C.tangent_error(est, truth), xi, atol=1e-9)
  q = C.nees(est, truth, cov)
  assert q.mean() == pytest.approx(3.0, abs=0.2)
  lo, hi = C.NEES_BAND
  assert np.mean((q >= lo) & (q <= hi)) == pytest.approx(0.95, abs=0.015)
  # the same errors against a covariance 4x too small fail
  assert C.nees(est, truth, cov / 4).mean() > 10


def test_lagged_correlation_finds_the_lag_and_respects_the_mask():
  rng = np.random.default_rng(1)
  t, n, lag = 300, 4, 7
  err = np.cumsum(rng.normal(size=(t + lag, n)), 0)
  u = np.empty_like(err)
  u[lag:] = err[:-lag]
  u[:lag] = err[0]
  err, u = err[:t], u[:t]
  alive = np.ones((t, n), dtype=bool)
  r0, best, r = C.masked_lagged_correlation(err, u, alive, max_lag=20)
  assert best == lag and r == pytest.approx(1.0, abs=1e-9) and r0 < r
  # garbage after a run's end must not count
  u2 = u.copy()
  u2[200:, 0] = 1e6
  alive[200:, 0] = False
  assert C.masked_lagged_correlation(err, u2, alive, max_lag=20)[1:] == (lag, pytest.approx(1.0, abs=1e-9))


def test_episode_u_is_normalized_per_run():
  cov = np.zeros((50, 2, 3, 3))
  for t in range(50):
    cov[t, 0] = np.eye(3) * (1e-4 * (1 + t))
    cov[t, 1] = np.eye(3) * 1e-2
  u = C.episode_u(cov)
  assert u.shape == (50, 2) and np.all((u >= 0) & (u <= 1))
  assert u[-1, 0] == pytest.approx(1.0) and np.all(u[:, 1] == 0.0)


def test_missing_fields_load_with_legacy_values(monkeypatch):
  """A stored SlamConfig without the new fields loads with SlamConfig.LEGACY, not the defaults."""
  d = to_dict(SlamConfig())
  for k in SlamConfig.LEGACY:
    d.pop(k)
  monkeypatch.setattr(SlamConfig, "LEGACY", {"match_covariance": "gradient", "map_var_scale": 3.0})
  cfg = from_dict(SlamConfig, d)
  assert cfg.match_covariance == "gradient" and cfg.map_var_scale == 3.0
  d["match_covariance"] = "spread"  # a stored value always wins
  assert from_dict(SlamConfig, d).match_covariance == "spread"


def test_shipped_policy_keeps_its_slam():
  """The shipped policy (trained before the gradient covariance existed) loads with the legacy SLAM."""
  from aslam.rl.export import load_policy
  from aslam.rl.runner import find_checkpoint

  path = find_checkpoint("env1_uncertainty")
  raw = torch.load(path, map_location="cpu", weights_only=True)
  stored = raw["infos"]["config"]["env"]["warp_slam"] if "infos" in raw else None
  _, cfg, _ = load_policy(path, device="cpu")
  s = cfg.env.warp_slam
  for k, v in SlamConfig.LEGACY.items():
    if stored is None or k not in stored:
      assert getattr(s, k) == v, k
  assert s.match_covariance == "spread"


@pytest.mark.slow
def test_corridor_gradient_covariance_leaves_the_along_direction_to_odometry():
  """Straight corridor (30 m, ends beyond the lidar's range): with the gradient covariance the match
  is flagged degenerate along the corridor and the estimate follows odometry there (legacy: it lags
  by metres); the along-corridor sd covers the error, the cross-corridor variance stays small."""
  from aslam.sim import BatchSim, SimConfig

  sim = BatchSim(SimConfig(scene=str(C.corridor_scene()), num_envs=1, device="cpu", seed=0))
  sim.reset(torch.tensor([0]), torch.tensor([[-12.0, 0.0, 0.0]]))
  grid = {"grid_size": (40, 340), "grid_origin": (-17.0, -2.0)}
  slams = {
    k: WarpSlam(SlamConfig(**{**to_dict(c), **grid}), 1, sim.lidar.angles_np, sim.robot.lidar_pos, device="cpu")
    for k, c in {"gradient": GRADIENT, "spread": SlamConfig()}.items()
  }
  for s in slams.values():
    s.reset(torch.tensor([0]), sim.pose.clone())
  dead = sim.pose[0].double().numpy().copy()
  from aslam.slam import reference as R

  along, cross, weak = [], [], 0
  for _ in range(100):  # 3 m
    sim.step(0.3, 0.0)
    dead = R.compose(dead, sim.odom[0].double().numpy())
    for s in slams.values():
      s.step(sim.ranges, sim.odom)
    g = slams["gradient"]
    weak += int(g.weak[0])
    c = g.cov[0].double().numpy()
    along.append(c[0, 0])
    cross.append(c[1, 1])
  truth = sim.pose[0].double().numpy()
  est = slams["gradient"].pose[0].double().numpy()
  lag_spread = abs(float(slams["spread"].pose[0, 0]) - truth[0])
  assert weak >= 80, weak
  assert abs(est[0] - truth[0]) < 0.15, (est, truth)
  assert abs(est[0] - dead[0]) < 0.15
  assert lag_spread > 3 * abs(est[0] - truth[0])
  along, cross = np.array(along), np.array(cross)
  # in anchor mode the along variance sits at the anchor prior's (sd 0.15 m) from the start and does
  # not grow with travel (docs/slam.md, Limits); the scans add nothing along the corridor
  anchor_var = SlamConfig().anchor_sd[0] ** 2
  assert np.all(along > 0.95 * anchor_var), along
  assert np.all(along[5:] > 10 * cross[5:])
  assert cross[5:].max() < 0.05**2
  assert np.sqrt(along[-1]) >= abs(est[0] - truth[0])  # the covariance covers the along error


@pytest.mark.slow
def test_nees_on_env1_rollout():
  """2 runs x 200 steps of wander on env1, replayed: the gradient covariance's median NEES lies in
  [0.5, 6] (measured 0.95 here, 1.21 on 8 x 600 steps, docs/validation.md); the legacy 'spread'
  model's is below 0.2 (0.018 on 8 x 600 steps: about 50x too conservative)."""
  rec = C.record("env1", "wander", n=2, steps=200, device="cpu")
  m_spread = C.metrics(rec.truth, rec.est, rec.cov, rec.alive)
  est, cov = C.replay(rec, GRADIENT)
  m = C.metrics(rec.truth, est, cov, rec.alive, C.default_u(GRADIENT))
  # its U calibration (GRADIENT_CALIBRATION) spreads U like the default's does for 'spread'; the
  # default calibration would clip it to 0
  assert 0.05 < m["mean_u_fixed"] < 0.5, m
  assert C.metrics(rec.truth, est, cov, rec.alive)["mean_u_fixed"] < 0.05
  assert 0.5 <= m["nees_median"] <= 6.0, m
  assert m_spread["nees_median"] < 0.2, m_spread
  assert m["ate_m"] < 0.1


@pytest.mark.slow
def test_corridor_target_with_the_map_variance_term():
  """The issue's corridor target: after 8 m of straight travel the along-corridor error is <= 0.15 m
  with the gradient covariance and the map-variance term (measured 0.044 m mean, 0.076 max over 4
  robots; the default covariance: 3.7 m), and within the covariance's along-corridor sd."""
  r = C.corridor({"map": SlamConfig(**{**to_dict(GRADIENT), "map_var_scale": 5.0}), "spread": SlamConfig()}, n=2)
  assert r["map"]["travel_m"] > 7.9
  assert r["map"]["along_err_max_m"] <= 0.15, r
  assert r["map"]["along_sd_m"] >= r["map"]["along_err_m"], r
  assert r["spread"]["along_err_m"] > 1.0, r


def test_metrics_series_reading_follows_a_shared_trend():
  """Errors and covariances that rise and fall together give a high corr in the series reading;
  shuffling the covariances across time destroys it."""
  rng = np.random.default_rng(2)
  t, n = 200, 4
  truth = np.zeros((t + 1, n, 3))
  scale = 0.02 + 0.015 * np.sin(2 * np.pi * np.arange(t + 1) / 80.0)
  est = truth + np.stack([scale[:, None] * (1 + 0.1 * rng.normal(size=(t + 1, n))), np.zeros((t + 1, n)), np.zeros((t + 1, n))], -1)
  cov = np.eye(3) * (scale**2)[:, None, None, None] * np.ones((1, n, 1, 1))
  alive = np.ones((t + 1, n), dtype=bool)
  m = C.metrics(truth, est, cov, alive)
  assert m["corr_series_best"] > 0.8 and m["lag_series_best"] <= 2, m
  shuffled = cov[np.r_[0, rng.permutation(np.arange(1, t + 1))]]
  assert C.metrics(truth, est, shuffled, alive)["corr_series_best"] < 0.5
