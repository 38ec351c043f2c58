"""How long the env waits for the external SLAM: per env.step, with lag 1, with lag 0, and without
the bridge.

    python -m aslam.bridge.bench --num-envs 4 --steps 150 [--device cuda:0]

For each configuration: the same seed and actions (a smoothed random walk at v about 0.2 m/s),
``warmup`` steps untimed, then ``steps`` timed env.step calls (synchronized on CUDA). Reported
per step: wall time of env.step, time blocked in ``AsyncExternalSlam.collect`` (the "GPU wait":
the env's thread waiting for results), the external job's own wall time (copy-in, resets,
GtsamSlam.step through the worker pipe; it runs in the shard threads and overlaps the env step),
and the share of the job hidden behind the env step, 1 - wait / job.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import torch

from aslam.bridge.config import BridgeConfig, default_gtsam_config
from aslam.bridge.env import BridgeEnv, gtsam_external
from aslam.env import ActiveSlamEnv, EnvConfig
from aslam.sim import BatchSim, SimConfig

__all__ = ["BenchConfig", "bench"]


@dataclass(frozen=True)
class BenchConfig:
  num_envs: int = 4
  """Parallel robots."""
  steps: int = 150
  """Timed env steps per configuration."""
  warmup: int = 10
  """Untimed steps first."""
  device: str = "cpu"
  """Device of the sim, the Warp SLAM and the env."""
  seed: int = 0
  """Sim and action seed."""
  shards: int | None = None
  """External shards (None: min(num_envs, cpu_count))."""


def _actions(n: int, steps: int, seed: int) -> torch.Tensor:
  g = torch.Generator().manual_seed(seed)
  w, out = torch.zeros(n), []
  for _ in range(steps):
    w = 0.9 * w + 0.3 * torch.randn(n, generator=g)
    out.append(torch.stack([torch.zeros(n), w], dim=-1))
  return torch.stack(out)


def _run(env, actions: torch.Tensor, warmup: int) -> dict[str, float]:
  dev = env.device
  ext = getattr(env, "external", None)
  times, waits, jobs = [], [], []
  for k, a in enumerate(actions):
    if dev.type == "cuda":
      torch.cuda.synchronize(dev)
    t0 = time.perf_counter()
    env.step(a.to(dev))
    if dev.type == "cuda":
      torch.cuda.synchronize(dev)
    if k >= warmup:
      times.append(time.perf_counter() - t0)
      if ext is not None:
        waits.append(ext.last_wait_s)
        jobs.append(ext.last_job_s)
  out = {"step_ms": 1e3 * float(np.mean(times)), "step_p99_ms": 1e3 * float(np.quantile(times, 0.99))}
  if ext is not None:
    out |= {
      "wait_ms": 1e3 * float(np.mean(waits)),
      "wait_p99_ms": 1e3 * float(np.quantile(waits, 0.99)),
      "job_ms": 1e3 * float(np.mean(jobs)),
      "faults": float(ext.faults),
    }
  return out


def bench(cfg: BenchConfig) -> str:
  """Runs the three configurations and returns a markdown table."""
  ecfg = EnvConfig(sim=SimConfig(num_envs=cfg.num_envs, device=cfg.device, seed=cfg.seed), slam="warp")
  actions = _actions(cfg.num_envs, cfg.warmup + cfg.steps, cfg.seed)
  sim = BatchSim(ecfg.sim)
  rows = []
  env = ActiveSlamEnv(ecfg, sim=sim)
  rows.append(("no bridge (Warp SLAM only)", _run(env, actions, cfg.warmup)))
  del env
  for lag in (1, 0):
    bcfg = BridgeConfig(lag=lag, shards=cfg.shards)
    env = BridgeEnv(dataclasses.replace(ecfg), bcfg, gtsam_external(default_gtsam_config()), sim=sim)
    try:
      rows.append((f"bridge, GtsamSlam, lag {lag} ({len(env.external.shards)} shards)", _run(env, actions, cfg.warmup)))
    finally:
      env.close()
  lines = [
    f"{cfg.num_envs} envs on {cfg.device}, {cfg.steps} timed steps after {cfg.warmup}, seed {cfg.seed}",
    "",
    "| configuration | env.step ms | p99 | blocked in collect ms (GPU wait) | p99 | external job ms | job hidden | faults |",
    "|---|---|---|---|---|---|---|---|",
  ]
  for name, r in rows:
    if "wait_ms" in r:
      hidden = 1.0 - r["wait_ms"] / r["job_ms"] if r["job_ms"] > 0 else float("nan")
      lines.append(
        f"| {name} | {r['step_ms']:.1f} | {r['step_p99_ms']:.1f} | {r['wait_ms']:.2f} | {r['wait_p99_ms']:.2f} | {r['job_ms']:.2f} | "
        f"{100 * hidden:.0f}% | {r['faults']:.0f} |"
      )
    else:
      lines.append(f"| {name} | {r['step_ms']:.1f} | {r['step_p99_ms']:.1f} | - | - | - | - | - |")
  return "\n".join(lines)


def main() -> None:
  import tyro

  print(bench(tyro.cli(BenchConfig)))


if __name__ == "__main__":
  main()
