"""``aslam train``: PPO + GRU training of an Active-SLAM policy with rsl-rl.

Run folder ``<log_root>/<run_name>/``: tensorboard events, ``config.json`` (the resolved
TrainConfig), ``model_<k>.pt`` after k iterations (every ``save_interval`` and at the end).
``--resume PATH|RUN_DIR|latest`` loads a checkpoint (weights, optimizer, iteration count) and
continues in its folder, or in ``<log_root>/<run_name>/`` when ``--run-name`` is given (a branch of
the run; never inside the package). ``--bench K`` measures throughput instead of training.
"""

from __future__ import annotations

import datetime
import json
import os
import time
from pathlib import Path
from typing import Annotated, Any

import torch
import tyro

from aslam.env import ActiveSlamEnv
from aslam.env.config import map_obs_shape
from aslam.rl.checkpoint import load_checkpoint
from aslam.rl.config import TrainConfig, from_dict, resolve, rsl_rl_cfg, to_dict
from aslam.rl.runner import AslamRunner, find_checkpoint

__all__ = ["train", "build", "benchmark_throughput", "format_benchmark", "checkpoint_infos"]


def checkpoint_infos(cfg: TrainConfig, env: ActiveSlamEnv) -> dict[str, Any]:
  """What every checkpoint carries besides the weights: the resolved config and observation sizes."""
  dims: dict[str, Any] = {"policy": env.obs_dim}
  shape = map_obs_shape(cfg.env)
  if shape is not None:
    dims["map"] = list(shape)
  if env.privileged_dim:
    dims["privileged"] = env.privileged_dim
  return {"config": to_dict(cfg), "obs_dims": dims, "format": "aslam-ppo-1"}


def build(cfg: TrainConfig, log_dir: str | Path | None = None, progress=print) -> tuple[ActiveSlamEnv, AslamRunner]:
  """Env and runner for a resolved ``cfg`` (``aslam.rl.config.resolve``)."""
  torch.manual_seed(cfg.seed)  # env.sim.seed
  env = ActiveSlamEnv(cfg.env)
  ppo_cfg = rsl_rl_cfg(cfg, privileged=env.privileged_dim > 0)
  if ppo_cfg["algorithm"]["num_mini_batches"] < cfg.ppo.num_mini_batches:
    progress(f"note: {cfg.ppo.num_mini_batches} mini-batches need as many envs; using {ppo_cfg['algorithm']['num_mini_batches']}")
  if cfg.fast.tf32:
    from aslam.rl.fast import set_tf32

    set_tf32(True)
  runner = AslamRunner(
    env,
    ppo_cfg,
    log_dir=None if log_dir is None else str(log_dir),
    device=str(env.device),
    infos=checkpoint_infos(cfg, env),
    progress=progress,
    fast=cfg.fast,
  )
  return env, runner


def _check_compatible(ckpt: Path, cfg: TrainConfig) -> None:
  infos = load_checkpoint(ckpt, require=("actor_state_dict", "critic_state_dict", "optimizer_state_dict", "iter")).get("infos") or {}
  saved = infos.get("config")
  if not saved:
    return
  old = from_dict(TrainConfig, saved)
  if old.variant != cfg.variant:
    raise ValueError(f"{ckpt} was trained with variant={old.variant!r}, this run has {cfg.variant!r}: pass --variant {old.variant}")
  if old.env.use_map and old.env.map_obs != cfg.env.map_obs:
    raise ValueError(f"{ckpt} was trained with other map observations (map_obs: {old.env.map_obs}); pass the same --env.map-obs.* settings")
  if old.policy != cfg.policy or old.env.privileged_critic != cfg.env.privileged_critic:
    raise ValueError(
      f"{ckpt} has another policy architecture (policy: {old.policy}, privileged_critic: {old.env.privileged_critic}); pass the same settings"
    )


def _write_json(path: Path, data: dict) -> None:
  tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
  tmp.write_text(json.dumps(data, indent=2))
  os.replace(tmp, path)


