"""The ROS 2 messages the project speaks, as Cyclone DDS ``IdlStruct`` types.

Each class mirrors one ROS 2 message field by field (same names, order and IDL types) and
carries the DDS type name that ``rmw_cyclonedds_cpp`` and ``rmw_fastrtps_cpp`` use: ROS type
``pkg/msg/T`` is DDS type ``pkg::msg::dds_::T_``. The structs are ``final`` (the default), so
``serialize()`` writes plain CDR (XCDR1, encapsulation ``00 01 00 00`` little endian) exactly as
a ROS 2 node does; tests/test_ros2_msgs.py checks every type byte for byte against rosbags'
independent CDR serializer and round-trips it back.

``ROS_TYPES`` maps each class to its ROS type name (for rosbag2 connections and rclpy).
"""

# no ``from __future__ import annotations``: cyclonedds reads the field types at class creation
import math
from dataclasses import dataclass, field

from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as t

__all__ = [
  "Time",
  "Header",
  "Vector3",
  "Point",
  "Quaternion",
  "Pose",
  "PoseWithCovariance",
  "PoseWithCovarianceStamped",
  "Twist",
  "TwistWithCovariance",
  "Transform",
  "TransformStamped",
  "TFMessage",
  "LaserScan",
  "Odometry",
  "MapMetaData",
  "OccupancyGrid",
  "Clock",
  "ROS_TYPES",
  "ros_type",
  "stamp",
  "stamp_seconds",
  "yaw_quaternion",
  "quaternion_yaw",
]


def _zeros36() -> list[float]:
  return [0.0] * 36


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
  """builtin_interfaces/msg/Time."""

  sec: t.int32 = 0
  nanosec: t.uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
  """std_msgs/msg/Header."""

  stamp: Time = field(default_factory=Time)
  frame_id: str = ""


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
  """geometry_msgs/msg/Vector3."""

  x: t.float64 = 0.0
  y: t.float64 = 0.0
  z: t.float64 = 0.0


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
  """geometry_msgs/msg/Point."""

  x: t.float64 = 0.0
  y: t.float64 = 0.0
  z: t.float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
  """geometry_msgs/msg/Quaternion (identity by default, as in ROS)."""

  x: t.float64 = 0.0
  y: t.float64 = 0.0
  z: t.float64 = 0.0
  w: t.float64 = 1.0


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
  """geometry_msgs/msg/Pose."""

  position: Point = field(default_factory=Point)
  orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
  """geometry_msgs/msg/PoseWithCovariance: 6x6 row-major over (x, y, z, roll, pitch, yaw)."""

  pose: Pose = field(default_factory=Pose)
  covariance: t.array[t.float64, 36] = field(default_factory=_zeros36)


@dataclass
class PoseWithCovarianceStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"):
  """geometry_msgs/msg/PoseWithCovarianceStamped."""

  header: Header = field(default_factory=Header)
  pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
  """geometry_msgs/msg/Twist."""

  linear: Vector3 = field(default_factory=Vector3)
  angular: Vector3 = field(default_factory=Vector3)


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
  """geometry_msgs/msg/TwistWithCovariance."""

  twist: Twist = field(default_factory=Twist)
  covariance: t.array[t.float64, 36] = field(default_factory=_zeros36)


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
  """geometry_msgs/msg/Transform."""

  translation: Vector3 = field(default_factory=Vector3)
  rotation: Quaternion = field(default_factory=Quaternion)


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
  """geometry_msgs/msg/TransformStamped: ``child_frame_id`` expressed in ``header.frame_id``."""

  header: Header = field(default_factory=Header)
  child_frame_id: str = ""
  transform: Transform = field(default_factory=Transform)


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
  """tf2_msgs/msg/TFMessage (the type of /tf and /tf_static)."""

  transforms: t.sequence[TransformStamped] = field(default_factory=list)


@dataclass
class LaserScan(IdlStruct, typename="sensor_msgs::msg::dds_::LaserScan_"):
  """sensor_msgs/msg/LaserScan: beam i at ``angle_min + i * angle_increment`` (rad, counter-clockwise
  from the x axis of ``header.frame_id``); REP 117: +inf no return, -inf too close, NaN invalid."""

  header: Header = field(default_factory=Header)
  angle_min: t.float32 = 0.0
  angle_max: t.float32 = 0.0
  angle_increment: t.float32 = 0.0
  time_increment: t.float32 = 0.0
  scan_time: t.float32 = 0.0
  range_min: t.float32 = 0.0
  range_max: t.float32 = 0.0
  ranges: t.sequence[t.float32] = field(default_factory=list)
  intensities: t.sequence[t.float32] = field(default_factory=list)


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
  """nav_msgs/msg/Odometry: pose in ``header.frame_id`` (odom), twist in ``child_frame_id`` (the base)."""

  header: Header = field(default_factory=Header)
  child_frame_id: str = ""
  pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)
  twist: TwistWithCovariance = field(default_factory=TwistWithCovariance)


