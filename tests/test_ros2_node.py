"""aslam ros2 explore's node: scan resampling, conversions, malformed input, the watchdog.

DDS traffic stays on this machine: every participant uses ``loopback_config()`` (the loopback
interface only, multicast off, peers 127.0.0.1) on a domain picked from the test's pid.
"""

from __future__ import annotations

import math
import os
import threading
import time

import numpy as np
import pytest

from aslam.lidar import LidarConfig
from aslam.ros2 import msgs as M
from aslam.ros2.convert import MalformedMessage, ScanResampler, between, compose, grid_values, make_scan, map_to_odom, occupancy_grid, odometry_pose
from aslam.ros2.explore import ExploreConfig, ExploreNode
from aslam.ros2.policy import load_explorer
from aslam.ros2.transport import RELIABLE_QOS, SENSOR_QOS, CycloneTransport, MemoryTransport, dds_topic, loopback_config

LID = LidarConfig()


def _scan(n=360, a0=0.0, a1=None, ranges=None, rmin=0.12, rmax=3.5, intensities=None) -> M.LaserScan:
  inc = 2 * math.pi / n
  a1 = a0 + inc * (n - 1) if a1 is None else a1
  r = np.full(n, 0.0, np.float32) if ranges is None else np.asarray(ranges, np.float32)
  return M.LaserScan(
    angle_min=a0, angle_max=a1, angle_increment=inc, range_min=rmin, range_max=rmax, ranges=r.tolist(), intensities=intensities or []
  )


def _odom(x=0.0, y=0.0, yaw=0.0, t=0.0) -> M.Odometry:
  return M.Odometry(
    header=M.Header(stamp=M.stamp(t), frame_id="odom"),
    child_frame_id="base_footprint",
    pose=M.PoseWithCovariance(pose=M.Pose(position=M.Point(x=x, y=y), orientation=M.yaw_quaternion(yaw))),
  )


# --- conversions ------------------------------------------------------------------------------


def test_lds_scan_resamples_to_the_policy_beams():
  """A TurtleBot3 LDS-01 scan (360 beams over 0..2pi, 0 = no echo) -> 128 beams over the front 180 deg."""
  r = np.zeros(360, np.float32)  # no echo anywhere
  r[30] = 1.234  # a wall 30 deg to the left
  r[355] = 0.05  # closer than the LDS's range_min: invalid -> no return
  r[300] = np.nan
  r[310] = np.inf
  r[90:100] = 4.0  # beyond range_max (3.5): no return
  out = ScanResampler(LID)(_scan(ranges=r))
  assert out.shape == (128,) and out.dtype == np.float32
  ang = ScanResampler(LID).angles
  j = int(np.abs(ang - math.radians(30)).argmin())
  assert out[j] == pytest.approx(1.23, abs=1e-6), "the hit lands on the policy beam nearest 30 deg, quantized to 0.01 m"
  others = np.delete(out, j)
  assert np.all(others == LID.max_range), "no echo, NaN, +inf and out-of-range all read the training's no-return (max_range)"
  # -inf (REP 117: too close) reads min_range; values above the policy's max clamp to it
  r2 = np.zeros(360, np.float32)
  r2[0] = -np.inf
  out2 = ScanResampler(LID)(_scan(ranges=r2))
  assert out2[64] == LID.min_range or out2[63] == LID.min_range


def test_scan_angle_offset_and_direction():
  """A scan from -pi..pi (another driver's convention) and a lidar mounted rotated by pi."""
  n = 720
  inc = 2 * math.pi / n
  r = np.full(n, np.inf, np.float32)
  r[int(round((math.radians(-45) + math.pi) / inc))] = 2.0  # 45 deg to the right
  s = M.LaserScan(angle_min=-math.pi, angle_max=-math.pi + inc * (n - 1), angle_increment=inc, range_min=0.1, range_max=12.0, ranges=r.tolist())
  res = ScanResampler(LID)
  out = res(s)
  j = int(np.argmin(out))
  assert abs(res.angles[j] - math.radians(-45)) < math.radians(1.5)
  rot = ScanResampler(LID, angle_offset=math.pi)(s)  # the same obstacle now 135 deg to the left: outside the front half
  assert np.all(rot == LID.max_range)


