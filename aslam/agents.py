"""Agents, all batched over the N envs of one ``ActiveSlamEnv``, and ``drive``: the one loop that
steps an env with an agent (used by ``aslam demo``, ``aslam eval``, the SLAM accuracy bench and the
validation rollouts).

Every agent returns commands (v, w) (N, 2) inside the action box v in [0, v_max], w in
[-w_max, w_max] (the paper's (0, 0.4) m/s and (-1, 1) rad/s) from ``act(env)``; ``reset(env)``
starts the episodes of all worlds.

- ``RandomAgent``: v and w uniform in the action box, drawn every ``hold`` steps.
- ``WanderAgent``: the scripted reactive wander (forward, turn away from the nearer side near
  obstacles), the fixed driver of the SLAM benchmarks and validation rollouts.
- ``FrontierAgent``: frontier-based exploration after Yamauchi (1997), on the SLAM's own
  log-odds map and pose estimate (never the ground truth). See ``FrontierAgent``.
- ``PolicyAgent``: an ``aslam train`` checkpoint, loaded with ``aslam.rl.export.load_policy``;
  the deterministic (mean) action unless ``stochastic``.
- ``MixedAgent``: several of these side by side in one env, each driving its own block of worlds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch
import torch.nn.functional as F
import warp as wp
from scipy import ndimage

from aslam.env.config import EnvConfig, action_to_command
from aslam.slam import MapBackend

if TYPE_CHECKING:
  from aslam.env import ActiveSlamEnv

__all__ = [
  "Agent",
  "FrontierConfig",
  "RandomAgent",
  "WanderAgent",
  "wander",
  "FrontierAgent",
  "PolicyAgent",
  "MixedAgent",
  "make_agent",
  "drive",
  "wavefront",
  "wavefront_reference",
]


class Agent(Protocol):
  """What ``drive`` needs of an agent."""

  name: str

  def reset(self, env: ActiveSlamEnv) -> None:
    """Starts the episodes of all envs (called once before the first ``act``)."""
    ...

  def act(self, env: ActiveSlamEnv) -> torch.Tensor:
    """(N, 2) commands (v, w) for the env's current state."""
    ...


def drive(
  env: ActiveSlamEnv,
  agent: Agent,
  steps: int,
  on_step: Callable[[int, torch.Tensor], None] | None = None,
  freeze_finished: bool = True,
  check_every: int = 100,
) -> int:
  """Steps ``env`` with ``agent`` from the env's current state for up to ``steps`` control steps.

  Every step: ``cmd = agent.act(env)``, commands of finished envs zeroed (``freeze_finished``: an env
  whose episode ended by collision stands still from then on), ``env.step_command(cmd)``, then
  ``on_step(t, active)`` with t = 1, 2, ... and ``active`` (N,) bool the envs that were still running
  during step t. Every ``check_every`` steps (one host sync) the loop stops early once no env runs.
  Returns the number of steps taken.
  """
  agent.reset(env)
  active = torch.ones(env.num_envs, dtype=torch.bool, device=env.device)
  t = 0
  for t in range(1, steps + 1):
    cmd = agent.act(env).to(env.device, torch.float32)
    if freeze_finished:
      cmd = cmd * active[:, None]
    env.step_command(cmd)
    if on_step is not None:
      on_step(t, active)
    if freeze_finished:
      active = active & ~env.terminated
      if check_every and t % check_every == 0 and not bool(active.any()):
        break
  return t


class RandomAgent:
  """Uniform random commands in the action box (see the module docstring)."""

  name = "random"

  def __init__(self, seed: int = 0, v_max: float = 0.4, w_max: float = 1.0, hold: int = 1):
    if hold < 1:
      raise ValueError(f"hold must be >= 1, got {hold}")
    self.seed, self.v_max, self.w_max, self.hold = seed, v_max, w_max, hold
    self._cmd: torch.Tensor | None = None
    self._t = 0

  def base_env_config(self) -> EnvConfig:
    return EnvConfig()

  def reset(self, env) -> None:
    self._gen = torch.Generator(device=env.device)
    self._gen.manual_seed(self.seed)
    self._cmd = torch.zeros(env.num_envs, 2, device=env.device)
    self._t = 0

  def act(self, env) -> torch.Tensor:
    if self._t % self.hold == 0:
      u = torch.rand(env.num_envs, 2, generator=self._gen, device=env.device)
      self._cmd = torch.stack([self.v_max * u[:, 0], self.w_max * (2.0 * u[:, 1] - 1.0)], dim=-1)
    self._t += 1
    return self._cmd


