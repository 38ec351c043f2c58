"""``aslam ros2 explore``: the trained explorer as a ROS 2 node for one robot.

Inputs: ``/scan`` (sensor_msgs/LaserScan, any beam count and field of view: resampled to the
policy's beams by ``aslam.ros2.convert.ScanResampler``) and the robot's odometry, from
``/odom`` (nav_msgs/Odometry) or from TF odom -> base_footprint on ``/tf``.

Every tick (``rate``, 10 Hz = the training's control period) with a new scan:

1. the Warp SLAM (``aslam.slam.WarpSlam``, one env, CPU) integrates the scan with the odometry
   increment since the previous scan, the odometry taken at the scan's stamp (interpolated
   between the buffered odometry messages around it; the newest one when the stamps do not
   overlap). The first scan starts the run: the SLAM is reset at the odometry pose, so the map
   frame coincides with the odom frame at the start;
2. U from the newest pose covariance (``aslam.uncertainty.UncertaintySignal``, the training's
   normalization; the first observation shows ``u_at_reset``, as after an env reset);
3. the observation [ranges, yaw, U] (``aslam.env.env.policy_observation``; yaw = odometry yaw +
   ``yaw_offset``, the TurtleBot3's odometry yaw comes from its IMU) -> the policy -> (v, w),
   limited to ``max_linear`` / ``max_angular``; v = 0 while a reading within
   ``stop_half_angle`` of the heading is closer than ``stop_distance`` (it may still turn).
   A map-variant policy also takes the egocentric crops of this node's own SLAM map, built as the
   training env builds them (``ActiveSlamEnv._observe``): the SLAM pose estimate marks its cell in
   the node's ``VisitedGrid`` (cleared whenever the SLAM is reset), then
   ``aslam.env.map_obs.map_crops(logodds, grid_origin, resolution, pose, policy.map_obs, visited)``;
4. publishes /cmd_vel, /pose (PoseWithCovarianceStamped in the map frame, covariance converted
   by ``convert.pose_covariance_ros``), map -> odom on /tf and, every ``map_every`` scans, /map
   (OccupancyGrid, transient local). Ticks without a new scan repeat the last command.

Watchdog: when the newest scan or odometry is older than its timeout (arrival time), a zero
Twist goes out at once (a watchdog thread checks every 20 ms) and on every tick until fresh
input arrives; SIGINT / SIGTERM and any error also end with zero Twists. Malformed messages
(``convert.MalformedMessage``, or bytes that do not decode) are dropped and counted by reason
(``stats()``, printed every 10 s and written to ``stats_out``).
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro

from aslam.ros2 import msgs as M
from aslam.ros2.convert import (
  MalformedMessage,
  ScanResampler,
  between,
  compose,
  grid_values,
  map_to_odom,
  occupancy_grid,
  odometry_pose,
  pose_covariance_ros,
  stamp_seconds,
  transform,
  transform_pose,
  wrap,
)
from aslam.ros2.policy import ExplorerPolicy, check_speed_limits, load_explorer
from aslam.ros2.transport import LATCHED_QOS, RELIABLE_QOS, SENSOR_QOS, TF_QOS, Transport, dds_topic, make_transport

__all__ = ["ExploreConfig", "ExploreNode", "explore", "robot_lidar_mount"]

MAX_GRID_CELLS = 8192
"""Largest SLAM grid side (cells): 8192 x 8192 cells of 0.1 m is a 0.8 km square, 256 MB of log-odds."""


@dataclass(frozen=True)
class ExploreConfig:
  """Topics, frames, rates and limits of the explorer node."""

  scan_topic: str = "/scan"
  """LaserScan input."""
  odom_topic: str = "/odom"
  """Odometry input (with ``odom_source`` 'topic')."""
  tf_topic: str = "/tf"
  """TF input (``odom_source`` 'tf') and output (map -> odom)."""
  cmd_vel_topic: str = "/cmd_vel"
  """Twist output."""
  pose_topic: str = "/pose"
  """PoseWithCovarianceStamped output (the SLAM estimate in ``map_frame``)."""
  map_topic: str = "/map"
  """OccupancyGrid output (transient local)."""
  map_frame: str = "map"
  odom_frame: str = "odom"
  base_frame: str = "base_footprint"
  odom_source: Literal["topic", "tf"] = "topic"
  """Where the odometry pose comes from: ``odom_topic`` or the TF odom_frame -> base_frame on ``tf_topic``."""
  rate: float = 10.0
  """Control ticks per second (the training's control period is 0.1 s)."""
  max_linear: float = 0.4
  """The node's own limit on |v| (m/s), the training action range by default: every Twist sent is clamped to
  it. A policy whose action range (policy.json, checkpoint) is not finite, or exceeds both this and the
  training range, is refused. A TurtleBot3 Burger drives at most 0.22 m/s (docs/ros2.md#speed-limits)."""
  max_angular: float = 1.0
  """The node's own limit on |w| (rad/s), the training action range by default (a Burger turns at most 2.84 rad/s)."""
  stop_distance: float = 0.2
  """Safety stop: v = 0 while a reading within ``stop_half_angle`` of the heading is closer (m, from the lidar); 0 disables."""
  stop_half_angle: float = 1.05
  """Half-width of the safety stop's sector (rad)."""
  scan_timeout: float = 0.4
  """Scans older than this (s, by arrival) are stale: zero Twist."""
  odom_timeout: float = 0.4
  """Odometry older than this (s, by arrival) is stale: zero Twist."""
  map_every: int = 10
  """Scans between /map publications."""
  yaw_offset: float = 0.0
  """Added to the odometry yaw for the policy's yaw observation (rad)."""
  scan_angle_offset: float = 0.0
  """Yaw of the scan frame in the base frame (rad), for a lidar mounted rotated."""
  allow_partial_fov: bool = False
  """Accept scans narrower than the policy's field of view (uncovered beams read no return); else they are dropped."""
  max_scan_beams: int = 8192
  """Scans with more beams are dropped and counted (``scan_size``): a 2D lidar has a few thousand at most
  (LDS-01: 360), and an oversized scan would stall the control loop."""
  grid_size: tuple[int, int] | None = None
  """SLAM grid cells (rows along y, columns along x), centred on the start pose; None: the policy's
  (200 x 200 cells of 0.1 m, a 20 m square). The SLAM maps nothing outside it."""
  lidar_mount: tuple[float, float, float] | None = None
  """Lidar position in the base frame (m); None: the training robot's (TurtleBot3 Burger, x -0.032, z 0.182)."""
  transport: Literal["cyclone", "rclpy", "auto", "memory"] = "cyclone"
  """'cyclone': DDS through cyclonedds on ``dds_interface``; 'rclpy' needs a sourced ROS 2 (its RMW's configuration)."""
  dds_interface: str = "lo"
  """The network interface DDS runs on, a name (lo, eth0, wlan0) or its IPv4 address; every DDS socket is
  confined to it. Default: loopback, nothing leaves this machine; the robot's network when deploying;
  'any': every interface (Cyclone's defaults or CYCLONEDDS_URI). docs/ros2.md#what-dds-exposes."""
  domain_id: int | None = None
  """DDS domain; None: $ROS_DOMAIN_ID or 0."""
  stop_twists: int = 3
  """Zero Twists the node sends when it ends (more than one, so that a lossy link delivers at least one)."""
  stop_twist_interval: float = 0.05
  """Seconds between those zero Twists."""

  def __post_init__(self) -> None:
    if not (math.isfinite(self.rate) and 0.1 <= self.rate <= 1000.0):
      raise ValueError(f"rate must be in [0.1, 1000] Hz, got {self.rate}")
    for name in ("scan_timeout", "odom_timeout"):
      v = getattr(self, name)
      if not (math.isfinite(v) and 0.001 <= v <= 3600.0):
        raise ValueError(f"{name} must be in [0.001, 3600] s, got {v}")
    for name, hi in (("max_linear", 10.0), ("max_angular", 50.0)):
      v = getattr(self, name)
      if not (math.isfinite(v) and 0 < v <= hi):
        raise ValueError(f"{name} must be a speed in (0, {hi:g}], got {v}")
    for name in ("stop_distance", "stop_half_angle", "yaw_offset", "scan_angle_offset"):
      if not math.isfinite(getattr(self, name)):
        raise ValueError(f"{name} must be finite, got {getattr(self, name)}")
    if self.stop_distance < 0 or self.stop_half_angle < 0:
      raise ValueError("stop_distance and stop_half_angle must be >= 0")
    if not 2 <= self.max_scan_beams <= 1_000_000:
      raise ValueError(f"max_scan_beams must be in [2, 1000000], got {self.max_scan_beams}")
    if self.lidar_mount is not None and not all(math.isfinite(v) and abs(v) <= 10 for v in self.lidar_mount):
      raise ValueError(f"lidar_mount must be finite, within 10 m of the base, got {self.lidar_mount}")
    if self.grid_size is not None and (len(self.grid_size) != 2 or min(self.grid_size) < 8 or max(self.grid_size) > MAX_GRID_CELLS):
      raise ValueError(f"grid_size must be (rows, cols) of 8 to {MAX_GRID_CELLS} cells each, got {self.grid_size}")
    if self.map_every < 1:
      raise ValueError(f"map_every must be >= 1, got {self.map_every}")
    if not 1 <= self.stop_twists <= 100:
      raise ValueError(f"stop_twists must be in [1, 100], got {self.stop_twists}")
    if not (math.isfinite(self.stop_twist_interval) and 0.0 <= self.stop_twist_interval <= 1.0):
      raise ValueError(f"stop_twist_interval must be in [0, 1] s, got {self.stop_twist_interval}")
    if self.odom_source not in ("topic", "tf"):
      raise ValueError(f"odom_source must be 'topic' or 'tf', got {self.odom_source!r}")
    for name in ("scan_topic", "odom_topic", "tf_topic", "cmd_vel_topic", "pose_topic", "map_topic"):
      dds_topic(getattr(self, name))


def robot_lidar_mount() -> tuple[float, float, float]:
  """The lidar site of the project's TurtleBot3 model, in the base frame."""
  import mujoco

  from aslam.scenes.registry import robot_path

  m = mujoco.MjModel.from_xml_path(str(robot_path()))
  site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "lidar")
  return tuple(float(v) for v in m.site_pos[site])


