"""WarpSlam: batched fixed-lag SLAM for N envs in Warp (log-odds grid, correlative scan
matching, sliding-window Gauss-Newton, Hessian covariance).

One ``step(ranges, odom)`` per control step, for every env at once:

1. advance: drop the oldest pose if the window is full (anchor or marginalize), append the
   pose predicted by odometry with its BetweenFactorPose2;
2. match: coarse-to-fine correlative matching of the scan against the env's map around
   the prediction; the best candidate becomes a PriorFactorPose2 on the newest pose;
3. optimize: ``gn_iterations`` damped Gauss-Newton steps over the window;
4. covariance: the newest pose's 3x3 block of H^-1 at the final estimate (undamped);
5. map: integrate the scan at the optimized newest pose with a match-dependent weight.

Measurement model of a match (documented choice, see docs/slam.md): quality
q = s * clip(margin / margin_ref, 0, 1) in [0, 1] from the normalized score s and the
margin over the best distinct candidate; covariance (body frame of the measurement)
Sigma = diag(sd_xy(q)^2, sd_xy(q)^2, sd_th(q)^2) + R^T Sigma_spread R with
sd(q) = sd_max - q (sd_max - sd_min) (release ranges 0.1..0.6 m, 0.2..1.1 rad) and
Sigma_spread the candidates' weighted spread. No factor when q < min_quality or fewer than
``min_beams`` beams returned (a degenerate scan: counted in ``degenerate``).
Map weight: 1 for the first scan of an episode, else w_min + (1 - w_min) q.

Every array is allocated once; the step is one captured graph (on the CPU, Warp's recorded launch stream).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
import warp as wp

from aslam.slam import grid as G
from aslam.slam import matching as M
from aslam.slam import window as W
from aslam.warp_util import PER_ENV_BLOCK_DIM, GraphRunner, default_device, torch_device

if TYPE_CHECKING:
  from aslam.sim import BatchSim

__all__ = ["SlamConfig", "WarpSlam"]


MAX_GRID_SIDE = 16384
"""Largest SLAM grid side (cells): 16384 x 16384 float32 log-odds (1.6 km at 0.1 m) are 1 GB per env."""


@dataclass(frozen=True)
class SlamConfig:
  window: int = 15
  """Poses in the sliding window (L)."""
  mode: str = "anchor"
  """'anchor' (the paper: weak prior on the oldest pose) or 'marginalize' (fixed-lag smoother)."""
  resolution: float = 0.1
  """Grid cell size (m)."""
  grid_size: tuple[int, int] = (200, 200)
  """Grid cells (rows along y, columns along x)."""
  grid_origin: tuple[float, float] | None = None
  """World (x, y) of the grid's lower-left corner; None centres the grid on the origin."""
  hit: float = 1.0
  miss: float = -0.35
  clamp: float = 20.0
  free_margin: float = 1.0
  """A hit frees only the cells its beam leaves at least this many cells before its end point: a
  beam grazing a wall crosses the corners of wall cells just before it hits, and freeing them
  erodes the walls the matcher aligns to (docs/slam.md: with 0, one env2 run slid 2.9 m along a
  corridor; with 1, its ATE is 0.023 m)."""
  search_xy: float = 0.5
  """Coarse search half-width in x and y (m)."""
  search_th: float = 0.5
  """Coarse search half-width in heading (rad)."""
  steps_xy: int = 7
  steps_th: int = 9
  refine_levels: int = 2
  """Fine levels of 3 x 3 x 3 candidates, each at a third of the previous step."""
  beam_stride: int = 2
  """The fine levels of the matcher use every stride-th beam (the map uses all)."""
  coarse_beam_stride: int = 4
  """The coarse level uses every stride-th beam: it only has to find the basin of the best pose,
  which the fine levels then refine with ``beam_stride`` (docs/slam.md: same ATE, half the cost)."""
  coarse_lookup: str = "bilinear"
  """How the coarse level reads the map at a beam endpoint: 'bilinear' (four cells, as the fine
  levels) or 'nearest' (the cell containing it: one read instead of four)."""
  temperature: float = 0.05
  """Spread-covariance temperature, in normalized score units."""
  margin_ref: float = 0.1
  """Margin (normalized score) at which the margin factor of the quality saturates."""
  flat_ratio: float = 0.6
  """A direction whose spread variance exceeds this fraction of a flat score's (over the coarse
  window) counts as unobserved by the scan (a featureless corridor)."""
  unobserved_var: float = 100.0
  """Variance given to the match along an unobserved direction (m^2 or rad^2: no information)."""
  match_covariance: str = "spread"
  """How a match's covariance is made: 'spread' (default; the release's, and what checkpoints without
  this field were trained with): sd(q) ranges plus the coarse candidates' spread; 'gradient'
  (docs/slam.md "Gradient covariance", measured but not the default): the point-to-wall information
  of the matched endpoints from the map's occupancy gradient, scaled by the quality, with a
  featureless direction left to odometry. Use it with a calibrated ``odom_sd`` (bench variant
  'gradient covariance')."""
  match_sd: float = 0.05
  """'gradient': sd (m) of one endpoint's point-to-wall residual."""
  match_inflation: float = 20.0
  """'gradient': variance factor on the match for the correlation of matches against the SLAM's own
  map (every match of the window sees the same map)."""
  gradient_min: float = 0.1
  """'gradient': smallest occupancy gradient (probability per cell) at which an endpoint sees a wall."""
  degenerate_ratio: float = 0.1
  map_var_scale: float = 0.0
  """'gradient': a match's xy covariance gains this times the map's own position variance where the
  scan landed (each cell keeps the position variance of the poses that mapped it, weighted by their
  evidence); > 0 adds an (N, H, W) float32 array. Scale about the window (every match of the window
  sees the same map). 0: off."""
  """'gradient': the xy information's eigenvalue ratio below which its weak direction counts as not
  observed by the scan (a featureless corridor): no information there, the prediction's value kept."""
  sd_xy: tuple[float, float] = (0.1, 0.6)
  """Scan-match sd in x, y (m) at quality 1 and 0."""
  sd_th: tuple[float, float] = (0.2, 1.1)
  """Scan-match sd in heading (rad) at quality 1 and 0."""
  min_quality: float = 0.05
  min_beams: int = 8
  map_weight_min: float = 0.2
  odom_sd: tuple[float, float, float, float] = (0.10, 0.30, 0.10, 0.30)
  """Odometry factor sd: (xy base, xy per metre, theta base, theta per rad) (paper: 0.10 + 0.30 |inc|)."""
  anchor_sd: tuple[float, float, float] = (0.15, 0.15, 0.25)
  """Gauge prior sd on the oldest pose (and on the start pose)."""
  gn_iterations: int = 2
  damping: float = 1e-3
  per_env_block_dim: int = PER_ENV_BLOCK_DIM
  """CUDA threads per block of the one-thread-per-env kernels (advance, candidate selection,
  Gauss-Newton, covariance); see ``aslam.warp_util.PER_ENV_BLOCK_DIM``. Ignored on the CPU."""
  capture_graph: bool = True
  """Capture step and reset as graphs: CUDA graphs on a GPU, Warp's recorded launch streams on the CPU
  (captured at first use; the same results, bit for bit). False: every launch from Python."""

  LEGACY: ClassVar[dict[str, Any]] = {"match_covariance": "spread", "map_var_scale": 0.0}
  """Values for fields that a stored configuration lacks (``aslam.rl.config.from_dict``): a checkpoint
  written before a field existed was trained with this behaviour, not with the field's new default."""

  def __post_init__(self) -> None:
    """The grid's size and cell are checked when the configuration is made (``--env.warp-slam.grid-size 100000 100000``
    would allocate 10^10 cells per env); the rest when the SLAM is built."""
    g = self.grid_size
    if len(g) != 2 or not all(not isinstance(v, bool) and isinstance(v, int) and 8 <= v <= MAX_GRID_SIDE for v in g):
      raise ValueError(f"SLAM grid_size must be (rows, cols) of 8 to {MAX_GRID_SIDE} cells each, got {g}")
    r = self.resolution
    if isinstance(r, bool) or not isinstance(r, (int, float)) or not (math.isfinite(r) and 1e-3 <= r <= 10.0):
      raise ValueError(f"SLAM resolution must be a cell size in [0.001, 10] m, got {r!r}")
    if self.grid_origin is not None and not all(isinstance(v, (int, float)) and math.isfinite(v) and abs(v) <= 1e6 for v in self.grid_origin):
      raise ValueError(f"SLAM grid_origin must be two finite numbers (m), got {self.grid_origin}")


