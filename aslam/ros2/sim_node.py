"""``aslam sim ros2``: one world of the simulator as a ROS 2 robot (a TurtleBot3 Burger in a scene).

Every control step (``SimConfig.control_dt``, 0.1 s of simulated time, paced to wall time by
``realtime_factor``) the newest /cmd_vel (geometry_msgs/Twist: linear.x, angular.z; zero when
older than ``cmd_timeout``) drives ``aslam.sim.BatchSim`` for one step, then it publishes:

- ``/clock`` (rosgraph_msgs/Clock): simulated time; every stamp below is in it;
- ``/scan`` (sensor_msgs/LaserScan, best effort): the lidar (128 beams over 180 degrees by
  default, ``SimConfig.lidar``), no return as +inf (REP 117), frame ``base_scan``;
- ``/odom`` (nav_msgs/Odometry): the sim's noisy odometry integrated from ``odom_origin``
  (the true spawn pose by default, so odom = world frame up to drift; 'zero': identity at
  start, as a real robot), twist = the applied (v, w), frame odom -> base_footprint;
- ``/tf``: odom -> base_footprint; ``/tf_static`` (transient local): base_footprint -> base_scan;
- ``/ground_truth`` (nav_msgs/Odometry): the true pose in the world frame (tests, evaluation).

``wait_for_cmd`` holds the physics (while publishing) until the first /cmd_vel arrives, so a
node that starts slowly sees the robot at its spawn. ``summary_out`` gets a JSON summary at
the end: steps, contacts, path length, start and end poses, the true trajectory.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from aslam.ros2 import msgs as M
from aslam.ros2.convert import compose, make_scan, transform
from aslam.ros2.transport import LATCHED_QOS, RELIABLE_QOS, SENSOR_QOS, TF_QOS, dds_topic, make_transport

__all__ = ["SimRos2Config", "SimRobot", "sim_config", "sim_ros2"]


@dataclass(frozen=True)
class SimRos2Config:
  """Topics, frames and pacing of the simulated ROS 2 robot."""

  scan_topic: str = "/scan"
  odom_topic: str = "/odom"
  tf_topic: str = "/tf"
  tf_static_topic: str = "/tf_static"
  clock_topic: str = "/clock"
  cmd_vel_topic: str = "/cmd_vel"
  ground_truth_topic: str = "/ground_truth"
  """True pose (nav_msgs/Odometry in ``world_frame``); empty string: not published."""
  world_frame: str = "world"
  odom_frame: str = "odom"
  base_frame: str = "base_footprint"
  scan_frame: str = "base_scan"
  odom_origin: Literal["spawn", "zero"] = "spawn"
  """'spawn': odometry starts at the true spawn pose (odom = world frame up to drift); 'zero': at the identity."""
  realtime_factor: float = 1.0
  """Simulated seconds per wall second (pacing of the control steps)."""
  cmd_timeout: float = 0.5
  """A /cmd_vel older than this (wall s) counts as zero."""
  wait_for_cmd: bool = False
  """Hold the physics until the first /cmd_vel arrives (the topics are published meanwhile)."""
  transport: Literal["cyclone", "rclpy", "auto", "memory"] = "cyclone"
  """'cyclone': DDS through cyclonedds on ``dds_interface``; 'rclpy' needs a sourced ROS 2 (its RMW's configuration)."""
  dds_interface: str = "lo"
  """The network interface DDS runs on, a name (lo, eth0, wlan0) or its IPv4 address; every DDS socket is
  confined to it. Default: loopback, nothing leaves this machine; the robot's network when deploying;
  'any': every interface (Cyclone's defaults or CYCLONEDDS_URI). docs/ros2.md#what-dds-exposes."""
  domain_id: int | None = None
  """DDS domain; None: $ROS_DOMAIN_ID or 0."""

  def __post_init__(self) -> None:
    if not (math.isfinite(self.realtime_factor) and 1e-3 <= self.realtime_factor <= 1e3):
      raise ValueError(f"realtime_factor must be in [0.001, 1000], got {self.realtime_factor}")
    if not (math.isfinite(self.cmd_timeout) and 1e-3 <= self.cmd_timeout <= 3600):
      raise ValueError(f"cmd_timeout must be in [0.001, 3600] s, got {self.cmd_timeout}")
    if self.odom_origin not in ("spawn", "zero"):
      raise ValueError(f"odom_origin must be 'spawn' or 'zero', got {self.odom_origin!r}")
    for name in ("scan_topic", "odom_topic", "tf_topic", "tf_static_topic", "clock_topic", "cmd_vel_topic"):
      dds_topic(getattr(self, name))
    if self.ground_truth_topic:
      dds_topic(self.ground_truth_topic)


class SimRobot:
  """One simulated robot on ROS 2 topics (see the module docstring)."""

  def __init__(self, cfg: SimRos2Config, sim, transport, spawn: np.ndarray | None = None):
    import torch

    self.cfg, self.sim, self.transport = cfg, sim, transport
    if spawn is not None:
      sim.reset(poses=torch.as_tensor(np.asarray(spawn, dtype=np.float32)[None], device=sim.torch_device))
    self.start = sim.pose[0].cpu().numpy().astype(np.float64)
    self.odom = self.start.copy() if cfg.odom_origin == "spawn" else np.zeros(3)
    self.t = 0.0
    self.steps = 0
    self.contacts = 0
    self.path = 0.0
    self.trajectory = [self.start.tolist()]
    self._cmd = (0.0, 0.0)
    self._cmd_arrival = -math.inf
    self.cmd_count = 0
    self._lock = threading.Lock()
    self._stop = threading.Event()
    lid = sim.cfg.lidar
    self.lidar = lid
    tr = transport
    self._pubs = {
      "clock": tr.publisher(cfg.clock_topic, M.Clock, RELIABLE_QOS),
      "scan": tr.publisher(cfg.scan_topic, M.LaserScan, SENSOR_QOS),
      "odom": tr.publisher(cfg.odom_topic, M.Odometry, RELIABLE_QOS),
      "tf": tr.publisher(cfg.tf_topic, M.TFMessage, TF_QOS),
    }
    if cfg.ground_truth_topic:
      self._pubs["gt"] = tr.publisher(cfg.ground_truth_topic, M.Odometry, RELIABLE_QOS)
    mount = sim.lidar_geometry.mount
    static = tr.publisher(cfg.tf_static_topic, M.TFMessage, LATCHED_QOS)
    st = transform(cfg.base_frame, cfg.scan_frame, np.array([mount[0], mount[1], 0.0]), 0.0)
    st.transform.translation.z = float(mount[2])
    static.publish(M.TFMessage(transforms=[st]))
    self._static = static
    tr.subscribe(cfg.cmd_vel_topic, M.Twist, RELIABLE_QOS, self.on_cmd)

  def on_cmd(self, msg: M.Twist) -> None:
    v, w = float(msg.linear.x), float(msg.angular.z)
    if not (math.isfinite(v) and math.isfinite(w)):
      return
    with self._lock:
      self._cmd, self._cmd_arrival = (v, w), time.monotonic()
      self.cmd_count += 1

  def command(self) -> tuple[float, float]:
    with self._lock:
      fresh = time.monotonic() - self._cmd_arrival <= self.cfg.cmd_timeout
      return self._cmd if fresh else (0.0, 0.0)

  def step(self) -> None:
    """One control step with the current command, then the topics."""
    sim = self.sim
    hold = self.cfg.wait_for_cmd and self.cmd_count == 0
    if not hold:
      v, w = self.command()
      prev = sim.pose[0].cpu().numpy().astype(np.float64)
      sim.step(v, w)
      self.steps += 1
      self.t += sim.cfg.control_dt
      pose = sim.pose[0].cpu().numpy().astype(np.float64)
      self.path += float(np.hypot(*(pose[:2] - prev[:2])))
      self.contacts += int(sim.collided[0] > 0)
      self.trajectory.append(pose.tolist())
      self.odom = compose(self.odom, sim.odom[0].cpu().numpy().astype(np.float64))
    self.publish()

  def publish(self) -> None:
    cfg, sim = self.cfg, self.sim
    t = self.t
    ts = M.stamp(t)
    self._pubs["clock"].publish(M.Clock(clock=ts))
    self._pubs["scan"].publish(make_scan(sim.ranges[0].cpu().numpy(), self.lidar, t, cfg.scan_frame))
    applied = sim.applied[0].cpu().numpy()
    twist = M.TwistWithCovariance(twist=M.Twist(linear=M.Vector3(x=float(applied[0])), angular=M.Vector3(z=float(applied[1]))))
    o = self.odom
    odom = M.Odometry(
      header=M.Header(stamp=ts, frame_id=cfg.odom_frame),
      child_frame_id=cfg.base_frame,
      pose=M.PoseWithCovariance(pose=M.Pose(position=M.Point(x=float(o[0]), y=float(o[1])), orientation=M.yaw_quaternion(float(o[2])))),
      twist=twist,
    )
    self._pubs["odom"].publish(odom)
    self._pubs["tf"].publish(M.TFMessage(transforms=[transform(cfg.odom_frame, cfg.base_frame, o, t)]))
    if "gt" in self._pubs:
      g = sim.pose[0].cpu().numpy().astype(np.float64)
      gt = M.Odometry(
        header=M.Header(stamp=ts, frame_id=cfg.world_frame),
        child_frame_id=cfg.base_frame,
        pose=M.PoseWithCovariance(pose=M.Pose(position=M.Point(x=float(g[0]), y=float(g[1])), orientation=M.yaw_quaternion(float(g[2])))),
        twist=twist,
      )
      self._pubs["gt"].publish(gt)

  def run(self, steps: int | None = None) -> None:
    """Steps at the configured pace until ``stop()`` or ``steps`` control steps."""
    period = self.sim.cfg.control_dt / self.cfg.realtime_factor
    nxt = time.monotonic()
    while not self._stop.is_set() and (steps is None or self.steps < steps):
      self.step()
      nxt += period
      now = time.monotonic()
      if nxt < now - period:
        nxt = now
      self._stop.wait(max(0.0, nxt - now))

  def stop(self) -> None:
    self._stop.set()

  def summary(self) -> dict:
    end = self.sim.pose[0].cpu().numpy().astype(np.float64)
    return {
      "steps": self.steps,
      "sim_time": self.t,
      "contacts": self.contacts,
      "path_length": self.path,
      "start": self.start.tolist(),
      "end": end.tolist(),
      "cmd_received": self.cmd_count,
      "trajectory": self.trajectory,
    }


def sim_config(scene: str, seed: int = 0, device: str = "cpu"):
  """The simulator of ``aslam sim ros2``: one world of ``scene`` (its contact budget sized from the scene,
  so a robot driven into a wall or a corner never fills it: ``aslam.sim.contacts``)."""
  from aslam.sim import SimConfig

  return SimConfig(scene=scene, seed=seed, device=device, num_envs=1)


def sim_ros2(
  scene: str = "env2",
  spawn: tuple[float, float, float] | None = None,
  steps: int | None = None,
  seed: int = 0,
  device: str = "cpu",
  config: Annotated[SimRos2Config, tyro.conf.OmitArgPrefixes] = SimRos2Config(),
  summary_out: Path | None = None,
) -> dict:
  """Run one world of the simulator as a ROS 2 robot (docs/ros2.md) until SIGINT / SIGTERM.

  Args:
    scene: built-in scene (env1, env2, env3, warehouse) or an MJCF path.
    spawn: start pose x y yaw (world frame); default: one of the sim's collision-free spawn poses (by seed).
    steps: stop after this many control steps (default: run until stopped).
    seed: spawn sampling and sensor noise.
    device: Warp device of the simulation ('cpu' or 'cuda:0').
    config: topics, frames, pacing, transport.
    summary_out: write a JSON summary (steps, contacts, path length, trajectory) here at the end (checked before
      the start, written atomically).
  """
  import warp as wp

  from aslam.safety import atomic_write_text, check_writable, require, require_int
  from aslam.sim import BatchSim

  require_int("--steps", steps, allow_none=True)
  require(spawn is None or all(math.isfinite(v) for v in spawn), f"--spawn must be three finite numbers x y yaw, got {spawn}")
  if summary_out is not None:
    check_writable(summary_out, "--summary-out", is_file=True)  # before the run, not after it
  wp.config.quiet = True
  wp.config.log_level = wp.LOG_WARNING
  sim = BatchSim(sim_config(scene, seed, device))
  transport = make_transport(config.transport, config.domain_id, node_name="aslam_sim", interface=config.dds_interface)
  robot = SimRobot(config, sim, transport, None if spawn is None else np.asarray(spawn, dtype=np.float64))

  def on_signal(signum, frame):
    robot.stop()

  old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
  try:
    print(
      f"aslam sim ros2: {scene} on {device}, robot at {np.round(robot.start, 3).tolist()}, publishing {config.scan_topic} {config.odom_topic} {config.tf_topic} {config.clock_topic}"
    )
    robot.run(steps)
  finally:
    for s, h in old.items():
      signal.signal(s, h)
    summary = robot.summary()
    print(f"aslam sim ros2: stopped after {summary['steps']} steps, {summary['contacts']} contact steps, path {summary['path_length']:.2f} m")
    if summary_out is not None:
      Path(summary_out).parent.mkdir(parents=True, exist_ok=True)
      atomic_write_text(summary_out, json.dumps(summary))
    transport.close()
  return summary
