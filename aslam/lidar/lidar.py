"""Batched 2D lidar: one Warp kernel casts, adds noise, dropouts and outliers, quantizes and clamps.

Conventions (docs/sim.md):
- beam i points at angle ``-fov/2 + i * fov / (n_beams - 1)`` from the robot's heading,
  in the horizontal plane through the lidar's optical centre (robot site ``lidar``);
- a hit at true distance d < ``min_range`` reads exactly ``min_range`` (no noise);
- otherwise the reading is round((d + N(0, noise_sd)) / resolution) * resolution,
  clamped to [min_range, max_range];
- no return within ``max_range`` reads exactly ``max_range``: consumers treat
  ``range >= max_range`` as "no return" (the SLAM frees cells along it, marks none);
- noise is drawn from a counter-based stream per (seed, world, scan counter, beam), so
  resetting some worlds never changes what another world sees.

One ray-casting path: ``scan_kernel`` is generic over the kind of scene (a Warp struct, one
``cast`` overload per kind), and every option is data:

- the scene: ``SharedMesh``, one Warp BVH of the static scene shared by all worlds (backend
  ``mesh``, the default: meshes, planes, height fields and primitives as triangles);
  ``WorldPrimitives`` / ``WorldPrimitiveGrid``, per-world 2D boxes, circles and triangles
  (aslam.sim.layouts), tested all or through a uniform grid; ``RayDistances``, distances cast by
  ``mujoco_warp.rays`` on the MJWarp model (backend ``mjwarp``, optionally with its per-world
  BVH), kept as a reference and for the benchmark;
- per-world tables of one row (every world) or N rows (one per world): the beam angles (NaN: no
  return), the lidar mount, and the sensor (noise sd, dropout and outlier probability), which
  aslam.sim.randomize fills for domain randomization.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
import warp as wp

from aslam.lidar.primitives import first_cross, ray_primitive, vec6f
from aslam.lidar.scene_mesh import static_scene_triangles

__all__ = [
  "LidarConfig",
  "LidarGeometry",
  "Lidar",
  "hash_seed",
  "SharedMesh",
  "WorldPrimitives",
  "WorldPrimitiveGrid",
  "RayDistances",
  "scan_kernel",
  "SCAN_KERNELS",
  "min_range_kernel",
  "SENSOR_NOISE",
  "SENSOR_DROPOUT",
  "SENSOR_OUTLIER",
  "NSENSOR",
]

SENSOR_NOISE, SENSOR_DROPOUT, SENSOR_OUTLIER = 0, 1, 2
"""Columns of a lidar's sensor table: range noise sd (m), per-beam probability of no return, of a spurious short return."""
NSENSOR = 3


@dataclass(frozen=True, eq=False)
class LidarGeometry:
  """What a consumer of the scans needs to know about the lidar (SLAM backends, seen-cell tracing,
  plots): ``BatchSim.lidar_geometry`` holds the sim's."""

  beam_angles: np.ndarray
  """(n_beams,) float32 beam angles from the heading (rad), negative to the right."""
  mount: tuple[float, float, float]
  """Lidar position (x, y, z) in the robot frame (m)."""
  min_range: float
  """Readings below this read min_range (m)."""
  max_range: float
  """A beam without a return reads max_range (m)."""


@dataclass(frozen=True)
class LidarConfig:
  n_beams: int = 128
  """Beams, evenly spread over the field of view, both ends included."""
  fov: float = math.pi
  """Field of view (rad), centred on the heading."""
  min_range: float = 0.1
  """Readings below this are reported as min_range (m)."""
  max_range: float = 10.0
  """No return reads max_range (m)."""
  noise_sd: float = 0.01
  """Gaussian range noise (m)."""
  resolution: float = 0.01
  """Quantization step (m); 0 disables."""
  groups: tuple[int, ...] = (0,)
  """Geom groups the lidar sees (scene convention: group 0)."""
  backend: str = "mesh"
  """'mesh' (one shared BVH) or 'mjwarp' (mujoco_warp.rays)."""
  mjwarp_bvh: bool = True
  """With backend 'mjwarp': use MJWarp's BVH render context."""

  def __post_init__(self) -> None:
    """Checks the numbers when the configuration is made (a flag such as ``--env.sim.lidar.fov nan``)."""
    n = self.n_beams
    if isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= 100_000:
      raise ValueError(f"lidar n_beams must be an integer in 2..100,000, got {n!r}")
    checks = (("fov", self.fov, 0.0, 2 * math.pi), ("min_range", self.min_range, 0.0, 1000.0), ("max_range", self.max_range, 0.0, 1000.0))
    for name, v, lo, hi in checks:
      if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo < v <= hi):
        raise ValueError(f"lidar {name} must be a finite number in ({lo:g}, {hi:.6g}] ({'rad' if name == 'fov' else 'm'}), got {v!r}")
    if not self.min_range < self.max_range:
      raise ValueError(f"lidar ranges must satisfy min_range < max_range, got {self.min_range}, {self.max_range}")
    for name in ("noise_sd", "resolution"):
      v = getattr(self, name)
      if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0.0 <= v <= 10.0):
        raise ValueError(f"lidar {name} must be a finite number in [0, 10] m, got {v!r}")