def wander(ranges: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
  """The scripted reactive wander (v (N,), w (N,)) from a scan (N, n_beams) at step k: v = 0.3 m/s
  while the front third of the scan reads at least 0.6 m, else 0.05 m/s turning at 1 rad/s toward
  the more open side third; while clear, a slow weave w = 0.4 sin(k / 25). Deterministic."""
  nb = ranges.shape[1]
  front = ranges[:, nb // 3 : 2 * nb // 3].min(1).values
  left = ranges[:, 2 * nb // 3 :].min(1).values
  right = ranges[:, : nb // 3].min(1).values
  turn = torch.where(left > right, 1.0, -1.0)
  near = front < 0.6
  v = torch.where(near, torch.full_like(front, 0.05), torch.full_like(front, 0.3))
  w = torch.where(near, turn, 0.4 * torch.sin(torch.full_like(front, k / 25.0)))
  return v, w


class WanderAgent:
  """``wander`` as an agent (the fixed driver of the SLAM accuracy bench and the validation rollouts)."""

  name = "wander"

  def __init__(self):
    self._k = 0

  def base_env_config(self) -> EnvConfig:
    return EnvConfig()

  def reset(self, env) -> None:
    self._k = 0

  def act(self, env) -> torch.Tensor:
    v, w = wander(env.sim.ranges, self._k)
    self._k += 1
    return torch.stack([v, w], dim=-1)


class PolicyAgent:
  """A trained policy (rsl-rl recurrent actor) from an ``aslam train`` checkpoint.

  The evaluation environment is built from the checkpoint's own environment configuration
  (``base_env_config``), so observations match training; the actor's raw action goes through the
  training action mapping to (v, w).
  """

  def __init__(self, checkpoint: str | Path, device: str | torch.device = "cpu", stochastic: bool = False):
    from aslam.rl.export import load_policy
    from aslam.rl.runner import find_checkpoint

    self.path = find_checkpoint(str(checkpoint))
    self.actor, self.train_cfg, self.infos = load_policy(self.path, device=device)
    self.stochastic = stochastic
    self.name = f"ppo_{self.train_cfg.env.variant}:{self.path.parent.name}/{self.path.stem}"

  def base_env_config(self) -> EnvConfig:
    return self.train_cfg.env

  def reset(self, env) -> None:
    self.actor.reset()

  def act(self, env) -> torch.Tensor:
    with torch.inference_mode():
      actions = self.actor(env.get_observations(), stochastic_output=self.stochastic)
    return action_to_command(actions.clone(), self.train_cfg.env.action)


@dataclass(frozen=True)
class FrontierConfig:
  """Frontier explorer parameters (lengths in metres, on the SLAM grid)."""

  free_threshold: float = 0.3
  """A cell is free when its log-odds is below -free_threshold."""
  occupied_threshold: float = 0.5
  """A cell is occupied when its log-odds is above occupied_threshold; unknown otherwise."""
  lethal_radius: float = 0.22
  """Cells within this distance of an occupied cell are not traversable (robot radius when turning in
  place, 0.125 m, plus margin and the map's discretization)."""
  soft_radius: float = 0.5
  """Traversal cost rises in cell-size steps from 1 beyond this distance of an occupied cell to 1 + soft_cost
  next to the lethal band."""
  soft_cost: float = 3.0
  """Extra cost per cell next to obstacles (keeps paths in the middle of corridors)."""
  min_cluster: int = 4
  """Frontier clusters (8-connected) with fewer cells are ignored."""
  utility_weight: float = 1.0
  """Selection: minimize path cost - utility_weight * min(cluster length, utility_cap) (0: nearest frontier)."""
  utility_cap: float = 2.0
  """Largest cluster length (m) that counts as utility."""
  replan_every: int = 10
  """Steps between plans (also replans when the goal is reached)."""
  goal_radius: float = 0.4
  """A goal within this distance of the robot counts as reached (the lidar sees a frontier from there;
  it cannot map closer than its 0.1 m minimum range); frontier cells this close are not goals."""
  lookahead: float = 0.5
  """Pure-pursuit lookahead along the path (m)."""
  v_max: float = 0.4
  """Top forward speed (m/s), inside the action box."""
  w_max: float = 1.0
  """Top turn rate (rad/s), inside the action box."""
  turn_in_place: float = 0.8
  """Heading error (rad) above which the robot turns in place."""
  heading_gain: float = 2.0
  """Smallest turn rate per rad of heading error (rad/s per rad)."""
  stop_distance: float = 0.12
  """No forward motion when an obstacle seen by the lidar is within this distance (m) of the
  robot's front, inside its swept width."""
  slow_distance: float = 0.5
  """Forward speed ramps down from v_max between slow_distance and stop_distance ahead."""
  stuck_steps: int = 80
  """When the robot has not moved 0.3 m within this many steps, its goal is given up (the area around it
  is excluded for the rest of the episode)."""
  blacklist_radius: float = 0.5
  """Radius (m) of the excluded area around a given-up goal."""
  spin_steps: int = 70
  """Steps of turning in place with no frontier left (the map is complete), or with no reachable cell of
  the plan nearby, after which the robot stops for good."""
  downsample: int = 1
  """Plan on a grid coarser than the SLAM's by this factor (1 = the SLAM grid)."""


_NB = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
_NB_LEN = [math.sqrt(dy * dy + dx * dx) for dy, dx in _NB]


def wavefront_reference(src: torch.Tensor, cost: torch.Tensor, max_iters: int | None = None, check_every: int = 16) -> torch.Tensor:
  """Multi-source shortest path costs on an 8-connected grid, batched: (N, H, W) (torch reference of ``wavefront``).

  ``src`` holds each source cell's initial value (+inf elsewhere), ``cost`` the cost of crossing one cell
  straight (+inf: not traversable; a diagonal move costs sqrt(2) times as much). Bellman-Ford relaxation
  d(x) = min(d(x), min_n d(n) + |x n| cost(x)) until nothing changes (checked every ``check_every``
  sweeps) or ``max_iters`` sweeps.
  """
  n, h, w = src.shape
  d = torch.where(torch.isfinite(cost), src, torch.full_like(src, math.inf))
  iters = max_iters if max_iters is not None else 2 * (h + w)
  lens = [c * cost for c in (1.0, math.sqrt(2.0))]
  for it in range(iters):
    p = F.pad(d, (1, 1, 1, 1), value=math.inf)
    best = d
    for (dy, dx), ln in zip(_NB, _NB_LEN):
      nb = p[:, 1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
      best = torch.minimum(best, nb + lens[0 if ln == 1.0 else 1])
    if (it + 1) % check_every == 0 and torch.equal(best, d):
      return best
    d = best
  return d


@wp.func
def _best_neighbour(field: wp.array3d[float], e: int, i: int, j: int, h: int, w: int, c: float):
  """The smallest field[n] + |step| c over the 8 neighbours n of (i, j) (field[n] alone where c is
  not finite) and that neighbour's (row, column); (1e30, i, j) when there is none."""
  best = wp.float32(1.0e30)
  bi = i
  bj = j
  for dy in range(-1, 2):
    for dx in range(-1, 2):
      y = i + dy
      x = j + dx
      if (dy != 0 or dx != 0) and y >= 0 and y < h and x >= 0 and x < w:
        ln = 1.0
        if dy != 0 and dx != 0:
          ln = 1.41421356
        score = field[e, y, x] + ln * c
        if not wp.isfinite(c):
          score = field[e, y, x]
        if score < best:
          best = score
          bi = y
          bj = x
  return best, bi, bj


@wp.func
def _relax(d: wp.array3d[float], cost: wp.array3d[float], e: int, i: int, j: int, h: int, w: int) -> int:
  """d[e, i, j] = min over the 8 neighbours n of d[n] + |step| cost[e, i, j]; returns 1 if it fell."""
  c = cost[e, i, j]
  if not wp.isfinite(c):
    return 0
  old = d[e, i, j]
  cand, bi, bj = _best_neighbour(d, e, i, j, h, w, c)
  best = wp.min(old, cand)
  if best < old - 1.0e-6:
    d[e, i, j] = best
    return 1
  return 0


@wp.kernel
def _sweep_rows_kernel(cost: wp.array3d[float], d: wp.array3d[float], changed: wp.array[int]):
  e, i = wp.tid()
  h = d.shape[1]
  w = d.shape[2]
  n = wp.int32(0)
  for j in range(w):
    n += _relax(d, cost, e, i, j, h, w)
  for k in range(w):
    n += _relax(d, cost, e, i, w - 1 - k, h, w)
  if n > 0:
    changed[e] = 1


@wp.kernel
def _sweep_cols_kernel(cost: wp.array3d[float], d: wp.array3d[float], changed: wp.array[int]):
  e, j = wp.tid()
  h = d.shape[1]
  w = d.shape[2]
  n = wp.int32(0)
  for i in range(h):
    n += _relax(d, cost, e, i, j, h, w)
  for k in range(h):
    n += _relax(d, cost, e, h - 1 - k, j, h, w)
  if n > 0:
    changed[e] = 1


@wp.kernel
def _descend_kernel(field: wp.array3d[float], cost: wp.array3d[float], steps: int, start: wp.array2d[int], out: wp.array2d[int]):
  """Follows the steepest descent of ``field`` (path cost included) for up to ``steps`` moves."""
  e = wp.tid()
  i = start[e, 0]
  j = start[e, 1]
  out[e, 0] = i
  out[e, 1] = j
  if i < 0:
    return
  h = field.shape[1]
  w = field.shape[2]
  for _ in range(steps):
    here = field[e, i, j]
    best, bi, bj = _best_neighbour(field, e, i, j, h, w, cost[e, i, j])
    bv = field[e, bi, bj]
    if not (bv < here - 1.0e-6):
      break
    i = bi
    j = bj
  out[e, 0] = i
  out[e, 1] = j


def _stream(device: torch.device):
  return wp.stream_from_torch(torch.cuda.current_stream(device)) if device.type == "cuda" else None


def wavefront(src: torch.Tensor, cost: torch.Tensor, max_rounds: int = 200) -> torch.Tensor:
  """Multi-source shortest path costs on an 8-connected grid, batched: (N, H, W).

  ``src`` holds each source cell's initial value (+inf elsewhere), ``cost`` the cost of crossing one cell
  straight (+inf: not traversable; a diagonal move costs sqrt(2) times as much). Fast sweeping in Warp:
  each round relaxes every row left-to-right and back (one thread per world and row), then every
  column up and back, in place, until a round changes nothing (one host check per round). Same fixed
  point as ``wavefront_reference``.
  """
  wp.init()
  dev = src.device
  d = torch.where(torch.isfinite(cost), src, torch.full_like(src, math.inf)).float().contiguous()
  cost = cost.float().contiguous()
  n, h, w = d.shape
  wd, wc = wp.from_torch(d), wp.from_torch(cost)
  changed = torch.zeros(n, dtype=torch.int32, device=dev)
  wch = wp.from_torch(changed)
  wdev, stream = wp.device_from_torch(dev), _stream(dev)
  for _ in range(max_rounds):
    changed.zero_()
    wp.launch(_sweep_rows_kernel, dim=(n, h), inputs=[wc], outputs=[wd, wch], device=wdev, stream=stream)
    wp.launch(_sweep_cols_kernel, dim=(n, w), inputs=[wc], outputs=[wd, wch], device=wdev, stream=stream)
    if not bool(changed.any()):
      break
  return d


def descend(field: torch.Tensor, cost: torch.Tensor, start: torch.Tensor, steps: int) -> torch.Tensor:
  """(N, 2) cells reached from ``start`` (N, 2) (row, col; -1 = none) after up to ``steps`` moves down ``field``."""
  wp.init()
  start = start.to(torch.int32).contiguous()
  out = torch.empty_like(start)
  wp.launch(
    _descend_kernel,
    dim=len(start),
    inputs=[wp.from_torch(field.contiguous()), wp.from_torch(cost.float().contiguous()), int(steps), wp.from_torch(start)],
    outputs=[wp.from_torch(out)],
    device=wp.device_from_torch(field.device),
    stream=_stream(field.device),
  )
  return out.long()


def _disk(radius_cells: float, device) -> torch.Tensor:
  r = int(math.floor(radius_cells))
  yy, xx = torch.meshgrid(torch.arange(-r, r + 1, device=device), torch.arange(-r, r + 1, device=device), indexing="ij")
  return ((yy * yy + xx * xx) <= radius_cells * radius_cells + 1e-9).float()[None, None]


def _dilate(mask: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
  k = kernel.shape[-1]
  return F.conv2d(mask.float()[:, None], kernel, padding=k // 2)[:, 0] > 0.5


class FrontierAgent:
  """Frontier-based exploration (Yamauchi 1997), batched over worlds, on the SLAM map and pose.

  Every ``replan_every`` steps (or when a goal is reached), per world:

  1. classify the SLAM log-odds grid into free / occupied / unknown (``free_threshold``,
     ``occupied_threshold``);
  2. inflate the occupied cells: cells within ``lethal_radius`` are not traversable, and the cost of
     traversal rises near obstacles up to ``soft_radius``;
  3. frontiers: traversable free cells with an unknown 8-neighbour; clustered into 8-connected
     components (SciPy on the host), clusters under ``min_cluster`` cells dropped;
  4. selection by distance and utility in one multi-source wavefront (Bellman-Ford relaxation in
     torch, all worlds at once): every frontier cell is a source with initial value
     -utility_weight * min(cluster length, utility_cap), so the field at the robot is
     min over frontiers of (path cost - weighted utility) and its descent is the path to the chosen
     frontier (utility_weight 0 gives Yamauchi's nearest frontier);
  5. when the robot makes no progress for ``stuck_steps`` steps its goal is given up (a disk around it
     is excluded from the frontiers).

  Every step: follow the field's descent from the robot's cell for ``lookahead`` metres and steer to
  that point with pure pursuit (turn in place above ``turn_in_place``), slowing and stopping for
  obstacles the lidar sees ahead. Without a reachable frontier the robot turns in place (the
  180-degree lidar cannot see behind it); after ``spin_steps`` steps with no frontier at all, or with
  no reachable cell of the plan within 0.4 m, it stops for good (``finished``).
  """

  name = "frontier"

  def __init__(self, cfg: FrontierConfig = FrontierConfig()):
    if cfg.downsample < 1 or cfg.replan_every < 1:
      raise ValueError("FrontierConfig: downsample and replan_every must be >= 1")
    self.cfg = cfg
    self.plan_count = 0
    """Plans made since the last reset (for timing)."""

  def base_env_config(self) -> EnvConfig:
    return EnvConfig()

  # --- set-up -----------------------------------------------------------------------------------

  def reset(self, env) -> None:
    slam = env.slam
    if not isinstance(slam, MapBackend):
      raise ValueError("the frontier agent needs a SLAM backend with a log-odds map (the Warp SLAM: --slam warp)")
    cfg = self.cfg
    self.device = env.device
    self.n = env.num_envs
    self.f = cfg.downsample
    h, w = slam.logodds.shape[1:]
    self.h, self.w = h // self.f, w // self.f
    self.res = float(slam.cfg.resolution) * self.f
    self.origin = tuple(float(v) for v in slam.grid_origin)
    dev = self.device
    self.lethal_k = _disk(cfg.lethal_radius / self.res, dev)
    self.soft_ks = [_disk(r / self.res, dev) for r in np.arange(cfg.lethal_radius + self.res, cfg.soft_radius + 1e-9, self.res)]
    self.field = torch.full((self.n, self.h, self.w), math.inf, device=dev)
    self.cost = torch.ones((self.n, self.h, self.w), device=dev)
    self.blacklist = torch.zeros((self.n, self.h, self.w), dtype=torch.bool, device=dev)
    self.goal = torch.full((self.n, 2), -1, dtype=torch.long, device=dev)
    self.anchor = env.est_pose[:, :2].to(dev, torch.float32).clone()
    self.since_progress = torch.zeros(self.n, dtype=torch.long, device=dev)
    self.no_frontier = torch.zeros(self.n, dtype=torch.long, device=dev)
    self.lost_steps = torch.zeros(self.n, dtype=torch.long, device=dev)
    self.has_frontier = torch.zeros(self.n, dtype=torch.bool, device=dev)
    self.finished = torch.zeros(self.n, dtype=torch.bool, device=dev)
    """Worlds whose robot stopped for good (no frontier left, or lost for spin_steps)."""
    self.t = 0
    self.last_plan = -(10**9)
    self.replan = True
    self.plan_count = 0
    geo = env.sim.lidar_geometry
    ang = torch.as_tensor(geo.beam_angles, dtype=torch.float32, device=dev)
    self._beam_cos, self._beam_sin = torch.cos(ang), torch.sin(ang)
    self._mount = geo.mount[:2]
    self._max_range = geo.max_range
    r = 4
    yy, xx = torch.meshgrid(torch.arange(-r, r + 1, device=dev), torch.arange(-r, r + 1, device=dev), indexing="ij")
    self._near_dy, self._near_dx = yy.reshape(-1), xx.reshape(-1)
    self._near_d2 = (yy * yy + xx * xx).reshape(-1).float()

  # --- planning ---------------------------------------------------------------------------------

  def _grid(self, env) -> tuple[torch.Tensor, torch.Tensor]:
    """free, occupied masks (N, h, w) on the planning grid."""
    lo = env.slam.logodds
    if self.f > 1:
      lo = lo[:, : self.h * self.f, : self.w * self.f]
      occ = F.max_pool2d(lo[:, None], self.f)[:, 0] > self.cfg.occupied_threshold
      free = (-F.max_pool2d(-lo[:, None], self.f)[:, 0] < -self.cfg.free_threshold) & ~occ
      return free, occ
    return lo < -self.cfg.free_threshold, lo > self.cfg.occupied_threshold

  def _plan(self, env, cells: torch.Tensor) -> None:
    cfg = self.cfg
    free, occ = self._grid(env)
    unknown = ~free & ~occ
    lethal = _dilate(occ, self.lethal_k)
    soft = torch.zeros_like(free, dtype=torch.float32)
    for k in self.soft_ks:
      soft += _dilate(occ, k).float()
    cost = self.res * (1.0 + cfg.soft_cost * soft / max(len(self.soft_ks), 1))  # metres per cell crossed
    trav = free & ~lethal
    cost = torch.where(trav, cost, torch.full_like(cost, math.inf))
    near = self._near_robot(cells, cfg.goal_radius)
    frontier = trav & ~self.blacklist & ~near & (F.max_pool2d(unknown.float()[:, None], 3, stride=1, padding=1)[:, 0] > 0)
    fr = frontier.cpu().numpy()
    structure = np.zeros((3, 3, 3), dtype=bool)
    structure[1] = True  # 8-connected within a world, never across worlds
    labels, count = ndimage.label(fr, structure=structure)
    src = torch.full(free.shape, math.inf, device=self.device)
    if count:
      sizes = np.bincount(labels.ravel())
      sizes[0] = 0
      size_cell = sizes[labels]
      keep = fr & (size_cell >= cfg.min_cluster)
      util = np.minimum(size_cell * self.res, cfg.utility_cap)
      src_np = np.where(keep, -cfg.utility_weight * util, np.inf).astype(np.float32)
      src = torch.from_numpy(src_np).to(self.device)
    self.field = wavefront(src, cost)
    self.cost = cost
    self.has_frontier = torch.isfinite(src).flatten(1).any(1)
    # goal of each world: follow the descent from the robot to its end
    self.goal = self._descend(self._start_cells(cells), 4 * (self.h + self.w))
    self.goal = torch.where(self.has_frontier[:, None], self.goal, torch.full_like(self.goal, -1))
    self.last_plan = self.t
    self.replan = False
    self.plan_count += 1

  def _near_robot(self, cells: torch.Tensor, radius: float) -> torch.Tensor:
    """(N, h, w) cells within ``radius`` (m) of each world's robot cell."""
    yy = torch.arange(self.h, device=self.device).view(1, -1, 1)
    xx = torch.arange(self.w, device=self.device).view(1, 1, -1)
    r = radius / self.res
    return ((yy - cells[:, 0].view(-1, 1, 1)) ** 2 + (xx - cells[:, 1].view(-1, 1, 1)) ** 2) <= r * r

  def _start_cells(self, cells: torch.Tensor) -> torch.Tensor:
    """The robot's cell, or the nearest cell with a finite field within 4 cells; (-1, -1) if none."""
    ar = torch.arange(self.n, device=self.device)
    r = (cells[:, :1] + self._near_dy[None]).clamp(0, self.h - 1)
    c = (cells[:, 1:] + self._near_dx[None]).clamp(0, self.w - 1)
    vals = self.field[ar[:, None], r, c]
    d2 = torch.where(torch.isfinite(vals), self._near_d2[None].expand_as(vals), torch.full_like(vals, math.inf))
    k = d2.argmin(1)
    ok = torch.isfinite(d2.gather(1, k[:, None])[:, 0])
    out = torch.stack([r.gather(1, k[:, None])[:, 0], c.gather(1, k[:, None])[:, 0]], dim=-1)
    return torch.where(ok[:, None], out, torch.full_like(out, -1))

  def _descend(self, cells: torch.Tensor, steps: int) -> torch.Tensor:
    """``steps`` moves along the field's steepest descent (8-neighbourhood, path cost included)."""
    return descend(self.field, self.cost, cells, steps)

  # --- acting -----------------------------------------------------------------------------------

  def _cells(self, xy: torch.Tensor) -> torch.Tensor:
    c = torch.floor((xy[:, 0] - self.origin[0]) / self.res).long()
    r = torch.floor((xy[:, 1] - self.origin[1]) / self.res).long()
    return torch.stack([r.clamp(0, self.h - 1), c.clamp(0, self.w - 1)], dim=-1)

  def _centre(self, cells: torch.Tensor) -> torch.Tensor:
    return torch.stack([self.origin[0] + (cells[:, 1].float() + 0.5) * self.res, self.origin[1] + (cells[:, 0].float() + 0.5) * self.res], dim=-1)

  def act(self, env) -> torch.Tensor:
    cfg = self.cfg
    pose = env.est_pose.to(self.device, torch.float32)
    cells = self._cells(pose[:, :2])
    if self.replan or self.t - self.last_plan >= cfg.replan_every or self.t == 1:  # t = 1: the first map
      self._plan(env, cells)
    start = self._start_cells(cells)
    look = self._descend(start, max(1, int(round(cfg.lookahead / self.res))))
    found = start[:, 0] >= 0
    goal_xy = self._centre(self.goal.clamp_min(0))
    near_goal = (self.goal[:, 0] >= 0) & ((goal_xy - pose[:, :2]).norm(dim=1) < cfg.goal_radius)
    reached = found & ((look == start).all(1) | near_goal)
    # progress: the robot must get 0.3 m away from where it last was within stuck_steps
    moved = (pose[:, :2] - self.anchor).norm(dim=1) > 0.3
    self.anchor = torch.where(moved[:, None], pose[:, :2], self.anchor)
    self.since_progress = torch.where(moved, torch.zeros_like(self.since_progress), self.since_progress + 1)
    stuck = found & (self.since_progress > cfg.stuck_steps) & (self.goal[:, 0] >= 0)
    self.no_frontier = torch.where(self.has_frontier, torch.zeros_like(self.no_frontier), self.no_frontier + 1)
    self.lost_steps = torch.where(found, torch.zeros_like(self.lost_steps), self.lost_steps + 1)
    if bool((reached | stuck).any()):
      if bool(stuck.any()):
        self._give_up(stuck)
      self.replan = True

    cmd = self._pursue(pose, self._centre(look), env.sim.ranges)
    spin = torch.stack([torch.zeros(self.n, device=self.device), torch.full((self.n,), cfg.w_max, device=self.device)], dim=-1)
    idle = torch.zeros_like(cmd)
    lost = ~found | reached
    cmd = torch.where(lost[:, None], spin, cmd)
    done = (self.no_frontier > cfg.spin_steps) | (self.lost_steps > cfg.spin_steps)
    self.finished |= done
    cmd = torch.where(self.finished[:, None], idle, cmd)
    self.t += 1
    return cmd

  def _give_up(self, stuck: torch.Tensor) -> None:
    rad = self.cfg.blacklist_radius / self.res
    yy = torch.arange(self.h, device=self.device).view(1, -1, 1)
    xx = torch.arange(self.w, device=self.device).view(1, 1, -1)
    g = self.goal
    disk = ((yy - g[:, 0].view(-1, 1, 1)) ** 2 + (xx - g[:, 1].view(-1, 1, 1)) ** 2) <= rad * rad
    self.blacklist |= disk & stuck.view(-1, 1, 1)
    self.since_progress = torch.where(stuck, torch.zeros_like(self.since_progress), self.since_progress)

  def _pursue(self, pose: torch.Tensor, target: torch.Tensor, ranges: torch.Tensor) -> torch.Tensor:
    """Pure pursuit towards ``target`` (N, 2) within the action box, with a lidar safety layer."""
    cfg = self.cfg
    c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
    d = target - pose[:, :2]
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    alpha = torch.atan2(ly, lx)
    dist = torch.hypot(lx, ly).clamp_min(1e-3)
    v = cfg.v_max * (1.0 - alpha.abs() / cfg.turn_in_place).clamp(0.0, 1.0)
    kappa = 2.0 * torch.sin(alpha) / dist  # pure pursuit: the arc through the lookahead point
    v = torch.minimum(v, cfg.w_max / kappa.abs().clamp_min(1e-6))
    # w = v kappa, but at least heading_gain * alpha so that slow motion still turns
    w = torch.sign(alpha) * torch.maximum((v * kappa).abs(), cfg.heading_gain * alpha.abs())
    w = w.clamp(-cfg.w_max, cfg.w_max)
    in_place = alpha.abs() >= cfg.turn_in_place
    w = torch.where(in_place, cfg.w_max * torch.sign(alpha), w)
    # lidar safety: obstacle points in the robot frame, inside the swept width ahead
    r = ranges.to(self.device, torch.float32)
    hit = r < self._max_range - 1e-3
    px = self._mount[0] + r * self._beam_cos[None]
    py = self._mount[1] + r * self._beam_sin[None]
    ahead = hit & (py.abs() < 0.16) & (px > 0.0)
    front = torch.where(ahead, px - 0.04, torch.full_like(px, math.inf)).min(1).values  # clearance from the bumper
    scale = ((front - cfg.stop_distance) / (cfg.slow_distance - cfg.stop_distance)).clamp(0.0, 1.0)
    v = torch.minimum(v, cfg.v_max * scale)
    blocked = front < cfg.stop_distance
    w = torch.where(blocked & (w.abs() < 0.3 * cfg.w_max), cfg.w_max * torch.where(alpha >= 0, 1.0, -1.0), w)
    return torch.stack([v.clamp(0.0, cfg.v_max), w.clamp(-cfg.w_max, cfg.w_max)], dim=-1)


class MixedAgent:
  """Several agents side by side in one env: ``agents[j]`` drives worlds ``j * block .. (j + 1) * block - 1``.

  Every agent acts on all worlds (they are batched; its commands for the other blocks are dropped).
  Recurrent and planner states are per world, so a world is driven by its agent alone, with one
  caveat shared with any batched run: a decision an agent makes for all worlds at once (the frontier
  explorer replans every world when any world reaches or gives up its goal) may come at other
  moments than in an env of its own block. On the CPU one env of k blocks costs little more than one of a block
  (the simulator's time is mostly per launch, not per world), so ``aslam demo`` runs its agents this
  way. The env is built from ``env_config`` (the agents' shared environment: e.g. the map variant's,
  whose 'policy' group is the uncertainty variant's observation)."""

  def __init__(self, agents: list, block: int, env_config: EnvConfig):
    if not agents or block < 1:
      raise ValueError("MixedAgent needs at least one agent and block >= 1")
    self.agents, self.block, self.env_config = list(agents), int(block), env_config
    self.name = "+".join(a.name for a in self.agents)

  def base_env_config(self) -> EnvConfig:
    return self.env_config

  def worlds(self, j: int) -> range:
    """The worlds agent j drives."""
    return range(j * self.block, (j + 1) * self.block)

  def reset(self, env) -> None:
    if env.num_envs != self.block * len(self.agents):
      raise ValueError(f"MixedAgent: {len(self.agents)} agents x {self.block} worlds need {self.block * len(self.agents)} envs, got {env.num_envs}")
    for a in self.agents:
      a.reset(env)

  def act(self, env) -> torch.Tensor:
    cmds = [a.act(env).to(env.device, torch.float32) for a in self.agents]
    return torch.cat([c[j * self.block : (j + 1) * self.block] for j, c in enumerate(cmds)], dim=0)


def make_agent(spec: str, device: str | torch.device = "cpu", seed: int = 0, frontier: FrontierConfig = FrontierConfig(), stochastic: bool = False):
  """'random', 'wander', 'frontier' or a checkpoint (a model_<k>.pt, a run folder, 'latest' or a shipped policy's name)."""
  if spec == "random":
    return RandomAgent(seed=seed)
  if spec == "wander":
    return WanderAgent()
  if spec == "frontier":
    return FrontierAgent(frontier)
  return PolicyAgent(spec, device=device, stochastic=stochastic)
