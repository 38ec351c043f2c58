"""Training configuration: the paper's PPO + GRU defaults as typed dataclasses, and their
translation into the rsl-rl 5.x ``train_cfg`` dict.

Defaults (release, docs/training.md): one GRU layer of 256, MLP [256, 256] ELU, initial action
sd 0.1, observation normalization; 512 steps per env per iteration, 500 iterations, lr 3e-4
fixed, gamma 0.999, GAE lambda 0.95, clip 0.2, entropy 0.005, 4 epochs, 25 mini-batches,
grad norm 0.5.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import tyro

from aslam.env.config import EnvConfig
from aslam.sim import SimConfig, default_device, default_num_envs

__all__ = ["PolicyConfig", "PPOConfig", "FastConfig", "RunConfig", "TrainConfig", "train_config", "resolve", "rsl_rl_cfg", "to_dict", "from_dict"]


@dataclass(frozen=True)
class PolicyConfig:
  rnn_type: Literal["gru"] = "gru"
  """Recurrent cell of actor and critic (GRU only: the exported actor carries one hidden state)."""
  rnn_hidden_dim: int = 256
  """Hidden size of the recurrent layer(s)."""
  rnn_num_layers: int = 1
  """Stacked recurrent layers."""
  hidden_dims: tuple[int, ...] = (256, 256)
  """MLP layers after the recurrent layer."""
  activation: str = "elu"
  """MLP activation (rsl-rl names: elu, relu, tanh, ...)."""
  init_std: float = 0.1
  """Initial sd of the Gaussian action distribution (learned, state independent)."""
  obs_normalization: bool = True
  """Running mean / sd normalization of the observations (part of the exported actor)."""
  critic_recurrent: bool = True
  """The critic has its own recurrent layer (False: an MLP critic)."""
  cnn_channels: tuple[int, ...] = (16, 32, 32)
  """Map variant: output channels of the map encoder's convolutions (rsl-rl's CNN, ELU)."""
  cnn_kernels: tuple[int, ...] = (5, 3, 3)
  """Map variant: kernel size of each convolution."""
  cnn_strides: tuple[int, ...] = (2, 2, 2)
  """Map variant: stride of each convolution (32 x 32 crops -> 32 x 2 x 2 = 128 features)."""

  def __post_init__(self) -> None:
    if not (len(self.cnn_channels) == len(self.cnn_kernels) == len(self.cnn_strides) >= 1):
      raise ValueError(
        f"policy.cnn_channels, cnn_kernels and cnn_strides need one entry per layer, got {self.cnn_channels}, {self.cnn_kernels}, {self.cnn_strides}"
      )


@dataclass(frozen=True)
class PPOConfig:
  learning_rate: float = 3e-4
  """Adam learning rate."""
  schedule: Literal["fixed", "adaptive"] = "fixed"
  """'fixed' learning rate, or rsl-rl's KL-adaptive schedule."""
  desired_kl: float = 0.01
  """Target KL of the adaptive schedule."""
  gamma: float = 0.999
  """Discount factor."""
  lam: float = 0.95
  """GAE lambda."""
  clip_param: float = 0.2
  """PPO ratio clip (also the value clip)."""
  entropy_coef: float = 0.005
  """Entropy bonus coefficient."""
  value_loss_coef: float = 1.0
  """Value loss coefficient."""
  num_learning_epochs: int = 4
  """Passes over the rollout per iteration."""
  num_mini_batches: int = 25
  """Mini-batches per epoch; recurrent batches split the envs, so at most num_envs (clamped)."""
  max_grad_norm: float = 0.5
  """Gradient norm clip."""
  use_clipped_value_loss: bool = True
  """Clipped value loss as in PPO2."""
  normalize_advantage_per_mini_batch: bool = False
  """Normalize advantages per mini-batch instead of over the whole rollout."""


