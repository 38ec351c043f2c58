"""The frontier explorer (Yamauchi 1997), batched over worlds, on the SLAM's own log-odds map and pose
estimate: ``FrontierAgent`` (an agent of ``aslam.agents``) and its configuration.

It lives in ``aslam.env`` because the env can also run it as a *planner* for its observation: with
``MapObsConfig.frontier_hint`` the map variant's policy sees the frontier planner's lookahead point
(``FrontierAgent.hint``), a hierarchy in which the planner picks the frontier and the path and the
learned policy drives (docs/imitation.md). It plans on what the robot has (its SLAM map, its
estimated pose and its lidar), never the ground truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
import warp as wp
from scipy import ndimage

from aslam.env.config import EnvConfig
from aslam.gridplan import GridPlanner, descend_from, nearest_reached, wavefront
from aslam.slam import MapBackend

__all__ = ["FrontierAgent", "FrontierConfig", "HINT_DIM"]

HINT_DIM = 5
"""Size of ``FrontierAgent.hint``, the planner's view a policy may observe (``MapObsConfig.frontier_hint``)."""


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
  """Steps between a world's plans (it also replans when its goal is reached or given up)."""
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
  planner: Literal["auto", "dijkstra", "sweep", "legacy"] = "auto"
  """How plans are made (docs/evaluation.md). 'dijkstra' and 'sweep': each world plans on its own
  schedule (every replan_every steps, or when its goal is reached or given up), with a truncated
  exact distance transform for the inflation, union-find frontier clusters and the wavefront by
  Dijkstra (one thread per world) or fast sweeping, all in Warp on the env's device; 'auto':
  Dijkstra on the CPU, sweeping on CUDA. 'legacy': the original pipeline, kept for timing
  comparisons (``aslam bench --what frontier``): conv2d disk dilations, SciPy cluster labels on the
  host, the sweeping wavefront, and every world replanned whenever one of them needs to."""


def _disk(radius_cells: float, device) -> torch.Tensor:
  r = int(math.floor(radius_cells))
  yy, xx = torch.meshgrid(torch.arange(-r, r + 1, device=device), torch.arange(-r, r + 1, device=device), indexing="ij")
  return ((yy * yy + xx * xx) <= radius_cells * radius_cells + 1e-9).float()[None, None]


