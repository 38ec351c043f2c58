"""Does the SLAM's covariance describe its error? ATE, NEES and corr(error, U) per scene and driver.

Protocol (docs/validation.md, "Covariance consistency"; pinned so numbers compare across changes):

- **Recording.** ``record(scene, driver)`` drives N robots of ``ActiveSlamEnv`` (the evaluation's
  environment: ``aslam.eval.run.eval_env_config``, SLAM grid covering the scene, no auto-reset, a run
  ends at its first physical contact) for T steps with one driver: ``wander`` (``aslam.agents.WanderAgent``),
  ``frontier`` (``aslam.agents.FrontierAgent``, on the SLAM's own map and pose), ``policy``
  (a checkpoint, default the shipped ``env1_uncertainty``, deterministic, in its own training
  configuration: its SLAM and U) or ``random`` (``RandomAgent``), stepped by ``aslam.agents.drive``. It stores the ground truth, the
  scans and odometry the SLAM saw, and which steps each run was still alive.
- **Replay.** ``replay(rec, slam_cfg)`` feeds the same scans and odometry to a fresh ``WarpSlam``
  with any configuration (open loop: the drive does not react to the replayed SLAM), so SLAM
  variants are compared on identical data.
- **Metrics** (``metrics``), over alive steps t >= 1 of every run, pooled:
  ATE = sqrt(mean |p_est - p_true|^2); NEES_t = e' Sigma^-1 e with e = Log(x_est^-1 x_true) (the
  body-frame tangent error of Sigma's convention), its mean and the share inside the two-sided
  95 % band of chi-square(3), [0.216, 9.348]; Pearson corr(|p_est - p_true|_t, U_{t+L}) pooled over
  runs at lag L = 0 and at the best L in 0..``max_lag`` (U lags the error), once with the fixed
  normalization (``UncertaintyConfig`` as given, mode 'fixed') and once with the paper's per-episode
  normalization (running minimum, decaying maximum of log det Sigma: mode 'episode'); and, the other
  reading of the paper's "corr(RMSE, U shifted)", the same for one time series: the RMSE over the
  runs at step t against their mean (episode-normalized) U, over the steps where every run lives.
- **Corridor** (``corridor``): a 30 m straight featureless corridor (``assets/mjcf/corridor.xml``,
  from ``assets/layouts/corridor.json``), robots start heading along it and drive straight at
  0.3 m/s; reported after 8 m of travel: the along-corridor error |x_est - x_true|, the covariance's
  along-corridor sd (world frame) and its cross-corridor sd.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from aslam.slam import SlamConfig
from aslam.uncertainty import UncertaintyConfig

__all__ = [
  "DRIVERS",
  "NEES_BAND",
  "Recording",
  "record",
  "replay",
  "metrics",
  "corridor",
  "masked_lagged_correlation",
  "episode_u",
  "tangent_error",
  "consistency_table",
  "default_u",
]

DRIVERS = ("wander", "frontier", "policy", "random")
NEES_BAND = (0.2158, 9.3484)
"""Two-sided 95 % interval of chi-square with 3 degrees of freedom."""
DEFAULT_POLICY = "env1_uncertainty"


@dataclass
class Recording:
  """One driven rollout: what a SLAM needs to be replayed, and the truth to score it."""

  scene: str
  driver: str
  truth: np.ndarray
  """(T + 1, N, 3) ground-truth poses (index 0: the start)."""
  est: np.ndarray
  """(T + 1, N, 3) the live SLAM's estimates (the one the driver saw)."""
  cov: np.ndarray
  """(T + 1, N, 3, 3) the live SLAM's newest-pose covariances."""
  ranges: np.ndarray
  """(T, N, B) float32 scans fed to the SLAM at steps 1..T."""
  odom: np.ndarray
  """(T, N, 3) float32 odometry increments."""
  alive: np.ndarray
  """(T + 1, N) bool: the run had not ended (first contact) before step t."""
  slam_cfg: SlamConfig
  """The live SLAM's configuration (grid covering the scene)."""
  angles: np.ndarray
  mount: tuple[float, float, float]
  min_range: float
  max_range: float

  def save(self, path: str | Path) -> None:
    from aslam.rl.config import to_dict

    np.savez_compressed(
      path,
      truth=self.truth,
      est=self.est,
      cov=self.cov,
      ranges=self.ranges,
      odom=self.odom,
      alive=self.alive,
      angles=self.angles,
      meta=np.array(
        [repr({"scene": self.scene, "driver": self.driver, "mount": list(self.mount), "min_range": self.min_range, "max_range": self.max_range})]
      ),
      slam_cfg=np.array([repr(to_dict(self.slam_cfg))]),
    )

  @classmethod
  def load(cls, path: str | Path) -> Recording:
    """Reads ``save`` output (plain arrays and literal dicts: no pickle, no code)."""
    import ast

    from aslam.rl.config import from_dict

    with np.load(path, allow_pickle=False) as z:
      meta = ast.literal_eval(str(z["meta"][0]))
      cfg = from_dict(SlamConfig, ast.literal_eval(str(z["slam_cfg"][0])))
      return cls(
        meta["scene"],
        meta["driver"],
        z["truth"],
        z["est"],
        z["cov"],
        z["ranges"],
        z["odom"],
        z["alive"],
        cfg,
        z["angles"],
        tuple(meta["mount"]),
        float(meta["min_range"]),
        float(meta["max_range"]),
      )


