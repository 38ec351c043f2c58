"""``aslam imitate``: DAgger imitation of the frontier explorer by the map-aware recurrent policy.

The expert is ``aslam.agents.FrontierAgent``: it plans on the robot's own SLAM map and pose, exactly
what the learner's ``map`` observation is built from, so it holds no privileged information. Every
env step the expert labels the current state with its command (v, w), whoever drives. Who drives is
drawn per env every ``segment_steps`` steps: the expert with probability beta, else the learner's
deterministic (mean) command; beta falls linearly from ``beta_start`` to ``beta_end`` over
``beta_iterations`` iterations (Ross et al. 2011: beta = 1 is behaviour cloning, then the learner
visits the states its own mistakes lead to and the expert says what to do there).

Episodes run in lock-step: all envs start together on freshly drawn procedural training layouts
(``--scene procedural``: seeds disjoint from ``procedural:test``), run ``episode_steps`` steps (an
env that collides stands still and its steps stop counting), then all are reset.

One iteration = ``steps_per_iter`` env steps for all envs (a chunk), then ``updates_per_iter``
gradient steps on chunks drawn from the last ``buffer_chunks`` (the aggregated DAgger dataset; the
newest chunk always first). A chunk is replayed through the GRU from the learner's hidden state at
its start (truncated back-propagation through ``steps_per_iter`` steps); episodes are multiples of
chunks, so no chunk crosses a reset. The loss is on the actor's mean action mapped to (v, w) by the
training action space (the Gaussian's mean a, before the tanh mapping), against the raw action that
gives the expert's command:

    u = [2 v / v_max - 1, w / w_max] in [-1, 1]^2 (the command scaled to the box),
    L = mean_valid |a - atanh(clip(u_expert, +-target_clip))|^2_W,   W = diag(1, w_weight)

The expert's commands sit mostly on the box's edges (stop, full speed, full turn), which tanh reaches
only at an infinite action: clipped at 0.9 the targets stay finite, and an error in the raw action
space keeps its gradient where tanh saturates (an error on tanh(a) instead let the first updates
saturate the actor for good). The observation normalizer is updated from every chunk.

The output is an ordinary ``aslam train`` checkpoint (``model_<k>.pt``, k = 0 PPO iterations: actor
trained, critic and optimizer fresh) in ``<log_root>/<run_name>/``, with ``config.json`` and
tensorboard events (Imitate/loss, agreement with the expert, the mapped area of expert- and
learner-driven episodes, collisions; the same per iteration in ``imitate_log.json``). ``aslam train --resume <run folder> --variant map --scene
procedural ... --critic-warmup-iterations K`` then fine-tunes it with PPO and the paper's reward
(docs/imitation.md: the value function learns alone for the first K iterations, so the first
policy updates see a meaningful advantage instead of a random critic's).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import torch
import tyro
from tensordict import TensorDict

from aslam.agents import FrontierAgent, FrontierConfig
from aslam.env import ActiveSlamEnv
from aslam.env.config import ActionConfig, EnvConfig, action_to_command
from aslam.env.map_obs import MapObsConfig
from aslam.rl.checkpoint import load_checkpoint
from aslam.rl.config import PolicyConfig, PPOConfig, RunConfig, TrainConfig, resolve, rsl_rl_cfg, to_dict
from aslam.rl.runner import AslamRunner
from aslam.rl.train import checkpoint_infos
from aslam.sim import SimConfig
from aslam.sim.layouts import is_procedural, parse_procedural

__all__ = ["DaggerConfig", "ImitateConfig", "imitate", "command_target", "bc_loss", "action_target", "label_rollout", "Chunk"]


@dataclass(frozen=True)
class DaggerConfig:
  """The DAgger schedule and the behaviour-cloning optimization (see the module docstring)."""

  iterations: int = 400
  """DAgger iterations (chunks of steps_per_iter env steps for all envs, each followed by updates)."""
  steps_per_iter: int = 32
  """Env steps per chunk: the truncated back-propagation length of the GRU."""
  episode_steps: int = 640
  """Steps of one lock-step episode (a multiple of steps_per_iter), after which every env is reset."""
  segment_steps: int = 64
  """The driver (expert or learner) of each env is redrawn every this many steps."""
  beta_start: float = 1.0
  """Probability that the expert drives an env, at iteration 0."""
  beta_end: float = 0.1
  """... after beta_iterations."""
  beta_iterations: int = 200
  """Iterations of the linear beta decay."""
  buffer_chunks: int = 48
  """Chunks kept for training (the aggregated dataset; oldest dropped first)."""
  updates_per_iter: int = 4
  """Gradient steps per iteration, each on one chunk (the newest first, then random ones)."""
  learning_rate: float = 5e-4
  """Adam learning rate of the actor."""
  w_weight: float = 1.0
  """Weight of the turn-rate error against the speed error."""
  target_clip: float = 0.9
  """Scaled expert commands are clipped to [-target_clip, target_clip] before their inverse mapping: the
  frontier explorer mostly commands the box's edges, which tanh reaches only at an infinite action."""
  max_grad_norm: float = 1.0
  """Gradient norm clip."""
  agree_v: float = 0.1
  """Agreement: |v - v_expert| <= agree_v * v_max ..."""
  agree_w: float = 0.2
  """... and |w - w_expert| <= agree_w * w_max."""
  final_std: float = 0.2
  """The Gaussian's sd written into the checkpoint (the PPO fine-tuning's exploration noise; BC does not train it)."""

  def __post_init__(self) -> None:
    for name in ("iterations", "steps_per_iter", "episode_steps", "segment_steps", "buffer_chunks", "updates_per_iter", "beta_iterations"):
      if getattr(self, name) < 1:
        raise ValueError(f"dagger.{name} must be >= 1, got {getattr(self, name)}")
    if self.episode_steps % self.steps_per_iter:
      raise ValueError(f"dagger.episode_steps ({self.episode_steps}) must be a multiple of dagger.steps_per_iter ({self.steps_per_iter})")
    for name in ("beta_start", "beta_end"):
      if not 0.0 <= getattr(self, name) <= 1.0:
        raise ValueError(f"dagger.{name} must be in [0, 1], got {getattr(self, name)}")
    if not 0.0 < self.target_clip <= 1.0:
      raise ValueError(f"dagger.target_clip must be in (0, 1], got {self.target_clip}")
    for name in ("learning_rate", "max_grad_norm", "agree_v", "agree_w", "final_std", "w_weight"):
      v = getattr(self, name)
      if not (math.isfinite(v) and v > 0):
        raise ValueError(f"dagger.{name} must be a finite number > 0, got {v}")

  def beta(self, iteration: int) -> float:
    f = min(1.0, max(iteration, 0) / self.beta_iterations)
    return self.beta_start + (self.beta_end - self.beta_start) * f


