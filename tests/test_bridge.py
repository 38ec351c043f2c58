"""The training bridge (aslam.bridge): schedule and blend, one U function for both sources, protocol
conformance with the toy backend, an end-to-end CPU fine-tune against GtsamSlam, and the fault
handling (worker death, worker timeout, a slow backend).

Hand-computed constants (fixed normalization d_min 0.005, d_max 0.3, D = det(Sigma)^(1/3)):
  toy sd 0.1 (the env's U_old):  D = 0.01, U_old = ln(0.01 / 0.005) / ln(60) = 0.693147 / 4.094345 = 0.169294
  toy sd 0.2 (the external):     D = 0.04, U_new = ln(0.04 / 0.005) / ln(60) = 2.079442 / 4.094345 = 0.507883
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time

import numpy as np
import pytest
import torch

from aslam.bridge import BridgeConfig, BridgedSignal, BridgeSchedule, blend, bridge_alpha
from aslam.bridge.env import BridgeEnv, gtsam_external, toy_external
from aslam.bridge.external import AsyncExternalSlam
from aslam.env import EnvConfig
from aslam.gtsam_backend.config import PAPER_ODOM_SIGMA, GtsamSlamConfig
from aslam.rl.checkpoint import load_checkpoint
from aslam.sim import BatchSim, SimConfig
from aslam.slam.protocol import SlamBackend
from aslam.slam.toy import GroundTruthNoiseSlam, ToySlamConfig
from aslam.uncertainty import UncertaintyConfig, UncertaintySignal

U_OLD = 0.169294  # toy sd 0.1
U_NEW = 0.507883  # toy sd 0.2


@pytest.fixture(scope="module")
def sim(device):
  return BatchSim(SimConfig(num_envs=2, device=device, seed=3))


def _env_cfg(sim: BatchSim, mode: str = "fixed") -> EnvConfig:
  return EnvConfig(sim=sim.cfg, slam="toy", toy_slam=ToySlamConfig(sd=(0.1, 0.1, 0.1)), uncertainty=UncertaintyConfig(mode=mode), episode_length=1000)


def _still(n: int) -> torch.Tensor:
  return torch.tensor([[-10.0, 0.0]]).repeat(n, 1)  # v = 0.2 (1 + tanh(-10)) = 0, w = 0: no collision


def _spin(n: int) -> torch.Tensor:
  return torch.tensor([[-10.0, 5.0]]).repeat(n, 1)  # v = 0, w = tanh(5) = 1 rad/s: keyframes for GtsamSlam, no collision


# --- schedule and blend -------------------------------------------------------------------------


def test_alpha_schedule_and_blend_are_exact():
  assert [bridge_alpha(t, 204_800) for t in (0, 51_200, 102_400, 204_800, 300_000)] == [0.0, 0.25, 0.5, 1.0, 1.0]
  assert bridge_alpha(0, 204_800, abrupt=True) == 1.0
  with pytest.raises(ValueError):
    bridge_alpha(-1, 10)
  # 'total': t grows by num_envs per env.step; the release's 204,800 with 4 envs = 100 iterations of 512 steps
  s = BridgeSchedule(204_800, num_envs=4, count="total")
  for _ in range(25_600):
    s.advance()
  assert s.t == 102_400 and s.alpha == 0.5
  for _ in range(25_600):
    s.advance()
  assert s.alpha == 1.0
  s = BridgeSchedule(10, num_envs=4, count="total")
  seen = []
  for _ in range(4):
    seen.append(s.alpha)
    s.advance()
  assert seen == [0.0, 0.4, 0.8, 1.0]
  s = BridgeSchedule(10, num_envs=4, count="per_env")
  for _ in range(5):
    s.advance()
  assert s.t == 5 and s.alpha == 0.5
  assert BridgeSchedule(10, 4, abrupt=True).alpha == 1.0
  # blend: 0.25 * 0.8 + 0.75 * 0.2 = 0.35; invalid envs keep U_old
  u = blend(torch.tensor([0.8, 0.8]), torch.tensor([0.2, 0.2]), 0.25, torch.tensor([True, False]))
  assert torch.allclose(u, torch.tensor([0.35, 0.2]), atol=1e-7, rtol=0)
  with pytest.raises(ValueError):
    BridgeConfig(lag=2)


def _spd(n: int, seed: int) -> torch.Tensor:
  g = torch.Generator().manual_seed(seed)
  a = 0.1 * torch.randn(n, 3, 3, generator=g)
  return a @ a.transpose(1, 2) + 1e-3 * torch.eye(3)


@pytest.mark.parametrize("mode", ["fixed", "episode"])
def test_same_u_function_for_both_sources(mode):
  n = 5
  cfg = UncertaintyConfig(mode=mode)
  valid = torch.ones(n, dtype=torch.bool)
  state = {}
  sched = BridgeSchedule(100, n)
  sig = BridgedSignal(UncertaintySignal(cfg, n), UncertaintySignal(cfg, n), sched, lambda: (state["cov"], valid), n)
  ref = UncertaintySignal(cfg, n)
  for k in range(6):
    cov = _spd(n, k)
    state["cov"] = cov.clone()  # the same covariance in both sources
    u = sig(cov)
    assert torch.equal(sig.u_old, sig.u_new), "one covariance must give one U in both sources"
    assert torch.equal(sig.u_old, ref(cov)), "U_old must be UncertaintySignal(cfg)"
    assert torch.allclose(u, sig.u_old, atol=1e-6)
    for _ in range(30):
      sched.advance()
  # the two sources must share one config
  with pytest.raises(ValueError):
    BridgedSignal(UncertaintySignal(cfg, n), UncertaintySignal(UncertaintyConfig(mode=mode, d_max=0.5), n), sched, lambda: (None, valid), n)


def test_episode_normalizer_of_u_new_restarts_at_its_first_valid_result():
  """With lag 1 the first result after a reset belongs to the previous episode: it must not enter
  the new episode's min / max of U_new."""
  n = 1
  cfg = UncertaintyConfig(mode="episode")
  state = {"valid": torch.tensor([True])}
  sig = BridgedSignal(
    UncertaintySignal(cfg, n), UncertaintySignal(cfg, n), BridgeSchedule(1, n, abrupt=True), lambda: (state["cov"], state["valid"]), n
  )
  big, small, mid = (torch.eye(3)[None] * v for v in (1.0, 1e-4, 1e-2))
  state["cov"] = big
  sig(big)  # old episode: U_new's running max is log det(I) = 0
  sig.reset(torch.tensor([True]))
  state["valid"] = torch.tensor([False])  # stale result of the old episode
  sig(small)
  state["valid"] = torch.tensor([True])
  state["cov"] = small
  assert float(sig(small)) == 0.0  # first value of the new episode: U = 0
  state["cov"] = mid
  u = float(sig(mid))
  # lo = 3 ln 1e-4, hi = 3 ln 1e-2 (the old episode's 0 forgotten): U = 1 at the new maximum
  assert u == pytest.approx(1.0)


