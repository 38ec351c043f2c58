"""BatchSim: N worlds of one scene plus the TurtleBot3, stepped by MuJoCo-Warp.

``step(v, w)`` advances one control step: the command kernel (wheel-speed limits, servo
targets), ``substeps`` MJWarp steps each followed by the contact check, the state read-out
(pose, odometry, IMU) and the lidar scan. All of it is one captured graph: on CUDA replayed on
the caller's torch stream, on the CPU Warp's recorded launch stream replayed in C++; every output is
a torch view of a Warp array that is written in place (the data pointers never change).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Literal

import mujoco_warp as mjw
import numpy as np
import torch
import tyro
import warp as wp

from aslam.lidar import Lidar, LidarConfig, LidarGeometry
from aslam.scenes.registry import SceneLimits, compose_scene
from aslam.sim import contacts as C
from aslam.sim import kernels as K
from aslam.sim import layouts as L
from aslam.sim import mjwarp_host
from aslam.sim.layouts import LayoutPoolConfig, is_procedural
from aslam.sim.randomize import RandomizationConfig, Randomizer
from aslam.sim.spawn import spawn_candidates
from aslam.warp_util import GraphRunner, default_device, default_num_envs, torch_device

__all__ = ["SimConfig", "BatchSim", "SimOverflowError"]

mjwarp_host.install()  # MuJoCo-Warp's per-step pair lookup without Warp's Python-call overhead


MAX_NUM_ENVS = 1 << 20
"""Most worlds of one simulator (16384 is the largest measured; docs/benchmarks.md)."""


def _finite_in(name: str, v, lo: float, hi: float) -> None:
  if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo <= v <= hi):
    raise ValueError(f"{name} must be a finite number in [{lo:g}, {hi:g}], got {v!r}")


class SimOverflowError(RuntimeError):
  """A contact or constraint buffer overflowed (``SimConfig.on_overflow='raise'``): contacts were dropped."""


@dataclass(frozen=True)
class SimConfig:
  # the four settings every command shares: one flag each, without prefix (--scene, --num-envs, ...)
  scene: Annotated[str, tyro.conf.arg(prefix_name=False)] = "env1"
  """Built-in scene name (env1, env2, env3, warehouse), a path to an MJCF scene file, or 'procedural'
  ('procedural:train[:N]', 'procedural:test[:N]'): a different procedural layout in every world
  (aslam.sim.layouts, docs/generalization.md)."""
  num_envs: Annotated[int | None, tyro.conf.arg(prefix_name=False)] = 4
  """Number of parallel envs (worlds) N; None: 4096 on CUDA, 4 on CPU."""
  device: Annotated[str | None, tyro.conf.arg(prefix_name=False)] = None
  """Warp/torch device ('cpu', 'cuda:0'); None picks CUDA when present."""
  seed: Annotated[int, tyro.conf.arg(prefix_name=False)] = 0
  """Seeds spawn sampling, lidar noise and odometry noise."""
  control_dt: float = 0.1
  """Control period (s)."""
  substeps: int = 2
  """Physics steps per control step (timestep = control_dt / substeps). 2 (0.05 s) tracks (v, w) as
  well as 5 (docs/robot.md) at a fraction of the cost; 5 cuts the wall penetration of a crash, for
  contact studies (figures in docs/benchmarks.md)."""
  wheel_radius: float = 0.033
  wheel_separation: float = 0.160
  max_wheel_speed: float = 15.0
  """Wheel speed limit (rad/s); covers the paper's action box (v 0.4 m/s with w 1 rad/s needs 14.5)."""
  odom_noise: tuple[float, float, float, float] = (0.001, 0.02, 0.001, 0.02)
  """Odometry noise sd per step: (xy base m, xy per metre, yaw base rad, yaw per rad)."""
  imu_noise: tuple[float, float] = (0.0, 0.0)
  """IMU noise sd: (yaw rad, yaw rate rad/s)."""
  lidar: LidarConfig = field(default_factory=LidarConfig)
  nconmax: int | None = None
  """Contact slots per world (pooled over all worlds); None: sized from the scene (aslam.sim.contacts):
  the pool holds one world's worst case (robot geoms x obstacles within reach x contacts per pair)
  and ``contact_floor`` slots per world."""
  contact_floor: int = 16
  """With ``nconmax`` None: the pool's slots per world (a robot flat against a wall makes 12)."""
  njmax: int | None = None
  """Constraint rows per world; None: the rows of the world's share of the contact pool (at most its worst case)."""
  on_overflow: Literal["collide", "raise"] = "collide"
  """A full contact or constraint buffer drops contacts. 'collide': the worlds whose contacts may have been
  cut count as collided in that step (``collided``, ``overflowed``; an env ends their episodes) and the run
  goes on, ``check()`` reports it once on stderr; 'raise': ``check()`` raises SimOverflowError (soak tests)."""
  overflow_check_every: int = 50
  """Steps between host checks of the overflow flags (each is one small readback)."""
  broadphase: str = "nxn"
  """MJWarp broadphase: 'nxn', 'sap_tile' or 'sap_segmented'."""
  solver_iterations: int = 20
  ls_iterations: int = 20
  spawn_margin: float = 0.05
  """Clearance between the robot's footprint and any obstacle at spawn (m)."""
  spawn_candidates: int = 4096
  """Collision-checked spawn poses drawn at start-up; resets pick among them."""
  capture_graph: bool = True
  """Capture step and reset as graphs and replay them: CUDA graphs on a GPU; on the CPU Warp's
  recorded launch streams, captured at first use and replayed in C++ (the same readings, bit for bit;
  tests/test_cpu_graphs.py). False: every launch from Python."""
  layouts: LayoutPoolConfig = field(default_factory=LayoutPoolConfig)
  """The layout bank of a 'procedural' scene (ignored for other scenes)."""
  randomize: RandomizationConfig = field(default_factory=RandomizationConfig)
  """Per-world domain randomization drawn at each reset (aslam.sim.randomize); all off by default."""
  limits: SceneLimits = field(default_factory=SceneLimits)
  """Size limits of an MJCF scene (geoms, mesh triangles, extent; docs/security.md)."""

  def __post_init__(self) -> None:
    """Checks every number when the configuration is made (a flag, a checkpoint's config): before any run folder exists."""
    n = self.num_envs
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_NUM_ENVS):
      raise ValueError(f"num_envs must be an integer in 1..{MAX_NUM_ENVS:,}, got {n!r}")
    _finite_in("control_dt", self.control_dt, 1e-4, 10.0)
    for name, lo, hi in (("substeps", 1, 1000), ("spawn_candidates", 1, 10_000_000), ("solver_iterations", 1, 10_000), ("ls_iterations", 1, 10_000)):
      v = getattr(self, name)
      if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"{name} must be an integer in {lo}..{hi:,}, got {v!r}")
    for name in ("wheel_radius", "wheel_separation", "max_wheel_speed"):
      _finite_in(name, getattr(self, name), 1e-6, 1e4)
    _finite_in("spawn_margin", self.spawn_margin, 0.0, 100.0)
    for name in ("odom_noise", "imu_noise"):
      for v in getattr(self, name):
        _finite_in(name, v, 0.0, 1e3)