@wp.func
def _inflate_unobserved(sp: wp.mat33d, var_uniform: wp.vec2d, ratio: wp.float64, big: wp.float64) -> wp.mat33d:
  """The spread with its unobserved directions inflated: the xy block's eigen-directions (closed
  form for a symmetric 2x2) and the heading, each compared with ratio * the variance of a flat
  score over the search window."""
  a = sp[0, 0]
  b = sp[0, 1]
  d = sp[1, 1]
  half_tr = wp.float64(0.5) * (a + d)
  disc = wp.sqrt(wp.max(wp.float64(0.25) * (a - d) * (a - d) + b * b, wp.float64(0.0)))
  l1 = half_tr + disc
  l2 = half_tr - disc
  # unit eigenvector of l1: (b, l1 - a), or an axis when b is 0
  vx = b
  vy = l1 - a
  if wp.abs(b) < wp.float64(1.0e-15):
    vx = wp.float64(1.0)
    vy = wp.float64(0.0)
    if d > a:
      vx = wp.float64(0.0)
      vy = wp.float64(1.0)
  nrm = wp.sqrt(vx * vx + vy * vy)
  vx = vx / nrm
  vy = vy / nrm
  lim = ratio * var_uniform[0]
  if l1 > lim:
    l1 = big
  if l2 > lim:
    l2 = big
  out = sp
  out[0, 0] = l1 * vx * vx + l2 * vy * vy
  out[0, 1] = (l1 - l2) * vx * vy
  out[1, 0] = out[0, 1]
  out[1, 1] = l1 * vy * vy + l2 * vx * vx
  if sp[2, 2] > ratio * var_uniform[1]:
    out[2, 2] = big
    out[0, 2] = wp.float64(0.0)
    out[1, 2] = wp.float64(0.0)
    out[2, 0] = wp.float64(0.0)
    out[2, 1] = wp.float64(0.0)
  return out