@dataclass(frozen=True)
class FastConfig:
  """Throughput variants of the learner and the rollout (issue 19, ``aslam.rl.fast``). Each computes
  the same PPO (same loss, epochs, mini-batches and samples); the ones marked exact give the same
  parameters as the default path on the CPU (tests/test_fast.py), the precision ones do not."""

  graph_policy: bool = False
  """Exact. The rollout's action sampling and transition storage (rsl-rl's act + process_env_step)
  as two replayed CUDA graphs writing the rollout storage at a device-side step index (no
  per-step Python tensor bookkeeping); eager on the CPU."""
  graph_env: bool = False
  """Exact. ``env.step`` as the sim's own graph plus one captured CUDA graph of everything after it
  (SLAM, U / reward, resets, observation; ``aslam.env.graph.GraphedEnvStep``); the sim's overflow
  check runs between replays."""
  sync_free_update: bool = False
  """Exact. The PPO update without a host sync per mini-batch: trajectories are padded and unpadded
  by index (one sync per update for the trajectory counts instead of boolean masks per
  mini-batch) and the logged losses are summed on the device."""
  packed_gru: bool = False
  """Exact up to rounding (needs sync_free_update). The recurrent mini-batches run the GRU on packed
  sequences (cuDNN skips the padding) instead of padded ones."""
  hidden_at_start: bool = False
  """Exact (needs graph_policy and sync_free_update). The rollout keeps each env's recurrent states
  at the rollout's start only, not at every step (rsl-rl stores 2 x 256 floats per env-step and reads
  them only at trajectory starts, where they are the rollout-start state or, after an episode end,
  zero): 1 MB less per env at 512 steps."""
  tf32: bool = False
  """Precision. TF32 tensor-core matmuls and cuDNN for the float32 learner (10-bit mantissa products)."""
  bf16: bool = False
  """Precision. rsl-rl's mixed precision: the update's forward pass and loss under bfloat16 autocast."""
  compile: str = ""
  """torch.compile mode for actor and critic ('' off; 'default' or 'max-autotune-no-cudagraphs')."""

  def __post_init__(self) -> None:
    if self.hidden_at_start and not (self.graph_policy and self.sync_free_update):
      raise ValueError("fast.hidden_at_start needs fast.graph_policy and fast.sync_free_update (aslam's rollout writer and mini-batch generator)")
    if self.packed_gru and not self.sync_free_update:
      raise ValueError("fast.packed_gru needs fast.sync_free_update (the packed GRU runs in aslam's mini-batch generator)")
    if self.compile and (self.graph_policy or self.compile not in ("default", "max-autotune-no-cudagraphs")):
      raise ValueError(f"fast.compile={self.compile!r}: use 'default' or 'max-autotune-no-cudagraphs', and not with fast.graph_policy")


@dataclass(frozen=True)
class RunConfig:
  """How long a training (or fine-tune) invocation runs and where it writes (its CLI flags carry no prefix)."""

  iterations: int = 500
  """PPO iterations to run in this invocation (a resumed run adds them to the checkpoint's count)."""
  steps_per_env: int = 512
  """Rollout length per env per iteration."""
  time_limit_min: float = 0.0
  """Stop (checkpointing as at the end) before an iteration that would end past this many minutes
  of training; 0: no limit, run all ``iterations``."""
  stop_at: float = 0.0
  """Unix time (s) by which training must have stopped: the run stops, checkpointing as at the end,
  before an iteration that would end later (judged like ``time_limit_min``); 0: none. For
  preemptible machines whose scheduler names a deadline (tools/gpu/paper.sh)."""
  save_interval: int = 50
  """Write model_<it>.pt every this many iterations (and always at the end)."""
  log_root: str = "runs"
  """Folder holding one sub-folder per run."""
  run_name: str = ""
  """Run folder name; empty: <date>_<time>_<scene>_<variant> (fine-tune: <date>_<time>_finetune_<external>)."""
  init_at_random_ep_len: bool = True
  """Start the first episodes at random lengths so that time-outs do not all fall on one step."""
  critic_warmup_iterations: int = 0
  """The first this many iterations of this invocation update the critic only (the actor, its action
  sd and its observation normalizer stay as loaded): the value-function warm-up of a policy that
  comes from imitation (``aslam imitate``), so that the first policy updates see a trained critic's
  advantages, not a random one's."""

  def __post_init__(self) -> None:
    if self.critic_warmup_iterations < 0:
      raise ValueError(f"critic_warmup_iterations must be >= 0, got {self.critic_warmup_iterations}")
    if self.iterations < 1 or self.steps_per_env < 1 or self.save_interval < 1:
      raise ValueError(f"iterations, steps_per_env and save_interval must be >= 1, got {self.iterations}, {self.steps_per_env}, {self.save_interval}")
    if not self.time_limit_min >= 0:
      raise ValueError(f"time_limit_min must be >= 0 (0: no limit), got {self.time_limit_min}")
    if not self.stop_at >= 0:
      raise ValueError(f"stop_at must be a Unix time >= 0 (0: none), got {self.stop_at}")


def _train_env() -> EnvConfig:
  return EnvConfig(sim=SimConfig(num_envs=None))