@pytest.mark.parametrize(
  "bad, reason",
  [
    (dict(ranges=np.ones(100)), "length"),
    (dict(intensities=[1.0] * 5), "length"),
    (dict(ranges=np.r_[np.ones(359), -1.0]), "negative"),
    (dict(a0=float("nan")), "geometry"),
    (dict(rmin=2.0, rmax=1.0), "geometry"),
  ],
)
def test_malformed_scans_raise_with_a_reason(bad, reason):
  kw = dict(ranges=np.ones(360))
  kw.update(bad)
  with pytest.raises(MalformedMessage) as e:
    ScanResampler(LID)(_scan(**kw))
  assert e.value.reason == reason


def test_narrow_scan_is_dropped_unless_partial_fov_is_allowed():
  n = 91  # 90 deg in front only
  inc = math.radians(1)
  s = M.LaserScan(angle_min=-math.pi / 4, angle_max=math.pi / 4, angle_increment=inc, range_min=0.1, range_max=10, ranges=[1.0] * n)
  with pytest.raises(MalformedMessage, match="fov"):
    ScanResampler(LID)(s)
  out = ScanResampler(LID, allow_partial_fov=True)(s)
  front = np.abs(ScanResampler(LID).angles) <= math.pi / 4
  assert np.all(out[front] == 1.0) and np.all(out[~front] == LID.max_range)


def test_sim_scan_message_round_trips_through_the_resampler():
  rng = np.random.default_rng(0)
  r = np.round(rng.uniform(0.1, 10.0, 128), 2).astype(np.float32)
  r[::7] = LID.max_range
  msg = make_scan(r, LID, 1.5)
  assert np.isinf(np.asarray(msg.ranges)[::7]).all(), "no return goes out as +inf (REP 117)"
  np.testing.assert_allclose(ScanResampler(LID)(M.LaserScan.deserialize(msg.serialize())), r, atol=1e-5)


def test_odometry_pose_and_map_to_odom():
  p = odometry_pose(_odom(1.0, 2.0, 0.5))
  np.testing.assert_allclose(p, [1.0, 2.0, 0.5])
  bad = _odom()
  bad.pose.pose.orientation.w = 2.0
  with pytest.raises(MalformedMessage, match="quaternion"):
    odometry_pose(bad)
  bad.pose.pose.orientation.w, bad.pose.pose.position.x = 1.0, float("nan")
  with pytest.raises(MalformedMessage, match="nonfinite"):
    odometry_pose(bad)
  map_base, odom_base = np.array([3.0, -1.0, 2.0]), np.array([0.5, 0.2, -0.4])
  t = map_to_odom(map_base, odom_base)
  np.testing.assert_allclose(compose(t, odom_base), map_base, atol=1e-12)
  np.testing.assert_allclose(compose(odom_base, between(odom_base, map_base)), map_base, atol=1e-12)


def test_occupancy_grid_layout():
  lo = np.zeros((3, 4), np.float32)
  lo[0, 1] = 5.0  # row 0 (lowest y), column 1
  lo[2, 3] = -5.0
  og = occupancy_grid(lo, (-1.0, 2.0), 0.1, 3.0)
  assert (og.info.width, og.info.height) == (4, 3) and og.info.resolution == pytest.approx(0.1)
  assert (og.info.origin.position.x, og.info.origin.position.y) == (-1.0, 2.0)
  d = grid_values(og)
  assert d.shape == (3, 4) and d.dtype == np.int8
  assert d[0, 1] == 99 and d[2, 3] == 1 and (d == -1).sum() == 10
  assert M.OccupancyGrid.deserialize(og.serialize()).data == og.data


def test_topic_names_and_loopback_config():
  assert dds_topic("/scan") == "rt/scan" and dds_topic("/tb3_0/cmd_vel") == "rt/tb3_0/cmd_vel"
  with pytest.raises(ValueError, match="absolute"):
    dds_topic("scan")
  cfg = loopback_config()
  assert "127.0.0.1" in cfg and "<AllowMulticast>false</AllowMulticast>" in cfg and "<Peer address='127.0.0.1'/>" in cfg


# --- the node ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def policy():
  return load_explorer("env1_uncertainty")


def _open_scan() -> M.LaserScan:
  r = np.full(128, LID.max_range, np.float32)
  r[20:40] = 2.5
  return make_scan(r, LID, 0.0)


