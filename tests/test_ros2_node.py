"""aslam ros2 explore's node: scan resampling, conversions, malformed input, the watchdog.

DDS traffic stays on this machine: every participant uses ``loopback_config()`` (the loopback
interface only, multicast off, peers 127.0.0.1) on a domain picked from the test's pid.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import threading
import time
from dataclasses import replace
from pathlib import Path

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


def _memory_cfg(**kw) -> ExploreConfig:
  """A node on the in-memory transport, whose shutdown twists need no spacing (``stop_twist_interval`` 0)."""
  return ExploreConfig(transport="memory", stop_twist_interval=0.0, **kw)


def _open_scan() -> M.LaserScan:
  r = np.full(128, LID.max_range, np.float32)
  r[20:40] = 2.5
  return make_scan(r, LID, 0.0)


def test_malformed_messages_are_dropped_and_counted(policy):
  tr = MemoryTransport()
  node = ExploreNode(_memory_cfg(), policy, tr, log=lambda s: None)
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
    sent = len(cmds)
    node.shutdown()
  # stop_twists (3) zero Twists; the watchdog thread may add one of its own meanwhile
  assert len(cmds) - sent >= 3 and set(cmds[sent:]) == {(0.0, 0.0)}, f"shutdown stops the robot: {cmds[sent:]}"


def test_safety_stop_and_speed_limits(policy):
  tr = MemoryTransport()
  node = ExploreNode(_memory_cfg(max_linear=0.05, max_angular=0.3, stop_distance=0.25), policy, tr, log=lambda s: None)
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
  node = ExploreNode(_memory_cfg(), policy, tr, log=lambda s: None)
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
  node = ExploreNode(_memory_cfg(odom_timeout=0.15), policy, tr, log=lambda s: None)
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


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
  """The shipped policy exported once (policy.onnx + policy.json); tests copy the folder before changing it."""
  pytest.importorskip("onnxruntime")
  from aslam.rl.export import export

  out = tmp_path_factory.mktemp("export")
  export("env1_uncertainty", out, onnx=True, torchscript=False, slim=False)
  return out


def _copy_export(exported: Path, dest: Path) -> Path:
  dest.mkdir(parents=True, exist_ok=True)
  for name in ("policy.onnx", "policy.json"):
    shutil.copy(exported / name, dest / name)
  return dest / "policy.onnx"


@pytest.mark.slow
def test_onnx_policy_matches_the_checkpoint(policy, exported, tmp_path):
  """The exported ONNX model with its GRU state gives the torch path's commands, step by step."""
  written = {"onnx": str(_copy_export(exported, tmp_path))}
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
  node = ExploreNode(_memory_cfg(odom_source="tf"), policy, tr, log=lambda s: None)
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


# --- issue 25: speed limits, stamps, oversized scans, untrusted policy files ----------------------


def _fake_policy(v_max: float, w_max: float = 1.0, out=(100.0, 100.0)):
  """An explorer whose network asks for ``out`` whatever it sees (a hostile or broken export)."""
  from aslam.ros2.policy import ExplorerPolicy
  from aslam.slam import SlamConfig
  from aslam.uncertainty import UncertaintyConfig

  return ExplorerPolicy(
    name="hostile/policy.onnx",
    lidar=LID,
    slam=SlamConfig(),
    uncertainty=UncertaintyConfig(),
    use_uncertainty=True,
    u_at_reset=0.0,
    obs_dim=130,
    v_max=v_max,
    w_max=w_max,
    _run=lambda obs, h: (np.array([out], np.float32), h),
    _h0=np.zeros((1, 1, 4), np.float32),
  )


