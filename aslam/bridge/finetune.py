"""``aslam finetune``: fine-tune a trained policy against an external SLAM through the training bridge.

    aslam finetune --checkpoint runs/<run>/model_500.pt --external gtsam --num-envs 16
    aslam finetune --checkpoint runs/<run> --abrupt            # alpha = 1 from the start (ablation)

The checkpoint's resolved TrainConfig gives the env (scene, U_old backend, reward, U
normalization) and the policy architecture; ``FinetuneConfig`` overrides envs, seed, device,
rollout length and the PPO step (``--ppo.*``; default lr 1e-5, 3 epochs, 2 mini-batches: the release's fine-tune).
Actor and critic weights (observation normalizers included) are loaded; Adam starts fresh at
the fine-tune learning rate (the checkpoint's moments belong to lr 3e-4 and the old U
statistics) and the iteration count starts at 0.

Run folder ``<log_root>/<run_name>/``, as ``aslam train`` writes it: tensorboard events,
``config.json`` (the resolved TrainConfig plus ``finetune`` = this FinetuneConfig and
``base_checkpoint``), ``model_<k>.pt`` after k fine-tune iterations (their infos carry the same
and ``bridge`` = {t, alpha}; ``aslam play`` / ``aslam export`` read them like any checkpoint),
and ``metrics.jsonl``: one JSON object of every logged scalar per iteration.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
from pathlib import Path
from typing import Annotated, Any

import torch
import tyro

from aslam.bridge.config import FinetuneConfig
from aslam.bridge.env import BridgeEnv, gtsam_external, toy_external
from aslam.rl.checkpoint import CheckpointError, load_checkpoint
from aslam.rl.config import TrainConfig, from_dict, resolve, rsl_rl_cfg, to_dict
from aslam.rl.runner import AslamRunner, find_checkpoint
from aslam.rl.train import checkpoint_infos
from aslam.sim import BatchSim

__all__ = ["finetune", "finetune_train_config", "load_base_config", "FinetuneRunner", "build_finetune"]


def _read_base(ckpt: Path) -> tuple[TrainConfig, bool]:
  """The TrainConfig stored in an aslam checkpoint's infos and whether it holds critic weights (a
  slim ``aslam export`` does not); ValueError if it is no aslam checkpoint."""
  data = load_checkpoint(ckpt)
  infos = data.get("infos") or {}
  if not isinstance(infos, dict) or "config" not in infos:
    raise CheckpointError(f"{ckpt} is not an aslam checkpoint (no actor weights or no config in its infos)")
  return from_dict(TrainConfig, infos["config"]), "critic_state_dict" in data


def load_base_config(ckpt: Path) -> TrainConfig:
  """The TrainConfig stored in an aslam checkpoint's infos (ValueError if there is none)."""
  return _read_base(ckpt)[0]


def finetune_train_config(base: TrainConfig, ft: FinetuneConfig) -> TrainConfig:
  """The resolved TrainConfig of the fine-tune: the base run's env and policy with ``ft``'s envs, seed,
  device, scene, run and PPO step (and U mode, if overridden)."""
  env = base.env
  if ft.uncertainty_mode != "checkpoint":
    env = dataclasses.replace(env, uncertainty=dataclasses.replace(env.uncertainty, mode=ft.uncertainty_mode))
  sim = dataclasses.replace(env.sim, scene=ft.scene or env.sim.scene, num_envs=ft.num_envs, seed=ft.seed, device=ft.device)
  env = dataclasses.replace(env, sim=sim)
  return resolve(dataclasses.replace(base, run=ft.run, resume=None, bench=0, env=env, ppo=ft.ppo))


class FinetuneRunner(AslamRunner):
  """AslamRunner that adds the bridge's exact counters to each iteration's scalars, records the
  schedule in every checkpoint and appends each iteration's scalars to ``metrics.jsonl``."""

  def _scalars(self, loss: dict, ep: dict, step_logs: dict, mean_step_reward: float, collect: float, learn: float) -> dict[str, float]:
    out = super()._scalars(loss, ep, step_logs, mean_step_reward, collect, learn)
    out.update(self.env.bridge_totals())
    out["Bridge/iteration"] = float(self.current_learning_iteration)
    if self.logger.log_dir is not None:
      with open(Path(self.logger.log_dir) / "metrics.jsonl", "a") as f:
        f.write(json.dumps(out) + "\n")
    return out

  def save(self, path: str, infos: dict | None = None) -> None:
    self.infos["bridge"] = {"t": self.env.schedule.t, "alpha": self.env.schedule.alpha}
    super().save(path, infos)


