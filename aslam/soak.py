"""``aslam soak``: drive the real ActiveSlamEnv for a long time with hostile actions and watch for trouble.

For each mode, ``num_envs`` robots take ``steps`` control steps with auto-reset (collisions and
time-outs restart episodes, as in training) and no policy update:

- ``random``: raw actions uniform in [-3, 3]^2 through the training action mapping (tanh), i.e.
  every speed and turn rate, mostly near the limits;
- ``fullspeed``: v = v_max on every step (raw a0 = +20, tanh saturates to 1 in float32) with
  random turn rates: the fastest the robots can hit walls.

Device-side, after every step, the count of non-finite values in the observations, the rewards,
the SLAM covariances and U is accumulated (no host sync); every ``check_every`` steps one sync
reads the counts, the sim's overflow flags (every contact / constraint buffer overflow is recorded,
not raised) and the memory (CUDA allocated / reserved / used on the card, host RSS). The report is
a table per mode and ``out`` (JSON, written atomically); the command exits with status 1 when any
non-finite value or overflow was seen, or memory grew by more than ``max_growth_mb`` after warm-up.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Literal

import torch

__all__ = ["soak", "soak_mode"]

_WATCHED = ("obs", "reward", "cov", "u")


def _host_rss_mb() -> float:
  """Resident set size of this process (MB), from /proc (0 where there is none)."""
  try:
    with open("/proc/self/status") as f:
      for line in f:
        if line.startswith("VmRSS:"):
          return float(line.split()[1]) / 1024.0
  except OSError:
    pass
  return 0.0


def _memory(dev: torch.device) -> dict[str, float]:
  out = {"host_rss_mb": _host_rss_mb()}
  if dev.type == "cuda":
    free, total = torch.cuda.mem_get_info(dev)
    out["cuda_allocated_mb"] = torch.cuda.memory_allocated(dev) / 2**20
    out["cuda_reserved_mb"] = torch.cuda.memory_reserved(dev) / 2**20
    out["cuda_used_mb"] = (total - free) / 2**20  # the whole card (Warp allocations included)
  return out


def soak_mode(mode: Literal["random", "fullspeed"], stepper, steps: int, check_every: int, seed: int, log=print) -> dict[str, Any]:
  """One soak run (see the module docstring) through ``stepper`` (an ``aslam.env.graph.GraphedEnvStep``;
  all envs are reset first); returns its record."""
  from aslam.sim.sim import SimOverflowError

  env = stepper.env
  env.reset()
  num_envs, dev = env.num_envs, env.device
  gen = torch.Generator(device=dev)
  gen.manual_seed(seed)
  actions = torch.empty(num_envs, 2, device=dev)
  counts = torch.zeros(len(_WATCHED), dtype=torch.long, device=dev)
  resets = torch.zeros((), dtype=torch.long, device=dev)
  overflows: list[dict[str, Any]] = []
  samples: list[dict[str, Any]] = []
  first_bad: dict[str, int] = {}
  last = torch.zeros_like(counts)

  def check(step: int) -> None:
    nonlocal last
    c = counts.cpu()  # the one sync of this check
    for i, k in enumerate(_WATCHED):
      if c[i] > last[i] and k not in first_bad:
        first_bad[k] = step
    last = c.clone()
    try:
      env.sim.check()
    except SimOverflowError as e:
      overflows.append({"step": step, "message": str(e)})
      log(f"  {mode}: step {step}: {e}")
    samples.append({"step": step, "wall_s": time.perf_counter() - t0, **_memory(dev)})

  t0 = time.perf_counter()
  t_warm, k_warm = None, 0
  for k in range(1, steps + 1):
    if mode == "random":
      torch.rand(num_envs, 2, device=dev, generator=gen, out=actions)
      actions.mul_(6.0).sub_(3.0)
    else:
      torch.rand(num_envs, 2, device=dev, generator=gen, out=actions)
      actions[:, 1].mul_(6.0).sub_(3.0)
      actions[:, 0].fill_(20.0)
    try:
      obs, reward, done, _ = stepper.step(actions)
    except SimOverflowError as e:  # GraphedEnvStep's own periodic check: recorded, the step itself ran
      overflows.append({"step": k, "message": str(e)})
      log(f"  {mode}: step {k}: {e}")
      obs, reward, done, _ = stepper.out  # type: ignore[misc]
    policy = obs["policy"]
    counts[0] += (~torch.isfinite(policy)).sum()
    counts[1] += (~torch.isfinite(reward)).sum()
    counts[2] += (~torch.isfinite(env.est_cov)).sum()
    counts[3] += (~torch.isfinite(env.u)).sum()
    resets += done.sum()
    if k == min(steps, max(2, check_every)):  # warm-up over: kernels loaded, graph captured
      if dev.type == "cuda":
        torch.cuda.synchronize(dev)
      t_warm, k_warm = time.perf_counter(), k
    if k % check_every == 0 or k == steps:
      check(k)
  if dev.type == "cuda":
    torch.cuda.synchronize(dev)
  wall = time.perf_counter() - t0
  timed = (time.perf_counter() - t_warm, steps - k_warm) if t_warm is not None and steps > k_warm else (wall, steps)
  c = counts.cpu().tolist()
  mem_keys = [k for k in samples[0] if k.endswith("_mb")] if samples else []
  growth = {k: samples[-1][k] - samples[0][k] for k in mem_keys} if len(samples) > 1 else {k: 0.0 for k in mem_keys}
  peak = {k: max(s[k] for s in samples) for k in mem_keys}
  rec = {
    "mode": mode,
    "num_envs": num_envs,
    "steps": steps,
    "env_steps": num_envs * steps,
    "scene": env.cfg.sim.scene,
    "slam": env.cfg.slam,
    "device": str(dev),
    "graph": stepper.graph is not None,
    "capture_error": stepper.capture_error,
    "wall_s": wall,
    "env_steps_per_s": num_envs * timed[1] / timed[0] if timed[0] > 0 else float("nan"),
    "episodes_ended": int(resets.item()),
    "nonfinite": dict(zip(_WATCHED, c)),
    "first_nonfinite_check_step": first_bad,
    "overflows": overflows,
    "max_contacts_in_a_substep": env.sim.max_contacts_seen,
    "memory_growth_mb": growth,
    "memory_peak_mb": peak,
    "memory_samples": samples,
  }
  return rec


def _table(records: list[dict[str, Any]]) -> str:
  head = f"| {'mode':<9} | {'envs':>6} | {'steps':>6} | {'env-steps':>11} | {'env-steps/s':>11} | {'episodes':>8} | {'non-finite obs/rew/cov/U':>24} | {'overflows':>9} | {'mem growth (MB)':<34} |"
  lines = [head, "|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|"]
  for r in records:
    nf = "/".join(str(r["nonfinite"][k]) for k in _WATCHED)
    mem = ", ".join(f"{k.removesuffix('_mb')} {v:+.0f}" for k, v in r["memory_growth_mb"].items())
    lines.append(
      f"| {r['mode']:<9} | {r['num_envs']:>6} | {r['steps']:>6} | {r['env_steps']:>11,} | {r['env_steps_per_s']:>11,.0f} | {r['episodes_ended']:>8,} | "
      f"{nf:>24} | {len(r['overflows']):>9} | {mem:<34} |"
    )
  return "\n".join(lines)


def soak(
  num_envs: int = 4096,
  steps: int = 2500,
  modes: tuple[Literal["random", "fullspeed"], ...] = ("random", "fullspeed"),
  check_every: int = 50,
  scene: str = "env1",
  slam: Literal["warp", "toy"] = "warp",
  device: str | None = None,
  seed: int = 0,
  graph: bool = True,
  max_growth_mb: float = 256.0,
  out: Path = Path("results/soak/soak.json"),
) -> list[dict[str, Any]]:
  """Soak the env with random and full-speed actions; NaN/Inf, overflow and memory checks; table + JSON.

  Args:
    num_envs: parallel envs (default 4096: 4096 x 2500 steps = 1.02e7 env-steps per mode).
    steps: control steps per mode.
    modes: 'random' (uniform raw actions in [-3, 3]) and/or 'fullspeed' (v = v_max, random turn rates).
    check_every: steps between host checks (one sync each: non-finite counts, overflow flags, memory).
    scene: scene name or MJCF path.
    slam: SLAM backend of the env.
    device: torch/Warp device; default CUDA when present.
    seed: seeds spawns, sensor noise and the actions.
    graph: step through the captured CUDA graph of the env step (as training with fast.graph_env).
    max_growth_mb: largest memory growth (any measure, first check to last) that still counts as bounded.
    out: JSON report (atomic); the table is printed.
  """
  from aslam.safety import atomic_write_text, check_writable, require, require_int
  from aslam.warp_util import default_device

  require_int("--num-envs", num_envs)
  require_int("--steps", steps)
  require_int("--check-every", check_every)
  require(len(modes) > 0, "--modes: give random and/or fullspeed")
  require(max_growth_mb >= 0, f"--max-growth-mb must be >= 0, got {max_growth_mb}")
  check_writable(out, "--out", is_file=True)
  dev = device or default_device()
  print(f"aslam soak: {num_envs} envs x {steps} steps per mode {list(modes)} in {scene} (slam {slam}) on {dev}, check every {check_every} steps")
  from aslam.env import ActiveSlamEnv, EnvConfig
  from aslam.env.graph import GraphedEnvStep
  from aslam.sim import SimConfig

  t0 = time.perf_counter()
  # on_overflow 'raise': check() raises for every overflow, which soak_mode records (the worlds concerned still end as collisions)
  env = ActiveSlamEnv(EnvConfig(sim=SimConfig(scene=scene, num_envs=num_envs, device=dev, seed=seed, on_overflow="raise"), slam=slam))
  stepper = GraphedEnvStep(env, capture=graph)
  print(f"  env built in {time.perf_counter() - t0:.1f} s", flush=True)
  records = []
  try:
    for k, mode in enumerate(modes):
      records.append(soak_mode(mode, stepper, steps, check_every, seed + k))
  finally:
    if hasattr(env, "close"):
      env.close()
  for r in records:
    print(
      f"  {r['mode']}: {r['env_steps']:,} env-steps in {r['wall_s']:.1f} s ({r['env_steps_per_s']:,.0f} env-steps/s after warm-up), "
      f"{r['episodes_ended']:,} episodes ended, non-finite {r['nonfinite']}, {len(r['overflows'])} overflows, "
      f"max contacts in a substep {r['max_contacts_in_a_substep']}, graph {r['graph']}",
      flush=True,
    )
  print(_table(records))
  problems = []
  for r in records:
    bad = {k: v for k, v in r["nonfinite"].items() if v}
    if bad:
      problems.append(f"{r['mode']}: non-finite values {bad} (first seen by the check at steps {r['first_nonfinite_check_step']})")
    if r["overflows"]:
      problems.append(f"{r['mode']}: {len(r['overflows'])} buffer overflows (first: {r['overflows'][0]['message']})")
    grown = {k: v for k, v in r["memory_growth_mb"].items() if v > max_growth_mb}
    if grown:
      problems.append(f"{r['mode']}: memory grew by {grown} MB (> {max_growth_mb:g})")
  report = {
    "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    "host": os.uname().nodename if hasattr(os, "uname") else "",
    "device_name": torch.cuda.get_device_name(torch.device(dev)) if str(dev).startswith("cuda") else "cpu",
    "settings": {"num_envs": num_envs, "steps": steps, "modes": list(modes), "check_every": check_every, "scene": scene, "slam": slam, "seed": seed},
    "total_env_steps": sum(r["env_steps"] for r in records),
    "problems": problems,
    "runs": records,
  }
  out.parent.mkdir(parents=True, exist_ok=True)
  atomic_write_text(out, json.dumps(report, indent=1, default=float))
  print(f"wrote {out}")
  if problems:
    print("soak found problems:\n  " + "\n  ".join(problems))
    raise SystemExit(1)
  print(f"soak passed: {report['total_env_steps']:,} env-steps, no NaN/Inf, no overflow, memory growth within {max_growth_mb:g} MB")
  return records
