"""The trained explorer for one robot outside the simulator: a checkpoint (torch) or the exported
ONNX model with its GRU state, plus what the node needs to rebuild the training observation.

``load_explorer(spec)``: ``spec`` is a shipped policy name, a checkpoint / run folder (through
``aslam.rl.export.load_policy``, the project's checkpoint loader), or a ``policy.onnx`` written
by ``aslam export`` (its ``policy.json`` beside it gives the observation layout, the lidar and
the uncertainty normalization; the SLAM then uses ``SlamConfig()``'s defaults). Both files are
untrusted: every policy.json value is checked (type, finite, range: ``_meta_number``), the
model must load and take one step with the layout the file describes, or the file is refused
(UserError naming it). ``check_speed_limits`` bounds the action range by the node's limits.
Both paths compute the same thing (``aslam.rl.export.ExportedActor``): normalizer, one GRU
step, MLP mean, the training's action mapping -> (v m/s, w rad/s).

A ``map`` variant policy (``ExportedMapActor``) also takes the egocentric crops of the robot's own
SLAM map each step (``step(obs, crops)``; the node builds them with ``aslam.env.map_obs.map_crops``).
Its ``MapObsConfig`` (``ExplorerPolicy.map_obs``) comes from the checkpoint's configuration, or from
policy.json (``aslam.rl.export.map_obs_from_meta``, every field checked), which also gives the SLAM's
resolution and log-odds increments the crops were trained on.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from aslam.env.map_obs import MapObsConfig, map_shape
from aslam.lidar import LidarConfig
from aslam.safety import UserError, one_line_text
from aslam.slam import SlamConfig
from aslam.uncertainty import UncertaintyConfig

__all__ = ["ExplorerPolicy", "check_speed_limits", "load_explorer", "read_policy_meta"]


@dataclass
class ExplorerPolicy:
  """A recurrent explorer: ``reset()`` at the start of a run, then ``step(obs) -> (v, w)``
  (``step(obs, crops)`` for a map policy: ``map_obs`` set)."""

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
  map_obs: MapObsConfig | None = None
  """The map variant's crops (``aslam.env.map_obs``) the policy takes besides the observation; None: none (a paper variant)."""
  _run: object = field(repr=False, default=None)
  _h0: np.ndarray = field(repr=False, default=None)
  _h: np.ndarray = field(repr=False, default=None)

  def reset(self) -> None:
    """Zero GRU state (a new run)."""
    self._h = self._h0.copy()

  @property
  def map_shape(self) -> tuple[int, int, int] | None:
    """(C, S, S) of the crops a map policy takes; None for a paper variant."""
    return None if self.map_obs is None else map_shape(self.map_obs)

  def step(self, obs: np.ndarray, crops: np.ndarray | torch.Tensor | None = None) -> tuple[float, float]:
    """One control step: (obs_dim,) observation (and, for a map policy, the (C, S, S) or (1, C, S, S)
    uint8 crops of ``map_crops``) -> command (v, w); advances the GRU state."""
    obs = np.asarray(obs, dtype=np.float32).reshape(1, -1)
    if obs.shape[1] != self.obs_dim:
      raise ValueError(f"policy {self.name} takes {self.obs_dim} observation values, got {obs.shape[1]}")
    if self._h is None:
      self.reset()
    if self.map_obs is None:
      if crops is not None:
        raise ValueError(f"policy {self.name} takes no map crops (it is not a map-variant policy)")
      cmd, self._h = self._run(obs, self._h)
    else:
      if crops is None:
        raise ValueError(f"policy {self.name} is a map-variant policy: it takes the map crops besides the observation")
      c = crops.numpy() if isinstance(crops, torch.Tensor) else np.asarray(crops)
      if c.dtype != np.uint8 or c.shape[-3:] != self.map_shape or c.size != int(np.prod(self.map_shape)):
        raise ValueError(f"policy {self.name} takes uint8 map crops of shape {self.map_shape}, got {c.dtype} {c.shape}")
      cmd, self._h = self._run(obs, self._h, np.ascontiguousarray(c.reshape(1, *self.map_shape)))
    return float(cmd[0, 0]), float(cmd[0, 1])


