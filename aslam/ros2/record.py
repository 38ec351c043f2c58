"""Recordings of simulated runs as rosbag2 bags (MCAP) and a live Foxglove view.

``open_recorder(root, env, name)`` (``aslam eval --record DIR`` and ``aslam play --record DIR``)
writes one bag per run (env) of an ``ActiveSlamEnv``: ``DIR/<name>_run<k>/`` (metadata.yaml +
one MCAP file, zstd-compressed chunks), readable by ROS 2 Humble and later (``ros2 bag play``,
``ros2 bag info``), by Foxglove and by the ``rosbags`` package. Topics, in simulated time
(step * control_dt; every message's header stamp equals its bag timestamp):

- ``/scan`` (sensor_msgs/LaserScan, frame base_scan; no return as +inf), every step;
- ``/odom`` (nav_msgs/Odometry, odom -> base_footprint): the noisy odometry the SLAM integrates,
  starting at the true spawn pose (odom = world frame up to drift, as ``aslam sim ros2``);
- ``/tf`` (tf2_msgs/TFMessage): odom -> base_footprint and map -> odom (from the SLAM estimate);
  ``/tf_static``: base_footprint -> base_scan, once;
- ``/ground_truth`` (nav_msgs/Odometry, world frame): the true pose;
- ``/pose`` (geometry_msgs/PoseWithCovarianceStamped, map frame): the SLAM estimate with its
  covariance in ROS's layout (``convert.pose_covariance_ros``);
- ``/map`` (nav_msgs/OccupancyGrid): the SLAM's grid every ``map_every`` steps and at the end
  (backends with a map only).

A run's bag gets no messages after the run ended (``step(active)``). The bytes are the same CDR
the DDS transport sends (``aslam.ros2.msgs``). ``live=True`` also serves the first run's
messages to Foxglove over a WebSocket bound to 127.0.0.1 (``foxglove-sdk``; open
``ws://127.0.0.1:<port>`` in Foxglove).

Every bag left behind is complete: each is written inside a hidden staging folder beside it
(``.<name>.tmp<pid>/<name>``) and moved into place by ``close()``; ``abort()`` (an error, Ctrl-C,
SIGTERM) removes the staging folders, and a later recorder removes those of a killed process.
One bag holds one open file while it is written: ``check_file_budget`` makes room for them under
the open-file limit (raising the soft limit up to the hard one) or refuses before anything starts.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from aslam.ros2 import msgs as M
from aslam.ros2.convert import compose, make_scan, map_to_odom, occupancy_grid, pose_covariance_ros, transform
from aslam.ros2.transport import LATCHED_QOS, RELIABLE_QOS, SENSOR_QOS, TF_QOS, QosProfile

__all__ = ["BagWriter", "EnvRecorder", "LiveView", "check_file_budget", "open_recorder", "TOPICS"]

FILES_PER_BAG = 2
"""Open files one bag writer may hold (its MCAP file, and one for the metadata when it closes)."""
FILE_MARGIN = 64
"""Open files kept free for everything else of the process (Python, torch, Warp, the figures)."""


def check_file_budget(bags: int, what: str = "--record") -> None:
  """Makes sure ``bags`` bag writers can be open at once: raises the soft open-file limit (RLIMIT_NOFILE)
  up to the hard one when needed, else UserError naming the limit (before any bag exists)."""
  try:
    import resource
  except ImportError:  # not a POSIX system: nothing to check
    return
  from aslam.safety import UserError

  try:
    open_now = len(os.listdir("/proc/self/fd"))
  except OSError:
    open_now = 32
  need = open_now + FILES_PER_BAG * bags + FILE_MARGIN
  soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
  if soft == resource.RLIM_INFINITY or need <= soft:
    return
  if hard == resource.RLIM_INFINITY or need <= hard:
    resource.setrlimit(resource.RLIMIT_NOFILE, (need, hard))
    return
  raise UserError(
    f"{what}: {bags} bags need about {need} open files at once, more than this process's limit of {hard} "
    f"(ulimit -n: soft {soft}, hard {hard}); raise it (ulimit -n {need}) or record fewer runs"
  )


TOPICS: dict[str, tuple[type, QosProfile]] = {
  "/scan": (M.LaserScan, SENSOR_QOS),
  "/odom": (M.Odometry, RELIABLE_QOS),
  "/tf": (M.TFMessage, TF_QOS),
  "/tf_static": (M.TFMessage, LATCHED_QOS),
  "/ground_truth": (M.Odometry, RELIABLE_QOS),
  "/pose": (M.PoseWithCovarianceStamped, RELIABLE_QOS),
  "/map": (M.OccupancyGrid, LATCHED_QOS),
}
"""The recorded topics: type and the QoS recorded as the offered profile."""


def _typestore():
  from rosbags.typesys import Stores, get_typestore

  return get_typestore(Stores.ROS2_HUMBLE)


def _rosbags_qos(q: QosProfile):
  from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

  zero = QosTime(0, 0)
  return Qos(
    QosHistory.KEEP_LAST,
    q.depth,
    QosReliability.RELIABLE if q.reliable else QosReliability.BEST_EFFORT,
    QosDurability.TRANSIENT_LOCAL if q.transient_local else QosDurability.VOLATILE,
    zero,
    zero,
    QosLiveliness.AUTOMATIC,
    zero,
    False,
  )


class LiveView:
  """A Foxglove WebSocket server on 127.0.0.1 with one CDR channel per topic (``foxglove-sdk``)."""

  def __init__(self, port: int = 8765, topics: dict[str, tuple[type, QosProfile]] = TOPICS):
    from aslam.safety import UserError

    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
      raise UserError(f"--live-port must be a TCP port 0..65535 (0: any free one), got {port!r}")
    try:
      import foxglove
    except ImportError as e:
      raise ImportError(f"--live needs the foxglove-sdk package (pip install foxglove-sdk): {e}") from e
    ts = _typestore()
    self._ctx = foxglove.Context()
    try:
      self.server = foxglove.start_server(name="aslam", host="127.0.0.1", port=port, context=self._ctx)
    except RuntimeError as e:  # FoxgloveError: the port is taken, ...
      raise UserError(f"--live: cannot serve on 127.0.0.1:{port} ({e}); pick another with --live-port (0: any free one)") from None
    self.port = self.server.port
    self._channels = {}
    for topic, (cls, _) in topics.items():
      name = M.ros_type(cls)
      msgdef, _ = ts.generate_msgdef(name, ros_version=2)
      schema = foxglove.Schema(name=name, encoding="ros2msg", data=msgdef.encode())
      self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="cdr", context=self._ctx)

  def log(self, topic: str, data: bytes, t_ns: int) -> None:
    self._channels[topic].log(data, log_time=t_ns)

  def close(self) -> None:
    self.server.stop()


class BagWriter:
  """One rosbag2 (MCAP, zstd chunks) with the ``TOPICS`` connections; ``write(topic, msg, t)``."""

  def __init__(self, path: Path, topics: dict[str, tuple[type, QosProfile]] = TOPICS):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

    self.path = Path(path)
    ts = _typestore()
    # metadata version 8 (Iron): its QoS profiles are a YAML string, as Humble reads them; Jazzy reads 8 and 9
    self._w = Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
    self._w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    self._w.open()
    self._conn = {}
    for topic, (cls, qos) in topics.items():
      self._conn[topic] = self._w.add_connection(topic, M.ros_type(cls), typestore=ts, offered_qos_profiles=[_rosbags_qos(qos)])
    self.counts = dict.fromkeys(topics, 0)

  def write(self, topic: str, msg, t: float) -> bytes:
    data = msg.serialize()
    self._w.write(self._conn[topic], round(t * 1e9), data)
    self.counts[topic] += 1
    return data

  def close(self) -> None:
    self._w.close()


class EnvRecorder:
  """Bags of the runs ``envs`` of an ActiveSlamEnv (see the module docstring). Create it after the
  env's reset (the start is recorded at t = 0), call ``step(active)`` after every ``env.step``
  and ``close()`` at the end."""

  def __init__(self, root: Path, env, name: str, envs: Sequence[int] | None = None, map_every: int = 10, live: bool = False, live_port: int = 8765):
    from aslam.safety import clean_stale_tmp, tmp_name

    if map_every < 1:
      raise ValueError(f"map_every must be >= 1, got {map_every}")
    self.env, self.map_every = env, map_every
    self.envs = list(range(env.num_envs)) if envs is None else [int(i) for i in envs]
    self.writers: list[BagWriter] = []
    self.live = None
    self._map_t = dict.fromkeys(self.envs, -1.0)
    self._last_t = dict.fromkeys(self.envs, 0.0)
    root = Path(root)
    self.paths = bag_paths(root, name, self.envs)
    for p in self.paths:
      if p.exists():
        raise FileExistsError(f"{p} exists already: recordings are never overwritten; pick another --record folder")
    check_file_budget(len(self.paths))
    root.mkdir(parents=True, exist_ok=True)
    clean_stale_tmp(root)  # the staging folders of a recorder that was killed
    self._staging = [tmp_name(p) for p in self.paths]
    sim = env.sim
    self.dt = sim.cfg.control_dt
    self.lidar = sim.cfg.lidar
    self.mount = sim.robot.lidar_pos
    self.has_map = hasattr(env.slam, "logodds")
    self.has_cov = hasattr(env.slam, "cov")
    self.step_count = 0
    try:
      self.live = LiveView(live_port) if live else None
      for p, stage in zip(self.paths, self._staging):
        stage.mkdir()
        self.writers.append(BagWriter(stage / p.name))
      pose = sim.pose.cpu().numpy().astype(np.float64)
      self.odom = {i: pose[i].copy() for i in self.envs}
      self._ended = dict.fromkeys(self.envs, False)
      st = transform("base_footprint", "base_scan", np.array([self.mount[0], self.mount[1], 0.0]), 0.0)
      st.transform.translation.z = float(self.mount[2])
      for k, _ in enumerate(self.envs):
        self._write(k, "/tf_static", M.TFMessage(transforms=[st]), 0.0)
      self._record(np.ones(env.num_envs, dtype=bool), 0.0, first=True)
    except BaseException:
      self.abort()
      raise

  def _write(self, k: int, topic: str, msg, t: float) -> None:
    data = self.writers[k].write(topic, msg, t)
    if self.live is not None and k == 0:
      self.live.log(topic, data, round(t * 1e9))

  def _record(self, active: np.ndarray, t: float, first: bool = False) -> None:
    env, sim = self.env, self.env.sim
    ranges = sim.ranges.cpu().numpy()
    true = sim.pose.cpu().numpy().astype(np.float64)
    est = env.est_pose.cpu().numpy().astype(np.float64)
    odo = sim.odom.cpu().numpy().astype(np.float64)
    applied = sim.applied.cpu().numpy()
    cov = env.slam.cov.cpu().numpy().astype(np.float64) if self.has_cov else None
    want_map = self.has_map and self.step_count % self.map_every == 0
    ts = M.stamp(t)
    for k, i in enumerate(self.envs):
      if self._ended[i] or not active[i]:
        continue
      if not first:
        self.odom[i] = compose(self.odom[i], odo[i])
      o = self.odom[i]
      self._write(k, "/scan", make_scan(ranges[i], self.lidar, t), t)
      twist = M.TwistWithCovariance(twist=M.Twist(linear=M.Vector3(x=float(applied[i, 0])), angular=M.Vector3(z=float(applied[i, 1]))))
      self._write(k, "/odom", _odometry("odom", o, ts, twist), t)
      self._write(k, "/ground_truth", _odometry("world", true[i], ts, twist), t)
      tf = [transform("odom", "base_footprint", o, t), transform("map", "odom", map_to_odom(est[i], o), t)]
      self._write(k, "/tf", M.TFMessage(transforms=tf), t)
      c = cov[i] if cov is not None and not first else np.zeros((3, 3))
      pose = M.PoseWithCovariance(
        pose=M.Pose(position=M.Point(x=float(est[i, 0]), y=float(est[i, 1])), orientation=M.yaw_quaternion(float(est[i, 2]))),
        covariance=pose_covariance_ros(c, float(est[i, 2])),
      )
      self._write(k, "/pose", M.PoseWithCovarianceStamped(header=M.Header(stamp=ts, frame_id="map"), pose=pose), t)
      self._last_t[i] = t
      if want_map:
        self._write_map(k, i, t)

  def _write_map(self, k: int, i: int, t: float) -> None:
    slam = self.env.slam
    self._write(k, "/map", occupancy_grid(slam.logodds[i].cpu().numpy(), slam.grid_origin, slam.cfg.resolution, t), t)
    self._map_t[i] = t

  def step(self, active=None) -> None:
    """Records the state after one ``env.step`` for the runs that were running in it (``active``: (N,) bool, None = all)."""
    self.step_count += 1
    act = np.ones(self.env.num_envs, dtype=bool) if active is None else np.asarray(active.cpu() if hasattr(active, "cpu") else active, dtype=bool)
    self._record(act, self.step_count * self.dt)
    for i in self.envs:
      if not act[i]:
        self._ended[i] = True

  def close(self) -> list[Path]:
    """Writes the final map of every run, closes the bags and moves them into place; returns their paths.
    Any error on the way removes every bag of this recorder (``abort``)."""
    try:
      if self.writers and self.has_map:
        for k, i in enumerate(self.envs):  # each run's final map, at the run's last time
          if self._map_t[i] != self._last_t[i]:
            self._write_map(k, i, self._last_t[i])
      while self.writers:
        self.writers.pop(0).close()
      for p, stage in zip(self.paths, self._staging):
        os.replace(stage / p.name, p)
        stage.rmdir()
    except BaseException:
      self.abort()
      raise
    self._close_live()
    return self.paths

  def abort(self) -> None:
    """Closes and removes every bag of this recorder (none is left half-written), and the live view."""
    for w in self.writers:
      try:
        w.close()
      except Exception:
        pass
    self.writers = []
    for stage in getattr(self, "_staging", []):
      shutil.rmtree(stage, ignore_errors=True)
    self._close_live()

  def _close_live(self) -> None:
    if self.live is not None:
      self.live.close()
      self.live = None


def _odometry(frame: str, p: np.ndarray, ts: M.Time, twist: M.TwistWithCovariance) -> M.Odometry:
  return M.Odometry(
    header=M.Header(stamp=ts, frame_id=frame),
    child_frame_id="base_footprint",
    pose=M.PoseWithCovariance(pose=M.Pose(position=M.Point(x=float(p[0]), y=float(p[1])), orientation=M.yaw_quaternion(float(p[2])))),
    twist=twist,
  )


def bag_paths(root: Path, name: str, envs: Sequence[int]) -> list[Path]:
  """Where the bags of runs ``envs`` of the recording ``name`` go: ``root/<name>_run<k>``."""
  return [Path(root) / f"{name}_run{int(i):03d}" for i in envs]


class _NoRecorder:
  def step(self, active=None) -> None:
    pass

  def close(self) -> list[Path]:
    return []

  def abort(self) -> None:
    pass


class _TempRecorder(EnvRecorder):
  """``--live`` without ``--record``: the bags go to a temporary folder (``aslam_live_*``), removed when the run fails."""

  def __init__(self, env, name: str, envs, live_port: int):
    import tempfile

    self._tmp_root = Path(tempfile.mkdtemp(prefix="aslam_live_"))
    try:
      super().__init__(self._tmp_root, env, name, envs=envs, live=True, live_port=live_port)
    except BaseException:
      shutil.rmtree(self._tmp_root, ignore_errors=True)
      raise

  def abort(self) -> None:
    super().abort()
    shutil.rmtree(self._tmp_root, ignore_errors=True)


def open_recorder(
  root: Path | None, env, name: str, envs: Sequence[int] | None = None, live: bool = False, live_port: int = 8765
) -> EnvRecorder | _NoRecorder:
  """An ``EnvRecorder`` writing under ``root`` (and a live view on ``live_port`` with ``live``), or one that does
  nothing when ``root`` is None and ``live`` is off (with ``live`` alone the bags go to a temporary folder).
  Call ``close()`` at the end of the run and ``abort()`` when it fails."""
  if root is None and not live:
    return _NoRecorder()
  if root is None:
    return _TempRecorder(env, name, envs, live_port)
  return EnvRecorder(Path(root), env, name, envs=envs, live=live, live_port=live_port)