def test_malformed_messages_are_dropped_and_counted(policy):
  tr = MemoryTransport()
  node = ExploreNode(ExploreConfig(transport="memory"), policy, tr, log=lambda s: None)
  node.start()
  try:
    cmds = []
    tr.subscribe("/cmd_vel", M.Twist, RELIABLE_QOS, lambda m: cmds.append((m.linear.x, m.angular.z)))
    scan = tr.publisher("/scan", M.LaserScan, SENSOR_QOS)
    odom = tr.publisher("/odom", M.Odometry, SENSOR_QOS)
    good = _open_scan()
    bad_len = _scan(ranges=np.ones(100))
    bad_neg = _scan(ranges=np.r_[np.ones(359), -0.5])
    bad_nan = _scan(ranges=np.ones(360))
    bad_nan.angle_increment = float("nan")
    bad_odom = _odom()
    bad_odom.pose.pose.position.y = float("nan")
    for m in (bad_len, bad_neg, bad_nan):
      scan.publish(m)
    odom.publish(bad_odom)
    tr.inject("/scan", good.serialize()[:40])  # truncated CDR
    tr.inject("/odom", b"\x00\x01\x00\x00\xff")
    node.tick()
    st = node.stats()
    assert st["scans"] == 0 and st["odom"] == 0, "nothing malformed is used"
    assert st["dropped"] == {"scan_length": 1, "scan_negative": 1, "scan_geometry": 1, "odom_nonfinite": 1, "decode": 2}
    assert cmds and cmds[-1] == (0.0, 0.0), "no valid input: the robot is held"
    # valid input afterwards drives the robot: the node survived
    for k in range(5):
      scan.publish(good)
      odom.publish(_odom(0.02 * k, t=0.1 * k))
      node.tick()
    st = node.stats()
    assert st["slam_steps"] == 4 and st["scans"] == 5
    assert cmds[-1][0] > 0.0, "the policy drives forward in open space"
    assert st["pose"] is not None and all(math.isfinite(v) for v in st["pose"])
  finally:
    node.shutdown()
  assert cmds[-1] == (0.0, 0.0), "shutdown stops the robot"


def test_safety_stop_and_speed_limits(policy):
  tr = MemoryTransport()
  node = ExploreNode(ExploreConfig(transport="memory", max_linear=0.05, max_angular=0.3, stop_distance=0.25), policy, tr, log=lambda s: None)
  node.start()
  try:
    cmds = []
    tr.subscribe("/cmd_vel", M.Twist, RELIABLE_QOS, lambda m: cmds.append((m.linear.x, m.angular.z)))
    scan, odom = tr.publisher("/scan", M.LaserScan, SENSOR_QOS), tr.publisher("/odom", M.Odometry, SENSOR_QOS)
    scan.publish(_open_scan())
    odom.publish(_odom())
    node.tick()
    assert 0.0 < cmds[-1][0] <= 0.05 and abs(cmds[-1][1]) <= 0.3
    r = np.full(128, LID.max_range, np.float32)
    r[64] = 0.2  # straight ahead, closer than stop_distance
    scan.publish(make_scan(r, LID, 0.1))
    odom.publish(_odom(t=0.1))
    node.tick()
    assert cmds[-1][0] == 0.0 and node.stats()["safety_stops"] == 1
  finally:
    node.shutdown()


def test_odometry_is_taken_at_the_scan_stamp(policy):
  tr = MemoryTransport()
  node = ExploreNode(ExploreConfig(transport="memory"), policy, tr, log=lambda s: None)
  node.start()
  try:
    scan, odom = tr.publisher("/scan", M.LaserScan, SENSOR_QOS), tr.publisher("/odom", M.Odometry, SENSOR_QOS)
    for k in range(3):
      odom.publish(_odom(x=0.1 * k, yaw=0.2 * k, t=10.0 + 0.1 * k))
    np.testing.assert_allclose(node.odom_at(10.05), compose(np.array([0.0, 0.0, 0.0]), 0.5 * between(np.zeros(3), np.array([0.1, 0, 0.2]))))
    np.testing.assert_allclose(node.odom_at(99.0), [0.2, 0.0, 0.4], atol=1e-12)  # outside the buffer: the newest
    s = _open_scan()
    s.header.stamp = M.stamp(10.15)
    scan.publish(s)
    node.tick()
    assert node.stats()["pose"][0] == pytest.approx(0.15, abs=1e-3), "the run starts at the odometry of the scan's time"
    x0, y0 = node._slam.grid_origin
    assert node._slam.logodds.shape[1:] == (200, 200) and x0 == pytest.approx(0.15 - 10.0) and y0 == pytest.approx(-10.0), "centred on the start"
  finally:
    node.shutdown()