@pytest.mark.parametrize("v_max", [math.inf, math.nan, 0.5, 100.0, 0.0, -1.0])
def test_a_policy_outside_the_nodes_speed_limits_is_refused(v_max):
  """Issue 25 item 2: policy.json's action_mapping.v_max = Infinity made the node publish 100 m/s; NaN was
  accepted too. The file's range must be finite, > 0 and within the node's limits (0.4 m/s, 1 rad/s)."""
  from aslam.safety import UserError

  with pytest.raises(UserError, match=r"hostile/policy\.onnx.*v_max"):
    ExploreNode(_memory_cfg(), _fake_policy(v_max), MemoryTransport(), log=lambda s: None)
  with pytest.raises(UserError, match="w_max"):
    ExploreNode(_memory_cfg(), _fake_policy(0.4, w_max=math.inf), MemoryTransport(), log=lambda s: None)


def _drive_once(cfg: ExploreConfig, pol, log=lambda s: None) -> tuple[float, float]:
  tr = MemoryTransport()
  node = ExploreNode(cfg, pol, tr, log=log)
  node.start()
  try:
    cmds = []
    tr.subscribe("/cmd_vel", M.Twist, RELIABLE_QOS, lambda m: cmds.append((m.linear.x, m.angular.z)))
    tr.publisher("/scan", M.LaserScan, SENSOR_QOS).publish(_open_scan())
    tr.publisher("/odom", M.Odometry, SENSOR_QOS).publish(_odom())
    node.tick()
    return cmds[-1]
  finally:
    node.shutdown()


def test_commands_are_clamped_to_the_nodes_own_limits():
  """A network asking for 100 m/s and 100 rad/s: the Twist is at most the node's limits. --max-linear 0.22
  (a TurtleBot3 Burger) clamps a 0.4 m/s policy to 0.22 and says so; a faster policy (0.5) needs the limit raised."""
  from aslam.safety import UserError

  free = _memory_cfg(stop_distance=0.0)
  assert _drive_once(free, _fake_policy(0.4)) == pytest.approx((0.4, 1.0))
  assert _drive_once(free, _fake_policy(0.3, 0.5)) == pytest.approx((0.3, 0.5))
  said = []
  assert _drive_once(replace(free, max_linear=0.22), _fake_policy(0.4), said.append) == pytest.approx((0.22, 1.0))
  assert any("clamped to --max-linear 0.22" in m for m in said)
  with pytest.raises(UserError, match="raise --max-linear to 0.5"):
    _drive_once(free, _fake_policy(0.5))
  assert _drive_once(replace(free, max_linear=0.5), _fake_policy(0.5)) == pytest.approx((0.5, 1.0))
  for bad in (math.inf, math.nan, 0.0, -0.1):
    with pytest.raises(ValueError, match="max_linear"):
      ExploreConfig(max_linear=bad)
  with pytest.raises(ValueError, match="rate"):
    ExploreConfig(rate=1e-300)
  for kw, name in (
    ({"stop_twists": 0}, "stop_twists"),
    ({"stop_twist_interval": -0.1}, "stop_twist_interval"),
    ({"stop_twist_interval": math.nan}, "stop_twist_interval"),
  ):
    with pytest.raises(ValueError, match=name):
      ExploreConfig(**kw)


def test_a_bad_stamp_is_dropped_and_the_node_goes_on(policy):
  """Issue 25 item 4: one LaserScan with header.stamp.sec = -5 stopped the explorer (exit status 2). It is
  dropped and counted like any malformed message (odometry and TF too), and the next valid scan drives."""
  tr = MemoryTransport()
  node = ExploreNode(_memory_cfg(), policy, tr, log=lambda s: None)
  node.start()
  try:
    cmds = []
    tr.subscribe("/cmd_vel", M.Twist, RELIABLE_QOS, lambda m: cmds.append((m.linear.x, m.angular.z)))
    scan, odom = tr.publisher("/scan", M.LaserScan, SENSOR_QOS), tr.publisher("/odom", M.Odometry, SENSOR_QOS)
    odom.publish(_odom())
    bad = _open_scan()
    bad.header.stamp.sec = -5
    scan.publish(bad)
    bad_odom = _odom(t=0.05)
    bad_odom.header.stamp.sec = -1
    odom.publish(bad_odom)
    node.tick()
    st = node.stats()
    assert st["scans"] == 0 and st["odom"] == 1 and st["dropped"] == {"scan_stamp": 1, "odom_stamp": 1}
    for k in range(3):  # the node goes on
      s = _open_scan()
      s.header.stamp = M.stamp(0.1 * (k + 1))
      scan.publish(s)
      odom.publish(_odom(0.01 * k, t=0.1 * (k + 1)))
      node.tick()
    assert node.stats()["slam_steps"] == 2 and cmds[-1][0] > 0
  finally:
    node.shutdown()


