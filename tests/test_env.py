"""ActiveSlamEnv on CPU with the toy SLAM backend: observations, termination, time-outs, auto-reset."""

from __future__ import annotations

import math

import pytest
import torch

from aslam.env import ActiveSlamEnv, EnvConfig
from aslam.sim import BatchSim, SimConfig
from aslam.slam.protocol import SlamBackend
from aslam.slam.toy import GroundTruthNoiseSlam, ToySlamConfig

N = 4
FAST = torch.tensor([[6.0, 0.0]] * N)  # v = 0.2 (1 + tanh 6) = 0.39999 m/s straight ahead
STILL = torch.tensor([[-8.0, 0.0]] * N)  # v = 0.2 (1 + tanh -8) ~ 5e-8 m/s


@pytest.fixture(scope="module")
def sim() -> BatchSim:
  return BatchSim(SimConfig(num_envs=N, device="cpu", seed=3))


def _env(sim: BatchSim, **kw) -> ActiveSlamEnv:
  kw.setdefault("toy_slam", ToySlamConfig(sd=(0.1, 0.1, 0.1), growth=0.5))
  return ActiveSlamEnv(EnvConfig(sim=sim.cfg, slam="toy", **kw), sim=sim)


def _wall_start(env: ActiveSlamEnv) -> None:
  # env 0 at (0, 4.2) facing +y: the north border's inner face is at y = 4.74 (bumps reach 4.64),
  # so the lidar (0.032 m behind the centre) reads about 0.47 m straight ahead
  poses = env.spawn_poses[:N].clone()
  poses[0] = torch.tensor([0.0, 4.2, math.pi / 2])
  env.reset(torch.arange(N), poses)


def test_toy_backend_is_a_protocol_backend(sim):
  env = _env(sim)
  assert isinstance(env.slam, GroundTruthNoiseSlam) and isinstance(env.slam, SlamBackend)
  assert env.slam.num_envs == N


def test_every_backend_is_built_from_the_sim_and_checked(sim):
  """One construction shape (Backend.from_sim(cfg, sim)) and one protocol for the three backends; the
  env refuses an object that is not a SlamBackend, naming what is missing."""
  from aslam.gtsam_backend import GtsamSlam, GtsamSlamConfig
  from aslam.slam import MapBackend, SlamConfig, WarpSlam

  geo = sim.lidar_geometry
  warp = WarpSlam.from_sim(SlamConfig(), sim)
  gt = GtsamSlam.from_sim(GtsamSlamConfig(num_workers=0, min_range=0.5), sim)
  toy = GroundTruthNoiseSlam.from_sim(ToySlamConfig(), sim)
  try:
    for b in (warp, gt, toy):
      assert isinstance(b, SlamBackend) and b.num_envs == N
    assert isinstance(warp, MapBackend) and not isinstance(toy, MapBackend)
    assert (warp.min_range, warp.max_range) == (geo.min_range, geo.max_range) and gt.cfg.min_range == geo.min_range
    assert gt.n_beams == len(geo.beam_angles) == warp.nbeam and tuple(gt.mount) == geo.mount[:2]
    mask = torch.zeros(N, dtype=torch.bool)
    mask[1] = True
    poses = torch.zeros(N, 3)
    poses[1] = torch.tensor([0.5, -0.5, 0.3])
    for b in (warp, gt, toy):
      b.reset_masked(mask, poses)
      p, cov = b.step(sim.ranges, torch.zeros(N, 3))
      assert p.shape == (N, 3) and cov.shape == (N, 3, 3)
      if b is not toy:  # the toy reports the sim's true pose plus noise, the others start where reset put them
        assert torch.allclose(p[1, :2].cpu(), poses[1, :2], atol=0.2)
  finally:
    gt.close()
  with pytest.raises(TypeError, match="no aslam.slam.SlamBackend"):
    ActiveSlamEnv(EnvConfig(sim=sim.cfg, slam="toy"), sim=sim, slam=lambda s: object())


def test_observation_shape_and_ranges(sim):
  env = _env(sim, privileged_critic=True)
  obs = env.get_observations()
  assert obs["policy"].shape == (N, 130) and obs["privileged"].shape == (N, 5)
  assert torch.all(obs["policy"][:, 129] == 0.0)  # U at reset
  us = []
  for _ in range(3):
    obs, rew, done, extras = env.step(STILL)
    p = obs["policy"]
    assert p.shape == (N, 130) and torch.isfinite(p).all()
    assert p[:, :128].min() >= 0.1 - 1e-6 and p[:, :128].max() <= 10.0 + 1e-6
    assert torch.allclose(p[:, :128], sim.ranges)
    assert p[:, 128].abs().max() <= math.pi + 1e-6
    assert torch.allclose(p[:, 128], sim.imu[:, 0])
    assert p[:, 129].min() >= 0.0 and p[:, 129].max() <= 1.0
    us.append(float(p[0, 129]))
    assert rew.shape == (N,) and done.shape == (N,) and extras["time_outs"].shape == (N,)
    assert torch.allclose(sum(env.last_reward_terms.values()), rew)
    assert set(extras["log"]) >= {"U/mean", "U/std", "SLAM/pos_err"}
  # the toy's covariance grows with steps since reset (growth 0.5): U rises
  assert us[0] < us[1] < us[2]
  env2 = _env(sim, variant="exploratory")
  obs = env2.get_observations()
  assert obs["policy"].shape == (N, 129) and "privileged" not in obs.keys()
  obs, *_ = env2.step(STILL)
  assert torch.allclose(obs["policy"][:, 128], sim.imu[:, 0])
  assert (env2.last_reward_terms["abs"] == 0).all() and (env2.last_reward_terms["delta"] == 0).all()


