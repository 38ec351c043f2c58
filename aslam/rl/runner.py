"""AslamRunner: rsl-rl's OnPolicyRunner with aslam's loop, logging and checkpoints.

Differences from ``rsl_rl.runners.OnPolicyRunner.learn`` (same PPO, storage and models):
- no host sync per step: per-step logs are summed on the device, episode statistics come from
  ``ActiveSlamEnv.consume_episode_stats`` and NaN checks run once per iteration on the rollout;
- iteration numbers count completed iterations: ``model_<k>.pt`` holds the policy after k
  iterations and resuming from it continues with iteration k + 1;
- checkpoints are written to a temporary file and renamed (never half-written) and carry the
  resolved configuration and observation sizes (``infos``), so play/export need nothing else;
- one progress line per iteration with env-steps/s and ETA; optional per-stage timing.
"""

from __future__ import annotations

import datetime
import os
import re
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner

from aslam.safety import UserError, check_writable

__all__ = ["AslamRunner", "atomic_torch_save", "find_checkpoint", "checkpoint_iteration", "shipped_policies", "inside_package", "output_beside"]

_CKPT = re.compile(r"^model_(\d+)\.pt$")


def atomic_torch_save(obj: dict, path: str | Path) -> None:
  """torch.save to ``path`` through a temporary file in the same folder and a rename."""
  path = Path(path)
  tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
  torch.save(obj, tmp)
  os.replace(tmp, path)


def checkpoint_iteration(path: str | Path) -> int:
  """k of a ``model_<k>.pt`` file name (-1 if the name does not match)."""
  m = _CKPT.match(Path(path).name)
  return int(m.group(1)) if m else -1


def shipped_policies() -> dict[str, Path]:
  """The policies that ship with aslam (``assets/policies/<name>.pt``, slim actor-only checkpoints), by name."""
  from aslam.scenes.registry import assets_dir

  folder = assets_dir() / "policies"
  return {p.stem: p for p in sorted(folder.glob("*.pt"))} if folder.is_dir() else {}


def inside_package(path: str | Path) -> bool:
  """Whether ``path`` lies inside the installed aslam package or its assets (shipped files: never an output folder)."""
  from aslam.scenes.registry import assets_dir

  p = Path(path).resolve()
  roots = [Path(__file__).resolve().parents[1], assets_dir().resolve()]
  return any(p == r or r in p.parents for r in roots)


def output_beside(source: str | Path, name: str, fallback: str | Path) -> Path:
  """Default output path: ``name`` beside the file ``source`` (e.g. a checkpoint in a user's run
  folder), or ``fallback`` when ``source`` is a shipped file inside the package or its folder is not writable."""
  folder = Path(source).parent
  if not inside_package(folder):
    try:
      check_writable(folder)
      return folder / name
    except UserError:
      pass
  return Path(fallback)


def find_checkpoint(spec: str, log_root: str | Path = "runs") -> Path:
  """The checkpoint named by ``spec``: a model_<k>.pt file, a run folder (its highest k), 'latest'
  (the highest k of the most recently modified run folder under ``log_root``) or the name of a
  shipped policy (``shipped_policies``, e.g. 'env1_uncertainty') when no such file or folder exists.

  Raises FileNotFoundError naming the path that was looked at.
  """

  def newest_in(folder: Path) -> Path | None:
    ckpts = [p for p in folder.glob("model_*.pt") if checkpoint_iteration(p) >= 0]
    return max(ckpts, key=checkpoint_iteration) if ckpts else None

  if spec == "latest":
    root = Path(log_root)
    runs = [d for d in root.iterdir() if d.is_dir() and newest_in(d) is not None] if root.is_dir() else []
    if not runs:
      raise FileNotFoundError(f"--resume latest: no run folder with a model_<it>.pt checkpoint under {root.resolve()}")
    return newest_in(max(runs, key=lambda d: newest_in(d).stat().st_mtime))  # type: ignore[union-attr]
  path = Path(spec)
  if path.is_dir():
    found = newest_in(path)
    if found is None:
      raise FileNotFoundError(f"no model_<it>.pt checkpoint in {path.resolve()}")
    return found
  if not path.is_file():
    shipped = shipped_policies()
    if spec in shipped:
      return shipped[spec]
    names = ", ".join(shipped) or "none"
    raise FileNotFoundError(f"checkpoint not found: {path.resolve()} (nor a shipped policy of that name; shipped: {names})")
  return path