def _imitate_env() -> EnvConfig:
  # collision_range 0: an episode ends on physical contact only, as in the evaluation. The paper's 0.3 m
  # lidar criterion (the PPO default) would end most expert-driven episodes too (the expert keeps 0.22 m
  # from walls), so the final phase of an episode (map complete: turn, then stop) would never be seen.
  return EnvConfig(
    sim=SimConfig(scene="procedural", num_envs=None),
    variant="map",
    map_obs=MapObsConfig(frontier_hint=True),
    privileged_critic=True,
    collision_range=0.0,
    action=ActionConfig(v_deadband=0.04),
  )


@dataclass(frozen=True)
class ImitateConfig:
  """One imitation run (``aslam imitate``)."""

  dagger: DaggerConfig = field(default_factory=DaggerConfig)
  """Schedule and optimization."""
  expert: FrontierConfig = field(default_factory=FrontierConfig)
  """The frontier explorer that labels every state."""
  env: EnvConfig = field(default_factory=_imitate_env)
  """Environment (the map variant on procedural training layouts by default; flags --scene, --num-envs,
  --seed, --device). It is also the configuration stored in the checkpoint for PPO fine-tuning."""
  policy: PolicyConfig = field(default_factory=PolicyConfig)
  """Actor-critic architecture."""
  ppo: PPOConfig = field(default_factory=PPOConfig)
  """PPO settings stored with the checkpoint (its fine-tuning's defaults)."""
  log_root: str = "runs"
  """Folder holding one sub-folder per run."""
  run_name: str = ""
  """Run folder name; empty: <date>_<time>_imitate_<scene>."""
  save_interval: int = 50
  """Write a checkpoint every this many iterations (and at the end)."""
  time_limit_min: float = 0.0
  """Stop (checkpointing) before an iteration that would end past this many minutes; 0: none."""
  stop_at: float = 0.0
  """Unix time (s) by which the run must have stopped (checkpointing as at the end); 0: none (tools/gpu/map.sh)."""
  resume: bool = False
  """Continue the DAgger of ``run_name``: its model_0.pt's actor (normalizer included) and iteration count;
  the optimizer and the aggregated dataset start empty, beta goes on from that iteration."""

  def __post_init__(self) -> None:
    if self.env.variant != "map":
      raise ValueError(f"aslam imitate trains the map variant (--variant map), got {self.env.variant!r}")
    scene = str(self.env.sim.scene)
    if is_procedural(scene) and parse_procedural(scene, self.env.sim.layouts)[0] == "test":
      raise ValueError(f"aslam imitate trains on procedural training layouts (--scene procedural[:train[:N]]), never on the held-out {scene!r}")
    if self.save_interval < 1:
      raise ValueError(f"save_interval must be >= 1, got {self.save_interval}")
    if not (math.isfinite(self.time_limit_min) and self.time_limit_min >= 0):
      raise ValueError(f"time_limit_min must be >= 0 (0: none), got {self.time_limit_min}")


