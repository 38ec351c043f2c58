"""Conversions between ROS 2 messages and what the simulator, the SLAM and the policy use.

Scans (``ScanResampler``): any LaserScan (beam count, field of view, direction) becomes the
policy's beams (``LidarConfig``: 128 beams over the front 180 degrees, beam i at
``-fov/2 + i fov/(n-1)`` from the heading): each policy beam takes the smallest reading of the
scan's beams within its own sector (half a policy beam spacing either side; a denser scan
such as the LDS-01's 1 degree then loses no obstacle between two policy beams), or the scan's
beam nearest in angle when none lies in the sector (a sparser scan). Readings follow the training lidar's convention (``aslam.lidar``): no return
reads ``max_range``, a hit closer than ``min_range`` reads ``min_range``, the rest is clamped
to [min_range, max_range] and quantized to the lidar's resolution. Of the scan's values
(REP 117), +inf, NaN, values above the scan's ``range_max`` and values below its ``range_min``
(the TurtleBot3 LDS driver reports 0 for no echo) are no return; -inf (REP 117: too close) is
``min_range``.

A scan is malformed (``MalformedMessage``, the node drops and counts it) when it has more than
``max_beams`` ranges, its stamp is no valid time (``stamp_seconds``), its geometry is
not finite or inconsistent (zero increment, ``ranges`` length not matching angle_min..angle_max,
``intensities`` neither empty nor as long as ``ranges``), a finite range is negative, or it
does not cover the policy's field of view (unless ``allow_partial_fov``: uncovered policy beams
then read no return).

Covariance (``pose_covariance_ros``): the SLAM's 3x3 covariance is over gtsam Pose2 tangent
coordinates with right perturbation, in the body frame (x_true = x_est * Exp(xi), see
``aslam.uncertainty``); ROS's PoseWithCovariance holds the covariance of (x, y, z, roll, pitch,
yaw) in the header's (parent) frame. To first order the parent-frame position error is
R(theta) (xi_x, xi_y) and the yaw error xi_theta, so Sigma_parent = J Sigma_body J^T with
J = blockdiag(R(theta), 1); it fills rows/columns (0, 1, 5) of the 6x6 row-major matrix, and
z, roll and pitch (fixed for a planar robot) are 0, as slam_toolbox and AMCL publish them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aslam.lidar import LidarConfig
from aslam.ros2 import msgs as M
from aslam.se2 import between, compose, inverse, wrap  # noqa: F401 (between, wrap: part of this module's API)

__all__ = [
  "MalformedMessage",
  "ScanResampler",
  "stamp_seconds",
  "odometry_pose",
  "pose_covariance_ros",
  "pose_covariance_body",
  "occupancy_grid",
  "grid_values",
  "map_to_odom",
  "between",
  "compose",
  "wrap",
  "make_scan",
]


class MalformedMessage(ValueError):
  """A message the node cannot use; ``reason`` names the check that failed (for the counters)."""

  def __init__(self, reason: str, detail: str):
    super().__init__(f"{reason}: {detail}")
    self.reason = reason


def stamp_seconds(t: M.Time) -> float:
  """Seconds of a message stamp; MalformedMessage ('stamp') unless it is a valid ROS time: sec >= 0,
  0 <= nanosec < 1e9 (a negative stamp, e.g. sec = -5, is no time the node can order or publish)."""
  sec, ns = t.sec, t.nanosec
  if not (isinstance(sec, int) and isinstance(ns, int)) or sec < 0 or not 0 <= ns < 1_000_000_000:
    raise MalformedMessage("stamp", f"header stamp sec={sec}, nanosec={ns} is no valid time")
  return sec + ns * 1e-9


def map_to_odom(map_base: np.ndarray, odom_base: np.ndarray) -> np.ndarray:
  """The map->odom transform that places the base at ``map_base`` given its odometry pose
  ``odom_base``: T_map_odom = T_map_base * T_odom_base^-1."""
  return compose(map_base, inverse(odom_base))


@dataclass(frozen=True)
class ScanResampler:
  """LaserScan -> the policy's beams (see the module docstring).

  Args:
    lidar: the training lidar (beam count, field of view, min/max range, resolution).
    angle_offset: added to the scan's beam angles (rad): the yaw of the scan frame in the base
      frame, for a lidar mounted rotated.
    allow_partial_fov: accept scans that do not cover the policy's field of view (the uncovered
      beams read no return) instead of dropping them.
    max_beams: the most ranges a scan may have.
  """

  lidar: LidarConfig = LidarConfig()
  angle_offset: float = 0.0
  allow_partial_fov: bool = False
  max_beams: int = 8192
  """Scans with more ranges (or intensities) are malformed ('size'), before any array is made of them."""

  @property
  def angles(self) -> np.ndarray:
    """(n,) policy beam angles from the heading (rad), as ``aslam.lidar.Lidar``."""
    n, fov = self.lidar.n_beams, self.lidar.fov
    return (-fov / 2 + np.arange(n) * fov / (n - 1)).astype(np.float32)

  def __call__(self, scan: M.LaserScan) -> np.ndarray:
    """The policy's (n_beams,) float32 ranges of ``scan``; raises MalformedMessage."""
    lid = self.lidar
    if len(scan.ranges) > self.max_beams or len(scan.intensities) > self.max_beams:
      raise MalformedMessage("size", f"{len(scan.ranges)} ranges, {len(scan.intensities)} intensities: more than max_scan_beams={self.max_beams}")
    a0, a1, inc = float(scan.angle_min), float(scan.angle_max), float(scan.angle_increment)
    rmin, rmax = float(scan.range_min), float(scan.range_max)
    if not all(math.isfinite(v) for v in (a0, a1, inc, rmin, rmax)):
      raise MalformedMessage("geometry", f"non-finite angle or range limits ({a0}, {a1}, {inc}, {rmin}, {rmax})")
    if inc == 0.0 or rmax <= 0.0 or rmin < 0.0 or rmin > rmax:
      raise MalformedMessage("geometry", f"angle_increment {inc}, range_min {rmin}, range_max {rmax}")
    r = np.asarray(scan.ranges, dtype=np.float32)
    n = len(r)
    expected = (a1 - a0) / inc + 1.0
    if n < 2 or abs(n - expected) > 1.5:
      raise MalformedMessage("length", f"{n} ranges, but angle_min..angle_max / angle_increment gives {expected:.1f}")
    if len(scan.intensities) not in (0, n):
      raise MalformedMessage("length", f"{len(scan.intensities)} intensities for {n} ranges")
    finite = np.isfinite(r)
    if (r[finite] < 0.0).any():
      raise MalformedMessage("negative", f"{int((r[finite] < 0).sum())} negative ranges")
    # per REP 117 / the LDS driver: no return -> the training's max_range, too close -> min_range
    out = np.where(finite & (r >= rmin) & (r <= rmax), r, np.float32(lid.max_range))
    out = np.where(np.isneginf(r), np.float32(lid.min_range), out)
    # nearest scan beam for each policy beam (angles wrapped, so 0..2pi scans work)
    src = a0 + inc * np.arange(n) + self.angle_offset
    d = (self.angles[:, None] - src[None, :] + np.pi) % (2 * np.pi) - np.pi
    j = np.abs(d).argmin(1)
    res = out[j]
    # a denser scan: the smallest reading within each policy beam's own sector, so no obstacle
    # seen by the scan falls between two policy beams
    half = 0.5 * lid.fov / (lid.n_beams - 1)
    in_bin = np.abs(d) <= half + 1e-6
    pooled = np.where(in_bin, out[None, :], np.inf).min(1)
    res = np.where(in_bin.any(1), pooled, res)
    uncovered = np.abs(d[np.arange(len(j)), j]) > 0.5 * abs(inc) + 1e-6
    if uncovered.any():
      if not self.allow_partial_fov:
        raise MalformedMessage("fov", f"the scan covers {abs(a1 - a0):.2f} rad, {int(uncovered.sum())} of the policy's beams lie outside it")
      res = np.where(uncovered, np.float32(lid.max_range), res)
    if lid.resolution > 0:
      res = np.round(res / lid.resolution) * lid.resolution
    return np.clip(res, lid.min_range, lid.max_range).astype(np.float32)


