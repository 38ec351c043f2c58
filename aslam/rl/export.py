"""``aslam export``: the recurrent actor as ONNX and TorchScript, hidden state explicit.

The exported module computes, for a batch of B observations and the GRU state:

    x      = (obs - mean) / (sd + eps)              (the training-time observation normalizer)
    y, h'  = GRU(x, h)                              (one step)
    a      = MLP(y)                                 (the Gaussian mean: deterministic action)
    cmd    = [v_max / 2 * (1 + s(a0)), w_max * s(a1)],  s = tanh or clip(., -1, 1) as in training

inputs ``obs`` (B, obs_dim) float32 and ``h_in`` (layers, B, hidden); outputs ``cmd`` (B, 2) =
(v m/s, w rad/s) ready for the robot, ``actions`` (B, 2) the raw actions and ``h_out``. Start
an episode with h_in = 0 and feed h_out back. ``policy.json`` beside the files records the
observation layout, sizes and the action mapping.
"""

from __future__ import annotations

import copy
import json
import warnings
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
from rsl_rl.utils import resolve_class
from tensordict import TensorDict

from aslam.env.config import ActionConfig
from aslam.rl.checkpoint import CheckpointError, load_checkpoint
from aslam.rl.config import TrainConfig, from_dict, rsl_rl_cfg
from aslam.rl.runner import find_checkpoint, output_beside

__all__ = ["ExportedActor", "load_policy", "export"]


MAX_LAYER_SIZE = 1 << 16
"""Largest layer width or observation size ``load_policy`` builds from a checkpoint's configuration."""


class ExportedActor(nn.Module):
  """Normalizer + GRU + MLP + action mapping of an rsl-rl ``RNNModel`` actor (see the module docstring)."""

  def __init__(self, actor: nn.Module, action: ActionConfig):
    super().__init__()
    rnn = actor.rnn.rnn
    if not isinstance(rnn, nn.GRU):
      raise NotImplementedError(f"export supports GRU actors, got {type(rnn).__name__}")
    self.obs_normalizer = copy.deepcopy(actor.obs_normalizer).cpu()
    self.rnn = copy.deepcopy(rnn).cpu()
    self.mlp = copy.deepcopy(actor.mlp).cpu()
    self.mean = actor.distribution.as_deterministic_output_module() if actor.distribution is not None else nn.Identity()
    self.use_tanh = action.mode == "tanh"
    self.v_half = 0.5 * float(action.v_max)
    self.w_max = float(action.w_max)
    self.obs_dim = int(actor.obs_dim)
    self.hidden_size = int(rnn.hidden_size)
    self.num_layers = int(rnn.num_layers)

  def forward(self, obs: torch.Tensor, h_in: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(obs (B, D), h_in (L, B, H)) -> (cmd (B, 2), actions (B, 2), h_out (L, B, H))."""
    x = self.obs_normalizer(obs)
    y, h_out = self.rnn(x.unsqueeze(0), h_in)
    a = self.mean(self.mlp(y.squeeze(0)))
    s = torch.tanh(a) if self.use_tanh else torch.clamp(a, -1.0, 1.0)
    cmd = torch.stack([self.v_half * (1.0 + s[:, 0]), self.w_max * s[:, 1]], dim=-1)
    return cmd, a, h_out

  def initial_state(self, batch: int = 1) -> torch.Tensor:
    """The zero GRU state of an episode start."""
    return torch.zeros(self.num_layers, batch, self.hidden_size)


def load_policy(checkpoint: str | Path, device: str | torch.device = "cpu") -> tuple[nn.Module, TrainConfig, dict[str, Any]]:
  """The actor (an rsl-rl RNNModel in eval mode), the run's TrainConfig and the checkpoint infos."""
  path = find_checkpoint(str(checkpoint))
  data = load_checkpoint(path, map_location=device)
  infos = data.get("infos") or {}
  if not isinstance(infos, dict) or "config" not in infos or "obs_dims" not in infos:
    raise CheckpointError(f"{path} is not an aslam checkpoint (no config / obs_dims in its infos)")
  try:
    cfg = from_dict(TrainConfig, infos["config"])
    dims = {str(k): int(d) for k, d in infos["obs_dims"].items()}
  except (TypeError, ValueError, KeyError, AttributeError) as e:
    raise CheckpointError(f"{path}: its stored configuration does not fit this aslam ({type(e).__name__}: {e})") from None
  # the architecture comes from the (untrusted) file: bound it before anything is allocated
  sizes = [cfg.policy.rnn_hidden_dim, cfg.policy.rnn_num_layers, *cfg.policy.hidden_dims, *dims.values()]
  if not all(isinstance(x, int) and 1 <= x <= MAX_LAYER_SIZE for x in sizes) or len(cfg.policy.hidden_dims) > 16:
    raise CheckpointError(f"{path}: its stored architecture is implausible (layer sizes {sizes}; at most {MAX_LAYER_SIZE} each, 16 MLP layers)")
  obs = TensorDict({k: torch.zeros(1, d, device=device) for k, d in dims.items()}, batch_size=[1], device=device)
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


def export(
  checkpoint: Path,
  out_dir: Path | None = None,
  onnx: bool = True,
  torchscript: bool = True,
  slim: bool = True,
  opset: int = 17,
) -> dict[str, str]:
  """Export a checkpoint's actor (normalizer, GRU, MLP, action mapping) to ONNX and TorchScript.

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
  model = ExportedActor(actor, cfg.env.action).eval()
  out.mkdir(parents=True, exist_ok=True)
  clean_stale_tmp(out, ".policy")  # left by an export killed with SIGKILL
  written: dict[str, str] = {}
  obs, h = torch.zeros(1, model.obs_dim), model.initial_state(1)
  with staged_files(out) as stage:
    if onnx:
      tmp = stage("policy.onnx")
      with warnings.catch_warnings():
        # rsl-rl/torch warn about GRU batch sizes unless h0 is an input: here it is
        warnings.simplefilter("ignore")
        torch.onnx.export(
          model,
          (obs, h),
          str(tmp),
          input_names=["obs", "h_in"],
          output_names=["cmd", "actions", "h_out"],
          dynamic_axes={"obs": {0: "batch"}, "h_in": {1: "batch"}, "cmd": {0: "batch"}, "actions": {0: "batch"}, "h_out": {1: "batch"}},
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
    layout = [f"range_{i}" for i in range(n_beams)] + ["yaw"] + (["U"] if cfg.env.variant == "uncertainty" else [])
    meta = {
      "checkpoint": str(path),
      "variant": cfg.env.variant,
      "obs_dim": model.obs_dim,
      "obs_layout": layout,
      "hidden": {"layers": model.num_layers, "size": model.hidden_size},
      "inputs": {"obs": ["batch", model.obs_dim], "h_in": [model.num_layers, "batch", model.hidden_size]},
      "outputs": {"cmd": ["batch", 2], "actions": ["batch", 2], "h_out": [model.num_layers, "batch", model.hidden_size]},
      "action_mapping": {"mode": cfg.env.action.mode, "v_max": cfg.env.action.v_max, "w_max": cfg.env.action.w_max},
      "lidar": {"n_beams": n_beams, "fov": cfg.env.sim.lidar.fov, "min_range": cfg.env.sim.lidar.min_range, "max_range": cfg.env.sim.lidar.max_range},
      "uncertainty": infos["config"]["env"]["uncertainty"],
    }
    stage("policy.json").write_text(json.dumps(meta, indent=2))
    written["meta"] = str(out / "policy.json")
  for k, v in written.items():
    print(f"{k}: {v}")
  return written