@wp.func
def _match_gate(
  e: int,
  min_beams: int,
  margin_ref: float,
  map_weight_min: float,
  used_in: wp.array[int],
  stats_in: wp.array[wp.vec3],
  map_ready_io: wp.array[int],
  degenerate_io: wp.array[int],
  quality_out: wp.array[float],
  weight_out: wp.array[float],
) -> float:
  """The match's quality q for env ``e`` (normalized score times the best-to-second margin), and the map
  weight of the scan; -1 when the scan gives no measurement: too few usable beams (counted as
  degenerate, not mapped) or the first usable scan of the episode (nothing to match against: mapped
  at full weight)."""
  if used_in[e] < min_beams:
    degenerate_io[e] = degenerate_io[e] + 1
    quality_out[e] = 0.0
    weight_out[e] = 0.0
    return -1.0
  if map_ready_io[e] == 0:
    map_ready_io[e] = 1
    quality_out[e] = 0.0
    weight_out[e] = 1.0
    return -1.0
  st = stats_in[e]
  q = st[0] * wp.clamp((st[0] - st[1]) / margin_ref, 0.0, 1.0)
  quality_out[e] = q
  weight_out[e] = map_weight_min + (1.0 - map_weight_min) * q
  return q


@wp.kernel
def _finalize_match_kernel(
  # Model:
  sd_xy: wp.vec2,
  sd_th: wp.vec2,
  var_uniform: wp.vec2d,
  flat_ratio: wp.float64,
  unobserved_var: wp.float64,
  margin_ref: float,
  min_quality: float,
  min_beams: int,
  map_weight_min: float,
  # Data in:
  used_in: wp.array[int],
  best_in: wp.array[wp.vec3d],
  stats_in: wp.array[wp.vec3],
  spread_in: wp.array[wp.mat33d],
  count_in: wp.array[int],
  # Data in/out:
  map_ready_io: wp.array[int],
  degenerate_io: wp.array[int],
  # Data out:
  meas_out: wp.array2d[wp.vec3d],
  meas_info_out: wp.array2d[wp.mat33d],
  meas_ok_out: wp.array2d[int],
  quality_out: wp.array[float],
  weight_out: wp.array[float],
):
  e = wp.tid()
  n = count_in[e]
  q = _match_gate(e, min_beams, margin_ref, map_weight_min, used_in, stats_in, map_ready_io, degenerate_io, quality_out, weight_out)
  if q < 0.0 or q < min_quality:  # q < 0: no measurement from this scan
    return
  z = best_in[e]
  sxy = wp.float64(sd_xy[1] - q * (sd_xy[1] - sd_xy[0]))
  sth = wp.float64(sd_th[1] - q * (sd_th[1] - sd_th[0]))
  # A direction in which the candidates' spread approaches that of a flat score over the whole
  # search window (var_uniform) is not observed by this scan (a featureless corridor): the
  # window truncates the ambiguity, so the spread is inflated to ``unobserved_var`` there.
  sp = _inflate_unobserved(spread_in[e], var_uniform, flat_ratio, unobserved_var)
  # world-frame spread -> body frame of the measurement: R^T S R on the xy block
  c = wp.cos(z[2])
  s = wp.sin(z[2])
  zero = wp.float64(0.0)
  one = wp.float64(1.0)
  rot = wp.mat33d(c, -s, zero, s, c, zero, zero, zero, one)
  spread = wp.transpose(rot) @ sp @ rot
  cov = spread + wp.mat33d(sxy * sxy, zero, zero, zero, sxy * sxy, zero, zero, zero, sth * sth)
  meas_out[e, n - 1] = z
  meas_info_out[e, n - 1] = wp.inverse(cov)
  meas_ok_out[e, n - 1] = 1


@wp.func
def _weak_xy_direction(h: wp.mat33d) -> wp.vec3d:
  """(v_x, v_y, lambda_min / lambda_max) of the xy block of a symmetric information matrix: the unit
  eigenvector of its smaller eigenvalue and the eigenvalue ratio (closed form for 2x2)."""
  a = h[0, 0]
  b = h[0, 1]
  d = h[1, 1]
  half_tr = wp.float64(0.5) * (a + d)
  disc = wp.sqrt(wp.max(wp.float64(0.25) * (a - d) * (a - d) + b * b, wp.float64(0.0)))
  l1 = half_tr + disc
  l2 = half_tr - disc
  # eigenvector of l2: (b, l2 - a), or an axis when b is 0
  vx = b
  vy = l2 - a
  if wp.abs(b) < wp.float64(1.0e-12) * (wp.abs(a) + wp.abs(d) + wp.float64(1.0e-30)):
    vx = wp.float64(1.0)
    vy = wp.float64(0.0)
    if d < a:
      vx = wp.float64(0.0)
      vy = wp.float64(1.0)
  nrm = wp.sqrt(vx * vx + vy * vy)
  ratio = wp.float64(0.0)
  if l1 > wp.float64(0.0):
    ratio = wp.max(l2, wp.float64(0.0)) / l1
  return wp.vec3d(vx / nrm, vy / nrm, ratio)