def command_target(cmd: torch.Tensor, action: ActionConfig) -> torch.Tensor:
  """Commands (..., 2) (v, w) scaled to the action box: [2 v / v_max - 1, w / w_max] in [-1, 1]^2."""
  return torch.stack([2.0 * cmd[..., 0] / action.v_max - 1.0, cmd[..., 1] / action.w_max], dim=-1).clamp(-1.0, 1.0)


@dataclass
class Chunk:
  """steps_per_iter steps of all envs: what one BC update replays."""

  obs: TensorDict
  """(T, N, ...) observations (the actor's groups)."""
  target: torch.Tensor
  """(T, N, 2) expert commands scaled by ``command_target``."""
  valid: torch.Tensor
  """(T, N) the env was running (not collided) at that step."""
  hidden: torch.Tensor
  """(layers, N, H) the learner's GRU state at the chunk's first step (zero at an episode start)."""


def action_target(target: torch.Tensor, action: ActionConfig, clip: float) -> torch.Tensor:
  """The raw action whose command is the scaled ``target`` clipped to +-``clip``: atanh for the tanh
  mapping, the value itself for 'clip' (the inverse of ``action_to_command`` on the open box)."""
  t = target.clamp(-clip, clip)
  return torch.atanh(t) if action.mode == "tanh" else t


def bc_loss(actor, chunk: Chunk, action: ActionConfig, w_weight: float = 1.0, target_clip: float = 0.9) -> tuple[torch.Tensor, torch.Tensor]:
  """(loss, scaled learner commands (T, N, 2)) of ``actor`` replayed over ``chunk``: the squared error of
  the actor's mean action against ``action_target`` of the expert's command, in the training action
  space (see the module docstring), averaged over the valid steps."""
  t, n = chunk.valid.shape
  masks = torch.ones((t, n), dtype=torch.bool, device=chunk.valid.device)
  mean = actor(chunk.obs, masks=masks, hidden_state=chunk.hidden)  # (T, N, 2) raw Gaussian means
  u = command_target(action_to_command(mean.reshape(-1, 2), action), action).view(t, n, 2)
  err = (mean - action_target(chunk.target, action, target_clip)).square()
  per = err[..., 0] + w_weight * err[..., 1]
  valid = chunk.valid.float()
  return (per * valid).sum() / valid.sum().clamp_min(1.0), u


def label_rollout(env: ActiveSlamEnv, expert: FrontierAgent, actor, steps: int) -> Chunk:
  """A fresh episode of ``steps`` steps driven by ``expert``, every state labelled by it: held-out data
  for ``bc_loss`` (the hidden state is the episode start's zero; ``actor`` gives its size and groups)."""
  env.reset()
  expert.reset(env)
  n, dev = env.num_envs, env.device
  groups = list(actor.obs_groups) + list(getattr(actor, "obs_groups_2d", []))
  active = torch.ones(n, dtype=torch.bool, device=dev)
  obs_steps, targets, valids = [], [], []
  for _ in range(steps):
    obs = env.get_observations()
    cmd = expert.act(env).to(dev, torch.float32)
    obs_steps.append(obs)
    targets.append(command_target(cmd, env.cfg.action))
    valids.append(active.clone())
    env.step_command(cmd * active[:, None])
    active &= ~env.terminated
  rnn = actor.rnn.rnn
  stacked = TensorDict({g: torch.stack([o[g] for o in obs_steps]) for g in groups}, batch_size=[steps, n], device=dev)
  return Chunk(
    obs=stacked, target=torch.stack(targets), valid=torch.stack(valids), hidden=torch.zeros(rnn.num_layers, n, rnn.hidden_size, device=dev)
  )