@wp.func
def hash_seed(seed: wp.int32, world: wp.int32) -> wp.int32:
  """A 32-bit integer mix (lowbias32) of seed and world, for independent noise streams."""
  h = wp.uint32(seed) * wp.uint32(0x9E3779B1) + wp.uint32(world) * wp.uint32(0x85EBCA77)
  h = h ^ (h >> wp.uint32(16))
  h = h * wp.uint32(0x7FEB352D)
  h = h ^ (h >> wp.uint32(15))
  h = h * wp.uint32(0x846CA68B)
  h = h ^ (h >> wp.uint32(16))
  return wp.int32(h & wp.uint32(0x7FFFFFFF))


@wp.func
def beam_ray(qpos: wp.array2d[float], w: int, qadr: wp.vec3i, mount: wp.vec3, angle: float):
  """Origin and unit direction of the beam at ``angle`` from the heading of world w's robot:
  the lidar sits at p + R(theta) (mount_x, mount_y) at height mount_z, beams are horizontal."""
  x = qpos[w, qadr[0]]
  y = qpos[w, qadr[1]]
  th = qpos[w, qadr[2]]
  c = wp.cos(th)
  s = wp.sin(th)
  a = th + angle
  return wp.vec3(x + c * mount[0] - s * mount[1], y + s * mount[0] + c * mount[1], mount[2]), wp.vec3(wp.cos(a), wp.sin(a), 0.0)


@wp.func
def lidar_reading(hit: bool, d: float, rng: wp.uint32, noise_sd: float, resolution: float, rmin: float, rmax: float) -> float:
  if not hit or d > rmax:
    return rmax
  if d < rmin:
    return rmin
  r = d + noise_sd * wp.randn(rng)
  if resolution > 0.0:
    r = wp.round(r / resolution) * resolution
  return wp.clamp(r, rmin, rmax)


# --- the kinds of scene a beam is cast against ------------------------------------------------


@wp.struct
class SharedMesh:
  """One BVH of the static scene, shared by every world (meshes, planes, height fields and primitives,
  triangulated by ``static_scene_triangles``)."""

  mesh: wp.uint64


@wp.struct
class WorldPrimitives:
  """Per-world 2D primitive records (``aslam.lidar.primitives``) in slot groups of one kind; every used
  record of the beam's world is tested."""

  group_start: wp.array[int]
  """(G,) first slot of each group."""
  group_kind: wp.array[int]
  """(G,) primitive kind of each group's slots."""
  rec: wp.array2d[vec6f]
  """(N, K) records per world and slot."""
  count: wp.array2d[int]
  """(N, G) used slots per world and group (used slots come first in their group)."""


@wp.struct
class WorldPrimitiveGrid:
  """The same per-world records, reached through a per-layout uniform grid of slot lists: a beam tests
  the slots of the cells it crosses (Amanatides-Woo walk) and stops at the first cell that holds a hit."""

  slot_kind: wp.array[int]
  """(K,) primitive kind of each slot."""
  origin: wp.vec2
  """Lower-left corner of the grid (m)."""
  cell: float
  """Cell size (m)."""
  nx: int
  ny: int
  cell_count: wp.array2d[int]
  """(L, nx * ny) slots listed per layout and cell (cell index cy * nx + cx)."""
  cell_items: wp.array3d[int]
  """(L, nx * ny, M) slot ids."""
  layout: wp.array[int]
  """(N,) the layout each world shows (its row of the cell lists)."""
  rec: wp.array2d[vec6f]
  """(N, K) records per world and slot."""


@wp.struct
class RayDistances:
  """Distances already cast elsewhere (``mujoco_warp.rays``), -1 for no hit: the beam reads its own."""

  dist: wp.array2d[float]
  """(N, n_beams)."""


@wp.func
def cast(scene: SharedMesh, w: int, b: int, origin: wp.vec3, direction: wp.vec3, limit: float) -> float:
  """Distance along beam b of world w to the scene, up to ``limit``; -1 for no hit (one overload per kind)."""
  q = wp.mesh_query_ray(scene.mesh, origin, direction, limit)
  if q.result:
    return q.t
  return -1.0