def _agent(driver: str, device: str, seed: int, policy: str):
  from aslam.agents import make_agent

  if driver not in DRIVERS:
    raise ValueError(f"unknown driver {driver!r}: use one of {', '.join(DRIVERS)}")
  return make_agent(policy if driver == "policy" else driver, device=device, seed=seed)


def record(
  scene: str,
  driver: str,
  n: int = 8,
  steps: int = 600,
  seed: int = 0,
  device: str | None = None,
  slam_cfg: SlamConfig | None = None,
  policy: str = DEFAULT_POLICY,
  starts: np.ndarray | None = None,
  log=None,
) -> Recording:
  """Drives ``n`` robots of ``scene`` for ``steps`` steps with ``driver`` and records everything.

  ``slam_cfg``: the live SLAM (default: the driver's own: the checkpoint's for a policy, else
  ``SlamConfig()``), its grid replaced by one covering the scene. ``starts`` (n, 3) fixes the spawn
  poses. The loop is ``aslam.agents.drive`` (a run that collided stands still, ``alive`` False).
  """
  from aslam.agents import drive
  from aslam.env.env import ActiveSlamEnv
  from aslam.eval.raster import scene_raster
  from aslam.eval.run import EvalOptions, eval_env_config, spawn_starts
  from aslam.warp_util import default_device

  device = device or default_device()
  agent = _agent(driver, device, seed, policy)
  base = agent.base_env_config()
  if slam_cfg is not None:
    base = dataclasses.replace(base, warp_slam=slam_cfg)
  opts = EvalOptions(runs=n, steps=steps, seed=seed, device=device)
  raster = scene_raster(scene, opts.raster)
  cfg = eval_env_config(base, scene, raster, opts, device)
  env = ActiveSlamEnv(cfg)
  sim, dev = env.sim, env.device
  if starts is None:
    starts = spawn_starts(env, n, seed)
  env.reset(poses=torch.as_tensor(starts, dtype=torch.float32, device=dev))
  nb = sim.ranges.shape[1]
  truth = torch.zeros(steps + 1, n, 3, device=dev)
  est = torch.zeros(steps + 1, n, 3, device=dev)
  cov = torch.zeros(steps + 1, n, 3, 3, device=dev)
  ranges = torch.zeros(steps, n, nb, device=dev)
  odom = torch.zeros(steps, n, 3, device=dev)
  alive = torch.zeros(steps + 1, n, dtype=torch.bool, device=dev)
  truth[0], est[0], alive[0] = sim.pose, env.est_pose, True  # cov[0] stays 0: the metrics start at t = 1

  def on_step(t: int, active: torch.Tensor) -> None:
    truth[t], est[t], cov[t] = env.true_pose, env.est_pose, env.est_cov
    ranges[t - 1], odom[t - 1] = sim.ranges, sim.odom
    alive[t] = active
    if log is not None and t % 200 == 0:
      log(f"  record {Path(str(scene)).stem}/{driver}: step {t}/{steps}, {int((active & ~env.terminated).sum())}/{n} running")

  drive(env, agent, steps, on_step, check_every=0)
  c = lambda x: x.cpu().numpy()
  geo = sim.lidar_geometry
  return Recording(
    str(scene),
    driver,
    c(truth).astype(np.float64),
    c(est).astype(np.float64),
    c(cov).astype(np.float64),
    c(ranges),
    c(odom),
    c(alive),
    cfg.warp_slam,
    np.asarray(geo.beam_angles, dtype=np.float32),
    geo.mount,
    geo.min_range,
    geo.max_range,
  )