def train(cfg: Annotated[TrainConfig, tyro.conf.arg(name="")]) -> Path | None:
  """Train an Active-SLAM policy (PPO + GRU, rsl-rl). Returns the run folder (None with --bench)."""
  from aslam.rl.runner import inside_package
  from aslam.safety import UserError, check_writable, clean_stale_tmp, require_int

  require_int("--bench", cfg.bench, minimum=0)
  ckpt = find_checkpoint(cfg.resume, cfg.run.log_root) if cfg.resume else None  # fails before anything is written
  cfg = resolve(cfg)
  if cfg.bench > 0:
    print(format_benchmark(benchmark_throughput(cfg, iterations=cfg.bench)))
    return None
  if ckpt is not None:
    _check_compatible(ckpt, cfg)
    run_dir = Path(cfg.run.log_root) / cfg.run.run_name if cfg.run.run_name else ckpt.parent
    if run_dir.resolve() != ckpt.parent.resolve() and run_dir.exists() and any(run_dir.glob("model_*.pt")):
      raise FileExistsError(f"run folder {run_dir} already holds checkpoints: pick another --run-name, or resume {run_dir} itself")
    if inside_package(run_dir):
      raise UserError(f"--resume {ckpt}: a shipped policy's folder is no run folder; name one with --run-name")
  else:
    name = cfg.run.run_name or f"{datetime.datetime.now():%Y-%m-%d_%H-%M-%S}_{Path(cfg.scene).stem}_{cfg.variant}"
    run_dir = Path(cfg.run.log_root) / name
    if run_dir.exists() and any(run_dir.glob("model_*.pt")):
      raise FileExistsError(f"run folder {run_dir} already holds checkpoints: pick another --run-name or --resume {run_dir}")
  check_writable(run_dir, "run folder")
  clean_stale_tmp(run_dir)  # temporaries of a run killed with SIGKILL while writing a checkpoint
  main_rank = int(os.environ.get("RANK", "0")) == 0 or not cfg.distributed
  env, runner = build(cfg, log_dir=run_dir if main_rank else None)
  import aslam

  runner.add_git_repo_to_log(aslam.__file__)
  if ckpt is not None:
    runner.load(str(ckpt))
    if main_rank:
      print(f"resumed from {ckpt} at iteration {runner.current_learning_iteration}")
  if main_rank:
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_json(run_dir / "config.json", {**to_dict(cfg), "resumed_from": str(ckpt) if ckpt else None, "world_size": runner.gpu_world_size})
    ranks = f" x {runner.gpu_world_size} ranks" if runner.is_distributed else ""
    print(f"run folder {run_dir} | {env.num_envs} envs{ranks} on {env.device} | scene {cfg.scene} | variant {cfg.variant} | slam {cfg.env.slam}")
  run = cfg.run
  limit = 60.0 * run.time_limit_min if run.time_limit_min > 0 else None
  if run.stop_at > 0:
    left = run.stop_at - time.time()
    limit = left if limit is None else min(limit, left)
  runner.critic_warmup_iterations = run.critic_warmup_iterations
  if run.critic_warmup_iterations:
    print(f"critic warm-up: the first {run.critic_warmup_iterations} iterations update the critic only")
  runner.learn(run.iterations, init_at_random_ep_len=run.init_at_random_ep_len and ckpt is None, time_limit_s=limit)
  return run_dir


# --- throughput ---------------------------------------------------------------------------------


def benchmark_throughput(cfg: TrainConfig, iterations: int = 3, warmup: int = 1, profile: bool = True) -> dict[str, Any]:
  """Env-steps/s of full PPO iterations (simulation, SLAM, reward, rollout and update) for ``cfg``.

  Runs ``warmup`` iterations (kernel compilation, allocator warm-up), then ``iterations`` timed
  end to end without extra synchronization, then (``profile``) the same number again with the
  device synchronized around every stage to split the time into env (sim / SLAM / reward and
  resets), policy inference and PPO update. Nothing is written to disk.
  """
  cfg = resolve(cfg)
  env, runner = build(cfg, log_dir=None, progress=lambda s: None)
  n, t = env.num_envs, cfg.run.steps_per_env
  runner.learn(warmup)
  dev = env.device
  if dev.type == "cuda":
    torch.cuda.synchronize(dev)
  t0 = time.perf_counter()
  runner.learn(iterations)
  if dev.type == "cuda":
    torch.cuda.synchronize(dev)
  wall = time.perf_counter() - t0
  steps = n * t * iterations
  out: dict[str, Any] = {
    "num_envs": n,
    "steps_per_env": t,
    "iterations": iterations,
    "device": str(dev),
    "slam": cfg.env.slam,
    "env_steps_per_s": steps / wall,
    "seconds_per_iteration": wall / iterations,
    "fast": to_dict(cfg.fast),
  }
  for name, why in runner.capture_errors().items():
    out[f"{name}_capture_error"] = why
  if profile:
    env.stage_times = {}
    runner.learn(iterations, profile=True)
    stages = {f"env/{k}": v for k, v in env.stage_times.items()}
    stages["policy"] = runner.timings["policy"]
    stages["update"] = runner.timings["update"]
    env.stage_times = None
    total = sum(stages.values())
    out["profiled_env_steps_per_s"] = steps / total
    out["stages_us_per_step"] = {k: 1e6 * v / (t * iterations) for k, v in stages.items()}
    out["stages_share"] = {k: v / total for k, v in stages.items()}
  return out


def format_benchmark(r: dict[str, Any]) -> str:
  """A table of ``benchmark_throughput``'s result."""
  lines = [
    f"train throughput: {r['num_envs']} envs x {r['steps_per_env']} steps, {r['iterations']} iterations on {r['device']} (slam {r['slam']})",
    f"end to end: {r['env_steps_per_s']:,.0f} env-steps/s ({r['seconds_per_iteration']:.2f} s per iteration)",
  ]
  on = [k for k, v in (r.get("fast") or {}).items() if v]
  if on:
    lines.insert(1, f"fast: {', '.join(on)}" + "".join(f"; {k}: {v}" for k, v in r.items() if k.endswith("_capture_error")))
  if "stages_us_per_step" in r:
    lines.append(f"profiled (synchronized per stage): {r['profiled_env_steps_per_s']:,.0f} env-steps/s")
    lines.append(f"{'stage':<16}{'us per step':>14}{'share':>9}{'env-steps/s alone':>20}")
    for k, us in r["stages_us_per_step"].items():
      alone = r["num_envs"] / (us * 1e-6) if us > 0 else float("inf")
      lines.append(f"{k:<16}{us:>14,.0f}{100 * r['stages_share'][k]:>8.1f}%{alone:>20,.0f}")
  return "\n".join(lines)