@wp.kernel
def _finalize_gradient_kernel(
  # Model:
  match_sd: wp.float64,
  inflation: wp.float64,
  degenerate_ratio: wp.float64,
  unobserved_var: wp.float64,
  margin_ref: float,
  min_quality: float,
  min_beams: int,
  map_weight_min: float,
  # Data in:
  used_in: wp.array[int],
  pred_in: wp.array[wp.vec3d],
  best_in: wp.array[wp.vec3d],
  stats_in: wp.array[wp.vec3],
  ginfo_in: wp.array[wp.mat33d],
  gcount_in: wp.array[int],
  gmapvar_in: wp.array[wp.float64],
  map_var_scale: wp.float64,
  count_in: wp.array[int],
  # Data in/out:
  map_ready_io: wp.array[int],
  degenerate_io: wp.array[int],
  # Data out:
  meas_out: wp.array2d[wp.vec3d],
  meas_info_out: wp.array2d[wp.mat33d],
  meas_ok_out: wp.array2d[int],
  quality_out: wp.array[float],
  weight_out: wp.array[float],
  weak_out: wp.array[int],
):
  """The match as a PriorFactorPose2 with the gradient covariance (``match_covariance='gradient'``,
  docs/slam.md): information q * H / (inflation * match_sd^2), H the point-to-wall information of
  the matched endpoints (world frame), plus 1 / unobserved_var on every axis; when the xy block's
  eigenvalue ratio is below ``degenerate_ratio`` (a featureless corridor) its weak direction carries
  no information and the measurement keeps the prediction's component along it."""
  e = wp.tid()
  n = count_in[e]
  weak_out[e] = 0
  q = _match_gate(e, min_beams, margin_ref, map_weight_min, used_in, stats_in, map_ready_io, degenerate_io, quality_out, weight_out)
  if q < 0.0 or q < min_quality or gcount_in[e] < 3:
    return
  z = best_in[e]
  h = ginfo_in[e]
  wd = _weak_xy_direction(h)
  zero = wp.float64(0.0)
  one = wp.float64(1.0)
  reg = one / unobserved_var
  if wd[2] < degenerate_ratio:
    # remove the weak direction v from H (P H P with P = I - v v') and from the correction
    p = wp.mat33d(one - wd[0] * wd[0], -wd[0] * wd[1], zero, -wd[0] * wd[1], one - wd[1] * wd[1], zero, zero, zero, one)
    h = p @ h @ p
    pr = pred_in[e]
    along = (z[0] - pr[0]) * wd[0] + (z[1] - pr[1]) * wd[1]
    z = wp.vec3d(z[0] - along * wd[0], z[1] - along * wd[1], z[2])
    weak_out[e] = 1
  lam = h * (wp.float64(q) / (inflation * match_sd * match_sd)) + wp.mat33d(reg, zero, zero, zero, reg, zero, zero, zero, reg)
  if map_var_scale > zero:
    # the map's own position uncertainty where the scan landed (isotropic in xy)
    mv = map_var_scale * gmapvar_in[e]
    lam = wp.inverse(wp.inverse(lam) + wp.mat33d(mv, zero, zero, zero, mv, zero, zero, zero, zero))
  # world-frame information -> body frame of the measurement: R^T Lambda R (R rotates xy)
  c = wp.cos(z[2])
  s = wp.sin(z[2])
  rot = wp.mat33d(c, -s, zero, s, c, zero, zero, zero, one)
  info = wp.transpose(rot) @ lam @ rot
  meas_out[e, n - 1] = z
  meas_info_out[e, n - 1] = wp.float64(0.5) * (info + wp.transpose(info))
  meas_ok_out[e, n - 1] = 1


@wp.kernel
def _newest_kernel(
  count_in: wp.array[int],
  pose_in: wp.array2d[wp.vec3d],
  cov_in: wp.array[wp.mat33d],
  newest_out: wp.array[wp.vec3d],
  pose_out: wp.array2d[float],
  cov_out: wp.array3d[float],
):
  """Newest pose (float64 for the map, float32 for torch) and the float32 covariance."""
  e = wp.tid()
  p = pose_in[e, count_in[e] - 1]
  newest_out[e] = p
  pose_out[e, 0] = float(p[0])
  pose_out[e, 1] = float(p[1])
  pose_out[e, 2] = float(p[2])
  c = cov_in[e]
  for i in range(3):
    for j in range(3):
      cov_out[e, i, j] = float(c[i, j])