def _sync(device: torch.device | str) -> None:
  if torch.device(device).type == "cuda":
    torch.cuda.synchronize(device)


class AslamRunner(OnPolicyRunner):
  """OnPolicyRunner with the loop described in the module docstring.

  Args:
    env: an ``ActiveSlamEnv`` (any VecEnv works; episode statistics need ``consume_episode_stats``).
    train_cfg: the rsl-rl train_cfg dict (``aslam.rl.config.rsl_rl_cfg``).
    log_dir: run folder (tensorboard events and checkpoints); None writes nothing.
    device: torch device of the learner.
    infos: stored in every checkpoint (the resolved configuration, observation sizes).
    progress: called with each iteration's progress line (default: print).
    fast: the rollout's throughput variants (``TrainConfig.fast``: graph_policy, graph_env).
  """

  def __init__(
    self,
    env,
    train_cfg: dict,
    log_dir: str | None = None,
    device: str = "cpu",
    infos: dict | None = None,
    progress: Callable[[str], None] = print,
    fast=None,
  ):
    super().__init__(env, train_cfg, log_dir=log_dir, device=device)
    from aslam.rl.config import FastConfig

    self.fast: FastConfig = fast or FastConfig()
    """Throughput variants (``aslam.rl.fast``); the learner's are in the algorithm already."""
    self._policy_step = None
    self._env_step = None
    self.infos = infos or {}
    self.progress = progress
    self.last_stats: dict[str, float] = {}
    """The last iteration's logged scalars (tensorboard tag -> value)."""
    self.timings: dict[str, float] = {}
    """With ``learn(profile=True)``: seconds per stage summed over the iterations of the call."""
    self.critic_warmup_iterations = 0
    """The first this many iterations of each ``learn`` call update the critic only (``RunConfig.critic_warmup_iterations``)."""

  # --- the loop -----------------------------------------------------------------------------

  def learn(
    self, num_learning_iterations: int, init_at_random_ep_len: bool = False, profile: bool = False, time_limit_s: float | None = None
  ) -> None:
    """Runs ``num_learning_iterations`` PPO iterations after the completed ones.

    With ``time_limit_s`` the loop also stops, checkpointing as at the end, before an iteration
    that would end after ``time_limit_s`` seconds from the call (judged by the mean iteration so
    far; under torchrun rank 0 decides for all ranks).

    SIGTERM or SIGINT (a preempted machine, a scheduler, Ctrl-C) stops the loop the same way after
    the iteration in progress, so the checkpoint and its tensorboard events are written; a second
    signal interrupts at once (KeyboardInterrupt). Handlers are installed only in the main thread
    and restored on return.

    With ``profile`` the device is synchronized around each stage of every step (slower) and
    ``timings`` gets seconds for 'env' (sim + SLAM + reward + resets), 'policy' (action sampling
    and storage) and 'update' (returns + PPO epochs).
    """
    env, alg, cfg = self.env, self.alg, self.cfg
    if self.is_distributed:
      alg.broadcast_parameters()  # every rank starts from rank 0's weights
    if init_at_random_ep_len:
      env.episode_length_buf.copy_(torch.randint_like(env.episode_length_buf, high=int(env.max_episode_length)))
    obs = env.get_observations().to(self.device)
    alg.train_mode()
    if self.logger.writer is None and self.logger.log_dir is not None:
      self.logger.init_logging_writer()
    writer = self.logger.writer
    steps = cfg["num_steps_per_env"]
    start_it = self.current_learning_iteration
    total_it = start_it + num_learning_iterations
    self.timings = {"env": 0.0, "policy": 0.0, "update": 0.0}
    signalled: list[int] = []
    if hasattr(env, "on_iteration"):
      env.on_iteration(start_it)  # e.g. the layout curriculum, also after a resume
    previous = self._install_stop_handlers(signalled)
    try:
      self._loop(obs, start_it, total_it, steps, profile, time_limit_s, signalled, writer)
    finally:
      for sig, handler in previous.items():
        signal.signal(sig, handler)

  @staticmethod
  def _install_stop_handlers(signalled: list[int]) -> dict:
    """SIGTERM/SIGINT append to ``signalled`` (a second one raises KeyboardInterrupt); returns the old handlers."""
    if threading.current_thread() is not threading.main_thread():
      return {}

    def request_stop(signum, frame):
      if signalled:
        raise KeyboardInterrupt(f"second signal {signal.Signals(signum).name}")
      signalled.append(signum)

    return {sig: signal.signal(sig, request_stop) for sig in (signal.SIGTERM, signal.SIGINT)}

  def _loop(self, obs, start_it: int, total_it: int, steps: int, profile: bool, time_limit_s: float | None, signalled: list[int], writer) -> None:
    """The iterations of ``learn``: rollout, returns, PPO update, logs, checkpoints, stop checks."""
    env, alg, cfg = self.env, self.alg, self.cfg
    elapsed = 0.0
    saved_at = -1
    loop_start = time.perf_counter()
    for it in range(start_it, total_it):
      t0 = time.perf_counter()
      log_sum: torch.Tensor | None = None
      log_keys: list[str] = []
      with torch.inference_mode():
        rew_sum = torch.zeros((), device=self.device)
        ps = self._rollout_policy(obs)
        env_step = self._rollout_env()
        if ps is not None:
          ps.begin()
        for _ in range(steps):
          ta = time.perf_counter()
          actions = alg.act(obs) if ps is None else ps.act(obs)
          if profile:
            _sync(self.device)
          tb = time.perf_counter()
          obs, rewards, dones, extras = env_step(actions.to(env.device))
          if profile:
            _sync(self.device)
          tc = time.perf_counter()
          obs, rewards, dones = obs.to(self.device), rewards.to(self.device), dones.to(self.device)
          if ps is None and self._env_step is not None:
            obs = obs.clone()  # rsl-rl's act keeps a reference; the graph's output is overwritten next step
          if ps is None:
            alg.process_env_step(obs, rewards, dones, extras)
          else:
            ps.process(rewards, dones, extras["time_outs"].to(self.device))
          rew_sum += rewards.mean()
          log = extras.get("log")
          if log:
            vals = torch.stack([torch.as_tensor(v, device=self.device, dtype=torch.float32).reshape(()) for v in log.values()])
            if log_sum is None:
              log_keys, log_sum = list(log.keys()), torch.zeros_like(vals)
            log_sum += vals
          if profile:
            _sync(self.device)
            td = time.perf_counter()
            self.timings["policy"] += (tb - ta) + (td - tc)
            self.timings["env"] += tc - tb
        if ps is not None:
          ps.end()
        alg.compute_returns(obs)
      if cfg.get("check_for_nan", True):
        self._check_rollout()
      _sync(self.device)
      t1 = time.perf_counter()
      warmup = it - start_it < self.critic_warmup_iterations
      loss_dict = self._critic_only_update() if warmup else alg.update()
      if ps is not None:
        ps.after_update()
      _sync(self.device)
      t2 = time.perf_counter()
      if profile:
        self.timings["update"] += t2 - t1
      self.current_learning_iteration = it + 1
      if hasattr(env, "on_iteration"):
        env.on_iteration(it + 1)
      collect, learn = t1 - t0, t2 - t1
      elapsed += collect + learn
      ep = env.consume_episode_stats() if hasattr(env, "consume_episode_stats") else {}
      step_logs = dict(zip(log_keys, (log_sum / steps).tolist())) if log_sum is not None else {}
      scalars = self._scalars(loss_dict, ep, step_logs, float(rew_sum) / steps, collect, learn)
      self.last_stats = scalars
      if writer is not None:
        for k, v in scalars.items():
          writer.add_scalar(k, v, it + 1)
      done_it = it + 1 - start_it
      eta = elapsed / done_it * (total_it - it - 1)
      if self.gpu_global_rank == 0:
        self.progress(self._line(it + 1, total_it, scalars, eta))
      if writer is not None and (it + 1) % cfg["save_interval"] == 0:
        self.save(os.path.join(self.logger.log_dir, f"model_{it + 1}.pt"))
        saved_at = it + 1
      if it + 1 < total_it and self._should_stop(loop_start, done_it, time_limit_s, bool(signalled)):
        if self.gpu_global_rank == 0:
          why = f"signal {signal.Signals(signalled[0]).name}" if signalled else f"time limit of {time_limit_s:.0f} s"
          self.progress(f"{why}: stopping after iteration {it + 1}")
        break
    if writer is not None:
      if saved_at != self.current_learning_iteration:
        self.save(os.path.join(self.logger.log_dir, f"model_{self.current_learning_iteration}.pt"))
      writer.flush()

  def _critic_only_update(self) -> dict:
    """PPO's update with the actor frozen: its parameters (the action sd included) get no gradient, so
    Adam leaves them alone, and its observation normalizer is put back as it was; the critic learns
    from the same mini-batches and returns as in a normal update."""
    actor = self.alg.actor
    params = [p for p in actor.parameters() if p.requires_grad]
    norm = {k: v.clone() for k, v in actor.state_dict().items() if "normalizer" in k}
    for p in params:
      p.requires_grad_(False)
    try:
      loss = self.alg.update()
    finally:
      for p in params:
        p.requires_grad_(True)
      if norm:
        actor.load_state_dict(norm, strict=False)
    return loss

  def capture_errors(self) -> dict[str, str]:
    """Why a graphed rollout part ('graph_policy', 'graph_env') fell back to eager steps, for the parts built so far."""
    parts = (("graph_policy", self._policy_step), ("graph_env", self._env_step))
    return {name: part.capture_error for name, part in parts if part is not None and part.capture_error}

  def _rollout_policy(self, obs):
    """The graphed policy step (``fast.graph_policy``), built on first use; None: rsl-rl's act."""
    if not self.fast.graph_policy:
      return None
    if self._policy_step is None:
      from aslam.rl.fast import PolicyStep

      self._policy_step = PolicyStep(self.alg, obs, hidden_at_start=self.fast.hidden_at_start)
    return self._policy_step

  def _rollout_env(self):
    """``env.step``, or its captured graph (``fast.graph_env``, built on first use)."""
    if not self.fast.graph_env:
      return self.env.step
    if self._env_step is None:
      from aslam.env.graph import GraphedEnvStep

      self._env_step = GraphedEnvStep(self.env)
    return self._env_step.step

  def _should_stop(self, loop_start: float, done: int, limit_s: float | None, signalled: bool) -> bool:
    """A stop signal arrived, or one more iteration (at the mean duration so far) would end past ``limit_s``."""
    spent = time.perf_counter() - loop_start
    stop = signalled or (limit_s is not None and spent + spent / done > limit_s)
    if self.is_distributed:  # every rank must stop at the same iteration: rank 0 decides
      import torch.distributed as dist

      flag = torch.tensor([float(stop)], device=self.device)
      dist.broadcast(flag, src=0)
      stop = bool(flag.item())
    return stop

  def _check_rollout(self) -> None:
    """One host sync: the rollout's observations and rewards must be finite."""
    st = self.alg.storage
    bad = [k for k, v in st.observations.items() if not torch.isfinite(v).all()]
    if not torch.isfinite(st.rewards).all():
      bad.append("rewards")
    if bad:
      raise ValueError(f"non-finite values in the rollout: {bad} (a bug in the environment's step or reset)")

  def _scalars(self, loss: dict, ep: dict, step_logs: dict, mean_step_reward: float, collect: float, learn: float) -> dict[str, float]:
    n = self.env.num_envs * self.cfg["num_steps_per_env"]
    out = {f"Loss/{k}": float(v) for k, v in loss.items()}
    out["Loss/learning_rate"] = float(self.alg.learning_rate)
    out["Policy/mean_std"] = float(self.alg.get_policy().output_std.detach().mean())
    out["Perf/env_steps_per_s"] = n / (collect + learn)
    out["Perf/collect_steps_per_s"] = n / collect
    out["Perf/collection_time"] = collect
    out["Perf/learning_time"] = learn
    out["Train/mean_step_reward"] = mean_step_reward
    for k, v in step_logs.items():
      out[k if "/" in k else f"Step/{k}"] = v
    out["Episode/count"] = ep.get("episodes", 0.0)
    if ep.get("episodes", 0.0) > 0:
      for k, v in ep.items():
        if k != "episodes":
          out[f"Episode/{k}"] = v
      out["Train/mean_reward"] = ep["return"]
      out["Train/mean_episode_length"] = ep["length"]
    return out

  @staticmethod
  def _line(it: int, total: int, s: dict[str, float], eta: float) -> str:
    parts = [
      f"[{it}/{total}]",
      f"{s['Perf/env_steps_per_s']:,.0f} steps/s",
      f"collect {s['Perf/collection_time']:.2f}s update {s['Perf/learning_time']:.2f}s",
    ]
    if "Episode/return" in s:
      parts.append(f"return {s['Episode/return']:.1f} len {s['Episode/length']:.0f} cells {s['Episode/new_cells']:.1f}")
      parts.append(f"ATE {s['Episode/ate']:.3f} col {100 * s['Episode/collision']:.0f}%")
    else:
      parts.append(f"step reward {s['Train/mean_step_reward']:.3f} (no episode ended)")
    if "U/mean" in s:
      parts.append(f"U {s['U/mean']:.2f}")
    parts.append(f"ETA {datetime.timedelta(seconds=int(eta))}")
    return " | ".join(parts)

  def _configure_multi_gpu(self) -> None:
    """rsl-rl's multi-GPU set-up, also on the CPU (gloo) and with NVLink multicast off
    (aslam.rl.distributed)."""
    from aslam.rl.distributed import dist_info, init_process_group

    info = dist_info(required=False)
    self.gpu_world_size = info.world_size
    self.is_distributed = info.world_size > 1
    self.gpu_local_rank, self.gpu_global_rank = info.local_rank, info.rank
    if not self.is_distributed:
      self.cfg["multi_gpu"] = None
      return
    self.cfg["multi_gpu"] = {"global_rank": info.rank, "local_rank": info.local_rank, "world_size": info.world_size}
    if str(self.device).startswith("cuda") and str(self.device) != f"cuda:{info.local_rank}":
      raise ValueError(f"device {self.device} does not match local rank {info.local_rank} (expected cuda:{info.local_rank})")
    init_process_group(info, str(self.device))

  # --- checkpoints ----------------------------------------------------------------------------

  def save(self, path: str, infos: dict | None = None) -> None:
    """Writes the models, optimizer, completed iteration count and ``infos`` atomically."""
    saved = self.alg.save()
    saved["iter"] = self.current_learning_iteration
    saved["infos"] = infos if infos is not None else self.infos
    atomic_torch_save(saved, path)
    self.logger.save_model(path, self.current_learning_iteration)

  def load(self, path: str, load_cfg: dict | None = None, strict: bool = True, map_location: str | None = None) -> dict:
    """Loads a checkpoint written by ``save`` (iteration count included); returns its infos.

    Replaces ``OnPolicyRunner.load``, which unpickles with weights-only mode off (a checkpoint could
    run code): the dict is read with ``aslam.rl.checkpoint.load_checkpoint`` (weights only) and
    handed to the algorithm as rsl-rl does. ``load_cfg`` as rsl-rl's (None: actor, critic,
    optimizer and iteration count); CheckpointError naming the file if a needed entry is missing.
    """
    from aslam.rl.checkpoint import CheckpointError, load_checkpoint

    cfg = load_cfg if load_cfg is not None else {"actor": True, "critic": True, "optimizer": True, "iteration": True, "rnd": True}
    need = [k for k, flag in (("actor_state_dict", "actor"), ("critic_state_dict", "critic"), ("optimizer_state_dict", "optimizer")) if cfg.get(flag)]
    if cfg.get("iteration"):
      need.append("iter")
    data = load_checkpoint(path, map_location=map_location or str(self.device), require=need)
    try:
      load_iteration = self.alg.load(data, cfg, strict)
    except (RuntimeError, KeyError, ValueError) as e:
      first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
      raise CheckpointError(f"{path} does not fit this run's policy (another architecture or observation size?): {first}") from None
    if load_iteration:
      self.current_learning_iteration = int(data["iter"])
    return data.get("infos") or {}
