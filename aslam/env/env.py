"""ActiveSlamEnv: BatchSim + a SLAM backend + U_t + the reward, as an rsl-rl 5.x ``VecEnv``.

One ``step(actions)`` for all N envs, on the sim's device, with no host synchronization:

1. actions (N, 2) -> commands (v, w) (``ActionConfig``), one sim control step;
2. SLAM step on (ranges, odometry) -> estimated poses and covariances; U_t = U(Sigma_t);
3. visited cells from the ground-truth position -> dcells; reward (``aslam.reward``);
4. termination: collision (min lidar range below ``collision_range`` and/or physical contact,
   or contacts cut by a full contact buffer: ``BatchSim.overflowed``) or time-out at
   ``episode_length`` (``extras['time_outs']``, bootstrapped by PPO);
5. episode statistics accumulated on the device, finished envs reset (spawn sampling, SLAM,
   visited cells, U), and the observation of the (possibly new) state is returned.

Observation groups (a TensorDict): ``policy`` = [ranges (n_beams), yaw, U_t] (130 values;
129 without U in the exploratory variant); in the map variant ``map`` = (C, S, S) uint8 egocentric
crops of the SLAM's own map at two scales (``aslam.env.map_obs.map_crops``); with
``privileged_critic``, ``privileged`` = [pose error dx, dy, dyaw in the estimate's frame, U_t,
t / episode_length].

Logging: ``extras['log']`` holds per-step 0-d device tensors (U statistics, SLAM pose error),
averaged over steps by the rsl-rl logger; episode statistics (each reward term's episode
sum, new cells, episode length, ATE, collision rate, ...) are read once per iteration with
``consume_episode_stats()``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from aslam.env.config import EnvConfig, action_to_command, obs_dim
from aslam.env.frontier import FrontierAgent, FrontierConfig
from aslam.env.map_obs import VisitedGrid, map_crops
from aslam.env.visited import VisitedCells
from aslam.reward import REWARD_TERMS, cell_increment, compute_reward
from aslam.se2 import wrap
from aslam.sim import BatchSim, SpawnError
from aslam.sim.clearance import clearance, lidar_positions, obstacle_segments
from aslam.slam import MapBackend, SlamBackend, WarpSlam
from aslam.slam.toy import GroundTruthNoiseSlam
from aslam.uncertainty import UncertaintySignal

__all__ = ["ActiveSlamEnv", "EPISODE_KEYS", "make_slam_backend", "policy_observation"]

EPISODE_KEYS = (
  "return",
  *(f"return/{t}" for t in REWARD_TERMS),
  "length",
  "new_cells",
  "u_mean",
  "ate",
  "collision",
  "timeout",
  "contact",
  "visited_overflow",
)
"""Episode statistics, each a mean over the episodes that ended: return (and per reward term),
length (steps), new_cells (cells entered for the first time), u_mean (mean U_t over the episode),
ate (RMSE of the SLAM position error over the episode, m), collision / timeout (share of
episodes ended by collision / time-out), contact (share with physical contact at some step),
visited_overflow (visited-table overflows per episode)."""

SlamFactory = Callable[[BatchSim], SlamBackend]


def make_slam_backend(cfg: EnvConfig, sim: BatchSim) -> SlamBackend:
  """The SLAM backend named by ``cfg.slam`` for ``sim`` (``Backend.from_sim``)."""
  if cfg.slam == "toy":
    return GroundTruthNoiseSlam.from_sim(cfg.toy_slam, sim)
  if cfg.slam == "warp":
    slam_cfg = cfg.warp_slam
    if sim.layouts is not None and slam_cfg.grid_origin is None:
      slam_cfg = layout_slam_grid(slam_cfg, sim.layouts.bank.half_extent)
    return WarpSlam.from_sim(slam_cfg, sim)
  raise ValueError(f"unknown SLAM backend {cfg.slam!r}")


def policy_observation(ranges: torch.Tensor, yaw: torch.Tensor, u: torch.Tensor | None) -> torch.Tensor:
  """The 'policy' observation (N, n_beams + 1 [+ 1]): [ranges (N, n_beams), yaw (N,), U (N,)], U left
  out when None (the exploratory variant). The one definition used by the env and by the ROS 2 node."""
  parts = [ranges, yaw[:, None]]
  if u is not None:
    parts.append(u[:, None])
  return torch.cat(parts, dim=-1)


def layout_slam_grid(slam_cfg, half_extent: tuple[float, float], margin: float = 1.0):
  """``slam_cfg`` with a grid centred on the origin that covers +-half_extent plus ``margin`` (m): with
  per-world layouts (all centred on the origin) every world's layout lies inside the one grid size."""
  import dataclasses

  res = slam_cfg.resolution
  w = int(math.ceil(2 * (half_extent[0] + margin) / res))
  h = int(math.ceil(2 * (half_extent[1] + margin) / res))
  return dataclasses.replace(slam_cfg, grid_size=(h, w), grid_origin=(-0.5 * w * res, -0.5 * h * res))