# --- the bridged env with toy backends (exact values) ------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("lag", [1, 0])
def test_bridged_u_in_observation_and_reward_is_exact(sim, lag):
  env = BridgeEnv(_env_cfg(sim), BridgeConfig(t_bridge=10, lag=lag, shards=2), toy_external(ToySlamConfig(sd=(0.2, 0.2, 0.2))), sim=sim)
  try:
    assert isinstance(env.slam, SlamBackend)
    n, u_prev = env.num_envs, env.u.clone()
    for k in range(7):
      alpha = min(1.0, 2 * k / 10)  # 'total' counting, 2 envs
      obs, rew, done, extras = env.step(_still(n))
      assert not done.any()
      valid_expected = k >= lag  # lag 1: no external result in the first step
      sig = env.uncertainty
      assert sig.alpha == pytest.approx(alpha, abs=1e-12)
      assert sig.valid.tolist() == [valid_expected] * n
      assert torch.allclose(sig.u_old, torch.full((n,), U_OLD), atol=2e-6)
      assert torch.allclose(sig.u_new[sig.valid], torch.full((int(sig.valid.sum()),), U_NEW), atol=2e-6)
      expect = alpha * U_NEW + (1 - alpha) * U_OLD if valid_expected else U_OLD
      assert torch.allclose(env.u, torch.full((n,), expect), atol=2e-6), (k, env.u, expect)
      assert torch.equal(obs["policy"][:, -1], env.u)  # the policy sees the bridged U
      # the reward uses the bridged U_{t-1} and U_t (the first step takes U_{t-1} = U_t)
      up = env.u if k == 0 else u_prev
      terms = env.last_reward_terms
      assert torch.allclose(terms["abs"], -0.2 * torch.exp(2 * up) * up, atol=1e-5)
      if k > 0:
        assert torch.allclose(terms["delta"], 1.5 * torch.exp(2 * up) * (up - env.u), atol=1e-5)
      log = extras["log"]
      assert float(log["Bridge/alpha"]) == pytest.approx(alpha) and float(log["Bridge/U_old"]) == pytest.approx(U_OLD, abs=2e-6)
      assert float(log["Bridge/valid_frac"]) == float(valid_expected)
      u_prev = env.u.clone()
    # a reset of env 0: with lag 1 its next result is stale (U_old), then valid again
    env.reset(env_ids=torch.tensor([0]))
    env.step(_still(n))
    assert env.uncertainty.valid.tolist() == [lag == 0, True]
    assert float(env.u[0]) == pytest.approx(U_NEW if lag == 0 else U_OLD, abs=2e-6)
    env.step(_still(n))
    assert env.uncertainty.valid.tolist() == [True, True]
    assert env.external.faults == 0
  finally:
    env.close()


