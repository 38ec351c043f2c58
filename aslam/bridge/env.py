"""``BridgeEnv``: the Active-SLAM env whose U is the bridged signal.

    U_old  = U(Sigma_old)   the SLAM the policy was trained on (the env's own backend, normally
                            the Warp fixed-lag SLAM), stepped as before
    U_new  = U(Sigma_new)   an external SLAM (any SlamBackend: GtsamSlam, the toy) fed the same
                            scans and odometry every step, asynchronously (``AsyncExternalSlam``)
    U      = alpha_t U_new + (1 - alpha_t) U_old      (U_old where U_new is not valid)

U is what the policy observes and what the reward uses (U_t and U_{t-1} of the reward are both
bridged values). ``U`` is one function: both sources go through an ``UncertaintySignal`` built
from the env's single ``UncertaintyConfig`` (``aslam.bridge.schedule.BridgedSignal``).

Wiring (no change to ``ActiveSlamEnv``): the env's SLAM backend is a ``BridgeSlam`` that steps
the U_old backend and feeds the external one, and the env's ``uncertainty`` attribute is
replaced by the ``BridgedSignal``; ``step`` advances the schedule and adds the bridge's
per-step logs (``Bridge/*``) to ``extras['log']``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch

from aslam.bridge.config import BridgeConfig
from aslam.bridge.external import AsyncExternalSlam, PoseFeed, ShardFactory
from aslam.bridge.schedule import BridgedSignal, BridgeSchedule
from aslam.env import ActiveSlamEnv, EnvConfig
from aslam.env.env import make_slam_backend
from aslam.gtsam_backend.config import GtsamSlamConfig
from aslam.sim import BatchSim
from aslam.slam.protocol import SlamBackend
from aslam.slam.toy import GroundTruthNoiseSlam, ToySlamConfig, growing_cov
from aslam.uncertainty import UncertaintySignal

__all__ = ["BridgeSlam", "BridgeEnv", "gtsam_external", "toy_external", "ExternalMaker"]

ExternalMaker = Callable[[BatchSim], ShardFactory]
"""Given the sim (beam angles, lidar mount, ranges), returns the shard factory of the external SLAM."""


def gtsam_external(cfg: GtsamSlamConfig | None = None) -> ExternalMaker:
  """GtsamSlam shards (one worker process each) with the sim's lidar geometry and range limits."""
  from aslam.gtsam_backend import GtsamSlam

  base = cfg or GtsamSlamConfig()

  def make(sim: BatchSim) -> ShardFactory:
    geo = sim.lidar_geometry
    g = dataclasses.replace(base, num_workers=1, min_range=geo.min_range, max_range=geo.max_range)
    angles = np.asarray(geo.beam_angles, dtype=np.float64)

    def factory(ids: np.ndarray, feed: PoseFeed) -> SlamBackend:
      return GtsamSlam(len(ids), beam_angles=angles, mount=geo.mount[:2], cfg=g)

    return factory

  return make


def toy_external(cfg: ToySlamConfig | None = None) -> ExternalMaker:
  """GroundTruthNoiseSlam shards reading the true poses through their PoseFeed (CPU)."""
  t = cfg or ToySlamConfig()
  cov = growing_cov(t.sd, t.growth) if t.growth else torch.diag(torch.tensor(t.sd, dtype=torch.float32) ** 2)

  def make(sim: BatchSim) -> ShardFactory:
    def factory(ids: np.ndarray, feed: PoseFeed) -> SlamBackend:
      return GroundTruthNoiseSlam(feed, cov, seed=t.seed + 1009 * int(ids[0]))

    return factory

  return make