def test_an_oversized_scan_is_dropped_before_it_is_processed(policy):
  """Issue 25 (low): a 300 k beam LaserScan was resampled (memory doubled, the loop stalled). Scans beyond
  max_scan_beams (8192) are dropped and counted without an array being made of them."""
  tr = MemoryTransport()
  node = ExploreNode(_memory_cfg(), policy, tr, log=lambda s: None)
  node.start()
  try:
    n = 300_000
    big = _scan(n=n, ranges=np.ones(n, np.float32))
    t0 = time.monotonic()
    node.on_scan(big)
    assert time.monotonic() - t0 < 0.05 and node.stats()["dropped"] == {"scan_size": 1} and node.stats()["scans"] == 0
    node.on_scan(_scan(n=360, ranges=np.ones(360, np.float32)))  # an LDS-01 scan still passes
    assert node.stats()["scans"] == 1
  finally:
    node.shutdown()
  with pytest.raises(ValueError, match="max_scan_beams"):
    ExploreConfig(max_scan_beams=1)


def _explore_cli(args: list[str]) -> tuple[int, str]:
  """``aslam ros2 explore ...`` in-process: (exit status, stderr)."""
  import contextlib
  import io

  from aslam.cli import main

  err = io.StringIO()
  with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as e:
    main(["ros2", "explore", "--transport", "memory", "--duration", "0.2", *args])  # the later flag wins
  return e.value.code, err.getvalue()


def test_explore_refuses_an_export_whose_policy_json_sets_an_infinite_speed(exported, tmp_path):
  """Issue 25 item 2, as reported: ``v_max = Infinity`` in policy.json: one line naming the file, status 2, no node."""
  onnx = _copy_export(exported, tmp_path / "inf")
  meta = json.loads(onnx.with_name("policy.json").read_text())
  meta["action_mapping"]["v_max"] = float("inf")
  onnx.with_name("policy.json").write_text(json.dumps(meta))  # json writes Infinity
  code, err = _explore_cli(["--policy", str(onnx)])
  assert code == 2 and len(err.strip().splitlines()) == 1 and str(onnx.with_name("policy.json")) in err and "v_max" in err, err


def _meta_edit(meta: dict, keys: str, value) -> dict:
  *path, last = keys.split(".")
  d = meta
  for k in path:
    d = d[k]
  d[last] = value
  return meta


@pytest.mark.parametrize(
  ("keys", "value", "needle"),
  [
    ("hidden.size", 10_000_000, "hidden.size"),
    ("hidden.layers", 0, "hidden.layers"),
    ("lidar.n_beams", -5, "lidar.n_beams"),
    ("lidar.n_beams", 0, "lidar.n_beams"),
    ("lidar.n_beams", "128", "lidar.n_beams"),
    ("lidar.n_beams", True, "lidar.n_beams"),
    ("lidar.fov", float("nan"), "lidar.fov"),
    ("lidar.max_range", 1e308, "lidar.max_range"),
    ("obs_dim", 131, "obs_dim"),
    ("variant", "<script>", "variant"),
    ("action_mapping.w_max", float("nan"), "w_max"),
  ],
)
def test_absurd_policy_json_values_are_refused_naming_the_file(exported, tmp_path, keys, value, needle):
  """Issue 25 (low): absurd policy.json values gave a traceback or started anyway; each is refused naming the file."""
  from aslam.safety import UserError

  onnx = _copy_export(exported, tmp_path)
  meta = _meta_edit(json.loads(onnx.with_name("policy.json").read_text()), keys, value)
  onnx.with_name("policy.json").write_text(json.dumps(meta))
  with pytest.raises(UserError, match=needle) as e:
    ExploreNode(_memory_cfg(), load_explorer(onnx), MemoryTransport(), log=lambda s: None)
  assert "policy" in str(e.value)