class EnvPlanner:
  """The expert when the env runs the frontier planner itself (``map_obs.frontier_hint``): its command
  for the current state, planned once per step by the env (``ActiveSlamEnv.planner``), which also
  restarts it with the env's resets; the same labels as a separate ``FrontierAgent``, at half the cost."""

  def __init__(self, env: ActiveSlamEnv, cfg: FrontierConfig):
    if cfg != env.planner.cfg:
      raise ValueError("with --env.map-obs.frontier-hint the expert is the env's own planner: leave the --expert.* options at their defaults")
    self.cfg = env.planner.cfg

  def reset(self, env: ActiveSlamEnv, env_ids: torch.Tensor | None = None) -> None:
    """Nothing: the env restarted its planner with its own reset."""

  def act(self, env: ActiveSlamEnv) -> torch.Tensor:
    return env.planner.cmd.clone()


def _train_config(cfg: ImitateConfig, run_name: str) -> TrainConfig:
  run = RunConfig(log_root=cfg.log_root, run_name=run_name, save_interval=cfg.save_interval)
  return TrainConfig(run=run, env=cfg.env, policy=cfg.policy, ppo=cfg.ppo)


def imitate(cfg: Annotated[ImitateConfig, tyro.conf.arg(name="")]) -> Path:
  """DAgger imitation of the frontier explorer by the map policy; writes an ``aslam train`` checkpoint. Returns the run folder."""
  from torch.utils.tensorboard import SummaryWriter

  from aslam.safety import check_writable, clean_stale_tmp

  d = cfg.dagger
  name = cfg.run_name or f"{datetime.datetime.now():%Y-%m-%d_%H-%M-%S}_imitate_{Path(cfg.env.sim.scene).stem}"
  run_dir = Path(cfg.log_root) / name
  if cfg.resume and not (run_dir / "model_0.pt").is_file():
    raise FileNotFoundError(f"--resume: no imitation checkpoint {run_dir / 'model_0.pt'} (pass the --run-name of an aslam imitate run)")
  if not cfg.resume and run_dir.exists() and any(run_dir.glob("model_*.pt")):
    raise FileExistsError(f"run folder {run_dir} already holds checkpoints: pick another --run-name, or --resume it")
  check_writable(run_dir, "run folder")
  tcfg = resolve(_train_config(cfg, name))
  torch.manual_seed(tcfg.seed)
  env = ActiveSlamEnv(dataclasses.replace(tcfg.env, auto_reset=False))
  runner = AslamRunner(
    env, rsl_rl_cfg(tcfg, privileged=env.privileged_dim > 0), log_dir=str(run_dir), device=str(env.device), infos=checkpoint_infos(tcfg, env)
  )
  run_dir.mkdir(parents=True, exist_ok=True)
  clean_stale_tmp(run_dir)
  _write_json(run_dir / "config.json", {"imitate": to_dict(cfg), "train": to_dict(tcfg)})
  print(
    f"run folder {run_dir} | {env.num_envs} envs on {env.device} | scene {tcfg.scene} | DAgger x {d.iterations} iterations of {d.steps_per_iter} steps"
  )
  actor = runner.alg.actor
  first = 0
  if cfg.resume:
    runner.load(str(run_dir / "model_0.pt"), load_cfg={"actor": True})
    prior = load_checkpoint(run_dir / "model_0.pt").get("infos", {}).get("imitate") or {}
    first = int(prior.get("iteration", 0)) if isinstance(prior, dict) else 0
    print(f"resumed the DAgger of {run_dir} after iteration {first}")
  groups = list(actor.obs_groups) + list(actor.obs_groups_2d)
  opt = torch.optim.Adam(actor.parameters(), lr=d.learning_rate)
  expert = FrontierAgent(cfg.expert) if env.planner is None else EnvPlanner(env, cfg.expert)
  action = tcfg.env.action
  dev, n = env.device, env.num_envs
  gen = torch.Generator(device=dev)
  gen.manual_seed(tcfg.seed + 4049)
  writer = SummaryWriter(log_dir=str(run_dir))
  buffer: list[Chunk] = []
  log_path = run_dir / "imitate_log.json"
  history: list[dict] = json.loads(log_path.read_text()).get("iterations", []) if cfg.resume and log_path.is_file() else []
  ep = _Episode(env, expert, actor, n, dev)
  start = time.perf_counter()
  limit = 60.0 * cfg.time_limit_min if cfg.time_limit_min > 0 else None
  if cfg.stop_at > 0:
    left = cfg.stop_at - time.time()
    limit = left if limit is None else min(limit, left)
  it = first - 1
  done = 0
  try:
    for it in range(first, d.iterations):
      t0 = time.perf_counter()
      beta = d.beta(it)
      chunk, stats = _collect(env, expert, actor, ep, d, beta, gen, action, groups)
      actor.update_normalization(TensorDict({g: chunk.obs[g].flatten(0, 1) for g in actor.obs_groups}, batch_size=[chunk.valid.numel()]))
      buffer.append(chunk)
      del buffer[: max(0, len(buffer) - d.buffer_chunks)]
      losses = []
      for u in range(d.updates_per_iter):
        c = buffer[-1] if u == 0 else buffer[int(torch.randint(len(buffer), (1,), generator=gen, device=dev))]
        loss, _ = bc_loss(actor, c, action, d.w_weight, d.target_clip)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(actor.parameters(), d.max_grad_norm)
        opt.step()
        losses.append(loss.item())
      stats["loss"] = losses[0]  # on the newest chunk before this iteration's updates: a held-out loss
      stats["loss_after"] = losses[-1]
      stats["beta"] = beta
      stats["seconds"] = time.perf_counter() - t0
      for k, v in stats.items():
        writer.add_scalar(f"Imitate/{k}", v, it + 1)
      history.append({"iteration": it + 1, **stats})
      done += 1
      elapsed = time.perf_counter() - start
      eta = elapsed / done * (d.iterations - it - 1)
      print(_line(it + 1, d.iterations, stats, n * d.steps_per_iter / stats["seconds"], eta), flush=True)
      if (it + 1) % cfg.save_interval == 0 and it + 1 < d.iterations:
        _save(runner, actor, d, run_dir / "model_0.pt", it + 1)
      if limit is not None and it + 1 < d.iterations and elapsed + elapsed / done > limit:
        print(f"time limit of {limit:.0f} s: stopping after iteration {it + 1}")
        break
  finally:
    writer.flush()
    writer.close()
    _write_json(run_dir / "imitate_log.json", {"iterations": history})
  _save(runner, actor, d, run_dir / "model_0.pt", it + 1)
  print(f"checkpoint {run_dir / 'model_0.pt'} (DAgger, {it + 1} iterations, {(it + 1) * n * d.steps_per_iter:,} labelled env-steps)")
  print(
    f"fine-tune with PPO: aslam train --resume {run_dir} --variant map --scene {tcfg.scene} --env.privileged-critic --critic-warmup-iterations 20"
  )
  return run_dir