def test_stale_odometry_stops_the_robot(policy):
  tr = MemoryTransport()
  node = ExploreNode(ExploreConfig(transport="memory", odom_timeout=0.15), policy, tr, log=lambda s: None)
  node.start()
  try:
    cmds = []
    tr.subscribe("/cmd_vel", M.Twist, RELIABLE_QOS, lambda m: cmds.append((m.linear.x, m.angular.z)))
    scan, odom = tr.publisher("/scan", M.LaserScan, SENSOR_QOS), tr.publisher("/odom", M.Odometry, SENSOR_QOS)
    scan.publish(_open_scan())
    odom.publish(_odom())
    node.tick()
    assert cmds[-1][0] > 0
    time.sleep(0.3)  # scans keep coming, odometry does not
    scan.publish(_open_scan())
    assert cmds[-1] == (0.0, 0.0), "the watchdog already stopped the robot"
    node.tick()
    assert cmds[-1] == (0.0, 0.0) and node.stats()["stale_stops"] == 1 and node.stats()["slam_steps"] == 0
  finally:
    node.shutdown()


def _domain() -> int:
  return 100 + os.getpid() % 100


@pytest.mark.slow
def test_stale_scans_give_a_zero_twist_within_half_a_second(policy):
  """Scan and odometry at 10 Hz over DDS (loopback), the node running at 10 Hz; the scans stop:
  the first zero Twist follows within 0.5 s."""
  tr = CycloneTransport(_domain(), loopback_config())
  node = ExploreNode(ExploreConfig(), policy, tr, log=lambda s: None)
  got: list[tuple[float, float, float]] = []
  tr.subscribe("/cmd_vel", M.Twist, RELIABLE_QOS, lambda m: got.append((time.monotonic(), m.linear.x, m.angular.z)))
  scan, odom = tr.publisher("/scan", M.LaserScan, SENSOR_QOS), tr.publisher("/odom", M.Odometry, SENSOR_QOS)
  node.start()
  runner = threading.Thread(target=node.run, kwargs={"duration": 6.0}, daemon=True)
  stop_odom = threading.Event()

  def odom_loop():
    k = 0
    while not stop_odom.is_set():
      odom.publish(_odom(t=0.1 * k))
      k += 1
      time.sleep(0.1)

  feeder = threading.Thread(target=odom_loop, daemon=True)
  try:
    feeder.start()
    runner.start()
    s = _open_scan()
    for _ in range(20):
      scan.publish(s)
      time.sleep(0.1)
    t_stop = time.monotonic()
    time.sleep(1.0)
    moving = [g for g in got if g[0] < t_stop and g[1] > 0]
    assert len(moving) >= 5, f"the node drove while scans came ({len(got)} commands)"
    zeros = [g for g in got if g[0] >= t_stop and g[1] == 0.0 and g[2] == 0.0]
    assert zeros, "a zero Twist after the scans stopped"
    assert zeros[0][0] - t_stop <= 0.5, f"zero Twist {zeros[0][0] - t_stop:.3f} s after the last scan"
    assert all(g[1] == 0.0 for g in got if g[0] >= zeros[0][0]), "and nothing but zero after it"
    assert node.stats()["stale_stops"] >= 1
  finally:
    node.stop()
    stop_odom.set()
    runner.join(timeout=5.0)
    feeder.join(timeout=2.0)
    tr.close()
  assert not runner.is_alive()


def test_onnx_policy_matches_the_checkpoint(policy, tmp_path):
  """The exported ONNX model with its GRU state gives the torch path's commands, step by step."""
  pytest.importorskip("onnxruntime")
  from aslam.rl.export import export

  written = export("env1_uncertainty", tmp_path, onnx=True, torchscript=False, slim=False)
  onnx = load_explorer(written["onnx"])
  assert (onnx.obs_dim, onnx.use_uncertainty, onnx.lidar.n_beams) == (policy.obs_dim, True, 128)
  rng = np.random.default_rng(0)
  policy.reset()
  onnx.reset()
  for _ in range(5):
    obs = np.r_[rng.uniform(0.1, 10.0, 128), rng.uniform(-3, 3), rng.uniform(0, 1)].astype(np.float32)
    np.testing.assert_allclose(onnx.step(obs), policy.step(obs), atol=1e-5)
  policy.reset()
  (tmp_path / "policy.json").unlink()
  with pytest.raises(FileNotFoundError, match="policy.json"):
    load_explorer(written["onnx"])