class BridgeSlam:
  """The env's ``SlamBackend``: steps ``inner`` (the U_old SLAM) and feeds ``external`` the same scans
  and odometry. Returns ``inner``'s poses and covariances; attributes not defined here are
  ``inner``'s (e.g. the Warp SLAM's map for plotting)."""

  def __init__(self, inner: SlamBackend, external: AsyncExternalSlam, pose_source: Callable[[], torch.Tensor]):
    self.inner = inner
    self.external = external
    self.pose_source = pose_source
    self.num_envs = int(inner.num_envs)
    if external.num_envs != self.num_envs:
      raise ValueError(f"external SLAM has {external.num_envs} envs, the U_old SLAM {self.num_envs}")

  def reset(self, env_ids: torch.Tensor, poses: torch.Tensor) -> None:
    self.inner.reset(env_ids, poses)
    self.external.reset(env_ids, poses)

  def reset_masked(self, mask: torch.Tensor, poses: torch.Tensor) -> None:
    self.inner.reset_masked(mask, poses)
    self.external.reset_masked(mask, poses)

  def step(self, scans: torch.Tensor, odometry: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    # queue the external step first, so that it runs while the U_old SLAM steps
    self.external.submit(scans, odometry, self.pose_source())
    out = self.inner.step(scans, odometry)
    self.external.collect()
    return out

  def __getattr__(self, name: str):
    if name in ("inner", "external", "pose_source", "num_envs"):
      raise AttributeError(name)
    return getattr(self.inner, name)


class BridgeEnv(ActiveSlamEnv):
  """``ActiveSlamEnv`` with the bridged U (module docstring).

  Args:
    cfg: env configuration; must be the 'uncertainty' variant. ``cfg.slam`` names the U_old backend.
    bridge: schedule, lag, timeout and shards.
    external: the external SLAM (``gtsam_external(...)``, ``toy_external(...)`` or any ``ExternalMaker``).
    sim: an existing BatchSim (None builds one from ``cfg.sim``).
    t0: the schedule's t at the start (a continued fine-tune).
  """

  def __init__(self, cfg: EnvConfig, bridge: BridgeConfig, external: ExternalMaker, sim: BatchSim | None = None, t0: int = 0):
    if not cfg.use_uncertainty:
      raise ValueError("the training bridge needs the 'uncertainty' variant (U in the observation and the reward), got 'exploratory'")
    sim = sim if sim is not None else BatchSim(cfg.sim)
    n = sim.num_envs
    self.external = AsyncExternalSlam(n, external(sim), bridge, sim.torch_device)
    try:
      inner = make_slam_backend(cfg, sim)
      super().__init__(cfg, sim=sim, slam=BridgeSlam(inner, self.external, lambda: sim.pose))
    except BaseException:
      self.external.close()
      raise
    self.bridge_cfg = bridge
    self.schedule = BridgeSchedule(bridge.t_bridge, n, bridge.count, bridge.abrupt, t0)
    new = UncertaintySignal(cfg.uncertainty, n, self.device)
    self.uncertainty = BridgedSignal(self.uncertainty, new, self.schedule, self.external.latest, n, self.device)

  def step(self, actions: torch.Tensor):
    obs, rew, done, extras = super().step(actions)
    self.schedule.advance()
    extras["log"].update(self._bridge_log())
    return obs, rew, done, extras

  def _bridge_log(self) -> dict[str, torch.Tensor | float]:
    sig = self.uncertainty
    v = sig.valid.float()
    cnt = v.sum().clamp_min(1.0)
    s = torch.stack([sig.u_old.mean(), (sig.u_new * v).sum() / cnt, ((sig.u_new - sig.u_old).abs() * v).sum() / cnt, v.mean(), self.u.mean()])
    out: dict[str, torch.Tensor | float] = {
      "Bridge/alpha": sig.alpha,
      "Bridge/U_old": s[0],
      "Bridge/U_new": s[1],
      "Bridge/U_gap": s[2],
      "Bridge/valid_frac": s[3],
      "Bridge/U_bridge": s[4],
    }
    st = self.external.stats()
    out["Bridge/wait_ms"] = st["wait_ms"]
    out["Bridge/job_ms"] = st["job_ms"]
    return out

  def bridge_totals(self) -> dict[str, float]:
    """Exact counters at this moment (for the end-of-iteration log): faults by kind, restarts,
    shards down, mean wait and job time per step so far, the schedule's t and alpha."""
    ext = self.external
    st = ext.stats()
    return {
      "Bridge/t": float(self.schedule.t),
      "Bridge/faults_total": st["faults"],
      **{f"Bridge/faults_{k}_total": st[f"faults_{k}"] for k in ("died", "timeout", "error")},
      "Bridge/restarts_total": st["restarts"],
      "Bridge/shards_down": st["shards_down"],
      "Bridge/mean_wait_ms_so_far": 1e3 * ext.wait_s_total / max(ext.steps, 1),
      "Bridge/mean_job_ms_so_far": 1e3 * ext.job_s_total / max(ext.jobs_collected, 1),
    }

  def close(self) -> None:
    """Stops the external SLAM's shards (worker processes and threads)."""
    self.external.close()