class _Input:
  """The newest message of one input: value, its stamp (s), arrival (monotonic s), sequence."""

  __slots__ = ("value", "stamp", "arrival", "seq")

  def __init__(self):
    self.value, self.stamp, self.arrival, self.seq = None, 0.0, -math.inf, 0


class ExploreNode:
  """The explorer (see the module docstring). ``start()`` subscribes and starts the watchdog,
  ``tick()`` runs one control step (``run()`` loops it at ``cfg.rate``), ``shutdown()`` stops the robot."""

  def __init__(self, cfg: ExploreConfig, policy: ExplorerPolicy, transport: Transport, log=print):
    self.cfg, self.policy, self.transport, self.log = cfg, policy, transport, log
    self.max_v, self.max_w = check_speed_limits(policy, cfg.max_linear, cfg.max_angular, log)
    self.resampler = ScanResampler(policy.lidar, cfg.scan_angle_offset, cfg.allow_partial_fov, max_beams=cfg.max_scan_beams)
    self.mount = cfg.lidar_mount if cfg.lidar_mount is not None else robot_lidar_mount()
    angles = self.resampler.angles
    self._front = np.abs(angles) <= cfg.stop_half_angle
    self._lock = threading.Lock()
    self._pub_lock = threading.Lock()
    self._scan, self._odom = _Input(), _Input()
    self._odom_hist: deque[tuple[float, np.ndarray]] = deque(maxlen=100)
    self._stop = threading.Event()
    self._watchdog: threading.Thread | None = None
    self.counts: dict[str, int] = {
      "scans": 0,
      "odom": 0,
      "ticks": 0,
      "slam_steps": 0,
      "cmd": 0,
      "cmd_zero": 0,
      "stale_stops": 0,
      "safety_stops": 0,
      "map": 0,
    }
    self.dropped: dict[str, int] = {}
    self.last_cmd = (0.0, 0.0)
    self._stale = True
    self._last_seq = 0
    self._slam = None
    self._signal = None
    self._prev_odom: np.ndarray | None = None
    self._u = policy.u_at_reset
    self.map_known = 0
    """Known cells of the last published map."""
    self.pose = None
    """Last SLAM pose (x, y, yaw) in the map frame."""
    self._visited = None
    """A map policy: the cells the SLAM's pose estimate passed through (``aslam.env.map_obs.VisitedGrid``, one env)."""
    self.crops: torch.Tensor | None = None
    self._planner = None
    """A map policy with the frontier hint: (FrontierAgent, _PlannerView) on this node's SLAM."""
    """A map policy: the (1, C, S, S) uint8 crops of the last control step (``map_crops``)."""
    self._warm_up()

  # --- set-up -----------------------------------------------------------------------------

  def _make_slam(self, center: np.ndarray | None):
    from aslam.slam import WarpSlam

    scfg = self.policy.slam
    if self.cfg.grid_size is not None:
      scfg = replace(scfg, grid_size=tuple(int(v) for v in self.cfg.grid_size))
    if center is not None:
      h, w = scfg.grid_size
      scfg = replace(scfg, grid_origin=(float(center[0]) - 0.5 * w * scfg.resolution, float(center[1]) - 0.5 * h * scfg.resolution))
    lid = self.policy.lidar
    return WarpSlam(
      scfg, num_envs=1, beam_angles=self.resampler.angles, lidar_mount=self.mount, min_range=lid.min_range, max_range=lid.max_range, device="cpu"
    )

  def _new_visited(self, slam):
    """A map policy: an empty visited grid on ``slam``'s grid (None for a paper policy)."""
    if self.policy.map_obs is None:
      return None
    from aslam.env.map_obs import VisitedGrid

    return VisitedGrid(1, tuple(slam.logodds.shape[1:]), tuple(slam.grid_origin), slam.resolution, torch.device("cpu"))

  def _new_planner(self, slam):
    """A map policy trained with ``map_obs.frontier_hint``: the frontier planner on this node's own SLAM
    (``aslam.env.frontier.FrontierAgent``, as the training env runs it), None otherwise."""
    if self.policy.map_obs is None or not self.policy.map_obs.frontier_hint:
      return None
    from aslam.env.frontier import FrontierAgent, FrontierConfig

    view = _PlannerView(slam, self.resampler.angles, self.mount, self.policy.lidar)
    planner = FrontierAgent(FrontierConfig())
    planner.reset(view)
    return planner, view

  def plan_hint(self, scan: np.ndarray, pose: np.ndarray) -> torch.Tensor:
    """(1, HINT_DIM) the planner's view after one planning step on the SLAM's map at ``pose`` with ``scan``."""
    planner, view = self._planner
    view.set(scan, pose)
    planner.act(view)
    return planner.hint.clone()

  def map_input(self, slam, visited, pose: np.ndarray) -> torch.Tensor:
    """The map policy's crops (1, C, S, S) uint8 of ``slam``'s map at ``pose`` (x, y, yaw): marks the pose's cell
    in ``visited``, then ``map_crops``, as ``ActiveSlamEnv._observe`` does in training."""
    from aslam.env.map_obs import map_crops

    est = torch.as_tensor(np.asarray(pose, dtype=np.float64), dtype=torch.float32).reshape(1, 3)
    visited.mark(est)
    return map_crops(slam.logodds, slam.grid_origin, slam.resolution, est, self.policy.map_obs, visited.cells)

  def _warm_up(self) -> None:
    """Loads the SLAM's kernels and runs the policy once (with crops, for a map policy), before any message is handled."""
    slam = self._make_slam(None)
    lid = self.policy.lidar
    p, _ = slam.step(torch.full((1, lid.n_beams), lid.max_range), torch.zeros(1, 3))
    visited = self._new_visited(slam)
    crops = None if visited is None else self.map_input(slam, visited, p[0].numpy())
    self._planner = self._new_planner(slam)
    if self._planner is not None:
      self.plan_hint(np.full(lid.n_beams, lid.max_range, np.float32), p[0].numpy())
    self._planner = None
    self.policy.reset()
    self.policy.step(np.zeros(self.policy.obs_dim, dtype=np.float32), crops)
    self.policy.reset()

  def start(self) -> None:
    cfg, tr = self.cfg, self.transport
    self._cmd_pub = tr.publisher(cfg.cmd_vel_topic, M.Twist, RELIABLE_QOS)
    self._pose_pub = tr.publisher(cfg.pose_topic, M.PoseWithCovarianceStamped, RELIABLE_QOS)
    self._map_pub = tr.publisher(cfg.map_topic, M.OccupancyGrid, LATCHED_QOS)
    self._tf_pub = tr.publisher(cfg.tf_topic, M.TFMessage, TF_QOS)
    tr.subscribe(cfg.scan_topic, M.LaserScan, SENSOR_QOS, self.on_scan, lambda e: self._drop("decode", e))
    if cfg.odom_source == "topic":
      tr.subscribe(cfg.odom_topic, M.Odometry, SENSOR_QOS, self.on_odom, lambda e: self._drop("decode", e))
    else:
      tr.subscribe(cfg.tf_topic, M.TFMessage, TF_QOS, self.on_tf, lambda e: self._drop("decode", e))
    self._watchdog = threading.Thread(target=self._watch, name="aslam-ros2-watchdog", daemon=True)
    self._watchdog.start()

  # --- inputs (transport threads) ---------------------------------------------------------

  def _drop(self, reason: str, err: Exception | None = None) -> None:
    with self._lock:
      first = reason not in self.dropped
      self.dropped[reason] = self.dropped.get(reason, 0) + 1
    if first:
      self.log(f"aslam ros2 explore: dropping a malformed message ({reason}): {err}")

  def on_scan(self, msg: M.LaserScan) -> None:
    try:
      stamp = stamp_seconds(msg.header.stamp)
      ranges = self.resampler(msg)
    except MalformedMessage as e:
      self._drop("scan_" + e.reason, e)
      return
    self._store(self._scan, ranges, stamp, "scans")

  def on_odom(self, msg: M.Odometry) -> None:
    try:
      stamp = stamp_seconds(msg.header.stamp)
      pose = odometry_pose(msg)
    except MalformedMessage as e:
      self._drop("odom_" + e.reason, e)
      return
    self._store(self._odom, pose, stamp, "odom")

  def on_tf(self, msg: M.TFMessage) -> None:
    for tr in msg.transforms:
      if tr.header.frame_id.lstrip("/") == self.cfg.odom_frame and tr.child_frame_id.lstrip("/") == self.cfg.base_frame:
        try:
          stamp = stamp_seconds(tr.header.stamp)
          pose = transform_pose(tr)
        except MalformedMessage as e:
          self._drop("tf_" + e.reason, e)
          continue
        self._store(self._odom, pose, stamp, "odom")

  def _store(self, slot: _Input, value, stamp: float, counter: str) -> None:
    with self._lock:
      slot.value, slot.stamp, slot.arrival = value, stamp, time.monotonic()
      slot.seq += 1
      self.counts[counter] += 1
      if slot is self._odom:
        self._odom_hist.append((stamp, value))

  def odom_at(self, t: float) -> np.ndarray:
    """The odometry pose at stamp ``t``: interpolated between the two buffered odometry messages
    around it (the last 2 s), else the newest one (``t`` outside the buffer or stamps unset)."""
    with self._lock:
      hist = list(self._odom_hist)
      newest = self._odom.value
    if t > 0 and len(hist) >= 2 and hist[0][0] <= t <= hist[-1][0]:
      for (t0, p0), (t1, p1) in zip(hist, hist[1:]):
        if t0 <= t <= t1:
          a = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
          d = between(p0, p1)
          return compose(p0, a * d)
    return newest

  # --- watchdog and commands --------------------------------------------------------------

  def _is_stale(self, now: float) -> bool:
    return now - self._scan.arrival > self.cfg.scan_timeout or now - self._odom.arrival > self.cfg.odom_timeout

  def _watch(self) -> None:
    while not self._stop.wait(0.02):
      with self._lock:
        stale = self._is_stale(time.monotonic())
      if stale and not self._stale:
        self._stale = True
        self.counts["stale_stops"] += 1
        self.publish_cmd(0.0, 0.0)

  def publish_cmd(self, v: float, w: float, fresh_only: bool = False) -> None:
    """Sends (v, w); with ``fresh_only`` a zero Twist instead when the inputs went stale meanwhile."""
    with self._pub_lock:
      if fresh_only:
        with self._lock:
          if self._is_stale(time.monotonic()):
            v = w = 0.0
      self._cmd_pub.publish(M.Twist(linear=M.Vector3(x=float(v)), angular=M.Vector3(z=float(w))))
      self.last_cmd = (float(v), float(w))
      self.counts["cmd"] += 1
      if v == 0.0 and w == 0.0:
        self.counts["cmd_zero"] += 1

  def _limit(self, v: float, w: float, ranges: np.ndarray) -> tuple[float, float]:
    if not (math.isfinite(v) and math.isfinite(w)):
      return 0.0, 0.0
    v = min(max(v, -self.max_v), self.max_v)
    w = min(max(w, -self.max_w), self.max_w)
    if self.cfg.stop_distance > 0 and v > 0 and float(ranges[self._front].min(initial=np.inf)) < self.cfg.stop_distance:
      self.counts["safety_stops"] += 1
      v = 0.0
    return v, w

  # --- the control step -------------------------------------------------------------------

  def tick(self) -> None:
    """One control step (see the module docstring)."""
    self.counts["ticks"] += 1
    with self._lock:
      now = time.monotonic()
      stale = self._is_stale(now)
      scan, scan_stamp, seq = self._scan.value, self._scan.stamp, self._scan.seq
    if stale:
      if not self._stale:
        self._stale = True
        self.counts["stale_stops"] += 1
      self.publish_cmd(0.0, 0.0)
      return
    self._stale = False
    if seq == self._last_seq:  # no new scan since the last step: hold the command
      self.publish_cmd(*self.last_cmd, fresh_only=True)
      return
    self._last_seq = seq
    odom = self.odom_at(scan_stamp)  # the odometry when the scan was taken
    pol = self.policy
    if self._slam is None:  # the run starts: map frame = odom frame at this pose
      self._slam = self._make_slam(odom)
      self._slam.reset(torch.zeros(1, dtype=torch.long), torch.as_tensor(odom, dtype=torch.float32)[None])
      self._visited = self._new_visited(self._slam)  # with the SLAM: a new run starts with nothing visited
      self._planner = self._new_planner(self._slam)  # and a fresh plan
      from aslam.uncertainty import UncertaintySignal

      self._signal = UncertaintySignal(pol.uncertainty, 1)
      pol.reset()
      u = pol.u_at_reset
      pose = odom.copy()
      cov = None
    else:
      inc = between(self._prev_odom, odom)
      p_t, c_t = self._slam.step(torch.as_tensor(scan)[None], torch.as_tensor(inc, dtype=torch.float32)[None])
      pose, cov = p_t[0].numpy().astype(np.float64), c_t[0].numpy().astype(np.float64)
      u = float(self._signal(c_t)[0])
      self.counts["slam_steps"] += 1
    self._prev_odom = odom
    self._u, self.pose = u, pose
    from aslam.env.env import policy_observation

    yaw = torch.tensor([wrap(float(odom[2]) + self.cfg.yaw_offset)])
    obs = policy_observation(torch.as_tensor(scan)[None], yaw, torch.tensor([u]) if pol.use_uncertainty else None)
    if pol.map_obs is not None:  # the map variant: crops of this node's own SLAM map at its estimate
      self.crops = self.map_input(self._slam, self._visited, pose)
      if self._planner is not None:  # trained with the frontier planner's hint: plan on the same map
        obs = torch.cat([obs, self.plan_hint(scan, pose)], dim=-1)
    v, w = self._limit(*pol.step(obs[0].numpy(), self.crops), scan)
    self.publish_cmd(v, w, fresh_only=True)
    self._publish_estimate(pose, cov, odom, scan_stamp)

  def _publish_estimate(self, pose: np.ndarray, cov: np.ndarray | None, odom: np.ndarray, t: float) -> None:
    cfg = self.cfg
    cov_ros = pose_covariance_ros(cov if cov is not None else np.zeros((3, 3)), float(pose[2]))
    msg = M.PoseWithCovarianceStamped(
      header=M.Header(stamp=M.stamp(t), frame_id=cfg.map_frame),
      pose=M.PoseWithCovariance(
        pose=M.Pose(position=M.Point(x=float(pose[0]), y=float(pose[1])), orientation=M.yaw_quaternion(float(pose[2]))), covariance=cov_ros
      ),
    )
    self._pose_pub.publish(msg)
    self._tf_pub.publish(M.TFMessage(transforms=[transform(cfg.map_frame, cfg.odom_frame, map_to_odom(pose, odom), t)]))
    if self.counts["slam_steps"] % cfg.map_every == 0:
      grid = self._slam.logodds[0].numpy()
      og = occupancy_grid(grid, self._slam.grid_origin, self._slam.cfg.resolution, t, cfg.map_frame)
      self.map_known = int(np.count_nonzero(grid_values(og) >= 0))
      self._map_pub.publish(og)
      self.counts["map"] += 1

  # --- loop -------------------------------------------------------------------------------

  def run(self, duration: float | None = None, stats_every: float = 10.0) -> None:
    """Ticks at ``cfg.rate`` until ``stop()`` (or ``duration`` seconds); then ``shutdown()``."""
    period = 1.0 / self.cfg.rate
    t0 = time.monotonic()
    nxt, last_log = t0, t0
    try:
      while not self._stop.is_set():
        self.tick()
        now = time.monotonic()
        if duration is not None and now - t0 >= duration:
          break
        if now - last_log >= stats_every:
          last_log = now
          self.log(f"aslam ros2 explore: {self.summary()}")
        nxt += period
        if nxt < now - period:  # fell behind (a slow step): do not burst
          nxt = now
        self._stop.wait(max(0.0, nxt - time.monotonic()))
    finally:
      self.shutdown()

  def stop(self) -> None:
    self._stop.set()

  def shutdown(self) -> None:
    """Zero Twists (``stop_twists``, ``stop_twist_interval`` apart), then the watchdog ends."""
    self._stop.set()
    for _ in range(self.cfg.stop_twists):
      try:
        self.publish_cmd(0.0, 0.0)
      except Exception:
        break
      time.sleep(self.cfg.stop_twist_interval)  # the last one too: time to go out before the transport closes
    if self._watchdog is not None:
      self._watchdog.join(timeout=1.0)

  def stats(self) -> dict:
    with self._lock:
      return {
        **self.counts,
        "dropped": dict(self.dropped),
        "last_cmd": list(self.last_cmd),
        "u": self._u,
        "pose": None if self.pose is None else [float(v) for v in self.pose],
        "map_known_cells": self.map_known,
      }

  def summary(self) -> str:
    s = self.stats()
    drops = sum(s["dropped"].values())
    return (
      f"{s['scans']} scans, {s['odom']} odom, {s['slam_steps']} SLAM steps, cmd {s['last_cmd'][0]:.2f} m/s {s['last_cmd'][1]:.2f} rad/s, "
      f"U {s['u']:.2f}, map {s['map_known_cells']} cells, {s['stale_stops']} stale stops, {s['safety_stops']} safety stops, {drops} dropped {s['dropped']}"
    )