def test_odometry_from_tf(policy):
  """odom_source 'tf': the odom -> base_footprint transform on /tf drives the SLAM; other frames are ignored."""
  from aslam.ros2.convert import transform
  from aslam.ros2.transport import TF_QOS

  tr = MemoryTransport()
  node = ExploreNode(ExploreConfig(transport="memory", odom_source="tf"), policy, tr, log=lambda s: None)
  node.start()
  try:
    scan, tf = tr.publisher("/scan", M.LaserScan, SENSOR_QOS), tr.publisher("/tf", M.TFMessage, TF_QOS)
    for k in range(3):
      scan.publish(_open_scan())
      other = transform("map", "odom", np.array([5.0, 5.0, 1.0]), 0.1 * k)
      tf.publish(M.TFMessage(transforms=[other, transform("odom", "base_footprint", np.array([0.05 * k, 0.0, 0.0]), 0.1 * k)]))
      node.tick()
    st = node.stats()
    assert st["odom"] == 3 and st["slam_steps"] == 2
    assert st["pose"][0] == pytest.approx(0.1, abs=0.05), "the SLAM follows the TF odometry"
  finally:
    node.shutdown()


def test_rclpy_message_copy_round_trips():
  """RclpyTransport's field-by-field copies, against stand-ins for rclpy message classes."""
  import dataclasses

  from aslam.ros2 import transport as T

  made: dict[str, type] = {}

  def standin(name: str) -> type:
    if name not in made:
      ours = {v: k for k, v in M.ROS_TYPES.items()}[name]

      def init(self, ours=ours):
        for f in dataclasses.fields(ours):
          sub = getattr(ours(), f.name)
          setattr(self, f.name, standin(M.ros_type(type(sub)))() if dataclasses.is_dataclass(sub) else sub)

      made[name] = type(name.split("/")[-1], (), {"__init__": init, "get_fields_and_field_types": staticmethod(lambda: {})})
    return made[name]

  orig = T._rclpy_class
  T._rclpy_class = standin
  try:
    msg = M.TFMessage(transforms=[M.TransformStamped(header=M.Header(stamp=M.stamp(1.5), frame_id="odom"), child_frame_id="base")])
    scan = M.LaserScan(header=M.Header(frame_id="s"), angle_min=-1.0, ranges=[1.0, 2.0], intensities=[])
    grid = M.OccupancyGrid(data=[0, 100, 255])
    for m in (msg, scan, M.Odometry(child_frame_id="b"), grid):
      r = T._to_rclpy(m, standin(M.ros_type(type(m))))
      assert type(r).__name__ == type(m).__name__
      if m is grid:
        assert r.data == [0, 100, -1], "int8 on the rclpy side"
      back = T._from_rclpy(r, type(m))
      assert back.serialize() == m.serialize()
  finally:
    T._rclpy_class = orig


def test_cyclone_participants_use_the_loopback_interface_only(tmp_path):
  """Cyclone's own trace of a participant made with loopback_config(): the one interface it selects
  is the loopback one, its address 127.0.0.1, multicast off."""
  log = tmp_path / "cyclone.log"
  cfg = loopback_config().replace("</Discovery>", f"</Discovery><Tracing><Verbosity>config</Verbosity><OutputFile>{log}</OutputFile></Tracing>")
  tr = CycloneTransport(100 + (os.getpid() + 71) % 100, cfg)
  try:
    tr.publisher("/cmd_vel", M.Twist, RELIABLE_QOS).publish(M.Twist())
  finally:
    tr.close()
  text = log.read_text()
  sel = [ln for ln in text.splitlines() if "selected interfaces:" in ln]
  assert sel and all("lo (" in ln and ln.count("(index") == 1 for ln in sel), sel
  assert "ownip: udp/127.0.0.1" in text
  assert "AllowMulticast/#text: false" in text
