"""Batched 2D lidar: one fused Warp kernel casts, adds noise, quantizes and clamps.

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

Backends: ``mesh`` (default) casts against one Warp BVH of the static scene shared by all
worlds; ``mjwarp`` calls ``mujoco_warp.rays`` on the MJWarp model (optionally with its
per-world BVH), kept as a reference and for the benchmark.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import warp as wp

from aslam.lidar.scene_mesh import static_scene_triangles

__all__ = ["LidarConfig", "LidarGeometry", "Lidar", "hash_seed"]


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


@wp.kernel
def _scan_mesh(
  # Model:
  mesh: wp.uint64,
  angles: wp.array2d[float],
  mount: wp.vec3,
  qadr: wp.vec3i,
  noise_sd: float,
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
  w, b = wp.tid()
  if mask_in[w] == 0:
    return
  # angles (1, B) shared, or (N, B) per world (randomized sensors); NaN: outside the field of view
  a = angles[w % angles.shape[0], b]
  hit = False
  d = float(-1.0)
  if wp.isfinite(a):
    origin, direction = beam_ray(qpos_in, w, qadr, mount, a)
    q = wp.mesh_query_ray(mesh, origin, direction, rmax * 2.0)
    if q.result:
      d = q.t
      hit = True
  true_out[w, b] = d
  rng = wp.rand_init(hash_seed(seed, w), counter_in[w] * angles.shape[1] + b)
  ranges_out[w, b] = lidar_reading(hit, d, rng, noise_sd, resolution, rmin, rmax)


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
def _noise_from_dist(
  # Model:
  nbeam: int,
  noise_sd: float,
  resolution: float,
  rmin: float,
  rmax: float,
  seed: int,
  # Data in:
  dist_in: wp.array2d[float],
  mask_in: wp.array[int],
  counter_in: wp.array[int],
  # Data out:
  true_out: wp.array2d[float],
  ranges_out: wp.array2d[float],
):
  w, b = wp.tid()
  if mask_in[w] == 0:
    return
  d = dist_in[w, b]
  true_out[w, b] = d
  rng = wp.rand_init(hash_seed(seed, w), counter_in[w] * nbeam + b)
  ranges_out[w, b] = lidar_reading(d >= 0.0, d, rng, noise_sd, resolution, rmin, rmax)


@wp.kernel
def _min_range(
  nbeam: int,
  ranges_in: wp.array2d[float],
  mask_in: wp.array[int],
  min_out: wp.array[float],
):
  w = wp.tid()
  if mask_in[w] == 0:
    return
  m = ranges_in[w, 0]
  for b in range(1, nbeam):
    m = wp.min(m, ranges_in[w, b])
  min_out[w] = m


class Lidar:
  """Lidar for N worlds of one scene. ``scan`` is a few launches, graph-capturable.

  Attributes (Warp arrays, allocated once):
    true_dist: (nworld, n_beams) exact distance before noise, -1 for no hit.
    ranges: (nworld, n_beams) readings (see module conventions).
    min_range: (nworld,) smallest reading of the last scan.
  """

  def __init__(self, cfg: LidarConfig, mjm: mujoco.MjModel, nworld: int, qpos_adr, mount, robot_body: int, device, seed: int = 0, m=None, d=None):
    if cfg.n_beams < 2:
      raise ValueError(f"lidar needs at least 2 beams, got {cfg.n_beams}")
    if not (0 < cfg.min_range < cfg.max_range):
      raise ValueError(f"lidar ranges must satisfy 0 < min_range < max_range, got {cfg.min_range}, {cfg.max_range}")
    if cfg.backend not in ("mesh", "mjwarp"):
      raise ValueError(f"lidar backend must be 'mesh' or 'mjwarp', got {cfg.backend!r}")
    self.cfg = cfg
    self.nworld = nworld
    self.device = device
    self.seed = int(seed)
    self.qadr = wp.vec3i(*[int(a) for a in qpos_adr])
    self.mount = wp.vec3(*[float(v) for v in mount])
    ang = -cfg.fov / 2 + np.arange(cfg.n_beams) * cfg.fov / (cfg.n_beams - 1)
    self.angles_np = ang.astype(np.float32)
    self.angles = wp.array(self.angles_np, dtype=float, device=device)
    self.angle_table = wp.array(self.angles_np[None], dtype=float, device=device)
    """(1, B) the nominal beam angles, or (N, B) per world: the angle each beam is cast at (NaN: no
    return); aslam.sim.randomize sets a per-world table for randomized beam counts and fields of view."""
    self.true_dist = wp.zeros((nworld, cfg.n_beams), dtype=float, device=device)
    self.ranges = wp.full((nworld, cfg.n_beams), cfg.max_range, dtype=float, device=device)
    self.min_range = wp.full(nworld, cfg.max_range, dtype=float, device=device)
    if cfg.backend == "mesh":
      verts, faces, _ = static_scene_triangles(mjm, groups=cfg.groups, exclude_body=robot_body)
      if len(faces) == 0:
        raise ValueError(f"lidar: the scene has no static geometry in groups {cfg.groups} to cast against")
      self.mesh = wp.Mesh(
        points=wp.array(verts.astype(np.float32), dtype=wp.vec3, device=device),
        indices=wp.array(faces.ravel(), dtype=int, device=device),
      )
      self.ntri = len(faces)
    else:
      import mujoco_warp as mjw

      self._mjw = mjw
      self._m, self._d = m, d
      self._pnt = wp.zeros((nworld, cfg.n_beams), dtype=wp.vec3, device=device)
      self._vec = wp.zeros((nworld, cfg.n_beams), dtype=wp.vec3, device=device)
      self._dist = wp.zeros((nworld, cfg.n_beams), dtype=float, device=device)
      self._geomid = wp.zeros((nworld, cfg.n_beams), dtype=int, device=device)
      self._normal = wp.zeros((nworld, cfg.n_beams), dtype=wp.vec3, device=device)
      self._bodyexclude = wp.full(cfg.n_beams, robot_body, dtype=int, device=device)
      from mujoco_warp._src.types import vec6

      self._geomgroup = vec6(*[1 if g in cfg.groups else 0 for g in range(6)])
      self._rc = None
      if cfg.mjwarp_bvh:
        self._rc = mjw.create_render_context(
          mjm, nworld=nworld, cam_res=(1, 1), render_rgb=False, render_depth=False, enabled_geom_groups=list(cfg.groups)
        )

  def scan(self, qpos: wp.array, mask: wp.array, counter: wp.array) -> None:
    """Scans the worlds whose ``mask`` is nonzero from the robot pose in ``qpos``."""
    cfg = self.cfg
    dim = (self.nworld, cfg.n_beams)
    if cfg.backend == "mesh":
      wp.launch(
        _scan_mesh,
        dim=dim,
        inputs=[
          self.mesh.id,
          self.angle_table,
          self.mount,
          self.qadr,
          cfg.noise_sd,
          cfg.resolution,
          cfg.min_range,
          cfg.max_range,
          self.seed,
          qpos,
          mask,
          counter,
        ],
        outputs=[self.true_dist, self.ranges],
        device=self.device,
      )
    else:
      wp.launch(_ray_setup, dim=dim, inputs=[self.angles, self.mount, self.qadr, qpos], outputs=[self._pnt, self._vec], device=self.device)
      if self._rc is not None:
        self._mjw.refit_bvh(self._m, self._d, self._rc)
      self._mjw.rays(
        self._m, self._d, self._pnt, self._vec, self._geomgroup, True, self._bodyexclude, self._dist, self._geomid, self._normal, self._rc
      )
      wp.launch(
        _noise_from_dist,
        dim=dim,
        inputs=[cfg.n_beams, cfg.noise_sd, cfg.resolution, cfg.min_range, cfg.max_range, self.seed, self._dist, mask, counter],
        outputs=[self.true_dist, self.ranges],
        device=self.device,
      )
    wp.launch(_min_range, dim=self.nworld, inputs=[cfg.n_beams, self.ranges, mask], outputs=[self.min_range], device=self.device)