@dataclass(frozen=True)
class TrainConfig:
  """One training run. Every setting is stored once: the scene, the number of envs, the seed, the
  device and the variant live in ``env`` (flags --scene, --num-envs, --seed, --device, --variant);
  ``resolve`` only fills the automatic choices (device None, num_envs None) and the rank offset of
  the seed under torchrun."""

  run: Annotated[RunConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=RunConfig)
  """Length and output of this invocation (flags without prefix: --iterations, --log-root, ...)."""
  resume: str | None = None
  """Continue from a checkpoint: a model_<it>.pt path, a run folder (its newest checkpoint), or 'latest'
  (the newest checkpoint under log_root). The run continues in the checkpoint's folder."""
  bench: int = 0
  """If > 0: no training; run this many iterations and print env-steps/s per stage."""
  distributed: bool = False
  """Multi-GPU training under torchrun (aslam.rl.distributed): one rank per GPU, each with its own
  num_envs worlds, seeds offset by 1000 * rank; rank 0 logs and checkpoints."""
  env: EnvConfig = field(default_factory=_train_env)
  """Environment; env.sim.num_envs None: 4096 on CUDA, 4 on CPU (aslam.sim.default_num_envs). The seed
  env.sim.seed also seeds the policy initialization and (plus env.toy_slam.seed) the toy SLAM."""
  policy: PolicyConfig = field(default_factory=PolicyConfig)
  """Actor-critic architecture."""
  ppo: PPOConfig = field(default_factory=PPOConfig)
  """PPO hyper-parameters."""
  fast: FastConfig = field(default_factory=FastConfig)
  """Throughput variants (all off: rsl-rl's PPO as is)."""

  @property
  def scene(self) -> str:
    return self.env.sim.scene

  @property
  def num_envs(self) -> int | None:
    return self.env.sim.num_envs

  @property
  def seed(self) -> int:
    return self.env.sim.seed

  @property
  def device(self) -> str | None:
    return self.env.sim.device

  @property
  def variant(self) -> str:
    return self.env.variant


def train_config(
  scene: str = "env1",
  num_envs: int | None = None,
  seed: int = 0,
  device: str | None = None,
  variant: Literal["uncertainty", "exploratory"] = "uncertainty",
  slam: Literal["warp", "toy"] = "warp",
  **fields: Any,
) -> TrainConfig:
  """A TrainConfig from the common settings; ``fields`` are RunConfig fields (iterations, ...) or
  TrainConfig fields (resume, policy, ppo, ...)."""
  run_names = {f.name for f in dataclasses.fields(RunConfig)}
  run = RunConfig(**{k: v for k, v in fields.items() if k in run_names})
  rest = {k: v for k, v in fields.items() if k not in run_names}
  env = rest.pop("env", EnvConfig())
  sim = dataclasses.replace(env.sim, scene=scene, num_envs=num_envs, seed=seed, device=device)
  return TrainConfig(run=run, env=dataclasses.replace(env, sim=sim, variant=variant, slam=slam), **rest)


def resolve(cfg: TrainConfig, device: str | None = None) -> TrainConfig:
  """Fills the automatic choices: the device (``device``, else env.sim.device, else CUDA when
  present), num_envs (None: 4096 on CUDA, 4 on CPU) and, under torchrun, the rank's seed offset."""
  sim = cfg.env.sim
  if device is None:
    device = sim.device
  seed = sim.seed
  if cfg.distributed:
    from aslam.rl.distributed import SEED_STRIDE, dist_info, rank_device

    info = dist_info()
    device = rank_device(info, device)
    seed = sim.seed + SEED_STRIDE * info.rank
  if device is None:
    device = default_device()
  num_envs = sim.num_envs if sim.num_envs is not None else default_num_envs(device)
  if num_envs < 1:
    raise ValueError(f"num_envs must be >= 1, got {num_envs}")
  sim = dataclasses.replace(sim, num_envs=num_envs, seed=seed, device=device)
  return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, sim=sim))