def build_finetune(ft: FinetuneConfig, ckpt: Path, log_dir: Path | None, progress=print) -> tuple[BridgeEnv, FinetuneRunner, TrainConfig]:
  """Env (BridgeEnv) and runner of a fine-tune, the base checkpoint's weights loaded."""
  base, has_critic = _read_base(ckpt)
  if base.variant != "uncertainty":
    raise ValueError(f"{ckpt} was trained with variant={base.variant!r}: the bridge blends U, which only the 'uncertainty' variant observes")
  tcfg = finetune_train_config(base, ft)
  torch.manual_seed(ft.seed)
  sim = BatchSim(tcfg.env.sim)
  maker = gtsam_external(ft.gtsam) if ft.external == "gtsam" else toy_external(dataclasses.replace(ft.toy, seed=ft.seed + ft.toy.seed))
  env = BridgeEnv(tcfg.env, ft.bridge, maker, sim=sim)
  try:
    ppo_cfg = rsl_rl_cfg(tcfg, privileged=env.privileged_dim > 0)
    if ppo_cfg["algorithm"]["num_mini_batches"] < ft.ppo.num_mini_batches:
      progress(f"note: {ft.ppo.num_mini_batches} mini-batches need as many envs; using {ppo_cfg['algorithm']['num_mini_batches']}")
    infos: dict[str, Any] = {**checkpoint_infos(tcfg, env), "finetune": to_dict(ft), "base_checkpoint": str(ckpt)}
    runner = FinetuneRunner(env, ppo_cfg, log_dir=None if log_dir is None else str(log_dir), device=str(env.device), infos=infos, progress=progress)
    # weights only: a fresh optimizer at the fine-tune lr, iterations counted from 0; a slim
    # checkpoint (aslam export: actor only) starts the critic fresh
    if not has_critic:
      progress(f"note: {ckpt} holds no critic (a slim export): the critic starts from scratch")
    runner.load(str(ckpt), load_cfg={"actor": True, "critic": has_critic})
    runner.current_learning_iteration = 0
  except BaseException:
    env.close()
    raise
  return env, runner, tcfg


def _write_json(path: Path, data: dict) -> None:
  tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
  tmp.write_text(json.dumps(data, indent=2))
  os.replace(tmp, path)


def finetune(cfg: Annotated[FinetuneConfig, tyro.conf.arg(name="")]) -> Path:
  """Fine-tune a trained policy against an external SLAM through the training bridge. Returns the run folder."""
  ckpt = find_checkpoint(cfg.checkpoint, cfg.run.log_root)  # a missing checkpoint fails before anything is built
  name = cfg.run.run_name or f"{datetime.datetime.now():%Y-%m-%d_%H-%M-%S}_finetune_{cfg.external}{'_abrupt' if cfg.bridge.abrupt else ''}"
  run_dir = Path(cfg.run.log_root) / name
  if run_dir.exists() and any(run_dir.glob("model_*.pt")):
    raise FileExistsError(f"run folder {run_dir} already holds checkpoints: pick another --run-name")
  from aslam.safety import check_writable, clean_stale_tmp

  check_writable(run_dir, "run folder")
  clean_stale_tmp(run_dir)  # temporaries of a run killed with SIGKILL while writing a checkpoint
  env, runner, tcfg = build_finetune(cfg, ckpt, run_dir)
  try:
    import aslam

    runner.add_git_repo_to_log(aslam.__file__)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "metrics.jsonl").unlink(missing_ok=True)
    _write_json(run_dir / "config.json", {**to_dict(tcfg), "finetune": to_dict(cfg), "base_checkpoint": str(ckpt)})
    b = cfg.bridge
    sched = "abrupt (alpha = 1)" if b.abrupt else f"T_bridge {b.t_bridge:,} ({b.count} env-steps)"
    print(
      f"run folder {run_dir} | fine-tune of {ckpt} | {env.num_envs} envs on {env.device} | U_old {tcfg.env.slam}, U_new {cfg.external} "
      f"({len(env.external.shards)} shards, lag {b.lag}) | {sched} | U mode {tcfg.env.uncertainty.mode}"
    )
    runner.learn(cfg.run.iterations, init_at_random_ep_len=cfg.run.init_at_random_ep_len)
  finally:
    env.close()
  return run_dir
