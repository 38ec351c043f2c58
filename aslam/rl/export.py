"""``aslam export``: the recurrent actor as ONNX and TorchScript, hidden state explicit.

The exported module computes, for a batch of B observations and the GRU state:

    x      = (obs - mean) / (sd + eps)              (the training-time observation normalizer)
    y, h'  = GRU(x, h)                              (one step)
    a      = MLP(y)                                 (the Gaussian mean: deterministic action)
    cmd    = [v_max / 2 * (1 + s(a0)), w_max * s(a1)],  s = tanh or clip(., -1, 1) as in training
             (v below the action's v_deadband becomes 0)

inputs ``obs`` (B, obs_dim) float32 and ``h_in`` (layers, B, hidden); outputs ``cmd`` (B, 2) =
(v m/s, w rad/s) ready for the robot, ``actions`` (B, 2) the raw actions and ``h_out``. Start
an episode with h_in = 0 and feed h_out back. ``policy.json`` beside the files records the
observation layout, sizes and the action mapping.

A ``map`` variant policy (``ExportedMapActor``) has one more input between the two, ``map``
(B, C, S, S) uint8: the egocentric crops exactly as ``aslam.env.map_obs.map_crops`` returns them
(fractions as bytes, 255 = 1; the model divides by 255). The GRU input is then
[normalize(obs), CNN(map / 255)], as in ``aslam.rl.models.MapRNNModel``. Its ``policy.json``
holds the whole ``MapObsConfig`` (``map_obs``), the channel names and the SLAM's resolution and
log-odds increments (``map_input``): what a robot needs to rebuild the crops from its own SLAM
with ``map_crops``. ``read_policy_meta`` reads a ``policy.json`` back and checks those fields
(they come from a file: finite, bounded, consistent with the ``map`` input's shape).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import warnings
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
from rsl_rl.utils import resolve_class
from tensordict import TensorDict

from aslam.env.config import ActionConfig, squashed_to_command
from aslam.env.map_obs import MapObsConfig, map_channels, map_shape
from aslam.rl.checkpoint import CheckpointError, load_checkpoint
from aslam.rl.config import TrainConfig, from_dict, rsl_rl_cfg
from aslam.rl.runner import find_checkpoint, output_beside

__all__ = [
  "ExportedActor",
  "ExportedMapActor",
  "exported_actor",
  "load_policy",
  "export",
  "read_policy_meta",
  "map_obs_from_meta",
  "map_channel_names",
]


MAX_LAYER_SIZE = 1 << 16
"""Largest layer width or observation size ``load_policy`` builds from a checkpoint's configuration."""