def explore(
  policy: str = "env1_uncertainty",
  config: Annotated[ExploreConfig, tyro.conf.OmitArgPrefixes] = ExploreConfig(),
  duration: float | None = None,
  stats_out: Path | None = None,
) -> dict:
  """Run the trained explorer as a ROS 2 node (docs/ros2.md) until SIGINT / SIGTERM.

  Args:
    policy: a shipped policy name, a checkpoint (model_<it>.pt, policy.pt), a run folder, or an exported policy.onnx.
    config: topics, frames, rate, speed limits, safety stop, watchdog timeouts, transport.
    duration: stop after this many seconds (default: run until stopped).
    stats_out: write the node's counters as JSON here at the end (checked before the start, written atomically).
  """
  import warp as wp

  from aslam.safety import atomic_write_text, check_writable, require

  require(duration is None or (math.isfinite(duration) and duration > 0), f"--duration must be a number of seconds > 0, got {duration}")
  if stats_out is not None:
    check_writable(stats_out, "--stats-out", is_file=True)  # before the run, not after it
  wp.config.quiet = True
  wp.config.log_level = wp.LOG_WARNING
  torch.set_num_threads(1)
  pol = load_explorer(policy)
  transport = make_transport(config.transport, config.domain_id, node_name="aslam_explorer", interface=config.dds_interface)
  node = ExploreNode(config, pol, transport)

  def on_signal(signum, frame):
    node.stop()

  old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
  try:
    node.start()
    crops = "" if pol.map_shape is None else f", map crops {'x'.join(map(str, pol.map_shape))} from its own SLAM"
    print(f"aslam ros2 explore: policy {pol.name}{crops}, {config.scan_topic} + {config.odom_source} -> {config.cmd_vel_topic} at {config.rate} Hz")
    node.run(duration)
  finally:
    for s, h in old.items():
      signal.signal(s, h)
    stats = node.stats()
    print(f"aslam ros2 explore: stopped; {node.summary()}")
    if stats_out is not None:
      Path(stats_out).parent.mkdir(parents=True, exist_ok=True)
      atomic_write_text(stats_out, json.dumps(stats, indent=1))
    transport.close()
  return stats


class _PlannerView:
  """What ``FrontierAgent`` reads of an env, for the node's one robot: its SLAM (map and grid), the pose
  estimate, the last scan and the lidar's geometry."""

  num_envs = 1
  device = torch.device("cpu")

  def __init__(self, slam, beam_angles: np.ndarray, mount, lidar):
    from types import SimpleNamespace

    from aslam.lidar import LidarGeometry

    self.slam = slam
    geo = LidarGeometry(
      beam_angles=np.asarray(beam_angles, np.float32), mount=tuple(float(v) for v in mount), min_range=lidar.min_range, max_range=lidar.max_range
    )
    self.sim = SimpleNamespace(lidar_geometry=geo, ranges=torch.full((1, len(beam_angles)), float(lidar.max_range)))
    self.est_pose = torch.zeros(1, 3)

  def set(self, scan: np.ndarray, pose: np.ndarray) -> None:
    self.sim.ranges = torch.as_tensor(np.asarray(scan, np.float32)).reshape(1, -1)
    self.est_pose = torch.as_tensor(np.asarray(pose, np.float64), dtype=torch.float32).reshape(1, 3)