def _torch_policy(spec: str) -> ExplorerPolicy:
  from aslam.rl.export import ExportedMapActor, exported_actor, load_policy

  actor, cfg, _ = load_policy(spec, device="cpu")
  model = exported_actor(actor, cfg.env.action).eval()
  env = cfg.env
  map_obs = None
  if isinstance(model, ExportedMapActor):
    if not env.use_map or tuple(model.map_shape) != map_shape(env.map_obs):
      raise UserError(f"{spec}: its actor takes map crops {tuple(model.map_shape)}, its configuration describes {env.variant!r} / {env.map_obs}")
    map_obs = env.map_obs

  def run(obs: np.ndarray, h: np.ndarray, crops: np.ndarray | None = None):
    with torch.inference_mode():
      if crops is None:
        cmd, _, h_out = model(torch.from_numpy(obs), torch.from_numpy(h))
      else:
        cmd, _, h_out = model(torch.from_numpy(obs), torch.from_numpy(crops), torch.from_numpy(h))
    return cmd.numpy(), h_out.numpy().copy()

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
    map_obs=map_obs,
    _run=run,
    _h0=model.initial_state(1).numpy(),
  )


MAX_META_BYTES = 1 << 20
"""Largest policy.json read (bytes); aslam export writes about 5 kB."""
MAX_ONNX_BYTES = 256 << 20
"""Largest policy.onnx loaded (bytes); the shipped policy's export is about 0.5 MB."""
MAX_BEAMS = 4096
"""Most lidar beams a policy may take (the paper's: 128)."""
MAX_HIDDEN = (8, 4096)
"""Most GRU layers and units a policy.json may describe."""


def _meta_number(meta_path: Path, meta: dict, keys: str, lo: float, hi: float, integer: bool = False, lo_open: bool = False) -> float:
  """The number at ``keys`` ('lidar.fov') of policy.json: a JSON number (no bool, no string), finite,
  in [lo, hi] (with ``lo_open``: above lo), an integer with ``integer``; else UserError naming the file and key."""
  v: object = meta
  for k in keys.split("."):
    if not isinstance(v, dict) or k not in v:
      raise UserError(f"{meta_path}: not an aslam export policy.json (no {keys})")
    v = v[k]
  ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
  ok = ok and (not integer or float(v).is_integer()) and (v > lo if lo_open else v >= lo) and v <= hi
  if not ok:
    kind = "an integer" if integer else "a number"
    raise UserError(f"{meta_path}: {keys} must be {kind} in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {v!r}")
  return int(v) if integer else float(v)


def read_policy_meta(meta_path: Path) -> dict:
  """policy.json as a dict (an untrusted file: size-capped, any JSON error or a non-object top is a UserError naming it)."""
  try:
    size = meta_path.stat().st_size
    if size > MAX_META_BYTES:
      raise UserError(f"{meta_path}: {size:,} bytes, more than the {MAX_META_BYTES:,} a policy.json may have")
    meta = json.loads(meta_path.read_bytes().decode("utf-8"))
  except UserError:
    raise
  except RecursionError:
    raise UserError(f"{meta_path}: not an aslam export policy.json (nested too deeply)") from None
  except (ValueError, UnicodeDecodeError) as e:
    raise UserError(f"{meta_path}: not valid JSON ({e})") from None
  if not isinstance(meta, dict):
    raise UserError(f"{meta_path}: not an aslam export policy.json (the top is a {type(meta).__name__}, not an object)")
  return meta


