"""Validation of the Warp SLAM against gtsam (issue 4, parts 1-2): window rebuild, covariances and
poses against gtsam Marginals, marginalize mode against gtsam's fixed-lag smoother, wrong
conventions that must fail, NEES. CPU only; about a minute warm."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
import warp as wp

from aslam.slam import SlamConfig
from aslam.slam import reference as R
from aslam.validate import fixed_lag as FL
from aslam.validate import suite as S
from aslam.validate.rebuild import key, marginal_factor, optimize, pose2, rebuild, solve, vec

wp.config.quiet = True

ANCHOR, MARG, CONV, CALIB = "anchor", "marginalize", "marginalize converged", "marginalize converged, calibrated noise"
STEPS = 100


@pytest.fixture(scope="module")
def env1():
  """100 steps of the wander policy in env1, 2 worlds, four Warp SLAMs on the same scans and
  odometry: the paper config (anchor), marginalize mode, and marginalize iterated to
  convergence every step (10 undamped GN iterations) with the paper's and with calibrated noise
  models, these two exported every step."""
  from aslam.validate.rollout import run_rollout

  conv = {"mode": "marginalize", "gn_iterations": 10, "damping": 0.0}
  backends = {ANCHOR: SlamConfig(), MARG: SlamConfig(mode="marginalize"), CONV: SlamConfig(**conv), CALIB: replace(S.CALIBRATED, **conv)}
  return run_rollout(backends, steps=STEPS, num_envs=2, seed=0, record_every={ANCHOR: 20, MARG: 20, CONV: 1, CALIB: 1})


# --- the rebuild's building blocks ---------------------------------------------------------------


def test_marginal_container_reproduces_warp_cost():
  """HessianFactor(G = Lambda, g = -grad, f) in a LinearContainerFactor at the mean: error
  1/2 d' Lambda d + grad' d + f/2 with d = Log(mean^-1 x) (Pose2's chart), and its linearization at
  x has Hessian Lambda and gradient Lambda d + grad (gtsam stores -gradient)."""
  rng = np.random.default_rng(0)
  for _ in range(20):
    a = rng.normal(size=(3, 3))
    lam, grad = a @ a.T + 0.5 * np.eye(3), rng.normal(size=3)
    mean, x = rng.normal(0, [2, 2, 2]), rng.normal(0, [2, 2, 2])
    x = R.compose(mean, rng.normal(0, 0.3, 3))
    f = marginal_factor(key(0), mean, lam, grad)
    v = gtsam.Values()
    v.insert(key(0), pose2(x))
    d = R.logmap(R.between(mean, x))
    np.testing.assert_allclose(pose2(mean).localCoordinates(pose2(x)), d, atol=1e-12)
    const = 0.5 * grad @ np.linalg.solve(lam, grad)
    assert f.error(v) == pytest.approx(0.5 * d @ lam @ d + grad @ d + const, rel=1e-12, abs=1e-12)
    h = gtsam.HessianFactor(f.linearize(v))
    np.testing.assert_allclose(h.information(), lam, atol=1e-12)
    np.testing.assert_allclose(-h.linearTerm().ravel(), lam @ d + grad, atol=1e-12)


def test_rebuilt_factors_have_warps_errors():
  """Every rebuilt factor's error at the window's poses is the NumPy reference's residual cost,
  so gtsam's graph error is Warp's cost plus the container constant."""
  rng = np.random.default_rng(1)
  for mode in ("anchor", "marginalize"):
    w = R.random_window(rng, 12, mode)
    graph, values = rebuild(w)
    _, _, cost = R.hessian(w)
    g = w["prior"]["grad"]
    const = 0.5 * g @ np.linalg.solve(w["prior"]["info"], g) if mode == "marginalize" else 0.0
    assert graph.error(values) == pytest.approx(cost + const, rel=1e-12)


# --- Warp against gtsam on windows -----------------------------------------------------------


@pytest.mark.slow
def test_random_windows_match_gtsam_marginals():
  """200 random windows per mode (sizes 1-15): Warp's newest-pose covariance within 1e-4 relative
  Frobenius of gtsam Marginals, optimized poses within 1e-4, both iterated to convergence."""
  windows = S.random_windows(200, seed=7)
  c = S.compare_windows(windows)
  assert len(c.cov_rel) == 400 and set(c.sizes) == set(range(1, 16))
  assert c.newton_warp.max() < 1e-8, "Warp did not converge"
  assert c.cov_rel.max() <= S.COV_TOL, c.summary()
  assert c.pose_err.max() <= S.POSE_TOL, c.summary()
  # the comparison is not trivial: the solvers moved the poses, and covariances are far from equal across windows
  moved = max(S.pose_error(w["poses"], p) for w, (p, _) in zip(windows[:20], S.warp_solve(windows[:20])))
  assert moved > 1e-2


@pytest.mark.slow
def test_recorded_env1_windows_match_gtsam_marginals(env1):
  """Windows recorded from env1 rollouts (anchor and marginalize, after the SLAM's own 2 damped
  iterations), iterated to convergence by both from the recorded state."""
  windows = S.recorded_windows(env1.traces[ANCHOR]) + S.recorded_windows(env1.traces[MARG])
  assert len(windows) == 20 and all(len(w["poses"]) == 15 for w in windows)
  assert all(len(w["scans"]) >= 10 for w in windows), "the rollout must produce scan factors"
  c = S.compare_windows(windows)
  assert c.cov_rel.max() <= S.COV_TOL, c.summary()
  assert c.pose_err.max() <= S.POSE_TOL, c.summary()


# --- wrong conventions fail -----------------------------------------------------------------


@pytest.mark.slow
def test_wrong_conventions_fail_the_comparison(env1):
  """Plain (x, y, theta) differences (a world-frame vector parametrization) and a world-frame
  covariance reported as body-frame both miss by far more than 1e-4, while the right
  comparison passes on the same windows."""
  rng = np.random.default_rng(3)
  windows = [R.random_window(rng, int(rng.integers(5, 16)), mode) for mode in ("anchor", "marginalize") for _ in range(15)]
  windows += S.recorded_windows(env1.traces[ANCHOR])[:4]
  r = S.wrong_convention(windows)
  assert r["correct"].max() <= S.COV_TOL
  for name in ("xytheta", "world_frame"):
    assert r[name].max() > 100 * S.COV_TOL, name
    assert np.mean(r[name] > S.COV_TOL) >= 0.9, (name, r[name])


def test_wrong_sign_of_the_marginal_gradient_fails():
  """The HessianFactor sign convention matters: a container built with g = +grad (instead of
  -grad) moves the optimum by far more than the pose tolerance."""
  rng = np.random.default_rng(4)
  errs = []
  for _ in range(5):
    w = R.random_window(rng, 10, "marginalize")
    graph, values = rebuild(w)
    good, _ = optimize(graph, values)
    bad_graph = gtsam.NonlinearFactorGraph()
    pr = w["prior"]
    bad_graph.add(marginal_factor(key(0), pr["mean"], pr["info"], -pr["grad"]))
    for i in range(1, graph.size()):
      bad_graph.add(graph.at(i))
    bad, _ = optimize(bad_graph, values)
    errs.append(S.pose_error(np.array([vec(good.atPose2(key(i))) for i in range(10)]), np.array([vec(bad.atPose2(key(i))) for i in range(10)])))
    np.testing.assert_allclose(np.array([vec(good.atPose2(key(i))) for i in range(10)]), solve(w).poses, atol=1e-9)
  assert min(errs) > 100 * S.POSE_TOL


# --- marginalize mode against gtsam's fixed-lag smoother --------------------------------------


def _windows(env1, name: str, env: int) -> list[dict]:
  return [env1.traces[name].windows[k][env] for k in range(STEPS + 1)]


def _sequences(env1, name: str = CONV) -> list[FL.FixedLagSequence]:
  tr = env1.traces[name]
  return [FL.sequence_from_windows(_windows(env1, name, e), tr.covs[:, e], 15) for e in range(env1.num_envs)]


@pytest.mark.slow
def test_fixed_lag_matches_gtsam_incremental_smoother(env1):
  """The recorded marginalize-mode stream of the paper's noise models (100 steps, 85
  marginalizations per env) into gtsam.IncrementalFixedLagSmoother with lag L - 1/2:
  newest-pose covariance, and the oldest window pose's (which depends directly on the marginal
  prior), within 1e-3 relative at every step (docs/validation.md justifies the tolerance)."""
  for seq in _sequences(env1, CONV):
    assert seq.steps == STEPS and sum(s is not None for s in seq.scans) >= 0.8 * STEPS
    assert seq.warp_newton_step.max() < 1e-8, "Warp must be iterated to convergence for this check"
    r = FL.compare(seq, FL.replay(seq))
    assert r["cov_rel"].max() <= S.FIXED_LAG_TOL, r["cov_rel"].max()
    assert r["oldest_cov_rel"].max() <= S.FIXED_LAG_TOL, r["oldest_cov_rel"].max()
    assert r["pose_err"].max() <= S.POSE_TOL
    # with closed-form Jacobians the newest-pose difference collapses (gtsam's Pose2 derivative
    # precision is its floor); the oldest pose keeps ~1e-5 from iSAM2's frozen linearization
    rc = FL.compare(seq, FL.replay(seq, jacobians="closed-form"))
    assert rc["cov_rel"].max() <= 1e-6
    assert rc["oldest_cov_rel"].max() <= 1e-4


@pytest.mark.slow
def test_fixed_lag_difference_is_the_linearization_policy(env1):
  """Calibrated (stiff) odometry: the oldest pose moves ~1e-3 within the step it is the oldest, and
  gtsam's smoother, which freezes its linearization point, differs from Warp by ~1e-3 (bounded
  here by 5e-3). Built from gtsam parts with Warp's policy (marginalize at the current estimate)
  and closed-form Jacobians, the difference vanishes (<= 1e-6): it is the policy, not an error."""
  for seq in _sequences(env1, CALIB):
    assert seq.warp_newton_step.max() < 1e-8
    st = FL.replay(seq)
    r = FL.compare(seq, st)
    assert r["cov_rel"].max() <= 5 * S.FIXED_LAG_TOL and r["oldest_cov_rel"].max() <= 5 * S.FIXED_LAG_TOL
    assert st.oldest_offset.max() > 1e-4
    rr = FL.compare(seq, FL.replay(seq, smoother="relinearized", jacobians="closed-form"))
    assert rr["cov_rel"].max() <= 1e-6 and rr["oldest_cov_rel"].max() <= 1e-6
    assert FL.compare(seq, FL.replay(seq, smoother="relinearized"))["cov_rel"].max() <= S.COV_TOL


@pytest.mark.slow
@pytest.mark.parametrize("name", [CONV, CALIB])
def test_fixed_lag_check_detects_a_window_that_forgets(env1, name):
  """The comparison fails for a deliberately wrong fixed-lag window that drops old poses with a
  weak anchor prior instead of marginalizing them (``forgetful_covariances``): the oldest pose's
  covariance is off by far more than 1e-3 at every step once a window's worth of poses left."""
  seq = _sequences(env1, name)[0]
  trace = FL.replay(seq)
  newest, oldest = FL.forgetful_covariances(_windows(env1, name, 0))
  rel_oldest = np.linalg.norm(oldest - trace.oldest_covs, axis=(1, 2)) / np.linalg.norm(trace.oldest_covs, axis=(1, 2))
  assert rel_oldest[2 * seq.window :].min() > 10 * S.FIXED_LAG_TOL