@wp.func
def cast(scene: WorldPrimitives, w: int, b: int, origin: wp.vec3, direction: wp.vec3, limit: float) -> float:  # noqa: F811 (a Warp overload)
  best = limit
  for gi in range(scene.group_start.shape[0]):
    s0 = scene.group_start[gi]
    kind = scene.group_kind[gi]
    for k in range(s0, s0 + scene.count[w, gi]):
      t = ray_primitive(kind, origin[0], origin[1], direction[0], direction[1], scene.rec[w, k])
      if t >= 0.0 and t < best:
        best = t
  if best < limit:
    return best
  return -1.0


@wp.func
def cast(scene: WorldPrimitiveGrid, w: int, b: int, origin: wp.vec3, direction: wp.vec3, limit: float) -> float:  # noqa: F811 (a Warp overload)
  ox = origin[0]
  oy = origin[1]
  dx = direction[0]
  dy = direction[1]
  lay = scene.layout[w]
  best = limit
  # Amanatides-Woo walk over the cells the beam crosses (lengths in cells)
  gx = (ox - scene.origin[0]) / scene.cell
  gy = (oy - scene.origin[1]) / scene.cell
  cx = int(wp.floor(gx))
  cy = int(wp.floor(gy))
  sx = 1
  if dx < 0.0:
    sx = -1
  sy = 1
  if dy < 0.0:
    sy = -1
  tdx = 1.0e30
  if wp.abs(dx) > 1.0e-9:
    tdx = 1.0 / wp.abs(dx)
  tdy = 1.0e30
  if wp.abs(dy) > 1.0e-9:
    tdy = 1.0 / wp.abs(dy)
  tmx = first_cross(gx, dx)
  tmy = first_cross(gy, dy)
  for _step in range(scene.nx + scene.ny + 2):
    if cx < 0 or cy < 0 or cx >= scene.nx or cy >= scene.ny:
      break
    c = cy * scene.nx + cx
    for j in range(scene.cell_count[lay, c]):
      k = scene.cell_items[lay, c, j]
      t = ray_primitive(scene.slot_kind[k], ox, oy, dx, dy, scene.rec[w, k])
      if t >= 0.0 and t < best:
        best = t
    t_exit = wp.min(tmx, tmy) * scene.cell
    if best <= t_exit or t_exit > limit:
      break
    if tmx < tmy:
      tmx = tmx + tdx
      cx = cx + sx
    else:
      tmy = tmy + tdy
      cy = cy + sy
  if best < limit:
    return best
  return -1.0


@wp.func
def cast(scene: RayDistances, w: int, b: int, origin: wp.vec3, direction: wp.vec3, limit: float) -> float:  # noqa: F811 (a Warp overload)
  return scene.dist[w, b]


# --- the one scan kernel -------------------------------------------------------------------------


@wp.kernel
def scan_kernel(
  # Model:
  scene: Any,
  angles: wp.array2d[float],
  mount: wp.array[wp.vec3],
  sensor: wp.array2d[float],
  qadr: wp.vec3i,
  resolution: float,
  rmin: float,
  rmax: float,
  seed: int,
  # Data in:
  qpos_in: wp.array2d[float],
  mask_in: wp.array[int],
  counter_in: wp.array[int],
  # Data out:
  true_out: wp.array2d[float],
  ranges_out: wp.array2d[float],
):
  """Casts beam b of world w against ``scene`` (any kind above), then noise, dropout and outliers.
  Tables of one row serve every world, of N rows one world each (row w % rows): ``angles`` (NaN: no
  return), ``mount`` and ``sensor`` (noise sd, dropout and outlier probability, SENSOR_*)."""
  w, b = wp.tid()
  if mask_in[w] == 0:
    return
  a = angles[w % angles.shape[0], b]
  d = float(-1.0)
  if wp.isfinite(a):  # NaN: outside a randomized field of view, no return
    origin, direction = beam_ray(qpos_in, w, qadr, mount[w % mount.shape[0]], a)
    d = cast(scene, w, b, origin, direction, 2.0 * rmax)
  true_out[w, b] = d
  s = w % sensor.shape[0]
  rng = wp.rand_init(hash_seed(seed, w), counter_in[w] * angles.shape[1] + b)
  r = lidar_reading(d >= 0.0, d, rng, sensor[s, SENSOR_NOISE], resolution, rmin, rmax)
  drop = sensor[s, SENSOR_DROPOUT]
  spurious = drop + sensor[s, SENSOR_OUTLIER]
  if spurious > 0.0:
    u = wp.randf(rng)
    if u < drop:
      r = rmax  # no return
    elif u < spurious:
      r = rmin + wp.randf(rng) * (r - rmin)  # a spurious short return
  ranges_out[w, b] = r


