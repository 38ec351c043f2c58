"""End-to-end training throughput of the default learner against the fast variants, in one process
on one card (``python -m aslam.perf.e2e``): ``aslam.rl.train.benchmark_throughput`` per variant
(warm-up, timed iterations without per-step syncs, then a profiled pass), one JSON for all."""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

__all__ = ["E2E_VARIANTS", "run"]

E2E_VARIANTS = {
  "rsl-rl": {},
  "exact fast": {"graph_policy": True, "graph_env": True, "sync_free_update": True, "hidden_at_start": True},
  "exact fast + tf32": {"graph_policy": True, "graph_env": True, "sync_free_update": True, "hidden_at_start": True, "tf32": True},
  "exact fast + tf32 + packed": {
    "graph_policy": True,
    "graph_env": True,
    "sync_free_update": True,
    "hidden_at_start": True,
    "tf32": True,
    "packed_gru": True,
  },
  "exact fast + bf16": {"graph_policy": True, "graph_env": True, "sync_free_update": True, "hidden_at_start": True, "bf16": True},
}
"""Named FastConfig settings compared end to end."""


def run(
  num_envs: int,
  steps_per_env: int,
  variants,
  iterations: int = 2,
  mini_batches: int = 4,
  scene: str = "env1",
  deadline: float | None = None,
  out: Path | None = None,
) -> dict:
  """Every variant's ``benchmark_throughput``; the JSON (``out``) is rewritten after each variant,
  so a run cut short by a time-out keeps what it measured."""
  import torch

  from aslam.rl.config import FastConfig, PPOConfig, train_config
  from aslam.rl.fast import set_tf32
  from aslam.rl.train import benchmark_throughput, format_benchmark

  runs = []
  for name in variants:
    if deadline is not None and time.time() > deadline:
      runs.append({"variant": name, "num_envs": num_envs, "error": "skipped: out of time"})
      continue
    prev = set_tf32(False)
    try:
      cfg = train_config(
        scene=scene,
        num_envs=num_envs,
        steps_per_env=steps_per_env,
        ppo=PPOConfig(num_mini_batches=mini_batches),
        fast=FastConfig(**E2E_VARIANTS[name]),
      )
      t0 = time.time()
      r = benchmark_throughput(cfg, iterations=iterations)
      r["variant"], r["wall_s"] = name, time.time() - t0
      if torch.cuda.is_available():
        r["max_memory_mb"] = torch.cuda.max_memory_allocated() / 2**20
      print(f"\n[{name}]\n{format_benchmark(r)}", flush=True)
    except Exception as e:
      r = {"variant": name, "num_envs": num_envs, "error": f"{type(e).__name__}: {e}"}
      print(f"\n[{name}] FAILED: {r['error']}", flush=True)
    finally:
      set_tf32(prev[0])
      torch.backends.cudnn.allow_tf32 = prev[1]
      gc.collect()  # the variant's env, runner and graphs
      if torch.cuda.is_available():
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    runs.append(r)
    if out is not None:
      _write(out, _result(runs, num_envs, steps_per_env))
  res = _result(runs, num_envs, steps_per_env)
  base = next((r for r in runs if r.get("variant") == variants[0] and "env_steps_per_s" in r), None)
  print(f"\nend to end, {num_envs} envs x {steps_per_env} steps")
  for r in runs:
    if "env_steps_per_s" in r:
      sp = f" ({r['env_steps_per_s'] / base['env_steps_per_s']:.2f}x)" if base else ""
      print(f"  {r['variant']:<30} {r['env_steps_per_s']:>12,.0f} env-steps/s{sp}")
    else:
      print(f"  {r['variant']:<30} {r.get('error', '?')[:120]}")
  return res


def _result(runs: list[dict], n: int, t: int) -> dict:
  rows = [
    {"stage": "end to end", "n": n, "variant": r["variant"], "ms": 1e3 * r["seconds_per_iteration"] / t} for r in runs if "seconds_per_iteration" in r
  ]
  return {"runs": runs, "train": rows}


def _write(path: Path, res: dict) -> None:
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.tmp")
  tmp.write_text(json.dumps(res, indent=1, default=float))
  tmp.replace(path)


def main(argv: list[str]) -> None:
  ap = argparse.ArgumentParser(prog="python -m aslam.perf.e2e", description=__doc__)
  ap.add_argument("--num-envs", type=int, default=8192)
  ap.add_argument("--steps-per-env", type=int, default=64)
  ap.add_argument("--iterations", type=int, default=2)
  ap.add_argument("--mini-batches", type=int, default=4)
  ap.add_argument("--scene", default="env1")
  ap.add_argument("--variants", nargs="+", default=list(E2E_VARIANTS))
  ap.add_argument("--budget-s", type=float, default=0.0, help="skip variants that would start after this many seconds (0: none)")
  ap.add_argument("--out", type=Path)
  a = ap.parse_args(argv)
  bad = [v for v in a.variants if v not in E2E_VARIANTS]
  if bad or a.num_envs < 1 or a.steps_per_env < 1 or a.iterations < 1:
    raise SystemExit(f"unknown variants {bad} (known: {list(E2E_VARIANTS)}) or a size < 1")
  run(
    a.num_envs,
    a.steps_per_env,
    a.variants,
    a.iterations,
    a.mini_batches,
    a.scene,
    deadline=time.time() + a.budget_s if a.budget_s > 0 else None,
    out=a.out,
  )


if __name__ == "__main__":
  main(sys.argv[1:])
