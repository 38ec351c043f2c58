"""Domain randomization per world, drawn at every reset of that world; everything off by default.

``RandomizationConfig`` (``SimConfig.randomize``) holds one optional (lo, hi) range per quantity;
``None`` leaves the quantity at its nominal value. At a reset each reset world draws its own
values uniformly from the ranges (integers: uniformly among lo..hi), from a counter-based stream
per (seed, world, reset), so the draw never depends on other worlds. What they do:

- ``lidar_noise_sd`` (m): the range noise sd replaces ``LidarConfig.noise_sd`` (quantization and
  clamping as usual). The lidar kernel reads these three from the per-world ``param`` table (its
  sensor table) and draws from a noise stream of its own while any of them is randomized.
- ``lidar_dropout``: per-beam probability that a beam returns nothing (reads ``max_range``: a
  dropout, i.e. a spurious max-range return).
- ``lidar_outlier``: per-beam probability of a spurious short return, uniform in [min_range, reading].
- ``sensor_beams``, ``sensor_fov`` (rad): the world's physical lidar has that many beams over that
  field of view; each of the policy's beams reads the physical beam nearest to its angle (the
  nearest-neighbour resampling a deployment does), and a policy beam outside the field of view
  reads ``max_range``. The policy and the SLAM keep the nominal angles.
- ``odom_noise_scale``: factor on the odometry noise of ``SimConfig.odom_noise``.
- ``wheel_slip``: the odometry over-reads the motion by this fraction (odom = odom_gt * (1 + s) + noise):
  wheels that slip turn more than the robot moves.
- ``latency`` (control steps, 0..2): a command takes effect that many steps after it was given
  (zero commands fill the delay line after a reset).
- ``max_wheel_speed`` (rad/s): the world's wheel-speed limit (the command is scaled down as by
  ``SimConfig.max_wheel_speed``, which still applies on top).

A value outside its valid range is refused at construction with a ``ValueError`` naming the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import warp as wp

from aslam.lidar.lidar import SENSOR_DROPOUT, SENSOR_NOISE, SENSOR_OUTLIER, hash_seed

__all__ = ["RandomizationConfig", "Randomizer", "LIMITS"]

LIMITS: dict[str, tuple[float, float, bool]] = {
  "lidar_noise_sd": (0.0, 0.5, False),
  "lidar_dropout": (0.0, 0.5, False),
  "lidar_outlier": (0.0, 0.5, False),
  "sensor_beams": (16, 4096, True),
  "sensor_fov": (0.1, 2 * math.pi, False),
  "odom_noise_scale": (0.0, 20.0, False),
  "wheel_slip": (-0.5, 0.5, False),
  "latency": (0, 2, True),
  "max_wheel_speed": (0.5, 100.0, False),
}
"""field -> (smallest, largest valid value, integer)."""

# columns of the per-world parameter table; the first three are the lidar's sensor table (aslam.lidar.lidar.SENSOR_*)
P_NOISE, P_DROP, P_OUT, P_BEAMS, P_FOV, P_ODOM, P_SLIP, P_LAT, P_WHEEL = range(9)
NPARAM = 9
assert (P_NOISE, P_DROP, P_OUT) == (SENSOR_NOISE, SENSOR_DROPOUT, SENSOR_OUTLIER)
LIDAR_SALT = 0x68E31DA4
"""Mixed into the lidar's noise seed when the lidar is randomized (a stream of its own)."""


