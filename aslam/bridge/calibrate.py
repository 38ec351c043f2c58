"""Scale of U_new: which GtsamSlam noise model and which U normalization give a usable U_new.

    python -m aslam.bridge.calibrate --num-envs 4 --steps 400 [--checkpoint runs/<run>]

One BatchSim rollout in env1 with the Warp SLAM (U_old) and, fed the same scans and odometry in
the same step (in-process, no workers), several GtsamSlam variants. For each source and for both
normalizations of ``aslam.uncertainty`` (fixed d_min 0.005 / d_max 0.3, and the paper's per-episode
one) it prints quantiles of U, the share of steps saturated at 0 or 1, the mean |U_t - U_{t-1}|
(roughness: the keyframe sawtooth shows here), the Pearson correlation with U_old, and
GtsamSlam's wall time per env-step. Actions: the checkpoint's policy (deterministic) if given,
else a smoothed random walk (v about 0.2 m/s). Results go to docs/bridge.md.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import torch

from aslam.env import ActiveSlamEnv, EnvConfig
from aslam.gtsam_backend.config import PAPER_ODOM_SIGMA, GtsamSlamConfig
from aslam.sim import SimConfig
from aslam.uncertainty import UncertaintyConfig, UncertaintySignal, d_optimality

__all__ = ["calibrate", "CalibrateConfig", "VARIANTS"]

VARIANTS: dict[str, dict] = {
  "gtsam default": {},
  "gtsam paper-odom": {"odom_sigma": PAPER_ODOM_SIGMA},
  "gtsam paper-odom, kf every step": {"odom_sigma": PAPER_ODOM_SIGMA, "keyframe_max_steps": 1},
  "gtsam default, kf every step": {"keyframe_max_steps": 1},
}
"""GtsamSlamConfig overrides compared (kf = keyframe)."""


@dataclass(frozen=True)
class CalibrateConfig:
  num_envs: int = 4
  """Parallel robots."""
  steps: int = 400
  """Control steps of the rollout."""
  seed: int = 0
  """Sim and action seed."""
  episode_length: int = 400
  """Episode time-out (steps)."""
  checkpoint: str | None = None
  """Drive with this policy (deterministic) instead of the random walk."""


class _Tap:
  """The env's SLAM: the Warp SLAM plus in-process GtsamSlams fed the same data; records covariances."""

  def __init__(self, inner, extras: dict):
    self.inner, self.extras = inner, extras
    self.num_envs = inner.num_envs
    self.covs: dict[str, list[np.ndarray]] = {"warp": [], **{k: [] for k in extras}}
    self.ms: dict[str, float] = dict.fromkeys(extras, 0.0)
    self.fresh = np.ones(inner.num_envs, dtype=bool)
    self.fresh_log: list[np.ndarray] = []

  def reset(self, env_ids, poses):
    self.inner.reset(env_ids, poses)
    for g in self.extras.values():
      g.reset(env_ids, poses)
    self.fresh[np.asarray(env_ids)] = True

  def reset_masked(self, mask, poses):
    self.inner.reset_masked(mask, poses)
    ids = mask.nonzero().squeeze(-1)
    if len(ids):
      for g in self.extras.values():
        g.reset(ids, poses[ids])
      self.fresh[ids.numpy()] = True

  def step(self, scans, odom):
    p, c = self.inner.step(scans, odom)
    self.covs["warp"].append(c.detach().cpu().double().numpy().copy())
    for k, g in self.extras.items():
      t0 = time.perf_counter()
      _, cg = g.step(scans, odom)
      self.ms[k] += 1e3 * (time.perf_counter() - t0)
      self.covs[k].append(cg.double().numpy().copy())
    self.fresh_log.append(self.fresh.copy())
    self.fresh[:] = False
    return p, c


def _u_series(covs: np.ndarray, fresh: np.ndarray, mode: str) -> np.ndarray:
  """U of (T, N, 3, 3) covariances with one UncertaintySignal, restarting episodes where ``fresh``."""
  sig = UncertaintySignal(UncertaintyConfig(mode=mode), covs.shape[1])
  out = []
  for c, f in zip(covs, fresh):
    sig.reset(torch.from_numpy(f))
    out.append(sig(torch.from_numpy(c)).numpy())
  return np.stack(out)