def make_scan(ranges: np.ndarray, lidar: LidarConfig, t: float, frame: str = "base_scan") -> M.LaserScan:
  """The LaserScan of a simulated scan (training convention in, REP 117 out: no return -> +inf)."""
  r = np.asarray(ranges, dtype=np.float32).copy()
  r[r >= lidar.max_range] = np.inf
  n = len(r)
  return M.LaserScan(
    header=M.Header(stamp=M.stamp(t), frame_id=frame),
    angle_min=-lidar.fov / 2,
    angle_max=lidar.fov / 2,
    angle_increment=lidar.fov / (n - 1),
    time_increment=0.0,
    scan_time=0.0,
    range_min=lidar.min_range,
    range_max=lidar.max_range,
    ranges=r.tolist(),
    intensities=[],
  )


def odometry_pose(msg: M.Odometry) -> np.ndarray:
  """(x, y, yaw) of an Odometry's pose; raises MalformedMessage on non-finite values or a
  quaternion far from unit norm."""
  p, q = msg.pose.pose.position, msg.pose.pose.orientation
  vals = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
  if not all(math.isfinite(v) for v in vals):
    raise MalformedMessage("nonfinite", f"odometry pose {vals}")
  norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
  if abs(norm - 1.0) > 1e-2:
    raise MalformedMessage("quaternion", f"orientation norm {norm:.4f}")
  return np.array([p.x, p.y, M.quaternion_yaw(q)])