class ExportedActor(nn.Module):
  """Normalizer + GRU + MLP + action mapping of an rsl-rl ``RNNModel`` actor (see the module docstring)."""

  def __init__(self, actor: nn.Module, action: ActionConfig):
    super().__init__()
    if getattr(actor, "obs_groups_2d", None) and type(self) is ExportedActor:
      raise ValueError("this actor takes map observations (the map variant): export it with ExportedMapActor (or exported_actor)")
    rnn = actor.rnn.rnn
    if not isinstance(rnn, nn.GRU):
      raise NotImplementedError(f"export supports GRU actors, got {type(rnn).__name__}")
    self.obs_normalizer = copy.deepcopy(actor.obs_normalizer).cpu()
    self.rnn = copy.deepcopy(rnn).cpu()
    self.mlp = copy.deepcopy(actor.mlp).cpu()
    self.mean = actor.distribution.as_deterministic_output_module() if actor.distribution is not None else nn.Identity()
    self.use_tanh = action.mode == "tanh"
    self.v_max = float(action.v_max)
    self.w_max = float(action.w_max)
    self.v_deadband = float(action.v_deadband)
    self.obs_dim = int(actor.obs_dim)
    self.hidden_size = int(rnn.hidden_size)
    self.num_layers = int(rnn.num_layers)

  def forward(self, obs: torch.Tensor, h_in: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(obs (B, D), h_in (L, B, H)) -> (cmd (B, 2), actions (B, 2), h_out (L, B, H))."""
    return self._step(self.obs_normalizer(obs), h_in)

  def _step(self, x: torch.Tensor, h_in: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GRU step, MLP mean and action mapping of the GRU input x (B, K)."""
    y, h_out = self.rnn(x.unsqueeze(0), h_in)
    a = self.mean(self.mlp(y.squeeze(0)))
    s = torch.tanh(a) if self.use_tanh else torch.clamp(a, -1.0, 1.0)
    return squashed_to_command(s, self.v_max, self.w_max, self.v_deadband), a, h_out

  def initial_state(self, batch: int = 1) -> torch.Tensor:
    """The zero GRU state of an episode start."""
    return torch.zeros(self.num_layers, batch, self.hidden_size)


class ExportedMapActor(ExportedActor):
  """``ExportedActor`` of the map variant's ``MapRNNModel``: one more input, the ``map`` crops
  (B, C, S, S) uint8 (``map_crops``' bytes, 255 = 1), encoded by the actor's CNN and concatenated
  after the normalized ``obs`` as the GRU input (see the module docstring)."""

  def __init__(self, actor: nn.Module, action: ActionConfig):
    super().__init__(actor, action)
    groups_2d, groups_1d = list(getattr(actor, "obs_groups_2d", [])), list(actor.obs_groups)
    if groups_2d != ["map"] or groups_1d != ["policy"]:
      raise NotImplementedError(f"export supports actors of the 'policy' and 'map' groups, got 1D {groups_1d} and 2D {groups_2d}")
    # the CNN's layers as a plain Sequential (rsl-rl's CNN adds properties TorchScript need not see)
    self.cnn = nn.Sequential(*[copy.deepcopy(m) for m in actor.cnns["map"]]).cpu()
    h, w = actor.obs_dims_2d[0]
    self.map_shape = (int(actor.obs_channels_2d[0]), int(h), int(w))

  def forward(self, obs: torch.Tensor, crops: torch.Tensor, h_in: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(obs (B, D) float32, crops (B, C, S, S) uint8, h_in (L, B, H)) -> (cmd (B, 2), actions (B, 2), h_out (L, B, H))."""
    z = self.cnn(crops.to(torch.float32) * (1.0 / 255.0))
    return self._step(torch.cat([self.obs_normalizer(obs), z], dim=-1), h_in)


def exported_actor(actor: nn.Module, action: ActionConfig) -> ExportedActor:
  """The exported module of an actor: ``ExportedMapActor`` for a map-variant actor, else ``ExportedActor``."""
  return ExportedMapActor(actor, action) if getattr(actor, "obs_groups_2d", None) else ExportedActor(actor, action)


def _obs_shape(d) -> tuple[int, ...]:
  """An observation group's stored size: an int (a 1D group) or [C, H, W] (a 2D one)."""
  if isinstance(d, bool):
    raise TypeError(f"observation size {d!r}")
  if isinstance(d, int):
    return (d,)
  if isinstance(d, (list, tuple)) and len(d) == 3 and all(isinstance(x, int) and not isinstance(x, bool) for x in d):
    return tuple(d)
  raise TypeError(f"observation size {d!r}: expected an int or [C, H, W]")


def load_policy(checkpoint: str | Path, device: str | torch.device = "cpu") -> tuple[nn.Module, TrainConfig, dict[str, Any]]:
  """The actor (an rsl-rl RNNModel in eval mode), the run's TrainConfig and the checkpoint infos."""
  path = find_checkpoint(str(checkpoint))
  data = load_checkpoint(path, map_location=device)
  infos = data.get("infos") or {}
  if not isinstance(infos, dict) or "config" not in infos or "obs_dims" not in infos:
    raise CheckpointError(f"{path} is not an aslam checkpoint (no config / obs_dims in its infos)")
  try:
    cfg = from_dict(TrainConfig, infos["config"])
    dims = {str(k): _obs_shape(d) for k, d in infos["obs_dims"].items()}
  except (TypeError, ValueError, KeyError, AttributeError) as e:
    raise CheckpointError(f"{path}: its stored configuration does not fit this aslam ({type(e).__name__}: {e})") from None
  # the architecture comes from the (untrusted) file: bound it before anything is allocated
  p = cfg.policy
  sizes = [
    p.rnn_hidden_dim,
    p.rnn_num_layers,
    *p.hidden_dims,
    *(x for d in dims.values() for x in d),
    *p.cnn_channels,
    *p.cnn_kernels,
    *p.cnn_strides,
  ]
  if not all(isinstance(x, int) and 1 <= x <= MAX_LAYER_SIZE for x in sizes) or len(p.hidden_dims) > 16 or len(p.cnn_channels) > 16:
    raise CheckpointError(
      f"{path}: its stored architecture is implausible (layer sizes {sizes}; at most {MAX_LAYER_SIZE} each, 16 MLP or CNN layers)"
    )
  if any(len(d) == 3 and d[0] * d[1] * d[2] > MAX_LAYER_SIZE * 64 for d in dims.values()):
    raise CheckpointError(f"{path}: its stored map observation is implausibly large ({dims})")
  obs = TensorDict(
    {k: torch.zeros(1, *d, device=device, dtype=torch.uint8 if len(d) == 3 else torch.float32) for k, d in dims.items()},
    batch_size=[1],
    device=device,
  )
  tcfg = rsl_rl_cfg(cfg, privileged="privileged" in dims)
  actor_class, actor_cfg = resolve_class(tcfg["actor"])
  actor = actor_class(obs, tcfg["obs_groups"], "actor", 2, **actor_cfg).to(device)
  try:
    actor.load_state_dict(data["actor_state_dict"])
  except (RuntimeError, TypeError, AttributeError) as e:
    first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    raise CheckpointError(f"{path}: the actor weights do not fit the architecture its configuration describes: {first}") from None
  actor.eval()
  return actor, cfg, infos


MAP_CHANNEL_NAMES = ("free", "occupied", "unknown", "visited")
"""The channels of one crop scale, in order (``visited`` only with ``MapObsConfig.visited``)."""

MAX_POLICY_JSON_BYTES = 1 << 20
"""Largest ``policy.json`` that ``read_policy_meta`` reads."""

_MAP_BOUNDS: dict[str, tuple[float, float]] = {
  "size": (4, 256),
  "fine_cell": (0.0, 100.0),
  "coarse_cell": (0.0, 100.0),
  "fine_supersample": (1, 16),
  "coarse_supersample": (1, 16),
  "free_threshold": (0.0, 100.0),
  "occupied_threshold": (0.0, 100.0),
}
"""Accepted ranges of the ``map_obs`` fields read from a ``policy.json``: integers inclusive, reals
in (low, high] (cells in metres, thresholds in log-odds)."""

_SLAM_BOUNDS = {"resolution": (0.0, 10.0), "hit": (-1000.0, 1000.0), "miss": (-1000.0, 1000.0), "clamp": (0.0, 1000.0)}
"""Accepted ranges of ``map_input.slam``: reals in (low, high]."""


def map_channel_names(cfg: MapObsConfig) -> list[str]:
  """The ``map`` input's channel names: ``fine/free``, ..., then ``coarse/...``."""
  names = MAP_CHANNEL_NAMES[: map_channels(cfg)]
  return [f"{scale}/{n}" for scale in ("fine", "coarse") for n in names]


def _map_meta(m: MapObsConfig, slam: Any, shape: tuple[int, ...]) -> dict[str, Any]:
  """The ``policy.json`` entries of a map policy: how to rebuild its ``map`` input on a robot."""
  return {
    "map_obs": dataclasses.asdict(m),
    "map_input": {
      "dtype": "uint8",
      "scale": 255,
      "shape": list(shape),
      "channels": map_channel_names(m),
      "builder": "aslam.env.map_obs.map_crops(logodds, grid_origin, resolution, est_pose, MapObsConfig(**map_obs), visited)",
      "slam": {"resolution": float(slam.resolution), "hit": float(slam.hit), "miss": float(slam.miss), "clamp": float(slam.clamp)},
    },
  }


def _real(where: str, name: str, v: Any, low: float, high: float) -> float:
  if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not low < v <= high:
    raise ValueError(f"{where}: {name} must be a finite number in ({low:g}, {high:g}], got {v!r}")
  return float(v)


def map_obs_from_meta(meta: Any, where: str = "policy.json") -> MapObsConfig:
  """The ``MapObsConfig`` of an exported map policy's ``policy.json`` (parsed), every field checked
  (``meta`` comes from a file): all of MapObsConfig's fields and no others, of their types, finite and
  inside ``_MAP_BOUNDS``; ``map_input`` (uint8, scale 255, the channel names and the SLAM's
  resolution and log-odds increments) and the ``map`` input's shape consistent with them.
  ValueError naming ``where`` and the field otherwise."""
  if not isinstance(meta, dict):
    raise ValueError(f"{where}: not an aslam export policy.json (a JSON object expected)")
  m = meta.get("map_obs")
  if not isinstance(m, dict):
    raise ValueError(f"{where}: map_obs must be an object of MapObsConfig's fields (is this a map-variant export?)")
  fields = [f.name for f in dataclasses.fields(MapObsConfig)]
  optional = {"frontier_hint": False}  # added later: an export written before it has none
  m = {**optional, **m}
  unknown, missing = sorted(set(m) - set(fields)), [f for f in fields if f not in m]
  if unknown or missing:
    raise ValueError(f"{where}: map_obs has unknown fields {unknown} / lacks {missing}")
  kwargs: dict[str, Any] = {}
  for name in fields:
    v = m[name]
    if name in ("visited", "frontier_hint"):
      if not isinstance(v, bool):
        raise ValueError(f"{where}: map_obs.{name} must be true or false, got {v!r}")
      kwargs[name] = v
    elif name in ("size", "fine_supersample", "coarse_supersample"):
      low, high = _MAP_BOUNDS[name]
      if isinstance(v, bool) or not isinstance(v, int) or not low <= v <= high:
        raise ValueError(f"{where}: map_obs.{name} must be an integer in [{low}, {high}], got {v!r}")
      kwargs[name] = v
    else:
      kwargs[name] = _real(where, f"map_obs.{name}", v, *_MAP_BOUNDS[name])
  cfg = MapObsConfig(**kwargs)
  shape = list(map_shape(cfg))
  mi = meta.get("map_input")
  if not isinstance(mi, dict):
    raise ValueError(f"{where}: map_input must be an object (dtype, scale, shape, channels, slam)")
  if mi.get("dtype") != "uint8" or mi.get("scale") != 255 or isinstance(mi.get("scale"), bool):
    raise ValueError(f"{where}: map_input must be dtype 'uint8' with scale 255, got {mi.get('dtype')!r} and {mi.get('scale')!r}")
  if mi.get("shape") != shape or mi.get("channels") != map_channel_names(cfg):
    raise ValueError(f"{where}: map_input.shape / channels {mi.get('shape')!r} / {mi.get('channels')!r} do not fit map_obs ({shape})")
  slam = mi.get("slam")
  if not isinstance(slam, dict) or set(slam) != set(_SLAM_BOUNDS):
    raise ValueError(f"{where}: map_input.slam must hold exactly {sorted(_SLAM_BOUNDS)}")
  for k, (low, high) in _SLAM_BOUNDS.items():
    _real(where, f"map_input.slam.{k}", slam[k], low, high)
  inputs = meta.get("inputs")
  if not isinstance(inputs, dict) or inputs.get("map") != ["batch", *shape]:
    got = inputs.get("map") if isinstance(inputs, dict) else None
    raise ValueError(f"{where}: inputs.map must be {['batch', *shape]} for this map_obs, got {got!r}")
  return cfg


def read_policy_meta(path: str | Path) -> dict[str, Any]:
  """An ``aslam export`` ``policy.json``, parsed and checked: its sizes (``obs_dim``, ``hidden``)
  integers in [1, MAX_LAYER_SIZE], and for a map policy (a ``map`` input or variant 'map') its map
  fields (``map_obs_from_meta``). ValueError (one line naming the file) otherwise."""
  path = Path(path)
  if path.stat().st_size > MAX_POLICY_JSON_BYTES:
    raise ValueError(f"{path}: {path.stat().st_size} bytes, larger than any policy.json (at most {MAX_POLICY_JSON_BYTES})")
  try:
    meta = json.loads(path.read_text())
  except (UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ValueError(f"{path}: not JSON ({type(e).__name__}: {e})") from None
  if not isinstance(meta, dict):
    raise ValueError(f"{path}: not an aslam export policy.json (a JSON object expected)")
  hidden = meta.get("hidden")
  sizes = {"obs_dim": meta.get("obs_dim")}
  if isinstance(hidden, dict):
    sizes.update({"hidden.layers": hidden.get("layers"), "hidden.size": hidden.get("size")})
  else:
    sizes["hidden"] = hidden
  for k, v in sizes.items():
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_LAYER_SIZE:
      raise ValueError(f"{path}: {k} must be an integer in [1, {MAX_LAYER_SIZE}], got {v!r}")
  inputs = meta.get("inputs")
  if meta.get("variant") == "map" or (isinstance(inputs, dict) and "map" in inputs):
    map_obs_from_meta(meta, str(path))
  return meta


def export(
  checkpoint: Path,
  out_dir: Path | None = None,
  onnx: bool = True,
  torchscript: bool = True,
  slim: bool = True,
  opset: int = 17,
) -> dict[str, str]:
  """Export a checkpoint's actor (normalizer, GRU, MLP, action mapping) to ONNX and TorchScript.

  Inputs ``obs`` and ``h_in``; a map-variant actor also takes ``map`` (B, C, S, S) uint8 between them
  (its CNN encoder is inside; ``policy.json`` records the ``MapObsConfig`` that rebuilds it with
  ``map_crops``). Outputs ``cmd``, ``actions``, ``h_out`` (see the module docstring).

  Args:
    checkpoint: a model_<it>.pt, a run folder (its newest checkpoint) or 'latest'.
    out_dir: output folder; default: <checkpoint folder>/exported, or results/export/<checkpoint name> for a
      shipped policy (never inside the installed package) or a read-only checkpoint folder.
    onnx: write policy.onnx (dynamic batch).
    torchscript: write policy.ts.pt (torch.jit.script).
    slim: write policy.pt, the checkpoint without critic and optimizer state (about a third of the
      size): ``aslam play``, ``aslam eval`` and ``aslam finetune`` take it like a model_<it>.pt
      (fine-tuning then starts a fresh critic), ``--resume`` does not.
    opset: ONNX opset version.

  The files are written to hidden temporaries and renamed into place together at the end: an error,
  Ctrl-C or SIGTERM leaves the previous export as it was; temporaries of a SIGKILLed export are
  removed by the next one.
  """
  from aslam.safety import check_writable, clean_stale_tmp, require, staged_files

  require(onnx or torchscript or slim, "nothing to export: --no-onnx, --no-torchscript and --no-slim together leave only policy.json")
  require(7 <= opset <= 23, f"--opset must be an ONNX opset between 7 and 23, got {opset}")
  path = find_checkpoint(str(checkpoint))
  out = Path(out_dir) if out_dir is not None else output_beside(path, "exported", Path("results") / "export" / path.stem)
  check_writable(out, "--out-dir")
  actor, cfg, infos = load_policy(path)
  model = exported_actor(actor, cfg.env.action).eval()
  is_map = isinstance(model, ExportedMapActor)
  out.mkdir(parents=True, exist_ok=True)
  clean_stale_tmp(out, ".policy")  # left by an export killed with SIGKILL
  written: dict[str, str] = {}
  obs, h = torch.zeros(1, model.obs_dim), model.initial_state(1)
  args, names = (obs, h), ["obs", "h_in"]
  axes = {"obs": {0: "batch"}, "h_in": {1: "batch"}, "cmd": {0: "batch"}, "actions": {0: "batch"}, "h_out": {1: "batch"}}
  if is_map:
    args, names = (obs, torch.zeros(1, *model.map_shape, dtype=torch.uint8), h), ["obs", "map", "h_in"]
    axes["map"] = {0: "batch"}
  with staged_files(out) as stage:
    if onnx:
      tmp = stage("policy.onnx")
      with warnings.catch_warnings():
        # rsl-rl/torch warn about GRU batch sizes unless h0 is an input: here it is
        warnings.simplefilter("ignore")
        torch.onnx.export(
          model,
          args,
          str(tmp),
          input_names=names,
          output_names=["cmd", "actions", "h_out"],
          dynamic_axes=axes,
          opset_version=opset,
          dynamo=False,
        )
      written["onnx"] = str(out / "policy.onnx")
    if torchscript:
      torch.jit.script(model).save(str(stage("policy.ts.pt")))
      written["torchscript"] = str(out / "policy.ts.pt")
    if slim:
      data = load_checkpoint(path)
      torch.save(
        {"actor_state_dict": data["actor_state_dict"], "iter": data.get("iter"), "infos": data.get("infos"), "slim": True}, stage("policy.pt")
      )
      written["slim"] = str(out / "policy.pt")
    n_beams = cfg.env.sim.lidar.n_beams
    layout = [f"range_{i}" for i in range(n_beams)] + ["yaw"] + (["U"] if cfg.env.use_uncertainty else [])
    if cfg.env.use_map and cfg.env.map_obs.frontier_hint:  # the frontier planner's view (aslam.env.frontier.FrontierAgent.hint)
      layout += ["plan_cos", "plan_sin", "plan_dist", "plan_turning", "plan_finished"]
    inputs: dict[str, Any] = {"obs": ["batch", model.obs_dim], "h_in": [model.num_layers, "batch", model.hidden_size]}
    if is_map:
      inputs = {"obs": inputs["obs"], "map": ["batch", *model.map_shape], "h_in": inputs["h_in"]}
    meta = {
      "checkpoint": str(path),
      "variant": cfg.env.variant,
      "obs_dim": model.obs_dim,
      "obs_layout": layout,
      "hidden": {"layers": model.num_layers, "size": model.hidden_size},
      "inputs": inputs,
      "outputs": {"cmd": ["batch", 2], "actions": ["batch", 2], "h_out": [model.num_layers, "batch", model.hidden_size]},
      "action_mapping": {
        "mode": cfg.env.action.mode,
        "v_max": cfg.env.action.v_max,
        "w_max": cfg.env.action.w_max,
        "v_deadband": cfg.env.action.v_deadband,
      },
      "lidar": {"n_beams": n_beams, "fov": cfg.env.sim.lidar.fov, "min_range": cfg.env.sim.lidar.min_range, "max_range": cfg.env.sim.lidar.max_range},
      "uncertainty": infos["config"]["env"]["uncertainty"],
    }
    if is_map:
      meta.update(_map_meta(cfg.env.map_obs, cfg.env.warp_slam, model.map_shape))
    stage("policy.json").write_text(json.dumps(meta, indent=2))
    written["meta"] = str(out / "policy.json")
  for k, v in written.items():
    print(f"{k}: {v}")
  return written