@pytest.mark.slow
def test_sequence_reconstruction_checks_consistency(env1):
  """Tampering with an older factor of one export is detected."""
  tr = env1.traces[CONV]
  windows = [tr.windows[k][0] for k in range(40)]
  bad = [dict(w) for w in windows]
  odo = list(bad[30]["odometry"])
  i0, i1, u, c = odo[3]
  odo[3] = (i0, i1, u + 1e-9, c)
  bad[30] = {**bad[30], "odometry": odo}
  FL.sequence_from_windows(windows, tr.covs[:40, 0], 15)
  with pytest.raises(ValueError, match="odometry factor"):
    FL.sequence_from_windows(bad, tr.covs[:40, 0], 15)


# --- NEES ------------------------------------------------------------------------------------


def test_nees_of_sampled_errors_is_three():
  """NEES uses the body-frame tangent (truth = est * Exp(e)): errors drawn from Sigma give ~3."""
  rng = np.random.default_rng(5)
  a = rng.normal(size=(3, 3)) * 0.05
  cov = a @ a.T + np.diag([1e-4, 1e-4, 1e-3])
  est = rng.normal(0, [3, 3, 3], size=(4000, 3))
  e = rng.multivariate_normal(np.zeros(3), cov, size=4000)
  truth = np.array([R.compose(x, R.expmap(ei)) for x, ei in zip(est, e)])
  v = S.nees(truth, est, np.repeat(cov[None], 4000, axis=0))
  assert v.mean() == pytest.approx(3.0, abs=0.15)
  # the plain world-frame difference (truth - est) against the same covariance is not consistent
  w = truth - est
  w[:, 2] = R.wrap(w[:, 2])
  v_world = np.einsum("ki,ij,kj->k", w, np.linalg.inv(cov), w)
  assert abs(v_world.mean() - 3.0) > 1.0


@pytest.mark.slow
def test_nees_on_env1_is_finite(env1):
  """NEES of the Warp estimate against the ground truth: finite, and far below 3 with the paper's
  conservative noise models (odometry sd ~70x the simulator's, scan sd >= 0.1 m)."""
  for name in (ANCHOR, MARG):
    tr = env1.traces[name]
    v = S.nees(env1.truth[1:], tr.poses[1:], tr.covs[1:])
    assert v.shape == (STEPS, 2) and np.isfinite(v).all()
    assert 0.0 < v.mean() < 3.0