def test_abrupt_swap_uses_u_new_from_the_first_result(sim):
  env = BridgeEnv(_env_cfg(sim), BridgeConfig(abrupt=True, lag=0, shards=1), toy_external(ToySlamConfig(sd=(0.2, 0.2, 0.2))), sim=sim)
  try:
    env.step(_still(2))
    assert env.uncertainty.alpha == 1.0 and torch.allclose(env.u, torch.full((2,), U_NEW), atol=2e-6)
  finally:
    env.close()


# --- protocol conformance with the toy backend ---------------------------------------------------------


def _se2_log(p: torch.Tensor) -> torch.Tensor:
  """Log of (..., 3) poses: w = theta, rho = V(w)^-1 t with V = [[a, -b], [b, a]], a = sin w / w, b = (1 - cos w) / w."""
  w = p[..., 2]
  a = torch.where(w.abs() < 1e-9, torch.ones_like(w), torch.sin(w) / w)
  b = torch.where(w.abs() < 1e-9, 0.5 * w, (1 - torch.cos(w)) / w)
  det = a * a + b * b
  x, y = p[..., 0], p[..., 1]
  return torch.stack([(a * x + b * y) / det, (-b * x + a * y) / det, w], dim=-1)


def _between(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
  """p^-1 q for (..., 3) poses."""
  c, s = torch.cos(p[..., 2]), torch.sin(p[..., 2])
  dx, dy = q[..., 0] - p[..., 0], q[..., 1] - p[..., 1]
  dth = torch.remainder(q[..., 2] - p[..., 2] + math.pi, 2 * math.pi) - math.pi
  return torch.stack([c * dx + s * dy, -s * dx + c * dy, dth], dim=-1)


@pytest.mark.slow
def test_protocol_conformance_with_toy_backend():
  """Ground truth plus noise of a known covariance through the bridge's external path: the reported
  covariance is Sigma, the error x_true = x_est * Exp(xi) has covariance Sigma (body frame, right
  perturbation), resets place the estimate, and a partial reset leaves the other envs alone."""
  n, steps = 8, 400
  sigma = torch.tensor([[4e-4, 1e-4, 0.0], [1e-4, 2.25e-4, 5e-5], [0.0, 5e-5, 1e-4]])

  def factory(ids, feed):
    return GroundTruthNoiseSlam(feed, sigma, seed=int(ids[0]))

  assert isinstance(GroundTruthNoiseSlam(lambda: torch.zeros(n, 3), sigma), SlamBackend)
  ext = AsyncExternalSlam(n, factory, BridgeConfig(lag=0, shards=2))
  try:
    g = torch.Generator().manual_seed(0)
    true = torch.rand(n, 3, generator=g) * 4 - 2
    ext.reset(np.arange(n), true)
    errs = []
    for _ in range(steps):
      true = true + 0.05 * torch.randn(n, 3, generator=g)
      true[:, 2] = torch.remainder(true[:, 2] + math.pi, 2 * math.pi) - math.pi
      ext.submit(torch.full((n, 128), 3.0), torch.zeros(n, 3), true)
      ext.collect()
      cov, valid = ext.latest()
      assert valid.all() and cov.shape == (n, 3, 3) and cov.dtype == torch.float32
      assert torch.allclose(cov, sigma.expand(n, 3, 3))
      errs.append(_se2_log(_between(ext.poses_new, true)))
    xi = torch.cat(errs).double()
    emp = torch.cov(xi.T)
    assert xi.mean(0).abs().max() < 3e-3
    assert torch.allclose(emp, sigma.double(), atol=3e-5, rtol=0.1), emp
    # a partial reset: env 3's next result is fresh (lag 0) and the others keep stepping
    ext.reset(np.array([3]), torch.zeros(1, 3))
    ext.submit(torch.full((n, 128), 3.0), torch.zeros(n, 3), true)
    ext.collect()
    assert ext.latest()[1].all() and int(ext.epoch[3]) == 2 and int(ext.epoch[0]) == 1
  finally:
    ext.close()


# --- a slow backend: timeout, fallback, rebuild on a fresh thread -------------------------------------------


class _SlowToy(GroundTruthNoiseSlam):
  """The toy backend with a step that sleeps while ``slow`` is set (no restart_worker, no timeout argument)."""

  slow = threading.Event()
  built = 0

  def __init__(self, *a, **kw):
    super().__init__(*a, **kw)
    type(self).built += 1

  def step(self, scans, odometry):
    if type(self).slow.is_set():
      time.sleep(3.0)
    return super().step(scans, odometry)


def test_slow_backend_times_out_falls_back_and_is_rebuilt(caplog):
  n, timeout = 4, 0.3
  _SlowToy.slow.clear()
  _SlowToy.built = 0
  ext = AsyncExternalSlam(n, lambda ids, feed: _SlowToy(feed, torch.eye(3) * 0.04, seed=0), BridgeConfig(lag=0, shards=2, timeout_s=timeout))
  data = (torch.full((n, 128), 3.0), torch.zeros(n, 3), torch.zeros(n, 3))
  try:
    ext.reset(np.arange(n), torch.zeros(n, 3))
    ext.submit(*data)
    ext.collect()
    assert ext.latest()[1].all() and _SlowToy.built == 2
    _SlowToy.slow.set()
    with caplog.at_level(logging.WARNING, logger="aslam.bridge"):
      t0 = time.perf_counter()
      ext.submit(*data)
      ext.collect()
      waited = time.perf_counter() - t0
    _SlowToy.slow.clear()
    assert waited < timeout + 0.5 + 0.5, f"collect waited {waited:.2f} s"
    assert not ext.latest()[1].any() and ext.fault_counts["timeout"] == 2 and ext.held.all()
    assert sum("use U_old" in r.message for r in caplog.records) == 2
    # recovery: a fresh backend per shard on a fresh thread (the stuck threads are abandoned)
    deadline = time.monotonic() + 10
    while ext.shards_down and time.monotonic() < deadline:
      ext.submit(*data)
      ext.collect()
      time.sleep(0.05)
    assert ext.shards_down == 0 and ext.restarts == 2 and _SlowToy.built == 4
    assert not ext.latest()[1].any()  # held until the episode reset
    ext.reset(np.arange(n), torch.zeros(n, 3))
    ext.submit(*data)
    ext.collect()
    assert ext.latest()[1].all()
  finally:
    _SlowToy.slow.clear()
    ext.close()


# --- GtsamSlam: end-to-end fine-tune, worker death, worker timeout --------------------------------------------


@pytest.mark.slow
def test_finetune_with_gtsam_end_to_end_writes_checkpoint(tmp_path):
  from aslam.cli import main
  from aslam.rl.config import PPOConfig, train_config
  from aslam.rl.export import load_policy
  from aslam.rl.train import train

  base = train(
    train_config(
      num_envs=2, device="cpu", slam="toy", steps_per_env=8, iterations=1, save_interval=1, log_root=str(tmp_path), run_name="base",
      ppo=PPOConfig(num_mini_batches=1, num_learning_epochs=1),
    )
  )  # fmt: skip
  with pytest.raises(FileNotFoundError, match="nope"):
    main(["--debug", "finetune", "--checkpoint", str(tmp_path / "nope.pt"), "--device", "cpu"])
  args = ["finetune", "--checkpoint", str(base), "--external", "gtsam", "--num-envs", "2", "--iterations", "1", "--steps-per-env", "8"]
  args += ["--device", "cpu", "--log-root", str(tmp_path), "--run-name", "ft", "--t-bridge", "8", "--save-interval", "1"]
  main(args)
  run = tmp_path / "ft"
  ckpt = load_checkpoint(run / "model_1.pt", require=())
  infos = ckpt["infos"]
  assert infos["bridge"] == {"t": 16, "alpha": 1.0}  # 8 steps x 2 envs, T_bridge 8
  ft = infos["finetune"]
  assert (ft["ppo"]["learning_rate"], ft["ppo"]["num_learning_epochs"], ft["ppo"]["num_mini_batches"], ft["external"]) == (1e-5, 3, 2, "gtsam")
  assert tuple(ft["gtsam"]["odom_sigma"]) == PAPER_ODOM_SIGMA and ft["gtsam"]["keyframe_max_steps"] == 1
  assert ckpt["optimizer_state_dict"]["param_groups"][0]["lr"] == 1e-5
  assert infos["config"]["ppo"]["learning_rate"] == 1e-5 and infos["config"]["env"]["sim"]["num_envs"] == 2
  assert (run / "config.json").is_file()
  rows = [__import__("json").loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
  assert len(rows) == 1
  m = rows[0]
  assert m["Bridge/faults_total"] == 0 and m["Bridge/valid_frac"] > 0.5 and 0 < m["Bridge/U_new"] < 1
  assert m["Bridge/alpha"] > 0 and "Bridge/wait_ms" in m
  actor, cfg, _ = load_policy(run / "model_1.pt")  # a fine-tuned checkpoint plays / exports like any other
  assert cfg.num_envs == 2


@pytest.fixture(scope="module")
def gtsam_env(sim):
  g = GtsamSlamConfig(odom_sigma=PAPER_ODOM_SIGMA, start_timeout_s=120.0)
  env = BridgeEnv(_env_cfg(sim), BridgeConfig(t_bridge=2, lag=1, shards=2, timeout_s=1.0), gtsam_external(g), sim=sim)
  yield env
  env.close()


def _step_until(env, cond, limit_s: float = 60.0) -> None:
  deadline = time.monotonic() + limit_s
  while not cond():
    assert time.monotonic() < deadline, "condition not reached"
    env.step(_spin(env.num_envs))


def _recover_and_release(env, shard: int, old_pid: int) -> None:
  _step_until(env, lambda: env.external.shards_down == 0)
  new_pid = env.external.shards[shard].backend.worker_pids[0]
  assert new_pid not in (None, old_pid)
  assert env.external.held[shard] and not env.uncertainty.valid[shard]  # held until the episode reset
  env.reset(env_ids=torch.tensor([shard]))
  env.step(_spin(env.num_envs))  # lag 1: stale result
  env.step(_spin(env.num_envs))
  assert env.uncertainty.valid.all()


def _check_fallback(env, shard: int, max_step_s: float, kind: str, caplog) -> None:
  ext = env.external
  before = ext.fault_counts[kind]
  with caplog.at_level(logging.WARNING, logger="aslam.bridge"):
    t_max = 0.0
    deadline = time.monotonic() + 30
    while ext.fault_counts[kind] == before:
      assert time.monotonic() < deadline, "the fault was never detected"
      t0 = time.perf_counter()
      env.step(_spin(env.num_envs))
      t_max = max(t_max, time.perf_counter() - t0)
  assert t_max < max_step_s, f"a step took {t_max:.2f} s"
  other = 1 - shard
  sig = env.uncertainty
  assert not sig.valid[shard] and sig.valid[other]
  assert float(env.u[shard]) == float(sig.u_old[shard])  # the faulted env continues with U_old
  assert float(env.u[other]) == pytest.approx(float(sig.u_new[other]))  # alpha = 1: the healthy env uses U_new
  assert any(f"shard {shard}" in r.message and "use U_old" in r.message for r in caplog.records)


@pytest.mark.slow
def test_gtsam_worker_death_falls_back_and_restarts(gtsam_env, caplog):
  env = gtsam_env
  _step_until(env, lambda: bool(env.uncertainty.valid.all()))
  pid = env.external.shards[0].backend.worker_pids[0]
  os.kill(pid, signal.SIGKILL)
  _check_fallback(env, 0, max_step_s=3.0, kind="died", caplog=caplog)
  _recover_and_release(env, 0, pid)


@pytest.mark.slow
def test_gtsam_worker_timeout_falls_back_and_restarts(gtsam_env, caplog):
  env = gtsam_env
  _step_until(env, lambda: bool(env.uncertainty.valid.all()))
  pid = env.external.shards[1].backend.worker_pids[0]
  os.kill(pid, signal.SIGSTOP)
  try:
    _check_fallback(env, 1, max_step_s=1.0 + 0.5 + 1.0, kind="timeout", caplog=caplog)
    _recover_and_release(env, 1, pid)
  finally:
    try:
      os.kill(pid, signal.SIGKILL)  # the restart kills it; make sure a stopped process never lingers
    except ProcessLookupError:
      pass