SCAN_KERNELS = {kind: wp.overload(scan_kernel, {"scene": kind}) for kind in (SharedMesh, WorldPrimitives, WorldPrimitiveGrid, RayDistances)}
"""The overload of ``scan_kernel`` for each kind of scene, launched directly (a launch of the generic kernel
infers the argument types every time: about 0.1 ms of Python per scan on the CPU)."""


def scan_kernel_for(scene) -> wp.Kernel:
  """The overload of ``scan_kernel`` for a scene instance."""
  for kind, kernel in SCAN_KERNELS.items():
    if isinstance(scene, kind.instance_type):
      return kernel
  raise TypeError(f"the lidar casts against {', '.join(k.key for k in SCAN_KERNELS)}, not {type(scene).__name__}")


@wp.kernel
def _ray_setup(
  # Model:
  angles: wp.array[float],
  mount: wp.vec3,
  qadr: wp.vec3i,
  # Data in:
  qpos_in: wp.array2d[float],
  # Data out:
  pnt_out: wp.array2d[wp.vec3],
  vec_out: wp.array2d[wp.vec3],
):
  w, b = wp.tid()
  origin, direction = beam_ray(qpos_in, w, qadr, mount, angles[b])
  pnt_out[w, b] = origin
  vec_out[w, b] = direction


@wp.kernel
def min_range_kernel(
  # Data in:
  ranges_in: wp.array2d[float],
  mask_in: wp.array[int],
  # Data out:
  min_out: wp.array[float],
):
  w = wp.tid()
  if mask_in[w] == 0:
    return
  m = ranges_in[w, 0]
  for b in range(1, ranges_in.shape[1]):
    m = wp.min(m, ranges_in[w, b])
  min_out[w] = m