def _roughness(u: np.ndarray, fresh: np.ndarray) -> float:
  d = np.abs(np.diff(u, axis=0))
  keep = ~fresh[1:]
  return float(d[keep].mean()) if keep.any() else float("nan")


def calibrate(cfg: CalibrateConfig) -> str:
  """Runs the rollout and returns the markdown tables (module docstring)."""
  from aslam.gtsam_backend import GtsamSlam

  ecfg = EnvConfig(sim=SimConfig(num_envs=cfg.num_envs, device="cpu", seed=cfg.seed), slam="warp", episode_length=cfg.episode_length)
  policy = None
  if cfg.checkpoint:
    from aslam.rl.export import load_policy

    policy, tcfg, _ = load_policy(cfg.checkpoint)
    ecfg = dataclasses.replace(tcfg.env, sim=ecfg.sim, episode_length=cfg.episode_length)
  taps: dict = {}

  def make(sim):
    from aslam.env.env import make_slam_backend

    for name, over in VARIANTS.items():
      taps[name] = GtsamSlam.from_sim(GtsamSlamConfig(num_workers=0, **over), sim)
    return _Tap(make_slam_backend(ecfg, sim), taps)

  env = ActiveSlamEnv(ecfg, slam=make)
  tap: _Tap = env.slam
  gen = torch.Generator().manual_seed(cfg.seed)
  w = torch.zeros(cfg.num_envs)
  obs = env.get_observations()
  with torch.inference_mode():
    for _ in range(cfg.steps):
      if policy is not None:
        a = policy(obs, stochastic_output=False)
      else:
        w = 0.9 * w + 0.3 * torch.randn(cfg.num_envs, generator=gen)
        a = torch.stack([torch.zeros(cfg.num_envs), w], dim=-1)
      obs, _, dones, _ = env.step(a)
      if policy is not None:
        policy.reset(dones)
  fresh = np.stack(tap.fresh_log)
  lines = [
    f"rollout: env1, {cfg.num_envs} envs x {cfg.steps} steps, seed {cfg.seed}, {'policy ' + cfg.checkpoint if cfg.checkpoint else 'random walk'}; "
    f"{int(fresh[1:].sum())} resets",
    "",
    "| source | U mode | D q50 | U q01 | U q10 | U q50 | U q90 | U q99 | at 0 / at 1 | mean abs dU per step | corr with U_old | ms per env-step |",
    "|---|---|---|---|---|---|---|---|---|---|---|---|",
  ]
  u_old = {m: _u_series(np.stack(tap.covs["warp"]), fresh, m) for m in ("fixed", "episode")}
  for name, series in tap.covs.items():
    covs = np.stack(series)
    dq = float(np.median(d_optimality(torch.from_numpy(covs)).numpy()))
    ms = "" if name == "warp" else f"{tap.ms[name] / (cfg.steps * cfg.num_envs):.2f}"
    for mode in ("fixed", "episode"):
      u = _u_series(covs, fresh, mode)
      q = np.quantile(u, [0.01, 0.1, 0.5, 0.9, 0.99])
      sat = f"{100 * np.mean(u <= 1e-6):.0f}% / {100 * np.mean(u >= 1 - 1e-6):.0f}%"
      corr = float(np.corrcoef(u.ravel(), u_old[mode].ravel())[0, 1]) if u.std() > 0 and name != "warp" else float("nan")
      label = "Warp SLAM (U_old)" if name == "warp" else name
      lines.append(
        f"| {label} | {mode} | {dq:.2g} | "
        + " | ".join(f"{v:.2f}" for v in q)
        + f" | {sat} | {_roughness(u, fresh):.3f} | "
        + ("" if np.isnan(corr) else f"{corr:.2f}")
        + f" | {ms} |"
      )
  for g in taps.values():
    g.close()
  return "\n".join(lines)


def main() -> None:
  import tyro

  print(calibrate(tyro.cli(CalibrateConfig)))


if __name__ == "__main__":
  main()