def rsl_rl_cfg(cfg: TrainConfig, privileged: bool) -> dict[str, Any]:
  """The rsl-rl 5.x ``train_cfg`` dict for a resolved ``cfg``."""
  p, o = cfg.policy, cfg.ppo
  n = cfg.num_envs or 1
  run = cfg.run
  mini_batches = min(o.num_mini_batches, n)
  common = {
    "hidden_dims": list(p.hidden_dims),
    "activation": p.activation,
    "obs_normalization": p.obs_normalization,
  }
  rnn = {"rnn_type": p.rnn_type, "rnn_hidden_dim": p.rnn_hidden_dim, "rnn_num_layers": p.rnn_num_layers}
  rnn_class = "aslam.rl.models:RNNModel"  # rsl-rl's RNNModel with a sync-free episode reset
  groups = ["policy"]
  if cfg.env.use_map:  # the map crops through a CNN encoder into the GRU (aslam.rl.models.MapRNNModel)
    rnn_class = "aslam.rl.models:MapRNNModel"
    groups = ["policy", "map"]
    rnn["cnn_cfg"] = {
      "output_channels": list(p.cnn_channels),
      "kernel_size": list(p.cnn_kernels),
      "stride": list(p.cnn_strides),
      "activation": p.activation,
    }
  actor = {
    "class_name": rnn_class,
    **common,
    **rnn,
    "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": p.init_std, "std_type": "scalar"},
  }
  if not p.critic_recurrent and cfg.env.use_map:
    raise ValueError("the map variant needs a recurrent critic (policy.critic_recurrent): its map encoder lives in the recurrent model")
  critic = {"class_name": rnn_class, **common, **rnn} if p.critic_recurrent else {"class_name": "MLPModel", **common}
  f = cfg.fast
  if cfg.env.use_map and (f.sync_free_update or f.graph_policy):
    raise ValueError("fast.sync_free_update and fast.graph_policy do not support the map variant's 2D observations yet")
  if cfg.env.use_map and cfg.env.map_obs.frontier_hint and f.graph_env:
    raise ValueError("fast.graph_env cannot capture the env step with map_obs.frontier_hint: the frontier planner reads the device from the host")
  algorithm: dict[str, Any] = {"class_name": "PPO"}
  if f.sync_free_update or f.graph_policy:
    algorithm = {"class_name": "aslam.rl.fast:FastPPO", "sync_free_update": f.sync_free_update, "packed_gru": f.packed_gru}
  if f.bf16:
    algorithm["use_mixed_precision"] = True
  return {
    "torch_compile_mode": f.compile or None,
    "num_steps_per_env": run.steps_per_env,
    "save_interval": run.save_interval,
    "obs_groups": {"actor": groups, "critic": [*groups, "privileged"] if privileged else groups},
    "check_for_nan": True,
    "logger": "tensorboard",
    "run_name": run.run_name,
    "algorithm": {
      **algorithm,
      "learning_rate": o.learning_rate,
      "schedule": o.schedule,
      "desired_kl": o.desired_kl,
      "gamma": o.gamma,
      "lam": o.lam,
      "clip_param": o.clip_param,
      "entropy_coef": o.entropy_coef,
      "value_loss_coef": o.value_loss_coef,
      "num_learning_epochs": o.num_learning_epochs,
      "num_mini_batches": mini_batches,
      "max_grad_norm": o.max_grad_norm,
      "use_clipped_value_loss": o.use_clipped_value_loss,
      "normalize_advantage_per_mini_batch": o.normalize_advantage_per_mini_batch,
    },
    "actor": actor,
    "critic": critic,
  }


def to_dict(obj: Any) -> Any:
  """A JSON-ready dict of a (nested) dataclass."""
  return dataclasses.asdict(obj)


_RUN_KEYS = tuple(f.name for f in dataclasses.fields(RunConfig))
_LEGACY_TOP = ("scene", "num_envs", "variant", "seed", "device")


def upgrade_legacy(cls: type, data: dict[str, Any]) -> dict[str, Any]:
  """Maps a config dict written before the one-name-per-setting layout onto today's fields:
  SimConfig ``num_worlds`` -> ``num_envs``; TrainConfig's top-level scene / num_envs / variant / seed /
  device (copies of the resolved env.sim / env values) dropped and its run fields moved into ``run``;
  the toy SLAM's seed, then a copy of the run seed, becomes today's offset 0."""
  data = dict(data)
  if cls is SimConfig and "num_worlds" in data:
    data.setdefault("num_envs", data.pop("num_worlds"))
  if cls is TrainConfig and any(k in data for k in _LEGACY_TOP + _RUN_KEYS):
    for k in _LEGACY_TOP:
      data.pop(k, None)
    run = dict(data.get("run") or {})
    for k in _RUN_KEYS:
      if k in data:
        run[k] = data.pop(k)
    data["run"] = run
    env = data.get("env")
    if isinstance(env, dict) and isinstance(env.get("toy_slam"), dict):
      data["env"] = {**env, "toy_slam": {**env["toy_slam"], "seed": 0}}
  return data


def from_dict(cls: type, data: dict[str, Any]) -> Any:
  """Rebuilds a (nested, frozen) dataclass from ``to_dict`` output (or an older layout, see
  ``upgrade_legacy``); lists become tuples, unknown keys are refused.

  A field that ``data`` lacks takes the value in the class's ``LEGACY`` mapping (a ``ClassVar``)
  where it has one, else its default: a checkpoint written before the field existed was trained
  with the legacy behaviour, which a later default may no longer be (``SlamConfig.LEGACY``).
  """
  data = upgrade_legacy(cls, data)
  hints = typing.get_type_hints(cls)
  names = {f.name for f in dataclasses.fields(cls)}
  unknown = set(data) - names
  if unknown:
    raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
  legacy = getattr(cls, "LEGACY", None) or {}
  kwargs = {k: v for k, v in legacy.items() if k in names and k not in data}
  for name, value in data.items():
    t = hints[name]
    if dataclasses.is_dataclass(t) and isinstance(value, dict):
      kwargs[name] = from_dict(t, value)
    elif isinstance(value, list):
      kwargs[name] = tuple(tuple(v) if isinstance(v, list) else v for v in value)
    else:
      kwargs[name] = value
  return cls(**kwargs)