@pytest.mark.parametrize("kind", ["empty", "truncated", "garbage", "deep_json", "list_json", "huge_json"])
def test_a_corrupt_export_gives_one_line_naming_the_file(exported, tmp_path, kind):
  """Issue 25 (low): a corrupt, empty or truncated .onnx, or a policy.json nested too deeply or not an object:
  ``aslam ros2 explore`` gives one line naming the file and status 2."""
  onnx = _copy_export(exported, tmp_path)
  meta = onnx.with_name("policy.json")
  bad = {"empty": onnx, "truncated": onnx, "garbage": onnx}.get(kind, meta)
  if kind == "empty":
    onnx.write_bytes(b"")
  elif kind == "truncated":
    onnx.write_bytes(onnx.read_bytes()[:4000])
  elif kind == "garbage":
    onnx.write_bytes(os.urandom(20000))
  elif kind == "deep_json":
    meta.write_text("[" * 100_000 + "]" * 100_000)
  elif kind == "list_json":
    meta.write_text("[1, 2, 3]")
  else:
    meta.write_text(" " * (2 << 20) + "{}")
  code, err = _explore_cli(["--policy", str(onnx)])
  assert code == 2 and len(err.strip().splitlines()) == 1 and str(bad) in err, err


# --- issue 25 item 3: DDS on one interface ----------------------------------------------------------


def _udp_sockets_of_this_process() -> list[tuple[str, int, str]]:
  """(address, port, device) of every UDP socket of this process: /proc/self/net/udp{,6} by inode, the
  device from SO_BINDTODEVICE ('' when not confined)."""
  import socket
  import struct

  fds = {}
  for fd in os.listdir("/proc/self/fd"):
    try:
      t = os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
      continue
    if t.startswith("socket:["):
      fds[t[8:-1]] = int(fd)
  out = []
  for proto in ("udp", "udp6"):
    for line in open(f"/proc/self/net/{proto}").read().splitlines()[1:]:
      f = line.split()
      if f[9] not in fds:
        continue
      hexaddr, hexport = f[1].split(":")
      addr = socket.inet_ntoa(struct.pack("<I", int(hexaddr, 16))) if len(hexaddr) == 8 else ("::" if int(hexaddr, 16) == 0 else hexaddr)
      s = socket.socket(fileno=os.dup(fds[f[9]]))
      try:
        dev = s.getsockopt(socket.SOL_SOCKET, socket.SO_BINDTODEVICE, 16).rstrip(b"\0").decode()
      finally:
        s.close()
      out.append((addr, int(hexport, 16), dev))
  return out


def test_every_dds_socket_is_confined_to_the_loopback_interface():
  """Issue 25 item 3: with the loopback configuration ``ss -tulpn`` showed UDP 0.0.0.0:7410 / 7411 (Cyclone binds
  its receiving sockets to the wildcard address whatever its configuration says). Now every socket the transport
  opens is on 127.0.0.1 or confined to 'lo' (ss: 0.0.0.0%lo): none listens on 0.0.0.0 for every interface."""
  before = {(a, p) for a, p, _ in _udp_sockets_of_this_process()}
  tr = CycloneTransport(100 + (os.getpid() + 53) % 100)  # the nodes' default: --dds-interface lo
  try:
    tr.publisher("/cmd_vel", M.Twist, RELIABLE_QOS).publish(M.Twist())
    mine = [s for s in _udp_sockets_of_this_process() if (s[0], s[1]) not in before]
    assert len(mine) >= 2 and tr.interface == ("lo", "127.0.0.1"), mine
    assert all(a == "127.0.0.1" or dev == "lo" for a, _, dev in mine), f"a DDS socket listens beyond loopback: {mine}"
    ss = shutil.which("ss")
    if ss:
      import subprocess

      lines = [ln for ln in subprocess.run([ss, "-uanp"], capture_output=True, text=True).stdout.splitlines() if f"pid={os.getpid()}," in ln]
      local = [ln.split()[3] for ln in lines]  # State Recv-Q Send-Q Local Peer Process
      assert local and not any(a.startswith(("0.0.0.0:", "*:", "[::]:")) for a in local), local
  finally:
    tr.close()


