"""The trained explorer for one robot outside the simulator: a checkpoint (torch) or the exported
ONNX model with its GRU state, plus what the node needs to rebuild the training observation.

``load_explorer(spec)``: ``spec`` is a shipped policy name, a checkpoint / run folder (through
``aslam.rl.export.load_policy``, the project's checkpoint loader), or a ``policy.onnx`` written
by ``aslam export`` (its ``policy.json`` beside it gives the observation layout, the lidar and
the uncertainty normalization; the SLAM then uses ``SlamConfig()``'s defaults).
Both paths compute the same thing (``aslam.rl.export.ExportedActor``): normalizer, one GRU
step, MLP mean, the training's action mapping -> (v m/s, w rad/s).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from aslam.lidar import LidarConfig
from aslam.slam import SlamConfig
from aslam.uncertainty import UncertaintyConfig

__all__ = ["ExplorerPolicy", "load_explorer"]


@dataclass
class ExplorerPolicy:
  """A recurrent explorer: ``reset()`` at the start of a run, then ``step(obs) -> (v, w)``."""

  name: str
  lidar: LidarConfig
  """The training lidar (beams, field of view, ranges, resolution)."""
  slam: SlamConfig
  """The training SLAM configuration."""
  uncertainty: UncertaintyConfig
  """How U was computed in training."""
  use_uncertainty: bool
  """U is part of the observation (the 'uncertainty' variant)."""
  u_at_reset: float
  """U shown in the first observation of a run."""
  obs_dim: int
  v_max: float
  w_max: float
  _run: object = field(repr=False, default=None)
  _h0: np.ndarray = field(repr=False, default=None)
  _h: np.ndarray = field(repr=False, default=None)

  def reset(self) -> None:
    """Zero GRU state (a new run)."""
    self._h = self._h0.copy()

  def step(self, obs: np.ndarray) -> tuple[float, float]:
    """One control step: (obs_dim,) observation -> command (v, w); advances the GRU state."""
    obs = np.asarray(obs, dtype=np.float32).reshape(1, -1)
    if obs.shape[1] != self.obs_dim:
      raise ValueError(f"policy {self.name} takes {self.obs_dim} observation values, got {obs.shape[1]}")
    if self._h is None:
      self.reset()
    cmd, self._h = self._run(obs, self._h)
    return float(cmd[0, 0]), float(cmd[0, 1])


def _torch_policy(spec: str) -> ExplorerPolicy:
  from aslam.rl.export import ExportedActor, load_policy

  actor, cfg, _ = load_policy(spec, device="cpu")
  model = ExportedActor(actor, cfg.env.action).eval()

  def run(obs: np.ndarray, h: np.ndarray):
    with torch.inference_mode():
      cmd, _, h_out = model(torch.from_numpy(obs), torch.from_numpy(h))
    return cmd.numpy(), h_out.numpy().copy()

  env = cfg.env
  return ExplorerPolicy(
    name=str(spec),
    lidar=env.sim.lidar,
    slam=env.warp_slam,
    uncertainty=env.uncertainty,
    use_uncertainty=env.use_uncertainty,
    u_at_reset=env.u_at_reset,
    obs_dim=model.obs_dim,
    v_max=env.action.v_max,
    w_max=env.action.w_max,
    _run=run,
    _h0=model.initial_state(1).numpy(),
  )


def _onnx_policy(path: Path) -> ExplorerPolicy:
  try:
    import onnxruntime as ort
  except ImportError as e:
    raise ImportError(f"an ONNX policy needs onnxruntime (pip install onnxruntime): {e}") from e
  meta_path = path.with_name("policy.json")
  if not meta_path.is_file():
    raise FileNotFoundError(f"{path}: no policy.json beside it (aslam export writes both); it gives the observation layout")
  meta = json.loads(meta_path.read_text())
  try:
    lid = meta["lidar"]
    lidar = LidarConfig(n_beams=int(lid["n_beams"]), fov=float(lid["fov"]), min_range=float(lid["min_range"]), max_range=float(lid["max_range"]))
    u = meta["uncertainty"]
    ucfg = UncertaintyConfig(mode=str(u["mode"]), d_min=float(u["d_min"]), d_max=float(u["d_max"]), decay=float(u["decay"]))
    act = meta["action_mapping"]
    layers, size = int(meta["hidden"]["layers"]), int(meta["hidden"]["size"])
    obs_dim, variant = int(meta["obs_dim"]), str(meta["variant"])
  except (KeyError, TypeError, ValueError) as e:
    raise ValueError(f"{meta_path}: not an aslam export policy.json ({type(e).__name__}: {e})") from None
  sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])

  def run(obs: np.ndarray, h: np.ndarray):
    cmd, _, h_out = sess.run(["cmd", "actions", "h_out"], {"obs": obs, "h_in": h})
    return cmd, h_out

  from aslam.env.config import EnvConfig

  return ExplorerPolicy(
    name=str(path),
    lidar=lidar,
    slam=SlamConfig(),
    uncertainty=ucfg,
    use_uncertainty=variant == "uncertainty",
    u_at_reset=EnvConfig().u_at_reset,
    obs_dim=obs_dim,
    v_max=float(act["v_max"]),
    w_max=float(act["w_max"]),
    _run=run,
    _h0=np.zeros((layers, 1, size), dtype=np.float32),
  )


def load_explorer(spec: str | Path) -> ExplorerPolicy:
  """The explorer named by ``spec`` (see the module docstring), on the CPU."""
  p = Path(spec)
  if p.suffix.lower() == ".onnx":
    if not p.is_file():
      raise FileNotFoundError(f"ONNX policy not found: {p}")
    return _onnx_policy(p)
  return _torch_policy(str(spec))