@dataclass(frozen=True)
class RandomizationConfig:
  """Per-world randomization ranges (lo, hi); None: off (see the module docstring)."""

  lidar_noise_sd: tuple[float, float] | None = None
  """Range noise sd (m), valid 0..0.5."""
  lidar_dropout: tuple[float, float] | None = None
  """Per-beam probability of no return (reads max_range), valid 0..0.5."""
  lidar_outlier: tuple[float, float] | None = None
  """Per-beam probability of a spurious short return, valid 0..0.5."""
  sensor_beams: tuple[int, int] | None = None
  """Beams of the physical lidar, resampled to the policy's beams, valid 16..4096."""
  sensor_fov: tuple[float, float] | None = None
  """Field of view of the physical lidar (rad), valid 0.1..2 pi."""
  odom_noise_scale: tuple[float, float] | None = None
  """Factor on SimConfig.odom_noise, valid 0..20."""
  wheel_slip: tuple[float, float] | None = None
  """Odometry over-reading fraction (slip), valid -0.5..0.5."""
  latency: tuple[int, int] | None = None
  """Control latency in steps, valid 0..2."""
  max_wheel_speed: tuple[float, float] | None = None
  """Wheel-speed limit (rad/s), valid 0.5..100."""

  def __post_init__(self) -> None:
    for f in fields(self):
      r = getattr(self, f.name)
      if r is None:
        continue
      lo_ok, hi_ok, integer = LIMITS[f.name]
      if not (isinstance(r, (tuple, list)) and len(r) == 2):
        raise ValueError(f"RandomizationConfig.{f.name} must be a (lo, hi) pair or None, got {r!r}")
      lo, hi = r
      if integer and not (float(lo).is_integer() and float(hi).is_integer()):
        raise ValueError(f"RandomizationConfig.{f.name} must be integers, got {r!r}")
      if not (math.isfinite(lo) and math.isfinite(hi) and lo_ok <= lo <= hi <= hi_ok):
        raise ValueError(f"RandomizationConfig.{f.name} = {tuple(r)} is outside its valid range: need {lo_ok} <= lo <= hi <= {hi_ok:.6g}")

  @property
  def enabled(self) -> bool:
    return any(getattr(self, f.name) is not None for f in fields(self))

  @property
  def lidar(self) -> bool:
    return any(getattr(self, k) is not None for k in ("lidar_noise_sd", "lidar_dropout", "lidar_outlier"))

  @property
  def beams(self) -> bool:
    return self.sensor_beams is not None or self.sensor_fov is not None

  @property
  def actuation(self) -> bool:
    return self.latency is not None or self.max_wheel_speed is not None

  @property
  def odometry(self) -> bool:
    return self.odom_noise_scale is not None or self.wheel_slip is not None


@wp.kernel
def _draw_kernel(
  # Model:
  seed: int,
  lo: wp.array[float],
  hi: wp.array[float],
  on: wp.array[int],
  integer: wp.array[int],
  nominal: wp.array[float],
  angles: wp.array[float],
  nominal_fov: float,
  # Data in:
  mask_in: wp.array[int],
  counter_in: wp.array[int],
  # Data out:
  param_out: wp.array2d[float],
  table_out: wp.array2d[float],
  delay_out: wp.array3d[float],
):
  w = wp.tid()
  if mask_in[w] == 0:
    return
  rng = wp.rand_init(hash_seed(seed ^ 0x2545F491, w), counter_in[w] * 16)
  for k in range(lo.shape[0]):
    v = nominal[k]
    u = wp.randf(rng)
    if on[k] != 0:
      if integer[k] != 0:
        v = wp.min(wp.floor(lo[k] + u * (hi[k] - lo[k] + 1.0)), hi[k])
      else:
        v = lo[k] + u * (hi[k] - lo[k])
    param_out[w, k] = v
  nb = angles.shape[0]
  beams = param_out[w, 3]
  fov = param_out[w, 4]
  if beams < 2.0:
    beams = float(nb)
  if fov <= 0.0:
    fov = nominal_fov
  step = fov / (beams - 1.0)
  for b in range(nb):
    a = angles[b]
    j = wp.round((a + 0.5 * fov) / step)
    if j < 0.0 or j > beams - 1.0:
      table_out[w, b] = wp.nan
    else:
      table_out[w, b] = -0.5 * fov + j * step
  for k in range(delay_out.shape[1]):
    delay_out[w, k, 0] = 0.0
    delay_out[w, k, 1] = 0.0


@wp.kernel
def _actuation_kernel(
  # Model:
  wheel_radius: float,
  wheel_sep: float,
  # Data in:
  param_in: wp.array2d[float],
  # Data in/out:
  delay: wp.array3d[float],
  cmd: wp.array2d[float],
):
  """Delay line (latency) then the world's wheel-speed limit, in place on the command."""
  w = wp.tid()
  for k in range(delay.shape[1] - 1, 0, -1):
    delay[w, k, 0] = delay[w, k - 1, 0]
    delay[w, k, 1] = delay[w, k - 1, 1]
  delay[w, 0, 0] = cmd[w, 0]
  delay[w, 0, 1] = cmd[w, 1]
  lat = int(param_in[w, 7])
  v = delay[w, lat, 0]
  om = delay[w, lat, 1]
  if wp.isfinite(v) and wp.isfinite(om):
    wl = (v - 0.5 * om * wheel_sep) / wheel_radius
    wr = (v + 0.5 * om * wheel_sep) / wheel_radius
    scale = wp.max(1.0, wp.max(wp.abs(wl), wp.abs(wr)) / param_in[w, 8])
    v = v / scale
    om = om / scale
  cmd[w, 0] = v
  cmd[w, 1] = om