def _map_meta(meta_path: Path, meta: dict) -> tuple[MapObsConfig, SlamConfig]:
  """A map policy's ``MapObsConfig`` and the SLAM its crops were trained on (``SlamConfig()`` with
  policy.json's ``map_input.slam``: resolution, hit, miss, clamp), checked; else UserError naming the file."""
  from aslam.rl.export import map_obs_from_meta

  try:
    cfg = map_obs_from_meta(meta, str(meta_path))
    s = meta["map_input"]["slam"]
    if not (s["hit"] > 0 > s["miss"]):
      raise ValueError(f"{meta_path}: map_input.slam needs hit > 0 > miss (log-odds increments), got {s['hit']!r} and {s['miss']!r}")
    slam = replace(SlamConfig(), resolution=float(s["resolution"]), hit=float(s["hit"]), miss=float(s["miss"]), clamp=float(s["clamp"]))
  except ValueError as e:
    msg = str(e)
    raise UserError(msg if msg.startswith(str(meta_path)) else f"{meta_path}: {msg}") from None
  return cfg, slam


def _onnx_policy(path: Path) -> ExplorerPolicy:
  try:
    import onnxruntime as ort
  except ImportError as e:
    raise ImportError(f"an ONNX policy needs onnxruntime (pip install onnxruntime): {e}") from e
  meta_path = path.with_name("policy.json")
  if not meta_path.is_file():
    raise FileNotFoundError(f"{path}: no policy.json beside it (aslam export writes both); it gives the observation layout")
  meta = read_policy_meta(meta_path)
  num = functools.partial(_meta_number, meta_path, meta)
  n_beams = num("lidar.n_beams", 2, MAX_BEAMS, integer=True)
  fov = num("lidar.fov", 0.0, 2 * math.pi, lo_open=True)
  min_range = num("lidar.min_range", 0.0, 1000.0, lo_open=True)
  max_range = num("lidar.max_range", min_range, 1000.0, lo_open=True)
  layers, size = num("hidden.layers", 1, MAX_HIDDEN[0], integer=True), num("hidden.size", 1, MAX_HIDDEN[1], integer=True)
  d_min = num("uncertainty.d_min", 0.0, 1e6, lo_open=True)
  d_max = num("uncertainty.d_max", d_min, 1e6, lo_open=True)
  decay = num("uncertainty.decay", 0.0, 1.0)
  v_max, w_max = (
    num("action_mapping.v_max", 0.0, 100.0, lo_open=True),
    num("action_mapping.w_max", 0.0, 100.0, lo_open=True),
  )  # the node's limits: check_speed_limits
  variant, mode = meta.get("variant"), meta["uncertainty"].get("mode")
  if variant not in ("uncertainty", "exploratory", "map"):
    raise UserError(f"{meta_path}: variant must be 'uncertainty', 'exploratory' or 'map', got {variant!r}")
  if mode not in ("fixed", "episode"):
    raise UserError(f"{meta_path}: uncertainty.mode must be 'fixed' or 'episode', got {mode!r}")
  use_u = variant in ("uncertainty", "map")
  map_obs, slam = None, SlamConfig()
  if variant == "map":
    map_obs, slam = _map_meta(meta_path, meta)
  hint = 5 if map_obs is not None and map_obs.frontier_hint else 0  # aslam.env.frontier.HINT_DIM
  obs_dim = num("obs_dim", 1, MAX_BEAMS + 2 + hint, integer=True)
  if obs_dim != n_beams + 1 + use_u + hint:
    raise UserError(
      f"{meta_path}: obs_dim {obs_dim} does not fit {n_beams} beams + yaw{' + U' if use_u else ''}{' + the planner hint' if hint else ''}"
    )
  lidar = LidarConfig(n_beams=n_beams, fov=fov, min_range=min_range, max_range=max_range)
  ucfg = UncertaintyConfig(mode=mode, d_min=d_min, d_max=d_max, decay=decay)
  size_b = path.stat().st_size
  if not 0 < size_b <= MAX_ONNX_BYTES:
    raise UserError(f"{path}: {size_b:,} bytes: not an ONNX policy (empty, or more than {MAX_ONNX_BYTES:,} bytes)")
  try:
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
  except Exception as e:  # onnxruntime's own exception types (InvalidProtobuf, Fail, ...)
    raise UserError(f"{path}: not a readable ONNX model ({one_line_text(str(e))[:300]})") from None
  h0 = np.zeros((layers, 1, size), dtype=np.float32)

  def run(obs: np.ndarray, h: np.ndarray, crops: np.ndarray | None = None):
    feed = {"obs": obs, "h_in": h} if crops is None else {"obs": obs, "map": crops, "h_in": h}
    cmd, _, h_out = sess.run(["cmd", "actions", "h_out"], feed)
    return cmd, h_out

  try:  # one step with the layout policy.json describes: the model must take it and give (1, 2) and the state back
    crops0 = None if map_obs is None else np.zeros((1, *map_shape(map_obs)), dtype=np.uint8)
    cmd, h1 = run(np.zeros((1, obs_dim), dtype=np.float32), h0, crops0)
    ok = np.shape(cmd) == (1, 2) and np.shape(h1) == h0.shape
  except Exception as e:
    raise UserError(f"{path}: the model does not run with the layout of {meta_path.name} ({one_line_text(str(e))[:300]})") from None
  if not ok:
    raise UserError(f"{path}: the model gives cmd {np.shape(cmd)} and h_out {np.shape(h1)}, {meta_path.name} describes (1, 2) and {h0.shape}")

  from aslam.env.config import EnvConfig

  return ExplorerPolicy(
    name=str(path),
    lidar=lidar,
    slam=slam,
    uncertainty=ucfg,
    use_uncertainty=use_u,
    u_at_reset=EnvConfig().u_at_reset,
    obs_dim=obs_dim,
    v_max=v_max,
    w_max=w_max,
    map_obs=map_obs,
    _run=run,
    _h0=h0,
  )