def _dilate(mask: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
  k = kernel.shape[-1]
  return F.conv2d(mask.float()[:, None], kernel, padding=k // 2)[:, 0] > 0.5


def _int_d2(radius_cells: float) -> int:
  """The largest integer squared cell distance d2 with d2 <= radius^2 in float32 (the test of the
  original torch code: an int64 tensor against a Python float)."""
  return int(math.floor(np.float32(radius_cells * radius_cells)))


@wp.struct
class _StepParams:
  """What ``_step_kernel`` needs of ``FrontierConfig`` and the grid (lengths in metres)."""

  ox: float
  oy: float
  res: float
  look_steps: int
  goal_radius: float
  stuck_steps: int
  spin_steps: int
  blacklist_r: int
  blacklist_d2: int
  v_max: float
  w_max: float
  turn_in_place: float
  heading_gain: float
  stop_distance: float
  slow_distance: float
  mount_x: float
  mount_y: float
  max_range: float
  look_dist: float


@wp.kernel
def _need_kernel(
  pose: wp.array2d[float],
  p: _StepParams,
  h: int,
  w: int,
  t: int,
  every: int,
  skip_finished: int,
  replan: wp.array[wp.bool],
  last_plan: wp.array[int],
  born: wp.array[int],
  finished: wp.array[wp.bool],
  cells: wp.array2d[int],
  need: wp.array[wp.bool],
  any_need: wp.array[int],
):
  """Each world's cell (row, col) and whether it plans now: at the first two steps of its episode
  (the second: its first map), ``every`` steps after its last plan, and after its goal was reached
  or given up (``replan``); not once it has finished (with ``skip_finished``)."""
  e = wp.tid()
  c = int(wp.floor((pose[e, 0] - p.ox) / p.res))
  r = int(wp.floor((pose[e, 1] - p.oy) / p.res))
  cells[e, 0] = wp.clamp(r, 0, h - 1)
  cells[e, 1] = wp.clamp(c, 0, w - 1)
  nd = replan[e] or (t - last_plan[e] >= every) or (t - born[e] <= 1)
  if skip_finished != 0 and finished[e]:
    nd = False
  need[e] = nd
  if nd:
    any_need[0] = 1


@wp.kernel
def _finish_kernel(
  field: wp.array3d[float],
  cost: wp.array3d[float],
  cells: wp.array2d[int],
  need: wp.array[wp.bool],
  has: wp.array[wp.bool],
  t: int,
  steps: int,
  has_frontier: wp.array[wp.bool],
  goal: wp.array2d[int],
  last_plan: wp.array[int],
  replan: wp.array[wp.bool],
  counts: wp.array[int],
):
  """After a plan of the ``need`` worlds: the goal (the end of the descent from the robot's start
  cell, none without a frontier), the plan step, and the plan counter."""
  e = wp.tid()
  if not need[e]:
    return
  has_frontier[e] = has[e]
  si, sj = nearest_reached(field, e, cells[e, 0], cells[e, 1], 4)
  gi = int(-1)
  gj = int(-1)
  if has[e] and si >= 0:
    gi, gj = descend_from(field, cost, e, si, sj, steps)
  goal[e, 0] = gi
  goal[e, 1] = gj
  last_plan[e] = t
  replan[e] = False
  wp.atomic_add(counts, 1, 1)


@wp.func
def _sign(x: float) -> float:
  s = float(0.0)
  if x > 0.0:
    s = 1.0
  elif x < 0.0:
    s = -1.0
  return s


@wp.kernel
def _step_kernel(
  pose: wp.array2d[float],
  cells: wp.array2d[int],
  field: wp.array3d[float],
  cost: wp.array3d[float],
  ranges: wp.array2d[float],
  beam_cos: wp.array[float],
  beam_sin: wp.array[float],
  p: _StepParams,
  goal: wp.array2d[int],
  anchor: wp.array2d[float],
  since_progress: wp.array[int],
  no_frontier: wp.array[int],
  lost_steps: wp.array[int],
  has_frontier: wp.array[wp.bool],
  finished: wp.array[wp.bool],
  replan: wp.array[wp.bool],
  blacklist: wp.array3d[wp.bool],
  cmd: wp.array2d[float],
  hint: wp.array2d[float],
):
  """One step of one world between plans (``FrontierAgent.act``): the start cell and the lookahead
  point down the field, goal reached / progress / stuck / give-up bookkeeping, and the command:
  pure pursuit with the lidar safety layer, a turn in place when lost or at the goal, a stop for
  good once finished."""
  e = wp.tid()
  px = pose[e, 0]
  py = pose[e, 1]
  th = pose[e, 2]
  si, sj = nearest_reached(field, e, cells[e, 0], cells[e, 1], 4)
  li, lj = descend_from(field, cost, e, si, sj, p.look_steps)
  found = si >= 0
  gi = goal[e, 0]
  gj = goal[e, 1]
  gx = p.ox + (float(wp.max(gj, 0)) + 0.5) * p.res
  gy = p.oy + (float(wp.max(gi, 0)) + 0.5) * p.res
  near_goal = gi >= 0 and wp.sqrt((gx - px) * (gx - px) + (gy - py) * (gy - py)) < p.goal_radius
  reached = found and ((li == si and lj == sj) or near_goal)
  # progress: the robot must get 0.3 m away from where it last was within stuck_steps
  ax = anchor[e, 0]
  ay = anchor[e, 1]
  sp = since_progress[e] + 1
  if wp.sqrt((px - ax) * (px - ax) + (py - ay) * (py - ay)) > 0.3:
    anchor[e, 0] = px
    anchor[e, 1] = py
    sp = 0
  stuck = found and sp > p.stuck_steps and gi >= 0
  nf = no_frontier[e] + 1
  if has_frontier[e]:
    nf = 0
  ls = lost_steps[e] + 1
  if found:
    ls = 0
  if stuck:  # give the goal up: a disk around it leaves the frontiers for the rest of the episode
    r = p.blacklist_r
    for a in range(-r, r + 1):
      for b in range(-r, r + 1):
        y = gi + a
        x = gj + b
        if a * a + b * b <= p.blacklist_d2 and y >= 0 and y < blacklist.shape[1] and x >= 0 and x < blacklist.shape[2]:
          blacklist[e, y, x] = True
    sp = 0
  since_progress[e] = sp
  no_frontier[e] = nf
  lost_steps[e] = ls
  if reached or stuck:
    replan[e] = True
  # pure pursuit towards the lookahead point's centre
  tx = p.ox + (float(lj) + 0.5) * p.res
  ty = p.oy + (float(li) + 0.5) * p.res
  c = wp.cos(th)
  s = wp.sin(th)
  dx = tx - px
  dy = ty - py
  lx = c * dx + s * dy
  ly = -s * dx + c * dy
  alpha = wp.atan2(ly, lx)
  dist = wp.max(wp.sqrt(lx * lx + ly * ly), 1.0e-3)
  v = p.v_max * wp.clamp(1.0 - wp.abs(alpha) / p.turn_in_place, 0.0, 1.0)
  kappa = 2.0 * wp.sin(alpha) / dist  # the arc through the lookahead point
  v = wp.min(v, p.w_max / wp.max(wp.abs(kappa), 1.0e-6))
  # w = v kappa, but at least heading_gain * alpha so that slow motion still turns
  om = _sign(alpha) * wp.max(wp.abs(v * kappa), p.heading_gain * wp.abs(alpha))
  om = wp.clamp(om, -p.w_max, p.w_max)
  if wp.abs(alpha) >= p.turn_in_place:
    om = p.w_max * _sign(alpha)
  # lidar safety: obstacle points in the robot frame, inside the swept width ahead
  front = float(wp.inf)
  for k in range(ranges.shape[1]):
    rk = ranges[e, k]
    if rk < p.max_range - 1.0e-3:
      bx = p.mount_x + rk * beam_cos[k]
      by = p.mount_y + rk * beam_sin[k]
      if wp.abs(by) < 0.16 and bx > 0.0:
        front = wp.min(front, bx - 0.04)  # clearance from the bumper
  scale = wp.clamp((front - p.stop_distance) / (p.slow_distance - p.stop_distance), 0.0, 1.0)
  v = wp.min(v, p.v_max * scale)
  if front < p.stop_distance and wp.abs(om) < 0.3 * p.w_max:
    om = p.w_max
    if alpha < 0.0:
      om = -p.w_max
  v = wp.clamp(v, 0.0, p.v_max)
  om = wp.clamp(om, -p.w_max, p.w_max)
  if not found or reached:  # lost, or at the goal until the next plan: turn in place
    v = 0.0
    om = p.w_max
  fin = finished[e] or nf > p.spin_steps or ls > p.spin_steps
  finished[e] = fin
  if fin:
    v = 0.0
    om = 0.0
  cmd[e, 0] = v
  cmd[e, 1] = om
  # the planner's view for a policy (FrontierAgent.hint): the lookahead point while following a plan
  follow = found and not reached and not fin
  hint[e, 0] = 0.0
  hint[e, 1] = 0.0
  hint[e, 2] = 0.0
  hint[e, 3] = 0.0
  hint[e, 4] = 0.0
  if follow:
    hint[e, 0] = wp.cos(alpha)
    hint[e, 1] = wp.sin(alpha)
    hint[e, 2] = wp.min(dist / p.look_dist, 1.0)
  elif fin:
    hint[e, 4] = 1.0
  else:
    hint[e, 3] = 1.0


_STATE = (
  "goal",
  "anchor",
  "since_progress",
  "no_frontier",
  "lost_steps",
  "has_frontier",
  "finished",
  "replan",
  "blacklist",
  "born",
  "last_plan",
  "cells",
  "need",
  "_any",
  "_counts",
  "_all",
  "cmd",
  "hint",
  "_beam_cos",
  "_beam_sin",
  "_pose",
  "_ranges",
)
"""The agent's per-world state tensors, updated in place by its kernels (their Warp views are made once per reset)."""


class FrontierAgent:
  """Frontier-based exploration (Yamauchi 1997), batched over worlds, on the SLAM map and pose.

  Each world plans on its own schedule: at the first two steps, every ``replan_every`` steps, and
  at the step after its goal was reached or given up. A plan of one world:

  1. classify the SLAM log-odds grid into free / occupied / unknown (``free_threshold``,
     ``occupied_threshold``);
  2. inflate the occupied cells: cells within ``lethal_radius`` are not traversable, and the cost of
     traversal rises near obstacles up to ``soft_radius`` (from an exact Euclidean distance
     transform truncated at ``soft_radius``: ``aslam.gridplan.obstacle_cost``);
  3. frontiers: traversable free cells with an unknown 8-neighbour; clustered into 8-connected
     components (union-find), clusters under ``min_cluster`` cells dropped;
  4. selection by distance and utility in one multi-source wavefront: every frontier cell is a
     source with initial value -utility_weight * min(cluster length, utility_cap), so the field at
     the robot is min over frontiers of (path cost - weighted utility) and its descent is the path
     to the chosen frontier (utility_weight 0 gives Yamauchi's nearest frontier); Dijkstra on the
     CPU, fast sweeping on CUDA (``FrontierConfig.planner``, ``aslam.gridplan.wavefront``);
  5. when the robot makes no progress for ``stuck_steps`` steps its goal is given up (a disk around it
     is excluded from the frontiers).

  All of it runs in Warp kernels on the env's device, masked to the worlds that plan; on CUDA the
  only host syncs are the sweeping wavefront's convergence checks (one per round, at every step:
  some world plans at nearly every step of a large batch).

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
    if cfg.planner not in ("auto", "dijkstra", "sweep", "legacy"):
      raise ValueError(f"FrontierConfig.planner must be auto, dijkstra, sweep or legacy, got {cfg.planner!r}")
    self.cfg = cfg
    self._counts: torch.Tensor | None = None

  @property
  def plan_count(self) -> int:
    """Steps since the last reset at which at least one world planned (reading it syncs on CUDA)."""
    return int(self._counts[0]) if self._counts is not None else 0

  @property
  def world_plan_count(self) -> int:
    """World plans since the last reset: a step that replans k worlds counts k (syncs on CUDA)."""
    return int(self._counts[1]) if self._counts is not None else 0

  def base_env_config(self) -> EnvConfig:
    return EnvConfig()

  # --- set-up -----------------------------------------------------------------------------------

  def reset(self, env, env_ids: torch.Tensor | None = None) -> None:
    """Starts the episodes of all worlds, or with ``env_ids`` (indices or an (N,) bool mask) of
    those worlds only, after the env reset them (auto-reset): their blacklist, goal, counters and
    plan are cleared, the other worlds go on. No host sync."""
    if env_ids is not None and getattr(self, "n", None) == env.num_envs:
      self._reset_worlds(env, env_ids)
      return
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
    soft_radii = np.arange(cfg.lethal_radius + self.res, cfg.soft_radius + 1e-9, self.res)
    self._lethal_cells = cfg.lethal_radius / self.res
    self._soft_cells = [float(r) / self.res for r in soft_radii]
    self._near_d2 = _int_d2(cfg.goal_radius / self.res)
    self._blacklist_d2 = _int_d2(cfg.blacklist_radius / self.res)
    self.legacy = cfg.planner == "legacy"
    if self.legacy:
      self.lethal_k = _disk(self._lethal_cells, dev)
      self.soft_ks = [_disk(r, dev) for r in self._soft_cells]
      self.field = torch.full((self.n, self.h, self.w), math.inf, device=dev)
      self.cost = torch.ones((self.n, self.h, self.w), device=dev)
    else:
      kw = dict(res=self.res, free_threshold=cfg.free_threshold, occupied_threshold=cfg.occupied_threshold, lethal_radius=self._lethal_cells)
      kw.update(soft_radii=self._soft_cells, soft_cost=cfg.soft_cost, near_d2=self._near_d2, min_cluster=cfg.min_cluster)
      kw.update(utility_weight=cfg.utility_weight, utility_cap=cfg.utility_cap, method="auto" if cfg.planner == "auto" else cfg.planner)
      key = (self.n, self.h, self.w, str(dev), tuple(sorted((k, str(v)) for k, v in kw.items())))
      if getattr(self, "_planner_key", None) == key:
        self.planner.reset()  # same worlds and grid: reuse the buffers
      else:
        self.planner = GridPlanner(self.n, self.h, self.w, dev, **kw)
        self._planner_key = key
      self.field, self.cost = self.planner.field, self.planner.cost
    self.blacklist = torch.zeros((self.n, self.h, self.w), dtype=torch.bool, device=dev)
    i32 = dict(dtype=torch.int32, device=dev)
    self.goal = torch.full((self.n, 2), -1, **i32)
    self.anchor = env.est_pose[:, :2].to(dev, torch.float32).clone()
    self.since_progress = torch.zeros(self.n, **i32)
    self.no_frontier = torch.zeros(self.n, **i32)
    self.lost_steps = torch.zeros(self.n, **i32)
    self.has_frontier = torch.zeros(self.n, dtype=torch.bool, device=dev)
    self.finished = torch.zeros(self.n, dtype=torch.bool, device=dev)
    """Worlds whose robot stopped for good (no frontier left, or lost for spin_steps)."""
    self.t = 0
    self.born = torch.zeros(self.n, **i32)
    """The step at which each world's episode started (its first two steps plan)."""
    self.last_plan = torch.full((self.n,), -(10**9), **i32)
    self.replan = torch.ones(self.n, dtype=torch.bool, device=dev)
    self.cells = torch.zeros((self.n, 2), **i32)
    self.need = torch.zeros(self.n, dtype=torch.bool, device=dev)
    self._any = torch.zeros(1, **i32)
    self._counts = torch.zeros(2, **i32)
    self._all = torch.ones(self.n, dtype=torch.bool, device=dev)
    self.cmd = torch.zeros((self.n, 2), device=dev)
    self.hint = torch.zeros((self.n, HINT_DIM), device=dev)
    """(N, HINT_DIM) the planner's view after the last ``act`` (``_step_kernel``): following a plan,
    (cos a, sin a, d / lookahead, 0, 0) for the lookahead point at bearing a and distance d in the
    robot's estimated frame; (0, 0, 0, 1, 0) turning in place (no reachable plan, or at the goal
    until the next plan); (0, 0, 0, 0, 1) stopped for good (finished)."""
    geo = env.sim.lidar_geometry
    ang = torch.as_tensor(geo.beam_angles, dtype=torch.float32, device=dev)
    self._beam_cos, self._beam_sin = torch.cos(ang).contiguous(), torch.sin(ang).contiguous()
    p = _StepParams()
    p.ox, p.oy, p.res = self.origin[0], self.origin[1], self.res
    p.look_steps = max(1, int(round(cfg.lookahead / self.res)))
    p.look_dist = float(cfg.lookahead)
    p.goal_radius, p.stuck_steps, p.spin_steps = cfg.goal_radius, cfg.stuck_steps, cfg.spin_steps
    p.blacklist_d2 = self._blacklist_d2
    p.blacklist_r = int(math.isqrt(max(self._blacklist_d2, 0)))
    p.v_max, p.w_max, p.turn_in_place, p.heading_gain = cfg.v_max, cfg.w_max, cfg.turn_in_place, cfg.heading_gain
    p.stop_distance, p.slow_distance = cfg.stop_distance, cfg.slow_distance
    p.mount_x, p.mount_y, p.max_range = float(geo.mount[0]), float(geo.mount[1]), float(geo.max_range)
    self._params = p
    self._pose = torch.zeros((self.n, 3), device=dev)
    self._ranges = torch.zeros(tuple(env.sim.ranges.shape), device=dev)
    self._wp = W = {k: wp.from_torch(getattr(self, k)) for k in _STATE}
    self._wdev = wp.device_from_torch(dev)
    # the two launches of every step, recorded once (a replay skips packing their arguments)
    inputs = [W["_pose"], p, self.h, self.w, 0, cfg.replan_every, 0 if self.legacy else 1]
    inputs += [W["replan"], W["last_plan"], W["born"], W["finished"], W["cells"], W["need"], W["_any"]]
    self._need_cmd = wp.launch(_need_kernel, dim=self.n, inputs=inputs, device=self._wdev, record_cmd=True)
    inputs = [W["_pose"], W["cells"], wp.from_torch(self.field), wp.from_torch(self.cost), W["_ranges"], W["_beam_cos"], W["_beam_sin"]]
    inputs += [p, W["goal"], W["anchor"], W["since_progress"], W["no_frontier"], W["lost_steps"], W["has_frontier"]]
    inputs += [W["finished"], W["replan"], W["blacklist"], W["cmd"], W["hint"]]
    self._step_cmd = wp.launch(_step_kernel, dim=self.n, inputs=inputs, device=self._wdev, record_cmd=True)

  def _stream(self):
    return wp.stream_from_torch(torch.cuda.current_stream(self.device)) if self.device.type == "cuda" else None

  def _reset_worlds(self, env, env_ids: torch.Tensor) -> None:
    m = torch.as_tensor(env_ids, device=self.device)
    if m.dtype != torch.bool:
      m = torch.zeros(self.n, dtype=torch.bool, device=self.device).index_fill_(0, m.long(), True)
    # in place: the kernels hold Warp views of these tensors
    self.blacklist.masked_fill_(m[:, None, None], False)
    self.goal.masked_fill_(m[:, None], -1)
    self.anchor.copy_(torch.where(m[:, None], env.est_pose[:, :2].to(self.device, torch.float32), self.anchor))
    for t in (self.since_progress, self.no_frontier, self.lost_steps):
      t.masked_fill_(m, 0)
    self.has_frontier.masked_fill_(m, False)
    self.finished.masked_fill_(m, False)
    self.born.masked_fill_(m, self.t)
    self.last_plan.masked_fill_(m, -(10**9))
    self.replan.masked_fill_(m, True)
    if self.legacy:
      self.field[m] = math.inf
    else:
      self.planner.reset(m)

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

  def _logodds(self, env) -> torch.Tensor:
    """The log-odds grid the planner classifies (the SLAM's own; with ``downsample``, a coarse grid
    of -inf (free), +inf (occupied) and NaN (unknown) cells from ``_grid``)."""
    if self.f == 1:
      return env.slam.logodds
    free, occ = self._grid(env)
    lo = torch.full(free.shape, math.nan, device=self.device)
    return lo.masked_fill(free, -math.inf).masked_fill(occ, math.inf)

  def _launch(self, kernel, dim, inputs) -> None:
    wp.launch(kernel, dim=dim, inputs=inputs, device=self._wdev, stream=self._stream())

  def _plan(self, env, cells: torch.Tensor, need: torch.Tensor) -> None:
    """Replans the ``need`` worlds (the others keep their field, cost, goal and frontier flag)."""
    has = self.planner.plan(self._logodds(env), cells, self.blacklist, need)
    self._finish_plan(need, has)

  def _finish_plan(self, need: torch.Tensor, has: torch.Tensor) -> None:
    W = self._wp
    self._counts[:1] += self._any
    inputs = [wp.from_torch(self.field), wp.from_torch(self.cost), W["cells"], wp.from_torch(need), wp.from_torch(has.contiguous())]
    inputs += [self.t, 4 * (self.h + self.w), W["has_frontier"], W["goal"], W["last_plan"], W["replan"], W["_counts"]]
    self._launch(_finish_kernel, self.n, inputs)

  def _plan_legacy(self, env, cells: torch.Tensor) -> None:
    """The original plan of every world at once (``FrontierConfig.planner='legacy'``)."""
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
    near = self._near_robot(cells.long(), cfg.goal_radius)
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
    self.field = wavefront(src, cost, method="sweep")
    self.cost = cost
    self._finish_plan(self._all, torch.isfinite(src).flatten(1).any(1))

  def _near_robot(self, cells: torch.Tensor, radius: float) -> torch.Tensor:
    """(N, h, w) cells within ``radius`` (m) of each world's robot cell."""
    yy = torch.arange(self.h, device=self.device).view(1, -1, 1)
    xx = torch.arange(self.w, device=self.device).view(1, 1, -1)
    r = radius / self.res
    return ((yy - cells[:, 0].view(-1, 1, 1)) ** 2 + (xx - cells[:, 1].view(-1, 1, 1)) ** 2) <= r * r

  # --- acting -----------------------------------------------------------------------------------

  def act(self, env) -> torch.Tensor:
    """(N, 2) commands (v, w): the plans due (``_need_kernel``, then the planner for those worlds),
    then one ``_step_kernel`` launch for the rest. Host syncs on CUDA: one per step to skip the
    planner when no world plans, and one per sweeping round (``GridPlanner.wavefront``); none with
    planner='dijkstra', whose masked kernels then launch at every step (on the CPU a sync costs
    nothing)."""
    self._pose.copy_(env.est_pose)
    self._any.zero_()
    self._need_cmd.set_param_at_index(4, self.t)
    self._need_cmd.launch(self._stream())
    # skip the planner when no world plans: free on the CPU, a sync on CUDA (where the sweeping
    # wavefront syncs every round anyway; Dijkstra on CUDA launches its masked kernels instead)
    check = self.legacy or self.device.type != "cuda" or self.planner.method == "sweep"
    if not check or bool(self._any[0]):
      if self.legacy:
        self._plan_legacy(env, self.cells)
        self._step_cmd.set_param_at_index(2, wp.from_torch(self.field))
        self._step_cmd.set_param_at_index(3, wp.from_torch(self.cost))
      else:
        self._plan(env, self.cells, self.need)
    self._ranges.copy_(env.sim.ranges)
    self._step_cmd.launch(self._stream())
    self.t += 1
    return self.cmd.clone()