def test_first_step_has_no_delta_term(sim):
  env = _env(sim)
  env.step(STILL)
  assert torch.equal(env.u_prev, env.u)
  assert (env.last_reward_terms["delta"] == 0).all()
  assert (env.last_reward_terms["abs"] < 0).all()


def test_collision_range_termination_and_auto_reset(sim):
  env = _env(sim, terminate_on_contact=False)
  _wall_start(env)
  resets = env.slam.reset_count.clone()
  taken = 0
  for _ in range(12):
    obs, rew, done, extras = env.step(FAST)
    taken += 1
    if bool(done[0]):
      break
  assert bool(done[0]), "driving at 0.4 m/s into the wall must end the episode within 12 steps"
  assert taken >= 4  # it started 0.47 m away: at least 4 steps of 0.04 m to get below 0.3 m
  assert float(rew[0]) == -500.0 and bool(env.terminated[0]) and not bool(extras["time_outs"][0])
  assert float(env.true_pose[0, 1]) > 4.3  # the terminal pose, before the reset
  # auto-reset of env 0: counters back to 0, SLAM reset, visited table reseeded, U back to its reset value
  assert int(env.episode_length_buf[0]) == 0
  assert int(env.slam.reset_count[0]) == int(resets[0]) + 1
  assert int(env.visited.count[0]) == 1
  assert float(env.u[0]) == 0.0 and bool(env.fresh[0])
  assert float((sim.pose[0, :2] - env.true_pose[0, :2]).norm()) > 1e-3
  assert torch.allclose(env.slam.poses[0], sim.pose[0])
  assert obs["policy"][0, 129] == 0.0
  stats = env.consume_episode_stats()
  assert stats["episodes"] >= 1 and stats["collision"] > 0
  assert env.consume_episode_stats() == {"episodes": 0.0}


def test_contact_termination(sim):
  env = _env(sim, collision_range=0.0, terminate_on_contact=True)
  _wall_start(env)
  for _ in range(20):
    _, rew, done, _ = env.step(FAST)
    if bool(done[0]):
      break
  assert bool(done[0]) and float(rew[0]) == -500.0 and bool(env.terminated[0])
  assert float(env.true_pose[0, 1]) > 4.55  # it reached the wall (front face 0.038 m ahead of the centre)


def test_time_out(sim):
  env = _env(sim, episode_length=3)
  resets = env.slam.reset_count.clone()
  for k in range(3):
    _, rew, done, extras = env.step(STILL)
    if k < 2:
      assert not done.any() and not extras["time_outs"].any()
  assert done.tolist() == [1] * N and extras["time_outs"].all() and not env.terminated.any()
  assert env.episode_length_buf.tolist() == [0] * N
  assert (env.slam.reset_count == resets + 1).all()
  stats = env.consume_episode_stats()
  assert stats["episodes"] == N and stats["timeout"] == 1.0 and stats["length"] == 3.0
  # standing still earns no exploration: the return is the sum of the -R_abs terms only
  assert stats["return/explore"] == 0.0 and stats["return"] < 0


@pytest.mark.slow
def test_start_from_sim_reproduces_a_bare_sim_rollout():
  """start_from_sim: the env adopts the sim's poses without a reset, so the same agent gives the very
  same trajectory and noise as driving the bare sim (what the validation rollouts rely on)."""
  from aslam.agents import WanderAgent, drive, wander

  cfg = SimConfig(num_envs=2, device="cpu", seed=5)
  bare, inner = BatchSim(cfg), BatchSim(cfg)
  start = inner.pose.clone()
  for k in range(15):
    v, w = wander(bare.ranges, k)
    bare.step(v, w)
  env = ActiveSlamEnv(EnvConfig(sim=cfg, slam="toy", auto_reset=False), sim=inner, start_from_sim=True)
  assert torch.equal(env.est_pose, start)
  drive(env, WanderAgent(), 15, freeze_finished=False)
  assert torch.equal(inner.pose, bare.pose) and torch.equal(inner.odom, bare.odom) and torch.equal(inner.ranges, bare.ranges)


def test_one_world_pushing_a_wall_ends_as_a_collision_and_keeps_running():
  """Issue 25: one world (the evaluation's set-up: no auto-reset, contact ends the episode) driven into
  env2's north wall, then pushed on past the sim's periodic overflow checks: the run goes on, the
  episode ended as a collision at the contact, no contact buffer overflowed."""
  sim = BatchSim(SimConfig(scene="env2", num_envs=1, device="cpu", seed=0, spawn_candidates=64, overflow_check_every=10))
  env = ActiveSlamEnv(EnvConfig(sim=sim.cfg, slam="toy", auto_reset=False, collision_range=0.0, terminate_on_contact=True), sim=sim)
  env.reset(torch.arange(1), torch.tensor([[-0.34, 4.6, math.pi / 2]]))
  ended = None
  for k in range(25):  # past two periodic overflow checks (the old code raised at the first)
    _, rew, done, _ = env.step_command(torch.tensor([[0.4, 0.0]]))
    if ended is None and bool(done[0]):
      ended = k
      assert float(rew[0]) == -500.0 and bool(env.terminated[0])
  assert ended is not None and ended < 8 and sim.max_contacts_seen >= 12
  assert sim.check() is None and not sim.overflowed.any()