class ActiveSlamEnv(VecEnv):
  """The Active-SLAM task for N robots (see the module docstring).

  Args:
    cfg: environment configuration.
    sim: an existing BatchSim to drive (e.g. shared by tests); None builds one from ``cfg.sim``.
    slam: a SlamBackend instance, or a factory ``slam(sim) -> SlamBackend``; None builds
      ``cfg.slam`` with ``make_slam_backend``.
    start_from_sim: the first episodes start where ``sim``'s robots stand, without a spawn draw or a
      sim reset (its noise streams continue untouched: a rollout that reproduces a bare-sim one).
  """

  def __init__(self, cfg: EnvConfig, sim: BatchSim | None = None, slam: SlamBackend | SlamFactory | None = None, start_from_sim: bool = False):
    self.cfg = cfg
    self.sim = sim if sim is not None else BatchSim(cfg.sim)
    self.num_envs = n = self.sim.num_envs
    self.num_actions = 2
    self.max_episode_length = cfg.episode_length
    self.device = dev = self.sim.torch_device
    if slam is None:
      self.slam = make_slam_backend(cfg, self.sim)
    elif isinstance(slam, SlamBackend):
      self.slam = slam
    else:
      self.slam = slam(self.sim)
    if not isinstance(self.slam, SlamBackend):
      raise TypeError(f"{type(self.slam).__name__} is no aslam.slam.SlamBackend (needs num_envs, reset, reset_masked and step)")
    if self.slam.num_envs != n:
      raise ValueError(f"SLAM backend has {self.slam.num_envs} envs, the sim {n}")
    self.uncertainty = UncertaintySignal(cfg.uncertainty, n, dev)
    rc = cfg.reward
    self.visited = VisitedCells(n, rc.cell_size, dev, cfg.visited_capacity, cfg.visited_max_probes)
    self.n_beams = self.sim.cfg.lidar.n_beams
    self.obs_dim = obs_dim(cfg)
    self.privileged_dim = 5 if cfg.privileged_critic else 0
    self.est_visited: VisitedGrid | None = None
    """The map variant: cells the *estimated* position passed through, on the SLAM grid."""
    if cfg.use_map:
      if not isinstance(self.slam, MapBackend):
        raise ValueError(f"variant 'map' needs a SLAM backend with a log-odds map (the Warp SLAM), got {type(self.slam).__name__}")
      self.est_visited = VisitedGrid(n, tuple(self.slam.logodds.shape[1:]), tuple(self.slam.grid_origin), self.slam.resolution, dev)
    self.planner: FrontierAgent | None = None
    """With ``map_obs.frontier_hint``: the frontier explorer run as a planner on the robot's own SLAM map
    at every step; its ``hint`` ends the policy observation and its ``cmd`` is what it would command."""
    if cfg.use_map and cfg.map_obs.frontier_hint:
      self.planner = FrontierAgent(FrontierConfig())

    # per-env state, allocated once
    self.episode_length_buf = torch.zeros(n, dtype=torch.long, device=dev)
    self.u = torch.full((n,), cfg.u_at_reset, device=dev)
    """U_t after the last step (U at reset right after a reset)."""
    self.u_prev = self.u.clone()
    """U_{t-1} used by the last step's reward."""
    self.fresh = torch.ones(n, dtype=torch.bool, device=dev)
    """No step taken since the last reset (the next step takes U_{t-1} = U_t)."""
    self.est_pose = torch.zeros(n, 3, device=dev)
    """SLAM estimate after the last step, before any reset (a reset env holds its spawn pose)."""
    self.est_cov = torch.zeros(n, 3, 3, device=dev)
    """The SLAM's covariance of the estimate after the last step (before any reset)."""
    self.true_pose = torch.zeros(n, 3, device=dev)
    """Ground-truth pose after the last step, before any reset."""
    self.command = torch.zeros(n, 2, device=dev)
    """(v, w) sent to the sim by the last step."""
    self.last_reward_terms: dict[str, torch.Tensor] = {}
    """The last step's reward terms (N,) (see aslam.reward.compute_reward)."""
    self.terminated = torch.zeros(n, dtype=torch.bool, device=dev)
    """The last step ended the episode by collision."""
    self.time_outs = torch.zeros(n, dtype=torch.bool, device=dev)
    """The last step ended the episode by time-out."""
    self._ep_terms = torch.zeros(len(REWARD_TERMS), n, device=dev)
    self._ep_u = torch.zeros(n, device=dev)
    self._ep_err2 = torch.zeros(n, device=dev)
    self._ep_contact = torch.zeros(n, dtype=torch.bool, device=dev)
    self._acc = torch.zeros(1 + len(EPISODE_KEYS), dtype=torch.float64, device=dev)
    self._all = torch.ones(n, dtype=torch.bool, device=dev)
    self._obs: TensorDict | None = None
    self.stage_times: dict[str, float] | None = None
    """Set to {} to time the stages of ``step`` (sim, slam, reward, reset_obs; seconds, summed); each
    stage boundary then synchronizes the device, so leave it None outside benchmarks."""
    self.spawn_poses = self._spawn_pool()
    """(K, 3) spawn poses: the sim's candidates with at least ``spawn_clearance`` around the lidar."""
    self._gen = torch.Generator(device=dev)
    self._gen.manual_seed(cfg.sim.seed + 7919)
    if cfg.curriculum.enabled and self.sim.layouts is None:
      raise ValueError(f"EnvConfig.curriculum needs a 'procedural' scene (per-world layouts), got scene {cfg.sim.scene!r}")
    self.curriculum_fraction = 1.0
    """Share of the layout bank (easiest first) that resets draw from (the curriculum)."""
    self.on_iteration(0)
    if start_from_sim:  # the episodes start where the sim's robots stand: no spawn draw, no sim reset
      self._reset_masked(self._all, self.sim.pose.clone(), reset_sim=False)
      if self.planner is not None:
        self.planner.reset(self)
        self.planner.act(self)
      self._obs = self._observe()
    else:
      self.reset()

  def on_iteration(self, iteration: int) -> None:
    """Called by the runner before the first and after every PPO iteration: advances the curriculum."""
    if self.cfg.curriculum.enabled:
      f = self.cfg.curriculum.fraction(iteration)
      if f != self.curriculum_fraction:
        self.sim.layouts.set_window(0.0, f)
        self.curriculum_fraction = f

  # --- VecEnv -------------------------------------------------------------------------------

  def get_observations(self) -> TensorDict:
    """The observation of the current state (see the module docstring)."""
    if self._obs is None:
      self._obs = self._observe()
    return self._obs

  def step(self, actions: torch.Tensor, check_sim: bool = True) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
    """One control step for all envs from the policy's raw actions (N, 2) (``ActionConfig`` maps them
    to (v, w)); returns (obs, rewards (N,), dones (N,) long, extras).

    Every persistent tensor is updated in place and nothing reads the device from the host, so
    the step can be captured as a CUDA graph (``aslam.env.graph``); ``check_sim`` False leaves out
    the sim's periodic overflow check (a host readback) for that."""
    return self.step_command(action_to_command(actions.to(self.device, torch.float32), self.cfg.action), check_sim)

  def step_command(self, command: torch.Tensor, check_sim: bool = True) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
    """``step`` from commands (N, 2) (v, w) as they are (the agents of ``aslam.agents``)."""
    prof = self.stage_times is not None
    t = self.tick(None, 0.0) if prof else 0.0
    self.step_sim(command, check_sim)
    if prof:
      t = self.tick("sim", t)
    return self.step_rest(t)

  def step_sim(self, command: torch.Tensor, check_sim: bool = True) -> None:
    """The first part of a step: the command and the sim's step (its own CUDA graph)."""
    self.command.copy_(command.to(self.device, torch.float32))
    self.sim.step(self.command, check=check_sim)

  def step_rest(self, t: float = 0.0) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
    """The rest of a step after the sim (SLAM, U, visited cells, reward, statistics, resets,
    observation): plain kernels only, what ``aslam.env.graph`` captures as one CUDA graph."""
    cfg, rc, sim = self.cfg, self.cfg.reward, self.sim
    prof = self.stage_times is not None
    poses, cov = self.slam.step(sim.ranges, sim.odom)
    if prof:
      t = self.tick("slam", t)
    u = self.uncertainty(cov).to(self.device, torch.float32)
    u_prev = torch.where(self.fresh, u, self.u)
    self.episode_length_buf += 1

    # exploration from the ground-truth position
    self.visited.update(sim.pose)
    v = self.visited
    dcells = cell_increment(v.is_new, v.entered, v.age, rc.revisit_horizon, rc.revisit_factor)

    # termination and reward
    d_min = sim.min_range
    contact = sim.collided > 0
    collided = (d_min < cfg.collision_range) | (sim.overflowed > 0)  # a world whose contacts a full buffer cut: a collision
    if cfg.terminate_on_contact:
      collided = collided | contact
    reward, terms = compute_reward(rc, dcells, u_prev, u, d_min, collided, cfg.use_uncertainty)
    timeout = (self.episode_length_buf >= self.max_episode_length) & ~collided
    done = collided | timeout

    # SLAM error and statistics (before any reset)
    self.true_pose.copy_(sim.pose)
    self.est_pose.copy_(poses)
    self.est_cov.copy_(cov)
    err = self.true_pose[:, :2] - self.est_pose[:, :2]
    err2 = err.square().sum(-1)
    self._ep_terms += torch.stack([terms[k] for k in REWARD_TERMS])
    self._ep_u += u
    self._ep_err2 += err2
    self._ep_contact |= contact
    self._accumulate(done, collided, timeout)
    yaw_err = wrap(self.true_pose[:, 2] - self.est_pose[:, 2]).abs()
    s = torch.stack([u.mean(), u.std(unbiased=False), u.min(), u.max(), err2.sqrt().mean(), yaw_err.mean()])
    log = {"U/mean": s[0], "U/std": s[1], "U/min": s[2], "U/max": s[3], "SLAM/pos_err": s[4], "SLAM/yaw_err": s[5]}

    self.u_prev.copy_(u_prev)
    self.u.copy_(u)
    self.fresh.zero_()
    self.terminated.copy_(collided)
    self.time_outs.copy_(timeout)
    self.last_reward_terms = terms
    if prof:
      t = self.tick("reward", t)
    if cfg.auto_reset:
      self._reset_masked(done)
    if self.planner is not None:
      if cfg.auto_reset:
        self.planner.reset(self, done)
      self.planner.act(self)
    self._obs = self._observe()
    if prof:
      self.tick("reset_obs", t)
    return self._obs, reward, done.long(), {"time_outs": timeout, "log": log}

  def tick(self, stage: str | None, t0: float) -> float:
    """Profiling: synchronizes the device, adds the time since ``t0`` to ``stage``; returns now."""
    if self.device.type == "cuda":
      torch.cuda.synchronize(self.device)
    now = time.perf_counter()
    if stage is not None and self.stage_times is not None:
      self.stage_times[stage] = self.stage_times.get(stage, 0.0) + now - t0
    return now

  # --- resets -------------------------------------------------------------------------------

  def _spawn_pool(self) -> torch.Tensor:
    if self.sim.layouts is not None:  # per-world layouts: each layout has its own pool (clearance applied there)
      return self.sim.layouts.spawn.reshape(-1, 3)
    poses = self.sim.spawn_poses_np
    if self.cfg.spawn_clearance > 0:
      segs = obstacle_segments(self.sim.mjm, self.sim.robot.body_id)
      clr = clearance(lidar_positions(poses, self.sim.lidar_geometry.mount), segs)
      keep = clr >= self.cfg.spawn_clearance
      if not keep.any():
        raise SpawnError(
          f"none of the sim's {len(poses)} spawn candidates has {self.cfg.spawn_clearance} m clearance around the lidar "
          f"(largest {clr.max():.3f} m); lower EnvConfig.spawn_clearance"
        )
      poses = poses[keep]
    return torch.as_tensor(poses, dtype=torch.float32, device=self.device)

  def sample_spawn(self, count: int) -> torch.Tensor:
    """``count`` spawn poses (x, y, yaw) drawn uniformly from ``spawn_poses`` on the device (no sync); with
    per-world layouts one per env (count must be N) from its next layout's pool."""
    if self.sim.layouts is not None:
      return self.sim.sample_spawn(count)
    idx = torch.randint(len(self.spawn_poses), (count,), generator=self._gen, device=self.device)
    return self.spawn_poses[idx]

  def reset(self, env_ids: torch.Tensor | None = None, poses: torch.Tensor | None = None) -> TensorDict:
    """Resets ``env_ids`` (all when None) to ``poses`` (k, 3) or to sampled spawn poses; returns the observation."""
    if env_ids is None:
      mask = self._all
    else:
      mask = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
      mask[torch.as_tensor(env_ids, device=self.device).long().reshape(-1)] = True
    full = None
    if poses is not None:
      full = self.sample_spawn(self.num_envs)
      full[mask] = torch.as_tensor(poses, dtype=torch.float32, device=self.device).reshape(-1, 3)
    self._reset_masked(mask, full)
    if self.planner is not None:
      self.planner.reset(self, None if env_ids is None else mask)
      self.planner.act(self)
    self._obs = self._observe()
    return self._obs

  def _reset_masked(self, mask: torch.Tensor, poses: torch.Tensor | None = None, reset_sim: bool = True) -> None:
    """Resets the envs where ``mask`` (N,) is true to ``poses`` (N, 3) (spawn samples when None; with
    per-world layouts, a new layout for each reset env and a spawn pose in it); ``reset_sim`` False
    leaves the sim as it stands (``poses`` are then its current ones)."""
    if poses is None and self.sim.layouts is not None:
      self.sim.layouts.draw(mask)
      poses = self.sim.layouts.sample_spawn()
    elif poses is None:
      poses = self.sample_spawn(self.num_envs)
    if reset_sim:
      self.sim.reset_masked(mask, poses)
    start = self.sim.pose  # the reset poses, yaw wrapped
    self.slam.reset_masked(mask, start)
    if self.cfg.uncertainty.mode != "fixed":
      self.uncertainty.reset(mask)
    self.visited.reset(mask, start)
    if self.est_visited is not None:
      self.est_visited.reset(mask)
    m = mask
    self.episode_length_buf.masked_fill_(m, 0)
    self.u.masked_fill_(m, self.cfg.u_at_reset)
    self.u_prev.masked_fill_(m, self.cfg.u_at_reset)
    self.fresh |= m
    self.est_pose.copy_(torch.where(m[:, None], start, self.est_pose))
    self._ep_terms.masked_fill_(m[None], 0.0)
    self._ep_u.masked_fill_(m, 0.0)
    self._ep_err2.masked_fill_(m, 0.0)
    self._ep_contact.masked_fill_(m, False)

  # --- observations and statistics ------------------------------------------------------------

  def _observe(self) -> TensorDict:
    """A fresh TensorDict (rsl-rl keeps a reference to it across the next step)."""
    sim = self.sim
    groups = {"policy": policy_observation(sim.ranges, sim.imu[:, 0], self.u if self.cfg.use_uncertainty else None)}
    if self.planner is not None:
      groups["policy"] = torch.cat([groups["policy"], self.planner.hint], dim=-1)
    if self.est_visited is not None:
      self.est_visited.mark(self.est_pose)
      slam = self.slam
      groups["map"] = map_crops(slam.logodds, slam.grid_origin, slam.resolution, self.est_pose, self.cfg.map_obs, self.est_visited.cells)
    if self.cfg.privileged_critic:
      est, true = self.est_pose, sim.pose
      c, s = torch.cos(est[:, 2]), torch.sin(est[:, 2])
      d = true[:, :2] - est[:, :2]
      # error expressed in the estimate's frame: R(-theta_est) (p_true - p_est)
      ex, ey = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
      eyaw = wrap(true[:, 2] - est[:, 2])
      progress = self.episode_length_buf.float() / float(self.max_episode_length)
      groups["privileged"] = torch.stack([ex, ey, eyaw, self.u, progress], dim=-1)
    return TensorDict(groups, batch_size=[self.num_envs], device=self.device)

  def _accumulate(self, done: torch.Tensor, collided: torch.Tensor, timeout: torch.Tensor) -> None:
    """Adds the episodes that end this step to the device accumulators (no sync)."""
    length = self.episode_length_buf.float()
    steps = length.clamp_min(1.0)
    terms = self._ep_terms
    vals = torch.stack(
      [
        terms.sum(0),
        *terms,
        length,
        (self.visited.count - 1).float(),
        self._ep_u / steps,
        (self._ep_err2 / steps).sqrt(),
        collided.float(),
        timeout.float(),
        self._ep_contact.float(),
        self.visited.overflow.float(),
      ]
    )
    d = done.to(vals.dtype)
    self._acc[0] += d.sum()
    self._acc[1:] += (vals * d).sum(-1).double()

  def consume_episode_stats(self) -> dict[str, float]:
    """Means over the episodes that ended since the last call (one host sync), keyed by
    ``EPISODE_KEYS`` plus 'episodes' (their count); resets the accumulators."""
    acc = self._acc.tolist()
    self._acc.zero_()
    count = acc[0]
    if count <= 0:
      return {"episodes": 0.0}
    out = {k: v / count for k, v in zip(EPISODE_KEYS, acc[1:])}
    out["episodes"] = count
    return out