class BatchSim(GraphRunner):
  """Batched simulator. See the module docstring; outputs are torch views:

  - ``ranges`` (N, n_beams) lidar readings, ``true_dist`` (N, n_beams) before noise (-1 no hit)
  - ``min_range`` (N,) smallest reading
  - ``pose`` (N, 3) ground truth x, y, yaw (yaw wrapped to [-pi, pi))
  - ``odom`` (N, 3) noisy body-frame increment of the last step, ``odom_gt`` (N, 3) exact
  - ``imu`` (N, 2) yaw and yaw rate
  - ``collided`` (N,) int32, 1 if the robot touched an obstacle during the last step;
    ``penetration`` (N,) deepest contact penetration of the step (m)
  - ``applied`` (N, 2) the (v, w) actually applied after the wheel-speed limit
  - ``overflowed`` (N,) int32, 1 if a full contact or constraint buffer may have cut the world's
    contacts during the last step; such a world also reads ``collided`` 1 (see ``SimConfig.on_overflow``)
  """

  def __init__(self, cfg: SimConfig):
    if cfg.num_envs is not None and cfg.num_envs < 1:
      raise ValueError(f"num_envs must be >= 1, got {cfg.num_envs}")
    if cfg.substeps < 1 or cfg.control_dt <= 0:
      raise ValueError(f"need substeps >= 1 and control_dt > 0, got {cfg.substeps}, {cfg.control_dt}")
    if cfg.broadphase not in ("nxn", "sap_tile", "sap_segmented"):
      raise ValueError(f"broadphase must be nxn, sap_tile or sap_segmented, got {cfg.broadphase!r}")
    if cfg.on_overflow not in ("collide", "raise"):
      raise ValueError(f"on_overflow must be 'collide' or 'raise', got {cfg.on_overflow!r}")
    for name in ("nconmax", "njmax", "contact_floor", "overflow_check_every"):
      v = getattr(cfg, name)
      if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
        raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    if is_procedural(cfg.scene) and cfg.lidar.backend == "mjwarp" and cfg.lidar.mjwarp_bvh:  # before any work
      raise ValueError("per-world layouts: the mjwarp lidar backend needs mjwarp_bvh=False (its BVH holds one scene)")
    wp.init()
    self.cfg = cfg
    self.device = cfg.device or default_device()
    self.wp_device = wp.get_device(self.device)
    self.torch_device = torch_device(self.device)
    self.num_envs = n = cfg.num_envs if cfg.num_envs is not None else default_num_envs(self.device)
    self.layouts = None
    """Per-world layouts (aslam.sim.layouts.WorldLayouts) of a 'procedural' scene, else None."""
    physics = dict(timestep=cfg.control_dt / cfg.substeps, solver_iterations=cfg.solver_iterations, ls_iterations=cfg.ls_iterations)
    batch_sizes = None
    if is_procedural(cfg.scene):
      bank, pool = self._pool_scene(physics)
      batch_sizes = {f: n for f in L.BATCHED_FIELDS}
      self.contact_budget = C.budget(self.mjm, self.robot, boxes=L.layout_boxes(bank))
    else:
      self.mjm, self.robot = compose_scene(cfg.scene, **physics, limits=cfg.limits)
      self.spawn_poses_np = spawn_candidates(self.mjm, self.robot, cfg.spawn_candidates, cfg.spawn_margin, seed=cfg.seed)
      self.contact_budget = C.budget(self.mjm, self.robot)
    """How many contacts the scene can make per world (aslam.sim.contacts)."""
    cb = self.contact_budget
    naconmax = cfg.nconmax * n if cfg.nconmax is not None else cb.pool(n, cfg.contact_floor)
    njmax = cfg.njmax if cfg.njmax is not None else cb.rows(n, cfg.contact_floor)
    with wp.ScopedDevice(self.device):
      self.m = mjw.put_model(self.mjm, batch_sizes=batch_sizes)
      self.m.opt.broadphase = mjw.BroadphaseType({"nxn": 0, "sap_tile": 1, "sap_segmented": 2}[cfg.broadphase])
      # solver / line-search iteration caps only bound convergence; buffer overflows stay reported
      quiet = mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS
      if cfg.on_overflow == "collide":  # handled here (the worlds end as collisions) and reported once by check()
        quiet |= mjw.OverflowType.NEFC | mjw.OverflowType.BROADPHASE | mjw.OverflowType.NARROWPHASE
      self.m.opt.warn_overflow = int(self.m.opt.warn_overflow) & ~int(quiet)
      self.d = mjw.make_data(self.mjm, nworld=n, naconmax=naconmax, njmax=njmax, naccdmax=naconmax)
      self._alloc()
      if cfg.lidar.backend == "mjwarp":
        mjw.forward(self.m, self.d)
      if batch_sizes is not None:
        self.layouts = L.WorldLayouts(bank, cfg.layouts, *pool, self.m, self.d, n, self.device, seed=cfg.seed)
      scene = None  # the lidar casts against the static scene of mjm
      if self.layouts is not None and cfg.lidar.backend == "mesh":
        scene = self.layouts.lidar_scene(self.robot.lidar_pos[2])
      r = self.robot
      self.lidar = Lidar(cfg.lidar, self.mjm, n, r.qpos_adr, r.lidar_pos, r.body_id, self.device, seed=cfg.seed, m=self.m, d=self.d, scene=scene)
      self.randomizer = Randomizer(cfg.randomize, cfg, self.lidar, n, self.device, cfg.seed) if cfg.randomize.enabled else None
      """Per-world domain randomization (aslam.sim.randomize), None when off."""
    self._views()
    self._gen = torch.Generator(device=self.torch_device)
    self._gen.manual_seed(cfg.seed)
    self.spawn_poses = torch.as_tensor(self.spawn_poses_np, dtype=torch.float32, device=self.torch_device)
    self._step_graph = self._reset_graph = None
    self.cpu_graphs = cfg.capture_graph  # on the CPU: step and reset captured at first use (GraphRunner._graph)
    self._steps_since_check = 0
    self.overflow_events = 0
    """Checks that found an overflow (``check``)."""
    self.reset()
    if self.wp_device.is_cuda and cfg.capture_graph:
      self._capture_graphs()

  # --- set-up ------------------------------------------------------------------------------

  def _pool_scene(self, physics: dict):
    """Bank and pool model of a 'procedural' scene (aslam.sim.layouts)."""
    cfg = self.cfg
    bank = L.bank_from_scene(cfg.scene, cfg.layouts)
    self.mjm, self.robot, slot_geom, off_pos, off_rot = L.compose_pool_scene(bank, **physics)
    clearance = max(cfg.layouts.clearance, L.footprint_radius(self.mjm, self.robot) + cfg.spawn_margin)
    bank.spawn = L.spawn_pools(
      bank.layouts, cfg.layouts.spawn_per_layout, clearance, self.robot.lidar_pos, seed=cfg.seed, workers=cfg.layouts.workers
    )
    self.spawn_poses_np = bank.spawn[0]
    return bank, (slot_geom, off_pos, off_rot)

  def timing_stages(self) -> dict[str, Callable[[], None]]:
    """The launch sequences of one ``step``, by name, for ``aslam bench`` to time (each as its own graph):
    'physics' (command kernel, substeps, contact check, read-out), 'lidar' (the scan), 'sim step' (both).
    Each replays on the current state with the last command."""
    return {
      "physics": self._step_physics,
      "lidar": lambda: self.lidar.scan(self.d.qpos, self._ones, self._counter),
      "sim step": self._step_impl,
    }

  @property
  def lidar_geometry(self) -> LidarGeometry:
    """Beam angles, mount and range limits of this sim's lidar (what SLAM backends are built from)."""
    lc = self.cfg.lidar
    return LidarGeometry(self.lidar.angles_np, tuple(float(v) for v in self.robot.lidar_pos), float(lc.min_range), float(lc.max_range))

  def _alloc(self) -> None:
    n, dev = self.num_envs, self.device
    self.qadr = wp.vec3i(*self.robot.qpos_adr)
    self.dadr = wp.vec3i(*self.robot.dof_adr)
    self.act = wp.vec3i(*self.robot.act_ids)
    robot_geom = np.zeros(self.mjm.ngeom, dtype=np.int32)
    robot_geom[list(self.robot.collision_geoms)] = 1
    self._robot_geom = wp.array(robot_geom, dtype=int, device=dev)
    self._cmd = wp.zeros((n, 2), dtype=float, device=dev)
    self._applied = wp.zeros((n, 2), dtype=float, device=dev)
    self._counter = wp.zeros(n, dtype=int, device=dev)
    self._pose = wp.zeros((n, 3), dtype=float, device=dev)
    self._prev = wp.zeros((n, 3), dtype=float, device=dev)
    self._odom = wp.zeros((n, 3), dtype=float, device=dev)
    self._odom_gt = wp.zeros((n, 3), dtype=float, device=dev)
    self._imu = wp.zeros((n, 2), dtype=float, device=dev)
    self._collided = wp.zeros(n, dtype=int, device=dev)
    self._depth = wp.zeros(n, dtype=float, device=dev)
    self._overflowed = wp.zeros(n, dtype=int, device=dev)
    self._overflow = wp.zeros(5, dtype=int, device=dev)
    self._obstacles = wp.array(self.contact_budget.obstacles, dtype=int, device=dev)
    self._overflow_reported = False
    self._ones = wp.ones(n, dtype=int, device=dev)
    self._reset_mask = wp.zeros(n, dtype=int, device=dev)
    self._reset_pose = wp.zeros((n, 3), dtype=float, device=dev)

  def _views(self) -> None:
    t = wp.to_torch
    self.ranges = t(self.lidar.ranges)
    self.true_dist = t(self.lidar.true_dist)
    self.min_range = t(self.lidar.min_range)
    self.pose = t(self._pose)
    self.odom = t(self._odom)
    self.odom_gt = t(self._odom_gt)
    self.imu = t(self._imu)
    self.collided = t(self._collided)
    self.penetration = t(self._depth)
    self.overflowed = t(self._overflowed)
    self.applied = t(self._applied)
    self._cmd_t = t(self._cmd)
    self._reset_mask_t = t(self._reset_mask)
    self._reset_pose_t = t(self._reset_pose)

  def _capture_graphs(self) -> None:
    wp.synchronize_device(self.device)
    with wp.ScopedDevice(self.device):
      self._step_impl()  # load modules before capture
    self._step_graph = self._capture(self._step_impl)
    self._reset_graph = self._capture(self._reset_impl)
    wp.synchronize_device(self.device)
    self.reset()

  # --- the step -----------------------------------------------------------------------------

  def _step_impl(self) -> None:
    self._step_physics()
    self.lidar.scan(self.d.qpos, self._ones, self._counter)

  def _step_physics(self) -> None:
    """Command kernel, the physics substeps with contact checks, and the state read-out."""
    cfg, m, d, n = self.cfg, self.m, self.d, self.num_envs
    if self.randomizer is not None:
      self.randomizer.actuate(self._cmd)  # latency and per-world wheel limits
    wp.launch(
      K.command_kernel,
      dim=n,
      inputs=[self.qadr, self.act, cfg.wheel_radius, cfg.wheel_separation, cfg.max_wheel_speed, cfg.control_dt, d.qpos, self._cmd],
      outputs=[d.ctrl, self._applied],
    )
    wp.launch(K.clear_step_kernel, dim=n, outputs=[self._collided, self._depth, self._overflowed])
    for _ in range(cfg.substeps):
      mjw.step(m, d)  # collision detection at the start of the substep, then integration
      self._check_contacts()
    # contacts at the final pose too, so a penetration made by the last substep is flagged now
    mjw.kinematics(m, d)
    mjw.collision(m, d)
    self._check_contacts()
    self._readout()
    if self.randomizer is not None:
      self.randomizer.odometry(self._odom_gt, self._odom)

  def _check_contacts(self) -> None:
    d = self.d
    wp.launch(
      K.contact_kernel,
      dim=d.naconmax,
      inputs=[d.naconmax, self._robot_geom, d.nacon, d.contact.geom, d.contact.worldid, d.contact.dist],
      outputs=[self._collided, self._depth],
    )
    wp.launch(
      K.overflow_kernel,
      dim=self.num_envs,
      inputs=[
        d.naconmax,
        d.njmax,
        self.contact_budget.reach,
        self.robot.body_id,
        self._obstacles,
        self.m.geom_aabb,
        d.nacon,
        d.ncollision,
        d.nefc,
        d.xpos,
        d.geom_xpos,
        d.geom_xmat,
      ],
      outputs=[self._overflow, self._overflowed, self._collided],
    )

  def _readout(self) -> None:
    cfg = self.cfg
    wp.launch(
      K.readout_kernel,
      dim=self.num_envs,
      inputs=[self.qadr, self.dadr, cfg.seed, wp.vec4(*cfg.odom_noise), wp.vec2(*cfg.imu_noise), self.d.qpos, self.d.qvel, self._prev],
      outputs=[self._counter, self._pose, self._odom_gt, self._odom, self._imu, self._prev],
    )

  def _reset_impl(self) -> None:
    d = self.d
    if self.layouts is not None:
      self.layouts.apply(self._reset_mask)
    if self.randomizer is not None:
      self.randomizer.draw(self._reset_mask, self._counter)
    wp.launch(
      K.reset_kernel,
      dim=self.num_envs,
      inputs=[self.qadr, self.dadr, self._reset_mask, self._reset_pose],
      outputs=[
        d.qpos,
        d.qvel,
        d.qacc_warmstart,
        d.ctrl,
        self._counter,
        self._pose,
        self._prev,
        self._odom_gt,
        self._odom,
        self._imu,
        self._collided,
        self._depth,
        self._applied,
        self._overflowed,
      ],
    )
    self.lidar.scan(d.qpos, self._reset_mask, self._counter)

  # --- public API ---------------------------------------------------------------------------

  def step(self, v: torch.Tensor | float, w: torch.Tensor | float | None = None, check: bool = True) -> None:
    """Advances one control step. ``v`` and ``w`` are (N,) tensors (or scalars), or ``v`` is
    an (N, 2) tensor of [v, w]. Non-finite commands are replaced by a stop. ``check`` False skips
    the periodic overflow check (a host readback; a captured step runs ``check()`` itself)."""
    if w is None:
      cmd = torch.as_tensor(v, device=self.torch_device)
      if cmd.shape != (self.num_envs, 2):
        raise ValueError(f"step(action) needs shape ({self.num_envs}, 2), got {tuple(cmd.shape)}")
      self._cmd_t.copy_(cmd)
    else:
      self._cmd_t[:, 0].copy_(torch.as_tensor(v, dtype=torch.float32, device=self.torch_device).expand(self.num_envs))
      self._cmd_t[:, 1].copy_(torch.as_tensor(w, dtype=torch.float32, device=self.torch_device).expand(self.num_envs))
    self._run(self._graph("_step_graph", self._step_impl), self._step_impl)
    self._steps_since_check += 1
    if check and self._steps_since_check >= self.cfg.overflow_check_every:
      self.check()

  def sample_spawn(self, count: int) -> torch.Tensor:
    """``count`` collision-free spawn poses (x, y, yaw) on the device. With per-world layouts: one pose
    per world (count must be N) from the pool of the world's next layout."""
    if self.layouts is not None:
      if count != self.num_envs:
        raise ValueError(f"per-world layouts: sample_spawn gives one pose per world, count must be {self.num_envs}, got {count}")
      return self.layouts.sample_spawn()
    idx = torch.randint(len(self.spawn_poses), (count,), generator=self._gen, device=self.torch_device)
    return self.spawn_poses[idx]

  def reset(self, env_ids: torch.Tensor | None = None, poses: torch.Tensor | None = None) -> None:
    """Resets the worlds ``env_ids`` (all when None) to ``poses`` (k, 3) or to spawn samples. With
    per-world layouts, a reset without poses also draws each reset world's next layout; every reset
    applies the worlds' ``layouts.next_layout``."""
    if env_ids is None:
      env_ids = torch.arange(self.num_envs, device=self.torch_device)
    env_ids = torch.as_tensor(env_ids, device=self.torch_device).long().reshape(-1)
    if poses is None and self.layouts is not None:
      mask = torch.zeros(self.num_envs, dtype=torch.bool, device=self.torch_device)
      mask[env_ids] = True
      self.layouts.draw(mask)  # a new layout for each reset world, then a spawn pose in it
      poses = self.layouts.sample_spawn()[env_ids]
    elif poses is None:
      poses = self.sample_spawn(len(env_ids))
    self._reset_ids(env_ids, poses)

  def check(self) -> dict[str, int] | None:
    """Reads the overflow flags (one readback). Returns None when no buffer overflowed since the last
    check, else what did: {'contacts': most contacts in one substep, 'naconmax', 'rows': most rows of a
    world, 'njmax', 'flagged': world-substeps flagged}. With ``on_overflow='raise'`` it raises
    SimOverflowError instead; with 'collide' (the default) the first overflow is reported on stderr."""
    self._steps_since_check = 0
    flags = self._overflow.numpy().copy()  # on the CPU numpy() is a view of the flags
    if not (flags[0] or flags[2]):
      return None
    # reported once: a later check reports only new overflows (the maxima are kept)
    self._overflow.assign(np.array([0, flags[1], 0, flags[3], 0], dtype=np.int32))
    self.overflow_events += 1
    out = {"contacts": int(flags[1]), "naconmax": int(self.d.naconmax), "rows": int(flags[3]), "njmax": int(self.d.njmax), "flagged": int(flags[4])}
    if flags[0]:
      msg = (
        f"contact buffer overflow: {flags[1]} contacts in one substep exceed naconmax={self.d.naconmax} "
        f"({self.d.naconmax // self.num_envs} per world); raise SimConfig.nconmax"
      )
    else:
      msg = f"constraint buffer overflow: a world needed {flags[3]} constraint rows, njmax={self.d.njmax}; raise SimConfig.njmax"
    if self.cfg.on_overflow == "raise":
      raise SimOverflowError(msg)
    if not self._overflow_reported:
      self._overflow_reported = True
      print(f"aslam sim: {msg}; the {flags[4]} world-substeps concerned count as collisions, the run goes on", file=sys.stderr, flush=True)
    return out

  @property
  def max_contacts_seen(self) -> int:
    return int(self._overflow.numpy()[1])

  @property
  def timestep(self) -> float:
    return self.cfg.control_dt / self.cfg.substeps