def _save(runner: AslamRunner, actor, d: DaggerConfig, path: Path, iteration: int) -> None:
  """The checkpoint after ``iteration`` DAgger iterations, with the Gaussian's sd set to ``final_std``
  (what PPO fine-tuning explores with)."""
  runner.infos["imitate"] = {"iteration": int(iteration)}
  dist = actor.distribution
  with torch.no_grad():
    for pname, p in dist.named_parameters():
      if "std" in pname:
        p.fill_(math.log(d.final_std) if "log" in pname else d.final_std)
  runner.save(str(path))


class _Episode:
  """Lock-step episode state: step counter, running envs, drivers, and the episode's statistics."""

  def __init__(self, env: ActiveSlamEnv, expert: FrontierAgent, actor, n: int, dev: torch.device):
    self.env, self.expert, self.actor = env, expert, actor
    self.t = 0
    self.active = torch.ones(n, dtype=torch.bool, device=dev)
    self.by_expert = torch.ones(n, dtype=torch.bool, device=dev)
    self.expert_share = torch.zeros(n, device=dev)
    self.start()

  def start(self) -> None:
    self.env.reset()
    self.expert.reset(self.env)
    self.actor.reset()
    self.t = 0
    self.active.fill_(True)
    self.expert_share.zero_()

  def mapped_area(self) -> torch.Tensor:
    """(N,) m^2 of free cells in each env's own SLAM map."""
    slam = self.env.slam
    free = (slam.logodds < -self.expert.cfg.free_threshold).flatten(1).sum(1).float()
    return free * slam.resolution**2