@wp.kernel
def _odometry_kernel(param_in: wp.array2d[float], odom_gt_in: wp.array2d[float], odom: wp.array2d[float]):
  w = wp.tid()
  s = 1.0 + param_in[w, 6]
  k = param_in[w, 5]
  for j in range(3):
    g = odom_gt_in[w, j]
    odom[w, j] = g * s + (odom[w, j] - g) * k


class Randomizer:
  """Per-world randomization state of a BatchSim: ``param`` (N, 9) the values drawn at the last reset
  (columns: noise sd, dropout, outlier, beams, fov, odometry noise factor, slip, latency, wheel limit)."""

  def __init__(self, cfg: RandomizationConfig, sim_cfg, lidar, nworld: int, device: str, seed: int):
    self.cfg, self.nworld, self.device, self.seed = cfg, nworld, device, int(seed)
    self.lidar = lidar
    lc = sim_cfg.lidar
    self.sim_cfg = sim_cfg
    names = [
      "lidar_noise_sd",
      "lidar_dropout",
      "lidar_outlier",
      "sensor_beams",
      "sensor_fov",
      "odom_noise_scale",
      "wheel_slip",
      "latency",
      "max_wheel_speed",
    ]
    nominal = [lc.noise_sd, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, sim_cfg.max_wheel_speed]
    rng = [getattr(cfg, k) for k in names]
    self._lo = wp.array(np.array([r[0] if r else 0.0 for r in rng], dtype=np.float32), dtype=float, device=device)
    self._hi = wp.array(np.array([r[1] if r else 0.0 for r in rng], dtype=np.float32), dtype=float, device=device)
    self._on = wp.array(np.array([r is not None for r in rng], dtype=np.int32), dtype=int, device=device)
    self._int = wp.array(np.array([LIMITS[k][2] for k in names], dtype=np.int32), dtype=int, device=device)
    self._nominal = wp.array(np.array(nominal, dtype=np.float32), dtype=float, device=device)
    self.param = wp.zeros((nworld, NPARAM), dtype=float, device=device)
    self._delay = wp.zeros((nworld, 3, 2), dtype=float, device=device)
    self._table = wp.zeros((nworld, lc.n_beams), dtype=float, device=device)
    if cfg.beams:
      if lc.backend != "mesh":
        raise ValueError("RandomizationConfig.sensor_beams / sensor_fov need the lidar backend 'mesh' (or per-world layouts)")
      lidar.angle_table = self._table
    if cfg.lidar:  # the lidar reads its noise sd, dropout and outlier probability from columns 0-2 of param
      lidar.sensor = self.param
      lidar.noise_seed = self.seed ^ LIDAR_SALT
    self._nominal_fov = float(lc.fov)

  def draw(self, mask: wp.array, counter: wp.array) -> None:
    """New values for the masked worlds (before their reset scan)."""
    wp.launch(
      _draw_kernel,
      dim=self.nworld,
      inputs=[self.seed, self._lo, self._hi, self._on, self._int, self._nominal, self.lidar.angles, self._nominal_fov, mask, counter],
      outputs=[self.param, self._table, self._delay],
      device=self.device,
    )

  def actuate(self, cmd: wp.array) -> None:
    if self.cfg.actuation:
      c = self.sim_cfg
      wp.launch(
        _actuation_kernel, dim=self.nworld, inputs=[c.wheel_radius, c.wheel_separation, self.param], outputs=[self._delay, cmd], device=self.device
      )

  def odometry(self, odom_gt: wp.array, odom: wp.array) -> None:
    if self.cfg.odometry:
      wp.launch(_odometry_kernel, dim=self.nworld, inputs=[self.param, odom_gt], outputs=[odom], device=self.device)