TRAINING_LIMITS = (0.4, 1.0)
"""The training action range (ActionConfig: v_max m/s, w_max rad/s): the node's default speed limits."""


def check_speed_limits(policy: ExplorerPolicy, max_linear: float, max_angular: float, log=None) -> tuple[float, float]:
  """The (v, w) limits the node sends at most for ``policy``: ``max_linear`` / ``max_angular`` (the node's own).

  The policy's action range (``v_max``, ``w_max``: from policy.json or the checkpoint, untrusted) must be
  finite and > 0, and within the training range (``TRAINING_LIMITS``) or the node's limits where these
  were raised; else UserError naming the file. A range above the node's limits (a 0.4 m/s policy with
  ``--max-linear 0.22`` for a TurtleBot3 Burger) is accepted and clamped, with one line saying so."""
  out = []
  for what, v, limit, train, flag in (
    ("v_max", policy.v_max, max_linear, TRAINING_LIMITS[0], "--max-linear"),
    ("w_max", policy.w_max, max_angular, TRAINING_LIMITS[1], "--max-angular"),
  ):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
      raise UserError(f"policy {policy.name}: its action range {what} = {v!r} is not a finite speed > 0; refused")
    ceiling = max(limit, train)
    if v > ceiling:
      raise UserError(
        f"policy {policy.name}: its action range {what} = {v:g} exceeds the node's limit {flag} {ceiling:g}; refused "
        f"(raise {flag} to {v:g} if the robot may go that fast)"
      )
    if v > limit and log is not None:
      log(f"aslam ros2 explore: the policy's {what} is {v:g}, its commands are clamped to {flag} {limit:g} (it drives slower than it was trained to)")
    out.append(min(float(v), limit))
  return out[0], out[1]


def load_explorer(spec: str | Path) -> ExplorerPolicy:
  """The explorer named by ``spec`` (see the module docstring), on the CPU."""
  p = Path(spec)
  if p.suffix.lower() == ".onnx":
    if not p.is_file():
      raise FileNotFoundError(f"ONNX policy not found: {p}")
    return _onnx_policy(p)
  return _torch_policy(str(spec))