def replay(rec: Recording, slam_cfg: SlamConfig | None = None, device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
  """The estimates (T + 1, N, 3) and covariances (T + 1, N, 3, 3) of a fresh ``WarpSlam`` fed the
  recording's scans and odometry. ``slam_cfg`` default: the recording's; its grid is always the
  recording's (it covers the scene)."""
  from aslam.slam import WarpSlam

  cfg = rec.slam_cfg if slam_cfg is None else dataclasses.replace(slam_cfg, grid_size=rec.slam_cfg.grid_size, grid_origin=rec.slam_cfg.grid_origin)
  steps, n = rec.ranges.shape[:2]
  slam = WarpSlam(cfg, n, rec.angles, rec.mount, rec.min_range, rec.max_range, device=device)
  slam.reset(torch.arange(n, device=slam.torch_device), torch.as_tensor(rec.truth[0], dtype=torch.float32, device=slam.torch_device))
  est = np.zeros((steps + 1, n, 3))
  cov = np.zeros((steps + 1, n, 3, 3))
  est[0], cov[0] = slam.pose.cpu().numpy(), slam.cov.cpu().numpy()
  for t in range(steps):
    p, c = slam.step(torch.as_tensor(rec.ranges[t], device=slam.torch_device), torch.as_tensor(rec.odom[t], device=slam.torch_device))
    est[t + 1], cov[t + 1] = p.cpu().numpy(), c.cpu().numpy()
  return est, cov


def tangent_error(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
  """e = Log(est^-1 truth) for (..., 3) poses: the body-frame tangent error of Sigma's convention."""
  dx, dy = truth[..., 0] - est[..., 0], truth[..., 1] - est[..., 1]
  c, s = np.cos(est[..., 2]), np.sin(est[..., 2])
  tx, ty = c * dx + s * dy, -s * dx + c * dy
  th = np.arctan2(np.sin(truth[..., 2] - est[..., 2]), np.cos(truth[..., 2] - est[..., 2]))
  # SE(2) Log: translation V(th)^-1 t
  small = np.abs(th) < 1e-9
  ths = np.where(small, 1.0, th)
  a = np.where(small, 1.0, np.sin(ths) / ths)
  b = np.where(small, 0.0, (1.0 - np.cos(ths)) / ths)
  det = a * a + b * b
  vx = (a * tx + b * ty) / det
  vy = (-b * tx + a * ty) / det
  return np.stack([vx, vy, th], axis=-1)


def nees(est: np.ndarray, truth: np.ndarray, cov: np.ndarray) -> np.ndarray:
  """e' Sigma^-1 e per pose (NaN where Sigma is not positive definite)."""
  e = tangent_error(est, truth)
  out = np.full(e.shape[:-1], np.nan)
  c = 0.5 * (cov + np.swapaxes(cov, -1, -2))
  ok = np.all(np.isfinite(c), axis=(-1, -2))
  ok[ok] = np.linalg.eigvalsh(c[ok])[..., 0] > 0
  out[ok] = np.einsum("...i,...i->...", e[ok], np.linalg.solve(c[ok], e[ok][..., None])[..., 0])
  return out


def episode_u(cov: np.ndarray, decay: float = 0.01) -> np.ndarray:
  """The paper's per-episode normalization of log det Sigma over (T + 1, N, 3, 3), episodes from index 0."""
  from aslam.uncertainty import EpisodeNormalizer

  n = cov.shape[1]
  norm = EpisodeNormalizer(n, "cpu", decay)
  norm.reset(torch.arange(n))
  return np.stack([norm(torch.as_tensor(c, dtype=torch.float64)).numpy() for c in cov])


def masked_lagged_correlation(err: np.ndarray, u: np.ndarray, alive: np.ndarray, max_lag: int = 50) -> tuple[float, int, float]:
  """Pearson corr(err[t], u[t + L]) over (T, N) arrays, pooled over runs, pairs where alive[t + L]
  (``aslam.metrics.lag_correlation``). Returns (r at lag 0, best lag, r at the best lag)."""
  from aslam.metrics import lag_correlation, lagged_correlation

  lag, r = lagged_correlation(err, u, max_lag, alive)
  return lag_correlation(err, u, 0, alive), lag, r


def metrics(truth: np.ndarray, est: np.ndarray, cov: np.ndarray, alive: np.ndarray, ucfg: UncertaintyConfig | None = None, max_lag: int = 50) -> dict:
  """The protocol's numbers for one SLAM trace (module docstring); steps t >= 1 while alive."""
  from aslam.metrics import rmse
  from aslam.uncertainty import u_fixed

  ucfg = ucfg or UncertaintyConfig()
  tr, es, cv, al = truth[1:], est[1:], cov[1:], alive[1:]
  err = np.linalg.norm(es[..., :2] - tr[..., :2], axis=-1)
  q = nees(es, tr, cv)
  qa = q[al & np.isfinite(q)]
  u_fix = u_fixed(torch.as_tensor(cv), ucfg.d_min, ucfg.d_max).numpy()
  u_ep = episode_u(cov, ucfg.decay)[1:]
  r0f, lagf, rf = masked_lagged_correlation(err, u_fix, al, max_lag)
  r0e, lage, re = masked_lagged_correlation(err, u_ep, al, max_lag)
  # the other reading of the paper's "corr(RMSE, U shifted)": one time series, the RMSE over the
  # runs alive at step t against their mean U (episode normalization), steps where all runs live
  full = al.all(1)
  if full.sum() > max_lag + 3:
    cnt = np.maximum(al.sum(1), 1)
    rmse_t = np.sqrt(np.where(al, err**2, 0.0).sum(1) / cnt)[full][:, None]
    u_t = (np.where(al, u_ep, 0.0).sum(1) / cnt)[full][:, None]
    r0s, lags, rs = masked_lagged_correlation(rmse_t, u_t, np.ones_like(rmse_t, dtype=bool), max_lag)
  else:
    r0s, lags, rs = float("nan"), 0, float("nan")
  lo, hi = NEES_BAND
  return {
    "runs": int(al.shape[1]),
    "steps_scored": int(al.sum()),
    "ate_m": rmse(err[al]),
    "nees_mean": float(qa.mean()) if len(qa) else float("nan"),
    "nees_median": float(np.median(qa)) if len(qa) else float("nan"),
    "nees_in_band": float(np.mean((qa >= lo) & (qa <= hi))) if len(qa) else float("nan"),
    "nees_undefined": int((al & ~np.isfinite(q)).sum()),
    "corr_fixed_lag0": r0f,
    "corr_fixed_best": rf,
    "lag_fixed_best": lagf,
    "corr_episode_lag0": r0e,
    "corr_episode_best": re,
    "lag_episode_best": lage,
    "corr_series_lag0": r0s,
    "corr_series_best": rs,
    "lag_series_best": lags,
    "mean_u_fixed": float(u_fix[al].mean()) if al.any() else float("nan"),
  }


def corridor_scene() -> Path:
  from aslam.scenes.registry import assets_dir

  return assets_dir() / "mjcf" / "corridor.xml"


def corridor(
  slam_cfgs: dict[str, SlamConfig], n: int = 4, travel: float = 8.0, speed: float = 0.3, seed: int = 0, device: str = "cpu"
) -> dict[str, dict]:
  """The corridor case (module docstring) for each SLAM variant on one recording: robots start at
  x = -12 m heading along +x (spread over y by +-0.2 m, heading +-0.05 rad) and drive straight
  (a small heading correction towards the corridor's axis, from the true pose: the SLAM is scored,
  not the driver)."""
  from aslam.sim import BatchSim, SimConfig
  from aslam.slam import WarpSlam

  sim = BatchSim(SimConfig(scene=str(corridor_scene()), num_envs=n, device=device, seed=seed))
  rng = np.random.default_rng(seed)
  starts = np.stack([np.full(n, -12.0), rng.uniform(-0.2, 0.2, n), rng.uniform(-0.05, 0.05, n)], axis=1)
  sim.reset(torch.arange(n), torch.as_tensor(starts, dtype=torch.float32))
  grid = {"grid_size": (40, 340), "grid_origin": (-17.0, -2.0)}
  slams = {k: WarpSlam.from_sim(dataclasses.replace(c, **grid), sim) for k, c in slam_cfgs.items()}
  for s in slams.values():
    s.reset(torch.arange(n), sim.pose.clone())
  steps = int(math.ceil(travel / (speed * 0.1)))
  start = sim.pose.clone()
  for _ in range(steps):
    p = sim.pose
    w = (-1.5 * p[:, 1] - 2.0 * p[:, 2]).clamp(-0.3, 0.3)
    sim.step(torch.full((n,), speed), w)
    for s in slams.values():
      s.step(sim.ranges, sim.odom)
  truth = sim.pose.double().numpy()
  out = {}
  for k, s in slams.items():
    est = s.pose.double().numpy()
    cov = s.cov.double().numpy()
    c, si = np.cos(est[:, 2]), np.sin(est[:, 2])
    rot = np.stack([np.stack([c, -si], -1), np.stack([si, c], -1)], -2)
    world = rot @ cov[:, :2, :2] @ np.swapaxes(rot, -1, -2)
    out[k] = {
      "travel_m": float(np.mean(truth[:, 0] - start[:, 0].double().numpy())),
      "along_err_m": float(np.mean(np.abs(est[:, 0] - truth[:, 0]))),
      "along_err_max_m": float(np.max(np.abs(est[:, 0] - truth[:, 0]))),
      "cross_err_m": float(np.mean(np.abs(est[:, 1] - truth[:, 1]))),
      "along_sd_m": float(np.mean(np.sqrt(world[:, 0, 0]))),
      "cross_sd_m": float(np.mean(np.sqrt(world[:, 1, 1]))),
    }
  return out


def consistency_table(
  scenes=("env1", "env2", "env3", "warehouse"),
  drivers=DRIVERS,
  variants: dict[str, SlamConfig] | None = None,
  n: int = 8,
  steps: int = 600,
  seed: int = 0,
  device: str | None = None,
  policy: str = DEFAULT_POLICY,
  ucfg: UncertaintyConfig | None = None,
  with_corridor: bool = True,
  log=print,
) -> dict:
  """Every (scene, driver) recording scored for every SLAM variant (replayed), plus the corridor.

  The recording is driven with the first variant as the live SLAM (policies: their own SLAM). The
  fixed U is ``ucfg``, default per variant ``default_u``.
  Returns {"rows": [...], "corridor": {...}}, and prints a markdown table.
  """
  from aslam.warp_util import default_device

  device = device or default_device()
  variants = variants or {"default": SlamConfig()}
  names = list(variants)
  rows = []
  for scene in scenes:
    for driver in drivers:
      live = None if driver == "policy" else variants[names[0]]
      rec = record(scene, driver, n=n, steps=steps, seed=seed, device=device, slam_cfg=live, policy=policy, log=log)
      for name in names:
        if driver != "policy" and name == names[0]:
          est, cov = rec.est, rec.cov
        else:
          est, cov = replay(rec, variants[name], device=device)
        m = metrics(rec.truth, est, cov, rec.alive, ucfg or default_u(variants[name]))
        rows.append({"scene": str(scene), "driver": driver, "variant": name, **m})
        log(_row_line(rows[-1]))
  out = {"rows": rows}
  if with_corridor:
    out["corridor"] = corridor(variants, device=device)
  log(format_table(out))
  return out


def default_u(cfg: SlamConfig) -> UncertaintyConfig:
  """The fixed U normalization calibrated for a SLAM configuration: ``GRADIENT_CALIBRATION`` for the
  gradient match covariance, else ``UncertaintyConfig()`` (calibrated on the release's covariance)."""
  from aslam.uncertainty import GRADIENT_CALIBRATION

  return GRADIENT_CALIBRATION if cfg.match_covariance == "gradient" else UncertaintyConfig()


def _row_line(r: dict) -> str:
  return (
    f"  {Path(r['scene']).stem}/{r['driver']}/{r['variant']}: ATE {r['ate_m']:.4f} m, NEES mean {r['nees_mean']:.3g} "
    f"(in band {100 * r['nees_in_band']:.0f} %), corr fixed {r['corr_fixed_lag0']:.2f} / {r['corr_fixed_best']:.2f}@{r['lag_fixed_best']}, "
    f"episode {r['corr_episode_lag0']:.2f} / {r['corr_episode_best']:.2f}@{r['lag_episode_best']}"
  )


def format_table(result: dict) -> str:
  """Markdown tables of ``consistency_table`` output."""
  lines = [
    "| scene | driver | variant | runs | ATE (m) | NEES mean | NEES median | in 95 % band | corr fixed lag 0 | best (lag) | corr episode lag 0 | best (lag) | series lag 0 | best (lag) | mean U |",
    "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
  ]
  for r in result["rows"]:
    lines.append(
      f"| {Path(r['scene']).stem} | {r['driver']} | {r['variant']} | {r['runs']} | {r['ate_m']:.4f} | {r['nees_mean']:.3g} | {r['nees_median']:.3g} | "
      f"{100 * r['nees_in_band']:.0f} % | {r['corr_fixed_lag0']:.2f} | {r['corr_fixed_best']:.2f} ({r['lag_fixed_best']}) | "
      f"{r['corr_episode_lag0']:.2f} | {r['corr_episode_best']:.2f} ({r['lag_episode_best']}) | "
      f"{r['corr_series_lag0']:.2f} | {r['corr_series_best']:.2f} ({r['lag_series_best']}) | {r['mean_u_fixed']:.2f} |"
    )
  if result.get("corridor"):
    lines += [
      "",
      "| corridor variant | travel (m) | along error (m, mean / max) | along sd (m) | cross error (m) | cross sd (m) |",
      "|---|---:|---:|---:|---:|---:|",
    ]
    for k, c in result["corridor"].items():
      lines.append(
        f"| {k} | {c['travel_m']:.2f} | {c['along_err_m']:.3f} / {c['along_err_max_m']:.3f} | {c['along_sd_m']:.3f} | {c['cross_err_m']:.3f} | {c['cross_sd_m']:.3f} |"
      )
  return "\n".join(lines)