def transform_pose(tr: M.TransformStamped) -> np.ndarray:
  """(x, y, yaw) of a TransformStamped; raises MalformedMessage as ``odometry_pose``."""
  v, q = tr.transform.translation, tr.transform.rotation
  vals = (v.x, v.y, v.z, q.x, q.y, q.z, q.w)
  if not all(math.isfinite(x) for x in vals):
    raise MalformedMessage("nonfinite", f"transform {vals}")
  norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
  if abs(norm - 1.0) > 1e-2:
    raise MalformedMessage("quaternion", f"rotation norm {norm:.4f}")
  return np.array([v.x, v.y, M.quaternion_yaw(q)])


_ROS_IDX = (0, 1, 5)  # x, y, yaw in ROS's (x, y, z, roll, pitch, yaw)


def pose_covariance_ros(cov_body: np.ndarray, theta: float) -> list[float]:
  """The 36 row-major values of a ROS pose covariance (parent frame) from the SLAM's 3x3 body-frame
  right-perturbation covariance at heading ``theta`` (see the module docstring)."""
  c, s = math.cos(theta), math.sin(theta)
  J = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
  cw = J @ np.asarray(cov_body, dtype=np.float64) @ J.T
  cw = 0.5 * (cw + cw.T)
  out = np.zeros((6, 6))
  out[np.ix_(_ROS_IDX, _ROS_IDX)] = cw
  return out.ravel().tolist()


def pose_covariance_body(cov_ros: list[float] | np.ndarray, theta: float) -> np.ndarray:
  """The inverse of ``pose_covariance_ros``: the 3x3 body-frame covariance at heading ``theta``."""
  cw = np.asarray(cov_ros, dtype=np.float64).reshape(6, 6)[np.ix_(_ROS_IDX, _ROS_IDX)]
  c, s = math.cos(theta), math.sin(theta)
  J = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
  return J.T @ cw @ J


def occupancy_grid(
  logodds: np.ndarray, origin: tuple[float, float], resolution: float, t: float, frame: str = "map", unknown_eps: float = 1e-3
) -> M.OccupancyGrid:
  """An OccupancyGrid of a (H, W) log-odds grid (row i along y, column j along x, cell (0, 0) at
  ``origin``, as ``aslam.slam.grid``): occupancy % round(100 / (1 + exp(-l))), -1 where |l| <
  ``unknown_eps`` (never observed)."""
  lo = np.asarray(logodds, dtype=np.float64)
  if lo.ndim != 2:
    raise ValueError(f"occupancy_grid takes an (H, W) grid, got shape {lo.shape}")
  p = np.rint(100.0 / (1.0 + np.exp(-np.clip(lo, -50.0, 50.0)))).astype(np.int8)
  p[np.abs(lo) < unknown_eps] = -1
  h, w = lo.shape
  ts = M.stamp(t)
  return M.OccupancyGrid(
    header=M.Header(stamp=ts, frame_id=frame),
    info=M.MapMetaData(
      map_load_time=ts,
      resolution=float(resolution),
      width=w,
      height=h,
      origin=M.Pose(position=M.Point(x=float(origin[0]), y=float(origin[1]), z=0.0)),
    ),
    data=p.ravel().view(np.uint8).tolist(),
  )


def grid_values(grid: M.OccupancyGrid) -> np.ndarray:
  """The (height, width) int8 occupancy of an OccupancyGrid (-1 unknown, 0..100 %)."""
  d = np.asarray(grid.data, dtype=np.uint8).view(np.int8)
  return d.reshape(int(grid.info.height), int(grid.info.width))


def transform(parent: str, child: str, pose: np.ndarray, t: float) -> M.TransformStamped:
  """A planar TransformStamped of ``child`` in ``parent`` at ``pose`` (x, y, yaw)."""
  return M.TransformStamped(
    header=M.Header(stamp=M.stamp(t), frame_id=parent),
    child_frame_id=child,
    transform=M.Transform(translation=M.Vector3(x=float(pose[0]), y=float(pose[1]), z=0.0), rotation=M.yaw_quaternion(float(pose[2]))),
  )