@dataclass
class MapMetaData(IdlStruct, typename="nav_msgs::msg::dds_::MapMetaData_"):
  """nav_msgs/msg/MapMetaData: cell (0, 0) is at ``origin``; ``resolution`` m per cell."""

  map_load_time: Time = field(default_factory=Time)
  resolution: t.float32 = 0.0
  width: t.uint32 = 0
  height: t.uint32 = 0
  origin: Pose = field(default_factory=Pose)


@dataclass
class OccupancyGrid(IdlStruct, typename="nav_msgs::msg::dds_::OccupancyGrid_"):
  """nav_msgs/msg/OccupancyGrid: row-major ``data`` (rows along y), 0..100 occupancy %, -1 unknown.

  ROS declares ``int8[] data``; here it is ``byte`` (octet): the same bytes on the wire, but the
  XTypes type object then says TK_BYTE, which Cyclone DDS 0.10 (the DDS of ROS 2 Humble and Jazzy)
  knows, while TK_INT8 (XTypes 1.3) makes a 0.10 peer fail on discovery
  (tests/test_ros2_interop.py). Values are 0..255 here: -1 (unknown) reads 255;
  ``aslam.ros2.convert.grid_values`` gives the int8 view."""

  header: Header = field(default_factory=Header)
  info: MapMetaData = field(default_factory=MapMetaData)
  data: t.sequence[t.byte] = field(default_factory=list)


@dataclass
class Clock(IdlStruct, typename="rosgraph_msgs::msg::dds_::Clock_"):
  """rosgraph_msgs/msg/Clock (the type of /clock)."""

  clock: Time = field(default_factory=Time)


ROS_TYPES: dict[type, str] = {
  Time: "builtin_interfaces/msg/Time",
  Header: "std_msgs/msg/Header",
  Vector3: "geometry_msgs/msg/Vector3",
  Point: "geometry_msgs/msg/Point",
  Quaternion: "geometry_msgs/msg/Quaternion",
  Pose: "geometry_msgs/msg/Pose",
  PoseWithCovariance: "geometry_msgs/msg/PoseWithCovariance",
  PoseWithCovarianceStamped: "geometry_msgs/msg/PoseWithCovarianceStamped",
  Twist: "geometry_msgs/msg/Twist",
  TwistWithCovariance: "geometry_msgs/msg/TwistWithCovariance",
  Transform: "geometry_msgs/msg/Transform",
  TransformStamped: "geometry_msgs/msg/TransformStamped",
  TFMessage: "tf2_msgs/msg/TFMessage",
  LaserScan: "sensor_msgs/msg/LaserScan",
  Odometry: "nav_msgs/msg/Odometry",
  MapMetaData: "nav_msgs/msg/MapMetaData",
  OccupancyGrid: "nav_msgs/msg/OccupancyGrid",
  Clock: "rosgraph_msgs/msg/Clock",
}
"""Message class -> ROS 2 type name ``pkg/msg/T``."""


def ros_type(cls: type) -> str:
  """The ROS 2 type name of a message class (``ROS_TYPES``)."""
  try:
    return ROS_TYPES[cls]
  except KeyError:
    raise TypeError(f"{cls.__name__} is not one of aslam.ros2.msgs' message types") from None


def stamp(seconds: float) -> Time:
  """A Time from seconds (floor to whole seconds, the remainder in nanoseconds)."""
  if not math.isfinite(seconds) or seconds < 0:
    raise ValueError(f"a stamp needs finite seconds >= 0, got {seconds}")
  ns = round(seconds * 1e9)
  return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_seconds(time: Time) -> float:
  """Seconds of a Time."""
  return time.sec + time.nanosec * 1e-9


def yaw_quaternion(yaw: float) -> Quaternion:
  """The rotation by ``yaw`` about z."""
  return Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))


def quaternion_yaw(q: Quaternion) -> float:
  """Yaw (rotation about z) of a quaternion, in (-pi, pi]; exact for planar rotations."""
  return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))