def _collect(env, expert, actor, ep: _Episode, d: DaggerConfig, beta: float, gen, action: ActionConfig, groups: list[str]) -> tuple[Chunk, dict]:
  """One chunk: steps_per_iter steps of all envs, each labelled by the expert (see the module docstring)."""
  n, t_len, dev = env.num_envs, d.steps_per_iter, env.device
  hs = actor.get_hidden_state()
  hidden = hs.detach().clone() if hs is not None else torch.zeros(actor.rnn.rnn.num_layers, n, actor.rnn.rnn.hidden_size, device=dev)
  obs_steps, targets, valids, learner_u = [], [], [], []
  for _ in range(t_len):
    if ep.t % d.segment_steps == 0:
      ep.by_expert = torch.rand(n, generator=gen, device=dev) < beta
    obs = env.get_observations()
    with torch.no_grad():
      mean = actor(obs)
    learner_cmd = action_to_command(mean, action)
    expert_cmd = expert.act(env).to(dev, torch.float32)
    obs_steps.append(obs)
    targets.append(command_target(expert_cmd, action))
    valids.append(ep.active.clone())
    learner_u.append(command_target(learner_cmd, action))
    cmd = torch.where(ep.by_expert[:, None], expert_cmd, learner_cmd) * ep.active[:, None]
    ep.expert_share += ep.by_expert.float() * ep.active.float()
    env.step_command(cmd)
    ep.active &= ~env.terminated
    ep.t += 1
  stacked = TensorDict({g: torch.stack([o[g] for o in obs_steps]) for g in groups}, batch_size=[t_len, n], device=dev)
  chunk = Chunk(obs=stacked, target=torch.stack(targets), valid=torch.stack(valids), hidden=hidden)
  # agreement of the learner's rollout commands with the expert's labels (before this chunk's updates)
  lu, tg, vm = torch.stack(learner_u), chunk.target, chunk.valid
  agree = ((lu[..., 0] - tg[..., 0]).abs() <= 2 * d.agree_v) & ((lu[..., 1] - tg[..., 1]).abs() <= d.agree_w)
  stats = {"agreement": float((agree & vm).sum() / vm.sum().clamp_min(1)), "running": float(ep.active.float().mean())}
  if ep.t >= d.episode_steps or (ep.t % d.segment_steps == 0 and not bool(ep.active.any())):
    area = ep.mapped_area()
    share = ep.expert_share / ep.t
    mostly_expert = share >= 0.5
    stats["episode_mapped_m2"] = float(area.mean())
    if bool(mostly_expert.any()):
      stats["episode_mapped_m2_expert"] = float(area[mostly_expert].mean())
    if bool((~mostly_expert).any()):
      stats["episode_mapped_m2_learner"] = float(area[~mostly_expert].mean())
      stats["episode_collision_learner"] = float((~ep.active[~mostly_expert]).float().mean())
    stats["episode_collision"] = float((~ep.active).float().mean())
    ep.start()
  return chunk, stats


def _line(it: int, total: int, s: dict, steps_per_s: float, eta: float) -> str:
  parts = [
    f"[{it}/{total}]",
    f"{steps_per_s:,.0f} steps/s",
    f"beta {s['beta']:.2f}",
    f"loss {s['loss']:.4f} -> {s['loss_after']:.4f}",
    f"agree {100 * s['agreement']:.0f}%",
  ]
  if "episode_mapped_m2" in s:
    part = f"episode: mapped {s['episode_mapped_m2']:.1f} m2"
    if "episode_mapped_m2_learner" in s:
      part += f" (learner-driven {s['episode_mapped_m2_learner']:.1f}, collisions {100 * s['episode_collision_learner']:.0f}%)"
    parts.append(part)
  parts.append(f"ETA {datetime.timedelta(seconds=int(eta))}")
  return " | ".join(parts)


def _write_json(path: Path, data: dict) -> None:
  tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
  tmp.write_text(json.dumps(data, indent=2))
  os.replace(tmp, path)
