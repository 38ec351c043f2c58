"""Scaling in the number of envs (``aslam bench --what scaling``): env-steps/s and device memory per env.

Each N runs in its own process (``python -m aslam.perf.scaling N ...``), so that its memory figures
start from nothing and an out-of-memory error ends that process only. Per N it builds the
training env (sim + lidar + Warp SLAM + visited cells), times, each as in ``aslam bench``:
- ``sim step`` and ``slam step`` (their captured graphs), and every SLAM sub-stage;
- ``env step``: ``ActiveSlamEnv.step`` as training calls it (eager torch around the stage graphs),
  and ``env step (graph)``: the whole step as one CUDA graph (``aslam.env.graph``);
- ``iteration``: full PPO iterations (rollout + update, ``steps_per_env`` steps) with the
  default learner and, with ``fast``, the exact fast variants;
and reads the memory after each build: torch's peak allocation, Warp's memory-pool high-water mark
and the device's used memory (``cudaMemGetInfo``: everything this process holds, CUDA context
included). Sizes run from small to large; the parent stops before a size whose predicted memory
(per env of the last size x N, plus 10 %) exceeds the free memory, and after a size that failed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Any

import torch
import warp as wp

__all__ = ["bench_scaling", "measure_one", "format_scaling"]

MB = 2**20


def _mem(dev: torch.device, wp_device: str) -> dict[str, float]:
  if dev.type != "cuda":
    return {}
  torch.cuda.synchronize(dev)
  free, total = torch.cuda.mem_get_info(dev)
  out = {"device_used_mb": (total - free) / MB, "device_total_mb": total / MB, "torch_peak_mb": torch.cuda.max_memory_allocated(dev) / MB}
  try:
    out["warp_pool_high_mb"] = wp.get_mempool_used_mem_high(wp_device) / MB
  except Exception:  # no mempool on this device / warp version
    pass
  return out


def _time(fn, dev: torch.device, k: int) -> float:
  """ms per call of ``fn`` over ``k`` calls after one warm-up (device synchronized around)."""
  fn()
  if dev.type == "cuda":
    torch.cuda.synchronize(dev)
  t0 = time.perf_counter()
  for _ in range(k):
    fn()
  if dev.type == "cuda":
    torch.cuda.synchronize(dev)
  return 1e3 * (time.perf_counter() - t0) / k


def measure_one(n: int, scene: str = "env1", device: str | None = None, steps_per_env: int = 32, reps: int = 10, fast: bool = True) -> dict[str, Any]:
  """The rows of one N (see the module docstring); ``mem`` holds the memory after each build."""
  from aslam.env import ActiveSlamEnv
  from aslam.env.graph import GraphedEnvStep
  from aslam.rl.config import FastConfig, PPOConfig, resolve, rsl_rl_cfg, train_config
  from aslam.rl.runner import AslamRunner
  from aslam.warp_util import default_device, time_stage

  wp.config.quiet = True
  device = device or default_device()
  cfg = resolve(train_config(scene=scene, num_envs=n, device=device, steps_per_env=steps_per_env, ppo=PPOConfig(num_mini_batches=4)))
  env = ActiveSlamEnv(cfg.env)
  dev = env.device
  mem = {"env": _mem(dev, device)}
  rows = []
  act = torch.zeros(n, 2, device=dev)
  act[:, 0] = 2.0  # about 0.39 m/s: robots drive, crash and reset as in training
  with torch.inference_mode():
    for _ in range(20):
      env.step(act)
    sim, slam = env.sim, env.slam
    for name, fn in sim.timing_stages().items():
      rows.append({"stage": name, "ms": time_stage(fn, device, reps)})
    for name, fn in slam.timing_stages(sim.ranges, sim.odom).items():
      rows.append({"stage": name, "ms": time_stage(fn, device, reps)})
    rows.append({"stage": "env step", "ms": _time(lambda: env.step(act), dev, reps)})
    g = GraphedEnvStep(env)
    g.step(act)  # eager: loads what the capture needs
    g.step(act)  # captures (CUDA) and replays
    row = {"stage": "env step (graph)", "ms": _time(lambda: g.step(act), dev, reps)}
    if g.capture_error:
      row["error"] = g.capture_error
    rows.append(row)
  mem["env_stepped"] = _mem(dev, device)
  variants = [("rsl-rl", FastConfig())]
  if fast:
    variants.append(("exact fast", FastConfig(graph_policy=True, graph_env=True, sync_free_update=True, hidden_at_start=True)))
  for name, fc in variants:
    try:
      c = resolve(train_config(scene=scene, num_envs=n, device=device, steps_per_env=steps_per_env, ppo=PPOConfig(num_mini_batches=4), fast=fc))
      torch.manual_seed(0)
      runner = AslamRunner(env, rsl_rl_cfg(c, privileged=env.privileged_dim > 0), log_dir=None, device=str(dev), progress=lambda s: None, fast=fc)
      runner.learn(1)
      ms = _time(lambda r=runner: r.learn(1), dev, 1)
      rows.append(
        {"stage": "iteration", "variant": name, "ms": ms, "env_steps_per_s": n * steps_per_env / (ms * 1e-3), "steps_per_env": steps_per_env}
      )
      mem[f"trained ({name})"] = _mem(dev, device)
      del runner
    except Exception as e:
      rows.append({"stage": "iteration", "variant": name, "ms": float("nan"), "error": f"{type(e).__name__}: {e}"})
  for r in rows:
    r.setdefault("variant", "default")
    r["n"] = n
    if r.get("ms", 0) and r["ms"] == r["ms"] and r["stage"] != "iteration":
      r["env_steps_per_s"] = n / (r["ms"] * 1e-3)
  return {"n": n, "rows": rows, "mem": mem, "device": wp.get_device(device).name}


def bench_scaling(
  sizes=(1024, 4096, 8192, 16384, 32768),
  scene: str = "env1",
  device: str | None = None,
  steps_per_env: int = 32,
  reps: int = 10,
  fast: bool = True,
  timeout_s: float = 150.0,
  deadline: float | None = None,
  on_size=None,
) -> dict[str, Any]:
  """Runs ``measure_one`` for each size in a child process (see the module docstring). Returns
  {"rows": [...], "mem": {N: {...}}, "stopped": reason or None}; ``on_size(partial result)`` after each size."""
  rows: list[dict] = []
  mems: dict[int, dict] = {}
  stopped = None
  per_env_mb = None
  for n in sorted(sizes):
    if per_env_mb is not None and torch.cuda.is_available():
      free, total = torch.cuda.mem_get_info()
      need = 1.1 * per_env_mb * n * MB
      if need > free:
        stopped = f"N={n}: predicted {need / MB:,.0f} MB ({per_env_mb:.2f} MB per env at the last size) > free {free / MB:,.0f} MB"
        break
    left = None if deadline is None else deadline - time.time()
    if left is not None and left < 20:
      stopped = f"N={n}: out of time"
      break
    limit = timeout_s if left is None else min(timeout_s, left - 5)
    cmd = [sys.executable, "-m", "aslam.perf.scaling", str(n), "--scene", scene, "--steps-per-env", str(steps_per_env), "--reps", str(reps)]
    if device:
      cmd += ["--device", device]
    if not fast:
      cmd.append("--no-fast")
    t0 = time.time()
    try:
      p = subprocess.run(cmd, capture_output=True, text=True, timeout=limit, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    except subprocess.TimeoutExpired:
      rows.append({"stage": "all", "n": n, "variant": "-", "ms": float("nan"), "error": f"timed out after {limit:.0f} s"})
      stopped = f"N={n}: timed out"
      break
    line = next((ln for ln in reversed(p.stdout.splitlines()) if ln.startswith("SCALING ")), None)
    if p.returncode != 0 or line is None:
      tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
      oom = any("out of memory" in t.lower() or "OutOfMemory" in t for t in tail)
      rows.append({"stage": "all", "n": n, "variant": "-", "ms": float("nan"), "error": ("OOM: " if oom else "") + " | ".join(tail)[-300:]})
      stopped = f"N={n}: {'out of memory' if oom else 'failed'} (exit {p.returncode})"
      break
    res = json.loads(line[len("SCALING ") :])
    rows += res["rows"]
    mems[n] = res["mem"]
    used = [m.get("device_used_mb") for m in res["mem"].values() if m.get("device_used_mb")]
    if used:
      per_env_mb = max(used) / n
    print(f"  done scaling N={n} in {time.time() - t0:.0f} s", flush=True)
    if on_size is not None:
      on_size({"rows": rows, "mem": mems, "stopped": None})
  return {"rows": rows, "mem": mems, "stopped": stopped}


def format_scaling(res: dict[str, Any]) -> str:
  """env-steps/s per stage and N, then memory per env."""
  rows = res["rows"]
  stages = ["sim step", "slam step", "env step", "env step (graph)", "iteration"]
  sizes = sorted({r["n"] for r in rows})
  lines = ["env-steps/s", f"| {'stage':<28} | " + " | ".join(f"{n:>10}" for n in sizes) + " |"]
  for st in stages:
    for v in sorted({r["variant"] for r in rows if r["stage"] == st}):
      cells = []
      for n in sizes:
        r = next((r for r in rows if r["stage"] == st and r["n"] == n and r["variant"] == v), None)
        cells.append(f"{r['env_steps_per_s']:>10,.0f}" if r and r.get("env_steps_per_s") else f"{'-':>10}")
      lines.append(f"| {(st + ('' if v == 'default' else ' ' + v))[:28]:<28} | " + " | ".join(cells) + " |")
  lines.append("memory: device used / N in MB per env (whole process, CUDA context included), after each build")
  mems = sorted((int(n), m) for n, m in res["mem"].items())
  for n, m in mems:
    parts = [f"{k}: {v['device_used_mb'] / n:.3f}" for k, v in m.items() if v.get("device_used_mb")]
    lines.append(f"  N={n}: " + ", ".join(parts))
  for (n1, m1), (n2, m2) in zip(mems, mems[1:]):  # the marginal cost of one more env (the context cancels)
    parts = [f"{k}: {(m2[k]['device_used_mb'] - m1[k]['device_used_mb']) / (n2 - n1):.3f}" for k in m2 if k in m1 and m1[k].get("device_used_mb")]
    lines.append(f"  marginal N={n1}->{n2}: " + ", ".join(parts))
  for r in rows:
    if r.get("error"):
      lines.append(f"  N={r['n']} {r['stage']} {r['variant']}: {r['error'][:200]}")
  if res.get("stopped"):
    lines.append(f"stopped: {res['stopped']}")
  return "\n".join(lines)


def _main(argv: list[str]) -> None:
  import argparse

  ap = argparse.ArgumentParser(prog="python -m aslam.perf.scaling", description="One size of the scaling benchmark (prints a SCALING json line).")
  ap.add_argument("n", type=int)
  ap.add_argument("--scene", default="env1")
  ap.add_argument("--device", default=None)
  ap.add_argument("--steps-per-env", type=int, default=32)
  ap.add_argument("--reps", type=int, default=10)
  ap.add_argument("--no-fast", action="store_true")
  a = ap.parse_args(argv)
  if a.n < 1 or a.steps_per_env < 1 or a.reps < 1:
    raise SystemExit("n, --steps-per-env and --reps must be >= 1")
  if a.scene.split(":")[0] != "procedural":  # a bad scene fails here, before the simulator's imports
    from aslam.scenes.registry import resolve_scene

    resolve_scene(a.scene)
  res = measure_one(a.n, a.scene, a.device, a.steps_per_env, a.reps, fast=not a.no_fast)
  print("SCALING " + json.dumps(res), flush=True)


if __name__ == "__main__":
  _main(sys.argv[1:])