def test_a_confined_socket_gets_nothing_from_other_interfaces():
  """What the confinement does, on a socket of our own bound to 0.0.0.0: a datagram to this machine's other
  address (when it has one) is not delivered, one to 127.0.0.1 is."""
  import socket

  from aslam.ros2.transport import _interface_address, confine_sockets

  other = next((a for _, n in socket.if_nameindex() if n != "lo" and (a := _interface_address(n)) and not a.startswith("127.")), None)
  rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
  rx.bind(("0.0.0.0", 0))
  rx.settimeout(0.3)
  try:
    inode = str(os.fstat(rx.fileno()).st_ino)
    assert confine_sockets({inode}, "lo", "127.0.0.1") == [("0.0.0.0", rx.getsockname()[1])]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
      if other is not None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as free:  # the control: an unconfined socket gets it
          free.bind(("0.0.0.0", 0))
          free.settimeout(1.0)
          tx.sendto(b"from outside", (other, free.getsockname()[1]))
          assert free.recvfrom(64)[0] == b"from outside"
        tx.sendto(b"from outside", (other, rx.getsockname()[1]))
        with pytest.raises(TimeoutError):
          rx.recvfrom(64)
      tx.sendto(b"local", ("127.0.0.1", rx.getsockname()[1]))
      assert rx.recvfrom(64)[0] == b"local"
  finally:
    rx.close()


def test_the_dds_interface_is_an_explicit_option():
  """--dds-interface takes a name or an IPv4 address of this machine; anything else is one clear error;
  a non-loopback interface gets a configuration on that interface alone (ROS 2's multicast discovery)."""
  import socket

  from aslam.ros2.sim_node import SimRos2Config
  from aslam.ros2.transport import interface_config, resolve_interface
  from aslam.safety import UserError

  assert ExploreConfig().dds_interface == "lo" and SimRos2Config().dds_interface == "lo"
  assert resolve_interface("lo") == ("lo", "127.0.0.1") and resolve_interface("127.0.0.1") == ("lo", "127.0.0.1")
  with pytest.raises(UserError, match="no interface of this machine"):
    resolve_interface("wlan9")
  with pytest.raises(UserError, match="no interface of this machine"):
    resolve_interface("10.255.255.254")
  assert interface_config("lo") == loopback_config()
  other = [n for _, n in socket.if_nameindex() if n != "lo"]
  if other:
    cfg = interface_config(other[0])
    assert f"<NetworkInterface name='{other[0]}'/>" in cfg and "127.0.0.1" not in cfg


def test_explore_checks_its_outputs_and_numbers_before_it_starts(tmp_path):
  """Issue 25 (low): ``--stats-out`` was checked only after the run; absurd rates gave tracebacks."""
  blocker = tmp_path / "file"
  blocker.write_text("x")
  for args, needle in (
    (["--stats-out", str(blocker / "stats.json")], "--stats-out"),
    (["--rate", "1e-300"], "rate"),
    (["--duration", "nan"], "--duration"),
    (["--grid-size", "100000", "100000"], "grid_size"),
    (["--max-linear", "inf"], "max_linear"),
  ):
    code, err = _explore_cli(args)
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, (args, err)
