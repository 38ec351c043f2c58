"""One recorded BatchSim rollout fed to several SLAM backends at once (same scans, same odometry).

``run_rollout`` drives an ``ActiveSlamEnv`` of N worlds with ``aslam.agents.WanderAgent`` on the
CPU (``aslam.agents.drive``); the env's SLAM is a ``aslam.slam.fanout.FanOut`` that hands the same
``sim.ranges`` and ``sim.odom`` to every backend: ``WarpSlam`` instances (one per ``SlamConfig``) and optionally ``GtsamSlam`` (a
``GtsamSlamConfig``). It records the ground truth, the odometry, dead reckoning, collisions,
each backend's newest pose and covariance (float64 for Warp: ``window_poses``,
``newest_covariance``), the wall time of each ``step`` call, and, for Warp backends, the
exported windows at chosen steps (``export_window``: the input of the gtsam rebuild and of the
fixed-lag replay).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from aslam.slam import SlamConfig
from aslam.slam import reference as R

__all__ = ["Trace", "Rollout", "run_rollout"]


@dataclass
class Trace:
  """One backend's outputs over a rollout (index 0: right after the reset)."""

  name: str
  poses: np.ndarray
  """(T + 1, N, 3) newest-pose estimates."""
  covs: np.ndarray
  """(T + 1, N, 3, 3) newest-pose covariances (body-frame tangent, right perturbation)."""
  step_ms: np.ndarray
  """(T,) wall milliseconds of each ``step`` call (all N envs)."""
  windows: dict[int, list[dict]] = field(default_factory=dict)
  """step -> per-env ``export_window`` dicts (Warp backends, recorded steps only; step 0 is the reset)."""
  info: dict[str, np.ndarray] = field(default_factory=dict)
  """GtsamSlam only: ``last_info`` fields per step, each (T, N) (keyframe, loop_closures_now, ...)."""


@dataclass
class Rollout:
  scene: str
  seed: int
  num_envs: int
  steps: int
  truth: np.ndarray
  """(T + 1, N, 3) ground-truth poses."""
  odom: np.ndarray
  """(T, N, 3) the noisy odometry increments every backend saw."""
  dead_reckoning: np.ndarray
  """(T + 1, N, 3) the odometry composed from the start pose."""
  collided: np.ndarray
  """(T, N) bool, the robot touched an obstacle during the step."""
  odom_noise: tuple[float, float, float, float]
  traces: dict[str, Trace]


def run_rollout(
  backends: dict[str, object],
  steps: int = 600,
  num_envs: int = 4,
  seed: int = 0,
  scene: str = "env1",
  record_every: dict[str, int] | None = None,
  odom_noise: tuple[float, float, float, float] | None = None,
  progress: bool = False,
) -> Rollout:
  """Runs the rollout (CPU) and returns every backend's trace.

  Args:
    backends: name -> ``SlamConfig`` (a ``WarpSlam``) or ``GtsamSlamConfig`` (a ``GtsamSlam``).
    steps: control steps T.
    num_envs: parallel envs N (on the CPU each costs tens of ms per step: keep N small).
    seed: BatchSim seed (spawn poses, lidar and odometry noise).
    scene: BatchSim scene.
    record_every: name -> k: export every env's window at steps 0, k, 2k, ... (1: every step).
    odom_noise: BatchSim odometry noise (default: ``SimConfig``'s).
    progress: print a line every 100 steps.
  """
  from aslam.agents import WanderAgent, drive
  from aslam.env import ActiveSlamEnv, EnvConfig
  from aslam.gtsam_backend.config import GtsamSlamConfig
  from aslam.sim import BatchSim, SimConfig
  from aslam.slam import WarpSlam
  from aslam.slam.fanout import FanOut

  record_every = record_every or {}
  kw = {} if odom_noise is None else {"odom_noise": tuple(odom_noise)}
  sim_cfg = SimConfig(scene=scene, num_envs=num_envs, device="cpu", seed=seed, spawn_margin=0.3, **kw)
  sim = BatchSim(sim_cfg)
  start = sim.pose.clone()  # the sim's own spawn draw
  n = num_envs
  objs: dict[str, object] = {}
  for name, cfg in backends.items():
    if isinstance(cfg, SlamConfig):
      objs[name] = WarpSlam.from_sim(cfg, sim)
    elif isinstance(cfg, GtsamSlamConfig):
      from aslam.gtsam_backend import GtsamSlam

      objs[name] = GtsamSlam.from_sim(cfg, sim)
    else:
      raise TypeError(f"backend {name!r}: expected SlamConfig or GtsamSlamConfig, got {type(cfg).__name__}")
  fan = FanOut(objs)
  truth = np.zeros((steps + 1, n, 3))
  odom = np.zeros((steps, n, 3))
  dead = np.zeros((steps + 1, n, 3))
  collided = np.zeros((steps, n), dtype=bool)
  truth[0] = dead[0] = start.double().numpy()
  traces = {name: Trace(name, np.zeros((steps + 1, n, 3)), np.zeros((steps + 1, n, 3, 3)), np.zeros(steps)) for name in objs}

  def read(name: str, k: int, out: tuple[torch.Tensor, torch.Tensor] | None) -> None:
    obj, tr = objs[name], traces[name]
    if isinstance(backends[name], SlamConfig):
      for e in range(n):
        tr.poses[k, e] = obj.window_poses(e)[-1]
        tr.covs[k, e] = obj.newest_covariance(e)
      every = record_every.get(name, 0)
      if every and k % every == 0:
        tr.windows[k] = [obj.export_window(e) for e in range(n)]
    elif out is None:  # GtsamSlam right after the reset: the start pose and its prior
      ps = backends[name].prior_sigma
      tr.poses[k] = truth[0]
      tr.covs[k] = np.diag([ps[0] ** 2, ps[0] ** 2, ps[1] ** 2])
    else:
      tr.poses[k] = out[0].double().numpy()
      tr.covs[k] = out[1].double().numpy()
      for f, v in obj.last_info.items():
        tr.info.setdefault(f, np.zeros((steps, n)))[k - 1] = v

  t0 = time.perf_counter()

  def record(t: int, active: torch.Tensor) -> None:
    k = t - 1
    truth[t] = sim.pose.double().numpy()
    odom[k] = sim.odom.double().numpy()
    collided[k] = sim.collided.numpy() != 0
    for e in range(n):
      dead[t, e] = R.compose(dead[k, e], odom[k, e])
    for name in objs:
      traces[name].step_ms[k] = fan.step_ms[name]
      read(name, t, fan.last[name])
    if progress and t % 100 == 0:
      print(f"  rollout step {t}/{steps} ({time.perf_counter() - t0:.0f} s)", flush=True)

  try:
    # no auto-reset, no spawn filtering: the robots wander from the sim's draw for all steps
    env_cfg = EnvConfig(sim=sim_cfg, slam="toy", auto_reset=False, spawn_clearance=0.0, episode_length=steps + 1)
    env = ActiveSlamEnv(env_cfg, sim=sim, slam=fan, start_from_sim=True)
    for name in objs:
      read(name, 0, None)
    drive(env, WanderAgent(), steps, record, freeze_finished=False)
  finally:
    fan.close()
  return Rollout(scene, seed, n, steps, truth, odom, dead, collided, tuple(sim.cfg.odom_noise), traces)