class Lidar:
  """Lidar for N worlds. ``scan`` is two launches of the kernels above (the mjwarp backend casts
  with ``mujoco_warp.rays`` first), graph-capturable: nothing is read back to the host.

  The scene the beams are cast against is ``scene`` (a ``WorldPrimitives`` or ``WorldPrimitiveGrid``
  of per-world layouts, aslam.sim.layouts) or, when None, built from the static geoms of ``mjm``
  (backend 'mesh': one shared BVH; 'mjwarp': MJWarp's own ray casts).

  Attributes (Warp arrays, allocated once):
    true_dist: (nworld, n_beams) exact distance before noise, -1 for no hit.
    ranges: (nworld, n_beams) readings (see module conventions).
    min_range: (nworld,) smallest reading of the last scan.
    angle_table, mount_table, sensor: the per-world option tables of ``scan_kernel`` (one row: the
      nominal values for every world); aslam.sim.randomize replaces them with per-world tables.
    noise_seed: the seed of the noise stream.
  """

  def __init__(
    self, cfg: LidarConfig, mjm: mujoco.MjModel, nworld: int, qpos_adr, mount, robot_body: int, device, seed: int = 0, m=None, d=None, scene=None
  ):
    if cfg.n_beams < 2:
      raise ValueError(f"lidar needs at least 2 beams, got {cfg.n_beams}")
    if not (0 < cfg.min_range < cfg.max_range):
      raise ValueError(f"lidar ranges must satisfy 0 < min_range < max_range, got {cfg.min_range}, {cfg.max_range}")
    if cfg.backend not in ("mesh", "mjwarp"):
      raise ValueError(f"lidar backend must be 'mesh' or 'mjwarp', got {cfg.backend!r}")
    self.cfg = cfg
    self.nworld = nworld
    self.device = device
    self.noise_seed = int(seed)
    self.qadr = wp.vec3i(*[int(a) for a in qpos_adr])
    self.mount = wp.vec3(*[float(v) for v in mount])
    ang = -cfg.fov / 2 + np.arange(cfg.n_beams) * cfg.fov / (cfg.n_beams - 1)
    self.angles_np = ang.astype(np.float32)
    self.angles = wp.array(self.angles_np, dtype=float, device=device)
    self.angle_table = wp.array(self.angles_np[None], dtype=float, device=device)
    """(1, B) the nominal beam angles, or (N, B) per world: the angle each beam is cast at (NaN: no
    return); aslam.sim.randomize sets a per-world table for randomized beam counts and fields of view."""
    self.mount_table = wp.array([self.mount], dtype=wp.vec3, device=device)
    """(1,) the lidar position in the robot frame, or (N,) per world."""
    sensor = np.zeros((1, NSENSOR), dtype=np.float32)
    sensor[0, SENSOR_NOISE] = cfg.noise_sd
    self.sensor = wp.array(sensor, dtype=float, device=device)
    """(1, >= NSENSOR) noise sd, dropout and outlier probability (columns SENSOR_*), or one row per world."""
    self.true_dist = wp.zeros((nworld, cfg.n_beams), dtype=float, device=device)
    self.ranges = wp.full((nworld, cfg.n_beams), cfg.max_range, dtype=float, device=device)
    self.min_range = wp.full(nworld, cfg.max_range, dtype=float, device=device)
    self._rays = None
    if scene is not None:
      self.scene = scene
    elif cfg.backend == "mesh":
      verts, faces, _ = static_scene_triangles(mjm, groups=cfg.groups, exclude_body=robot_body)
      if len(faces) == 0:
        raise ValueError(f"lidar: the scene has no static geometry in groups {cfg.groups} to cast against")
      self.mesh = wp.Mesh(
        points=wp.array(verts.astype(np.float32), dtype=wp.vec3, device=device),
        indices=wp.array(faces.ravel(), dtype=int, device=device),
      )
      self.ntri = len(faces)
      self.scene = SharedMesh()
      self.scene.mesh = self.mesh.id
    else:
      self._rays = _MjwarpRays(cfg, mjm, nworld, robot_body, device, m, d)
      self.scene = RayDistances()
      self.scene.dist = self._rays.dist
    self._scan_kernel = scan_kernel_for(self.scene)

  def scan(self, qpos: wp.array, mask: wp.array, counter: wp.array) -> None:
    """Scans the worlds whose ``mask`` is nonzero from the robot pose in ``qpos``."""
    cfg = self.cfg
    if self._rays is not None:
      self._rays.cast(self.angles, self.mount, self.qadr, qpos)
    wp.launch(
      self._scan_kernel,
      dim=(self.nworld, cfg.n_beams),
      inputs=[
        self.scene,
        self.angle_table,
        self.mount_table,
        self.sensor,
        self.qadr,
        cfg.resolution,
        cfg.min_range,
        cfg.max_range,
        self.noise_seed,
        qpos,
        mask,
        counter,
      ],
      outputs=[self.true_dist, self.ranges],
      device=self.device,
    )
    wp.launch(min_range_kernel, dim=self.nworld, inputs=[self.ranges, mask], outputs=[self.min_range], device=self.device)


class _MjwarpRays:
  """The 'mjwarp' backend's cast: beam origins and directions, then ``mujoco_warp.rays`` (optionally
  through MJWarp's BVH render context), into ``dist`` (N, n_beams)."""

  def __init__(self, cfg: LidarConfig, mjm: mujoco.MjModel, nworld: int, robot_body: int, device, m, d):
    import mujoco_warp as mjw
    from mujoco_warp._src.types import vec6

    self._mjw, self._m, self._d, self.device = mjw, m, d, device
    shape = (nworld, cfg.n_beams)
    self._pnt = wp.zeros(shape, dtype=wp.vec3, device=device)
    self._vec = wp.zeros(shape, dtype=wp.vec3, device=device)
    self.dist = wp.zeros(shape, dtype=float, device=device)
    self._geomid = wp.zeros(shape, dtype=int, device=device)
    self._normal = wp.zeros(shape, dtype=wp.vec3, device=device)
    self._bodyexclude = wp.full(cfg.n_beams, robot_body, dtype=int, device=device)
    self._geomgroup = vec6(*[1 if g in cfg.groups else 0 for g in range(6)])
    self._rc = None
    if cfg.mjwarp_bvh:
      self._rc = mjw.create_render_context(
        mjm, nworld=nworld, cam_res=(1, 1), render_rgb=False, render_depth=False, enabled_geom_groups=list(cfg.groups)
      )

  def cast(self, angles: wp.array, mount: wp.vec3, qadr: wp.vec3i, qpos: wp.array) -> None:
    wp.launch(_ray_setup, dim=self.dist.shape, inputs=[angles, mount, qadr, qpos], outputs=[self._pnt, self._vec], device=self.device)
    if self._rc is not None:
      self._mjw.refit_bvh(self._m, self._d, self._rc)
    self._mjw.rays(self._m, self._d, self._pnt, self._vec, self._geomgroup, True, self._bodyexclude, self.dist, self._geomid, self._normal, self._rc)