class WarpSlam(GraphRunner):
  """Batched fixed-lag SLAM implementing ``aslam.slam.SlamBackend``.

  Outputs (torch views, written in place): ``pose`` (N, 3), ``cov`` (N, 3, 3),
  ``quality`` (N,), ``degenerate`` (N,) int32 count of degenerate scans since reset,
  ``logodds`` (N, H, W).
  """

  def __init__(
    self, cfg: SlamConfig, num_envs: int, beam_angles, lidar_mount, min_range: float = 0.1, max_range: float = 10.0, device: str | None = None
  ):
    if num_envs < 1:
      raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if cfg.mode not in ("anchor", "marginalize"):
      raise ValueError(f"SLAM mode must be 'anchor' or 'marginalize', got {cfg.mode!r}")
    if cfg.window < 2:
      raise ValueError(f"SLAM window must hold at least 2 poses, got {cfg.window}")
    if cfg.steps_xy < 1 or cfg.steps_th < 1 or cfg.beam_stride < 1 or cfg.coarse_beam_stride < 1 or cfg.gn_iterations < 1:
      raise ValueError("SLAM search steps, beam stride and Gauss-Newton iterations must be >= 1")
    if cfg.per_env_block_dim < 1 or cfg.per_env_block_dim > 1024:
      raise ValueError(f"SLAM per_env_block_dim must be in [1, 1024], got {cfg.per_env_block_dim}")
    if cfg.match_covariance not in ("gradient", "spread"):
      raise ValueError(f"SLAM match_covariance must be 'gradient' or 'spread', got {cfg.match_covariance!r}")
    if not (cfg.match_sd > 0 and cfg.match_inflation > 0 and cfg.gradient_min > 0 and cfg.degenerate_ratio >= 0):
      raise ValueError("SLAM match_sd, match_inflation and gradient_min must be > 0, degenerate_ratio >= 0")
    if cfg.coarse_lookup not in ("bilinear", "nearest"):
      raise ValueError(f"SLAM coarse_lookup must be 'bilinear' or 'nearest', got {cfg.coarse_lookup!r}")
    wp.init()
    self.cfg = cfg
    self.num_envs = n = num_envs
    self.device = device or default_device()
    self.wp_device = wp.get_device(self.device)
    self.torch_device = torch_device(self.device)
    self.min_range, self.max_range = float(min_range), float(max_range)
    h, w = cfg.grid_size
    if cfg.grid_origin is None:
      self.grid_origin = (-0.5 * w * cfg.resolution, -0.5 * h * cfg.resolution)
    else:
      self.grid_origin = tuple(float(v) for v in cfg.grid_origin)
    self.mode = W.MODE_ANCHOR if cfg.mode == "anchor" else W.MODE_MARGINALIZE
    self.anchor_info = wp.mat33d(*np.diag(1.0 / np.square(cfg.anchor_sd)).ravel())
    self.dims = wp.vec3i(cfg.steps_xy, cfg.steps_xy, cfg.steps_th)
    sx = 2 * cfg.search_xy / (cfg.steps_xy - 1) if cfg.steps_xy > 1 else 0.0
    st = 2 * cfg.search_th / (cfg.steps_th - 1) if cfg.steps_th > 1 else 0.0
    self.coarse_step = (sx, sx, st)
    self.ncand = cfg.steps_xy * cfg.steps_xy * cfg.steps_th
    # variance of a flat score over the coarse grid: step^2 (n^2 - 1) / 12 per axis
    self.var_uniform = (sx * sx * (cfg.steps_xy**2 - 1) / 12.0, st * st * (cfg.steps_th**2 - 1) / 12.0)
    L = cfg.window
    dev = self.device
    with wp.ScopedDevice(dev):
      self.angles = wp.array(np.asarray(beam_angles, dtype=np.float32), dtype=float)
      self.nbeam = len(beam_angles)
      self.mount = wp.vec3(*[float(v) for v in lidar_mount])
      z = lambda *shape, dtype=float: wp.zeros(shape, dtype=dtype)
      # window state
      self.count = z(n, dtype=int)
      self.win_pose = z(n, L, dtype=wp.vec3d)
      self.prior_mean = z(n, dtype=wp.vec3d)
      self.prior_info = z(n, dtype=wp.mat33d)
      self.prior_grad = z(n, dtype=wp.vec3d)
      self.meas = z(n, L, dtype=wp.vec3d)
      self.meas_info = z(n, L, dtype=wp.mat33d)
      self.meas_ok = z(n, L, dtype=int)
      self.odo = z(n, L, dtype=wp.vec3d)
      self.odo_info = z(n, L, dtype=wp.mat33d)
      # the window, in the argument order of advance_kernel and linearize_kernel
      self._window_state = [
        self.count,
        self.win_pose,
        self.prior_mean,
        self.prior_info,
        self.prior_grad,
        self.meas,
        self.meas_info,
        self.meas_ok,
        self.odo,
        self.odo_info,
      ]
      # scratch
      self.hd = z(n, L, dtype=wp.mat33d)
      self.ho = z(n, L, dtype=wp.mat33d)
      self.g = z(n, L, dtype=wp.vec3d)
      self.s = z(n, L, dtype=wp.mat33d)
      self.y = z(n, L, dtype=wp.vec3d)
      self.cost = z(n, dtype=wp.float64)
      self.cov64 = z(n, dtype=wp.mat33d)
      self.newest = z(n, dtype=wp.vec3d)
      self.scores = z(n, self.ncand)
      self.fine_scores = z(n, 27)
      self.best = z(n, dtype=wp.vec3d)
      self.stats = z(n, dtype=wp.vec3)
      self.spread = z(n, dtype=wp.mat33d)
      self.used = z(n, dtype=int)
      self.ginfo = z(n, dtype=wp.mat33d)
      self.gcount = z(n, dtype=int)
      self.gmapvar = z(n, dtype=wp.float64)
      track = cfg.match_covariance == "gradient" and cfg.map_var_scale > 0
      self.mapvar = z(n, h, w) if track else z(1, 1, 1)
      self._weak = z(n, dtype=int)
      self.map_ready = z(n, dtype=int)
      self._quality = z(n)
      self._weight = z(n)
      self._degenerate = z(n, dtype=int)
      self._logodds = z(n, h, w)
      # I/O
      self._ranges = z(n, self.nbeam)
      self._odom = z(n, 3)
      self._pose = z(n, 3)
      self._cov = z(n, 3, 3)
      self._reset_mask = z(n, dtype=int)
      self._reset_pose = z(n, 3)
    t = wp.to_torch
    self.pose, self.cov, self.quality, self.degenerate, self.logodds = (
      t(self._pose),
      t(self._cov),
      t(self._quality),
      t(self._degenerate),
      t(self._logodds),
    )
    self._ranges_t, self._odom_t = t(self._ranges), t(self._odom)
    self.weak = t(self._weak)
    """(N,) int32: 1 where the last match left a featureless direction to odometry ('gradient')."""
    self._reset_mask_t, self._reset_pose_t = t(self._reset_mask), t(self._reset_pose)
    self._step_graph = self._reset_graph = None
    self.cpu_graphs = cfg.capture_graph  # on the CPU: step and reset captured at first use (GraphRunner._graph)
    self.reset(torch.arange(n, device=self.torch_device), torch.zeros(n, 3, device=self.torch_device))
    if self.wp_device.is_cuda and cfg.capture_graph:
      self._capture_graphs()

  # --- graphs -------------------------------------------------------------------------------

  def _capture_graphs(self) -> None:
    """Captures reset and step as graphs (after one eager step, so every module is loaded),
    then resets every env."""
    self._run(None, self._step_impl)
    wp.synchronize_device(self.device)
    self._reset_graph = self._capture(self._reset_impl)
    self._step_graph = self._capture(self._step_impl)
    wp.synchronize_device(self.device)
    self.reset(torch.arange(self.num_envs, device=self.torch_device), torch.zeros(self.num_envs, 3, device=self.torch_device))

  # --- stages (each a few launches) ---------------------------------------------------------

  def _per_env(self, kernel, inputs, outputs) -> None:
    """Launches a one-thread-per-env kernel with ``per_env_block_dim`` threads per block."""
    wp.launch(kernel, dim=self.num_envs, inputs=inputs, outputs=outputs, block_dim=self.cfg.per_env_block_dim)

  def _advance(self) -> None:
    cfg = self.cfg
    self._per_env(W.advance_kernel, [self.mode, cfg.window, self.anchor_info, wp.vec4d(*cfg.odom_sd), self._odom], self._window_state)

  def _match(self) -> None:
    cfg, n = self.cfg, self.num_envs
    origin = wp.vec2(*self.grid_origin)
    inv_res = 1.0 / cfg.resolution
    common = [self.angles, self.mount, cfg.beam_stride, self.min_range, self.max_range, origin, inv_res]
    coarse = [self.angles, self.mount, cfg.coarse_beam_stride, self.min_range, self.max_range, origin, inv_res, int(cfg.coarse_lookup == "nearest")]
    self._per_env(W.newest_pose_kernel, [self.count, self.win_pose], [self.newest])
    self._per_env(M.count_beams_kernel, [cfg.beam_stride, self.min_range, self.max_range, self._ranges], [self.used])
    step = wp.vec3(*self.coarse_step)
    wp.launch(
      M.coarse_scores_kernel, dim=(n, self.ncand), inputs=[*coarse, self.dims, step, self._logodds, self._ranges, self.newest], outputs=[self.scores]
    )
    self._per_env(M.coarse_select_kernel, [self.dims, step, cfg.temperature, self.scores, self.newest], [self.best, self.stats, self.spread])
    fine = list(self.coarse_step)
    for _ in range(cfg.refine_levels):
      fine = [f / 3.0 for f in fine]
      fstep = wp.vec3(*fine)
      wp.launch(M.refine_kernel, dim=(n, 27), inputs=[*common, fstep, self._logodds, self._ranges, self.best], outputs=[self.fine_scores])
      self._per_env(M.refine_select_kernel, [fstep, self.fine_scores], [self.best, self.stats])
    if cfg.match_covariance == "gradient":
      self._per_env(
        M.gradient_information_kernel,
        [*common, cfg.gradient_min, self._logodds, self.mapvar, self._ranges, self.best],
        [self.ginfo, self.gcount, self.gmapvar],
      )
      self._per_env(
        _finalize_gradient_kernel,
        [
          wp.float64(cfg.match_sd),
          wp.float64(cfg.match_inflation),
          wp.float64(cfg.degenerate_ratio),
          wp.float64(cfg.unobserved_var),
          cfg.margin_ref,
          cfg.min_quality,
          cfg.min_beams,
          cfg.map_weight_min,
          self.used,
          self.newest,
          self.best,
          self.stats,
          self.ginfo,
          self.gcount,
          self.gmapvar,
          wp.float64(cfg.map_var_scale),
          self.count,
        ],
        [self.map_ready, self._degenerate, self.meas, self.meas_info, self.meas_ok, self._quality, self._weight, self._weak],
      )
      return
    self._per_env(
      _finalize_match_kernel,
      [
        wp.vec2(*cfg.sd_xy),
        wp.vec2(*cfg.sd_th),
        wp.vec2d(*self.var_uniform),
        wp.float64(cfg.flat_ratio),
        wp.float64(cfg.unobserved_var),
        cfg.margin_ref,
        cfg.min_quality,
        cfg.min_beams,
        cfg.map_weight_min,
        self.used,
        self.best,
        self.stats,
        self.spread,
        self.count,
      ],
      [self.map_ready, self._degenerate, self.meas, self.meas_info, self.meas_ok, self._quality, self._weight],
    )

  def _linearize(self) -> None:
    self._per_env(W.linearize_kernel, [self.mode, *self._window_state], [self.hd, self.ho, self.g, self.cost])

  def _solve(self, damping: float, apply: bool) -> None:
    self._per_env(
      W.solve_kernel, [wp.float64(damping), int(apply), self.count, self.hd, self.ho, self.g], [self.s, self.y, self.win_pose, self.cov64]
    )

  def optimize(self, iterations: int | None = None) -> None:
    """``iterations`` damped Gauss-Newton steps, then the undamped newest-pose covariance."""
    for _ in range(self.cfg.gn_iterations if iterations is None else iterations):
      self._linearize()
      self._solve(self.cfg.damping, True)
    self._linearize()
    self._solve(0.0, False)

  def _outputs(self) -> None:
    self._per_env(_newest_kernel, [self.count, self.win_pose, self.cov64], [self.newest, self._pose, self._cov])

  def _integrate(self) -> None:
    cfg = self.cfg
    wp.launch(
      G.integrate_kernel,
      dim=(self.num_envs, self.nbeam),
      inputs=[
        self.angles,
        self.mount,
        self.min_range,
        self.max_range,
        wp.vec2(*self.grid_origin),
        cfg.resolution,
        cfg.hit,
        cfg.miss,
        cfg.clamp,
        cfg.free_margin,
        self._ranges,
        self.newest,
        self._weight,
      ],
      outputs=[self._logodds],
    )
    if self.mapvar.shape[1] > 1:
      wp.launch(
        G.map_variance_kernel,
        dim=(self.num_envs, self.nbeam),
        inputs=[
          self.angles,
          self.mount,
          self.min_range,
          self.max_range,
          wp.vec2(*self.grid_origin),
          cfg.resolution,
          cfg.hit,
          self._ranges,
          self.newest,
          self.cov64,
          self._weight,
          self._logodds,
        ],
        outputs=[self.mapvar],
      )

  def _step_impl(self) -> None:
    self._advance()
    self._match()
    self.optimize()
    self._outputs()
    self._integrate()

  def _reset_impl(self) -> None:
    h = self.cfg.grid_size[0]
    wp.launch(
      W.reset_window_kernel,
      dim=self.num_envs,
      inputs=[self.anchor_info, self._reset_mask, self._reset_pose],
      outputs=[self.count, self.win_pose, self.prior_mean, self.prior_info, self.prior_grad, self.meas_ok, self.cov64],
    )
    wp.launch(W.reset_aux_kernel, dim=self.num_envs, inputs=[self._reset_mask], outputs=[self.map_ready, self._degenerate, self._quality])
    wp.launch(G.clear_map_kernel, dim=(self.num_envs, h), inputs=[self._reset_mask], outputs=[self._logodds])
    if self.mapvar.shape[1] > 1:
      wp.launch(G.clear_map_kernel, dim=(self.num_envs, h), inputs=[self._reset_mask], outputs=[self.mapvar])
    self._outputs()

  @classmethod
  def from_sim(cls, cfg: SlamConfig, sim: BatchSim) -> WarpSlam:
    """A WarpSlam for every env of ``sim``, with its lidar geometry, on its device."""
    g = sim.lidar_geometry
    return cls(cfg, sim.num_envs, g.beam_angles, g.mount, g.min_range, g.max_range, device=sim.device)

  # --- public API ---------------------------------------------------------------------------

  def timing_stages(self, scans: torch.Tensor, odometry: torch.Tensor) -> dict[str, Callable[[], None]]:
    """The launch sequences of one ``step`` on these inputs, by name, for ``aslam bench`` to time (each as
    its own graph): advance, match, gauss-newton, covariance, map update and the whole 'slam step'."""
    self._ranges_t.copy_(torch.as_tensor(scans, device=self.torch_device))
    self._odom_t.copy_(torch.as_tensor(odometry, device=self.torch_device))
    gn = self.cfg.gn_iterations

    def gauss_newton() -> None:
      for _ in range(gn):
        self._linearize()
        self._solve(self.cfg.damping, True)

    def covariance() -> None:
      self._linearize()
      self._solve(0.0, False)

    return {
      "advance": self._advance,
      "match": self._match,
      "gauss-newton": gauss_newton,
      "covariance": covariance,
      "map update": self._integrate,
      "slam step": self._step_impl,
    }

  @property
  def resolution(self) -> float:
    """Grid cell size (m)."""
    return float(self.cfg.resolution)

  def reset(self, env_ids: torch.Tensor, poses: torch.Tensor) -> None:
    """Starts envs ``env_ids`` at known ``poses`` (k, 3): empty map, one-pose window."""
    self._reset_ids(env_ids, poses)

  def step(self, scans: torch.Tensor, odometry: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One control step for every env; returns torch views (pose (N, 3), cov (N, 3, 3))."""
    self._ranges_t.copy_(torch.as_tensor(scans, device=self.torch_device))
    self._odom_t.copy_(torch.as_tensor(odometry, device=self.torch_device))
    self._run(self._graph("_step_graph", self._step_impl), self._step_impl)
    return self.pose, self.cov

  # --- factor export / import (gtsam validation, tests) ---------------------------------------

  def export_window(self, env: int) -> dict:
    """The current window of one env: everything another backend needs to rebuild the problem.

    Keys: ``mode``; ``poses`` (n, 3) current estimates (oldest first); ``prior``:
    {"mean", "info", "grad"} (anchor: PriorFactorPose2(mean, info^-1), grad = 0; marginalize:
    linear container at ``mean``: 1/2 d' info d + grad' d, d = Log(mean^-1 x0));
    ``odometry``: list of (i-1, i, measurement (3,), covariance (3, 3)); ``scans``: list of
    (i, measurement (3,), covariance (3, 3)). All float64 numpy, gtsam Pose2 conventions.
    """
    wp.synchronize_device(self.device)
    n = int(self.count.numpy()[env])
    poses = self.win_pose.numpy()[env, :n].astype(np.float64)
    odo, odo_info = self.odo.numpy()[env], self.odo_info.numpy()[env]
    meas, meas_info, ok = self.meas.numpy()[env], self.meas_info.numpy()[env], self.meas_ok.numpy()[env]
    return {
      "mode": self.cfg.mode,
      "poses": poses,
      "prior": {
        "mean": self.prior_mean.numpy()[env].copy(),
        "info": self.prior_info.numpy()[env].copy(),
        "grad": self.prior_grad.numpy()[env].copy(),
      },
      "odometry": [(i - 1, i, odo[i].copy(), np.linalg.inv(odo_info[i])) for i in range(1, n)],
      "scans": [(i, meas[i].copy(), np.linalg.inv(meas_info[i])) for i in range(n) if ok[i]],
    }

  def import_window(self, env: int, window: dict) -> None:
    """Loads a window (the ``export_window`` format) into env ``env`` (tests, validation)."""
    L = self.cfg.window
    poses = np.asarray(window["poses"], dtype=np.float64)
    n = len(poses)
    if not 1 <= n <= L:
      raise ValueError(f"window must hold 1..{L} poses, got {n}")

    def put(arr, value, idx=None):
      a = arr.numpy()
      if idx is None:
        a[env] = value
      else:
        a[env, idx] = value
      arr.assign(a)

    put(self.count, n)
    wp_pose = self.win_pose.numpy()
    wp_pose[env, :n] = poses
    self.win_pose.assign(wp_pose)
    put(self.prior_mean, window["prior"]["mean"])
    put(self.prior_info, window["prior"]["info"])
    put(self.prior_grad, window["prior"].get("grad", np.zeros(3)))
    ok = np.zeros(L, dtype=np.int32)
    meas, meas_info = self.meas.numpy(), self.meas_info.numpy()
    for i, z, cov in window["scans"]:
      ok[i] = 1
      meas[env, i] = z
      meas_info[env, i] = np.linalg.inv(cov)
    self.meas.assign(meas)
    self.meas_info.assign(meas_info)
    okall = self.meas_ok.numpy()
    okall[env] = ok
    self.meas_ok.assign(okall)
    odo, odo_info = self.odo.numpy(), self.odo_info.numpy()
    for _, i, u, cov in window["odometry"]:
      odo[env, i] = u
      odo_info[env, i] = np.linalg.inv(cov)
    self.odo.assign(odo)
    self.odo_info.assign(odo_info)

  def window_poses(self, env: int) -> np.ndarray:
    wp.synchronize_device(self.device)
    return self.win_pose.numpy()[env, : int(self.count.numpy()[env])].copy()

  def newest_covariance(self, env: int) -> np.ndarray:
    """float64 newest-pose covariance of env (the last ``optimize``)."""
    wp.synchronize_device(self.device)
    return self.cov64.numpy()[env].copy()

  @property
  def grid_extent(self) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the grid, for plotting."""
    h, w = self.cfg.grid_size
    x0, y0 = self.grid_origin
    return (x0, x0 + w * self.cfg.resolution, y0, y0 + h * self.cfg.resolution)
