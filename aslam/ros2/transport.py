"""One publish/subscribe interface over ROS 2's wire, with or without a ROS installation.

``Transport`` is what the nodes use: ``publisher(topic, type, qos)`` and ``subscribe(topic,
type, qos, callback)``. Implementations:

- ``CycloneTransport`` (default): speaks DDS directly through the ``cyclonedds`` package, as
  ``rmw_cyclonedds_cpp`` does: ROS topic ``/x`` is DDS topic ``rt/x``, the types are those of
  ``aslam.ros2.msgs`` (DDS names ``pkg::msg::dds_::T_``, plain CDR / XCDR1), QoS as ROS sets it
  (``QosProfile``). DDS runs on one network interface (``interface``, the nodes'
  ``--dds-interface``): loopback by default (``loopback_config()``: multicast off, unicast
  discovery of peers on 127.0.0.1), or the robot's network when deploying
  (``interface_config()``: that interface only, multicast discovery as ROS 2 does). Cyclone
  binds its receiving sockets to 0.0.0.0 whatever its configuration says (ddsi_udp.c), so
  every socket it opens is then confined to the interface with SO_BINDTODEVICE
  (``confine_sockets``): a datagram that arrives on another interface is not delivered. If
  that fails the transport is refused. ``interface='any'``: Cyclone's own choice (or
  ``CYCLONEDDS_URI``), every interface. Nothing leaves the machine unless the user asks.
- ``RclpyTransport``: through rclpy, where a ROS 2 installation is sourced (``rclpy`` imports).
- ``MemoryTransport``: in-process, every message serialized to CDR and decoded again on the
  way (tests of the nodes' logic without DDS; ``inject`` delivers raw bytes).

Subscriptions decode each sample separately: a sample that fails to decode is dropped and
reported to ``on_error`` (the node counts it), never raised into the transport's thread.
"""

from __future__ import annotations

import os
import re
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from aslam.ros2.msgs import OccupancyGrid, ros_type
from aslam.safety import UserError

__all__ = [
  "QosProfile",
  "SENSOR_QOS",
  "RELIABLE_QOS",
  "TF_QOS",
  "LATCHED_QOS",
  "Publisher",
  "Transport",
  "CycloneTransport",
  "MemoryTransport",
  "RclpyTransport",
  "confine_sockets",
  "dds_topic",
  "interface_config",
  "loopback_config",
  "make_transport",
  "resolve_interface",
]


@dataclass(frozen=True)
class QosProfile:
  """The QoS settings ROS 2 exposes (a subset of DDS's)."""

  reliable: bool = True
  """RELIABLE (True) or BEST_EFFORT delivery."""
  depth: int = 10
  """KEEP_LAST history depth."""
  transient_local: bool = False
  """TRANSIENT_LOCAL durability: late joiners get the last ``depth`` samples (latched topics)."""


SENSOR_QOS = QosProfile(reliable=False, depth=5)
"""rclcpp's SensorDataQoS: best effort, keep last 5, volatile (/scan, /odom subscriptions)."""
RELIABLE_QOS = QosProfile(reliable=True, depth=10)
"""ROS 2's default: reliable, keep last 10, volatile (/cmd_vel, /odom, /pose, /clock)."""
TF_QOS = QosProfile(reliable=True, depth=100)
"""tf2's /tf: reliable, keep last 100, volatile."""
LATCHED_QOS = QosProfile(reliable=True, depth=1, transient_local=True)
"""/map and /tf_static: reliable, transient local, keep last 1."""

_TOPIC = re.compile(r"^/[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")


def dds_topic(topic: str) -> str:
  """The DDS topic of ROS topic ``topic`` (an absolute name, e.g. '/scan' -> 'rt/scan')."""
  if not _TOPIC.match(topic):
    raise ValueError(f"ROS topic names here are absolute ('/scan', '/robot1/odom'), got {topic!r}")
  return "rt" + topic


def loopback_config(max_participants: int = 32) -> str:
  """Cyclone DDS configuration that keeps all traffic on 127.0.0.1: the loopback interface only,
  no multicast, unicast discovery with 127.0.0.1 as the only peer (participant indices up to
  ``max_participants`` are probed there, one per DDS participant on the machine)."""
  return (
    "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface address='127.0.0.1'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    f"<MaxAutoParticipantIndex>{int(max_participants)}</MaxAutoParticipantIndex><Peers><Peer address='127.0.0.1'/></Peers>"
    "</Discovery></Domain></CycloneDDS>"
  )


def _sockets_by_inode() -> dict[str, int]:
  """This process's sockets: inode -> one of its file descriptors (from /proc/self/fd)."""
  out: dict[str, int] = {}
  try:
    fds = os.listdir("/proc/self/fd")
  except OSError:
    return out
  for fd in fds:
    try:
      target = os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
      continue
    if target.startswith("socket:["):
      out.setdefault(target[8:-1], int(fd))
  return out


def _interface_address(name: str) -> str | None:
  """IPv4 address of interface ``name`` (SIOCGIFADDR), None when it has none."""
  import fcntl
  import struct

  with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
    try:
      res = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name.encode()[:15]))  # SIOCGIFADDR
    except OSError:
      return None
  return socket.inet_ntoa(res[20:24])


def resolve_interface(spec: str) -> tuple[str, str]:
  """(name, IPv4 address) of the network interface ``spec``: a name ('lo', 'eth0') or one of its IPv4
  addresses; UserError naming the interfaces of this machine otherwise."""
  names = [n for _, n in socket.if_nameindex()]
  if spec in names:
    addr = _interface_address(spec)
    if addr is None:
      raise UserError(f"--dds-interface {spec}: the interface has no IPv4 address")
    return spec, addr
  for n in names:
    if _interface_address(n) == spec:
      return n, spec
  raise UserError(f"--dds-interface {spec!r}: no interface of this machine has that name or IPv4 address (interfaces: {', '.join(names)}; or 'any')")


def interface_config(name: str, max_participants: int = 32) -> str:
  """Cyclone DDS configuration on the one interface ``name``: for the loopback interface ``loopback_config()``;
  else that interface only, with ROS 2's multicast discovery (a robot's network)."""
  if name == "lo" or _interface_address(name) == "127.0.0.1":
    return loopback_config(max_participants)
  return f"<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface name='{name}'/></Interfaces></General></Domain></CycloneDDS>"


def confine_sockets(inodes: set[str], name: str, address: str) -> list[tuple[str, int]]:
  """Confines the sockets ``inodes`` of this process to interface ``name``: a socket bound to the wildcard
  address gets SO_BINDTODEVICE (only datagrams that arrive on ``name`` reach it); one bound to another
  address than ``address`` is an error. Returns the (address, port) of every socket checked; UserError
  when one cannot be confined."""
  fds = _sockets_by_inode()
  seen = []
  for inode in sorted(inodes):
    fd = fds.get(inode)
    if fd is None:
      continue
    try:
      s = socket.socket(fileno=os.dup(fd))
    except OSError:
      continue
    try:
      if s.family not in (socket.AF_INET, socket.AF_INET6):
        continue
      host, port = s.getsockname()[:2]
      seen.append((host, port))
      if host in ("0.0.0.0", "::"):
        try:
          s.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_BINDTODEVICE", 25), name.encode())
          ok = s.getsockopt(socket.SOL_SOCKET, getattr(socket, "SO_BINDTODEVICE", 25), 16).rstrip(b"\0") == name.encode()
        except OSError as e:
          ok, why = False, e.strerror or str(e)
        else:
          why = "the option did not hold"
        if not ok:
          raise UserError(
            f"DDS: cannot confine Cyclone's socket {host}:{port} to interface {name} ({why}; Linux before 5.7 needs CAP_NET_RAW for it); "
            "--dds-interface any runs DDS on every interface instead"
          )
      elif host not in (address, "127.0.0.1" if name == "lo" else address):
        raise UserError(f"DDS: Cyclone bound a socket to {host}:{port}, outside interface {name} ({address})")
    finally:
      s.close()
  return seen


class Publisher(Protocol):
  def publish(self, msg: Any) -> None: ...


Callback = Callable[[Any], None]
ErrorCallback = Callable[[Exception], None]


class Transport(Protocol):
  """Publish/subscribe on ROS 2 topics with ``aslam.ros2.msgs`` types (see the module docstring)."""

  def publisher(self, topic: str, msg_type: type, qos: QosProfile) -> Publisher: ...

  def subscribe(self, topic: str, msg_type: type, qos: QosProfile, callback: Callback, on_error: ErrorCallback | None = None) -> None: ...

  def close(self) -> None: ...


# --- Cyclone DDS -------------------------------------------------------------------------------


class _CyclonePublisher:
  def __init__(self, writer):
    self._writer = writer
    self._lock = threading.Lock()

  def publish(self, msg: Any) -> None:
    with self._lock:
      self._writer.write(msg)


class CycloneTransport:
  """DDS through the ``cyclonedds`` package (see the module docstring).

  Args:
    domain_id: the DDS domain (ROS_DOMAIN_ID); default: $ROS_DOMAIN_ID, else 0.
    config: Cyclone XML; default: ``interface_config(interface)``; with interface 'any' $CYCLONEDDS_URI or Cyclone's defaults.
    interface: the network interface (name or IPv4 address) every socket is confined to; 'any': none.
  """

  def __init__(self, domain_id: int | None = None, config: str | None = None, interface: str = "lo", log=None):
    import sys

    from cyclonedds.domain import Domain, DomainParticipant

    if domain_id is None:
      env = os.environ.get("ROS_DOMAIN_ID", "0")
      try:
        domain_id = int(env)
      except ValueError:
        raise ValueError(f"ROS_DOMAIN_ID must be an integer, got {env!r}") from None
    if not 0 <= domain_id <= 232:
      raise ValueError(f"DDS domain id must be in 0..232 (ROS 2's range), got {domain_id}")
    target = None if interface == "any" else resolve_interface(interface)
    if config is None:
      if target is None:
        config = os.environ.get("CYCLONEDDS_URI") or None
      else:
        if os.environ.get("CYCLONEDDS_URI"):
          (log or (lambda m: print(m, file=sys.stderr)))(
            f"aslam: CYCLONEDDS_URI is not used: DDS runs on --dds-interface {interface} (--dds-interface any uses it)"
          )
        config = interface_config(target[0])
    self.domain_id = domain_id
    self.config = config
    self._topics: dict[str, Any] = {}
    self._entities: list[Any] = []
    self.interface = target
    """(name, IPv4 address) of the interface every DDS socket is confined to; None: any."""
    before = set(_sockets_by_inode())
    self._domain = Domain(domain_id, config) if config is not None else Domain(domain_id)
    self._participant = DomainParticipant(domain_id)
    self.sockets: list[tuple[str, int]] = []
    """(address, port) of the sockets Cyclone opened for this transport."""
    if target is not None:
      try:
        self.sockets = confine_sockets(set(_sockets_by_inode()) - before, *target)
      except BaseException:
        self.close()
        raise

  def _qos(self, qos: QosProfile):
    from cyclonedds.core import Policy, Qos
    from cyclonedds.util import duration

    rel = Policy.Reliability.Reliable(duration(milliseconds=100)) if qos.reliable else Policy.Reliability.BestEffort
    dur = Policy.Durability.TransientLocal if qos.transient_local else Policy.Durability.Volatile
    # XCDR1 only, as rmw_cyclonedds
    return Qos(rel, dur, Policy.History.KeepLast(qos.depth), Policy.DataRepresentation(use_cdrv0_representation=True))

  def _topic(self, topic: str, msg_type: type):
    from cyclonedds.topic import Topic

    name = dds_topic(topic)
    ros_type(msg_type)  # one of ours
    tp = self._topics.get(name)
    if tp is None:
      tp = self._topics[name] = Topic(self._participant, name, msg_type)
    elif tp.data_type is not msg_type:
      raise TypeError(f"topic {topic} is already used with {tp.data_type.__name__}, not {msg_type.__name__}")
    return tp

  def publisher(self, topic: str, msg_type: type, qos: QosProfile) -> _CyclonePublisher:
    from cyclonedds.pub import DataWriter

    w = DataWriter(self._participant, self._topic(topic, msg_type), self._qos(qos))
    self._entities.append(w)
    return _CyclonePublisher(w)

  def subscribe(self, topic: str, msg_type: type, qos: QosProfile, callback: Callback, on_error: ErrorCallback | None = None) -> None:
    from cyclonedds.core import Listener
    from cyclonedds.sub import DataReader

    def on_data(reader) -> None:
      # one sample per take: a sample that fails to decode is removed and reported alone
      for _ in range(1000):
        try:
          got = reader.take(1)
        except Exception as e:  # a malformed sample
          if on_error is not None:
            on_error(e)
          continue
        if not got:
          return
        msg = got[0]
        if isinstance(msg, msg_type):  # skip dispose/unregister notifications
          try:
            callback(msg)
          except Exception as e:
            if on_error is not None:
              on_error(e)

    r = DataReader(self._participant, self._topic(topic, msg_type), self._qos(qos), listener=Listener(on_data_available=on_data))
    self._entities.append(r)

  def close(self) -> None:
    self._entities.clear()
    self._topics.clear()
    self._participant = None
    self._domain = None


# --- in-process -------------------------------------------------------------------------------


class _MemoryPublisher:
  def __init__(self, transport: MemoryTransport, topic: str, msg_type: type, qos: QosProfile):
    self._t, self.topic, self.msg_type, self.qos = transport, topic, msg_type, qos

  def publish(self, msg: Any) -> None:
    if not isinstance(msg, self.msg_type):
      raise TypeError(f"{self.topic} carries {self.msg_type.__name__}, got {type(msg).__name__}")
    self._t.inject(self.topic, msg.serialize(), latch=self.qos.transient_local)


class MemoryTransport:
  """In-process topics: ``publish`` serializes to CDR, each subscriber decodes the bytes on the
  publisher's thread (synchronous). Latched (transient local) topics keep their last sample for
  late subscribers. ``published[topic]`` counts messages."""

  def __init__(self):
    self._subs: dict[str, list[tuple[type, Callback, ErrorCallback | None]]] = {}
    self._latched: dict[str, bytes] = {}
    self._lock = threading.RLock()
    self.published: dict[str, int] = {}

  def publisher(self, topic: str, msg_type: type, qos: QosProfile) -> _MemoryPublisher:
    dds_topic(topic)
    ros_type(msg_type)
    return _MemoryPublisher(self, topic, msg_type, qos)

  def subscribe(self, topic: str, msg_type: type, qos: QosProfile, callback: Callback, on_error: ErrorCallback | None = None) -> None:
    dds_topic(topic)
    with self._lock:
      self._subs.setdefault(topic, []).append((msg_type, callback, on_error))
      data = self._latched.get(topic) if qos.transient_local else None
    if data is not None:
      self._deliver(data, msg_type, callback, on_error)

  @staticmethod
  def _deliver(data: bytes, msg_type: type, callback: Callback, on_error: ErrorCallback | None) -> None:
    try:
      msg = msg_type.deserialize(data)
    except Exception as e:
      if on_error is not None:
        on_error(e)
      return
    try:
      callback(msg)
    except Exception as e:
      if on_error is not None:
        on_error(e)

  def inject(self, topic: str, data: bytes, latch: bool = False) -> None:
    """Delivers the raw CDR ``data`` to every subscriber of ``topic`` (tests: malformed bytes)."""
    with self._lock:
      self.published[topic] = self.published.get(topic, 0) + 1
      if latch:
        self._latched[topic] = bytes(data)
      subs = list(self._subs.get(topic, ()))
    for msg_type, cb, err in subs:
      self._deliver(bytes(data), msg_type, cb, err)

  def close(self) -> None:
    with self._lock:
      self._subs.clear()
      self._latched.clear()


# --- rclpy ------------------------------------------------------------------------------------


def _to_rclpy(msg: Any, cls: type) -> Any:
  """Field-by-field copy of one of our messages into the rclpy class ``cls`` (same field names)."""
  import dataclasses

  out = cls()
  for f in dataclasses.fields(msg):
    v = getattr(msg, f.name)
    cur = getattr(out, f.name)
    if dataclasses.is_dataclass(v):
      v = _to_rclpy(v, type(cur))
    elif isinstance(v, list) and v and dataclasses.is_dataclass(v[0]):
      item_cls = _rclpy_class(ros_type(type(v[0])))
      v = [_to_rclpy(x, item_cls) for x in v]
    elif isinstance(msg, OccupancyGrid) and f.name == "data":  # byte here, int8 in ROS (msgs.OccupancyGrid)
      v = [x - 256 if x > 127 else x for x in v]
    setattr(out, f.name, v)
  return out


def _from_rclpy(obj: Any, cls: type) -> Any:
  """The inverse of ``_to_rclpy``: an rclpy message into our class ``cls``."""
  import dataclasses
  import typing

  hints = typing.get_type_hints(cls, include_extras=True)
  kwargs = {}
  for f in dataclasses.fields(cls):
    v = getattr(obj, f.name)
    sub = hints[f.name]
    if isinstance(sub, type) and dataclasses.is_dataclass(sub):
      v = _from_rclpy(v, sub)
    elif isinstance(v, (list, tuple)) and v and hasattr(v[0], "get_fields_and_field_types"):
      item = next(c for c in _ROS_BY_NAME().values() if c.__name__ == type(v[0]).__name__)
      v = [_from_rclpy(x, item) for x in v]
    elif hasattr(v, "tolist"):
      v = v.tolist()
    elif isinstance(v, (tuple, bytes, bytearray)):
      v = list(v)
    if cls is OccupancyGrid and f.name == "data":
      v = [x & 0xFF for x in v]
    kwargs[f.name] = v
  return cls(**kwargs)


def _ROS_BY_NAME() -> dict[str, type]:
  from aslam.ros2.msgs import ROS_TYPES

  return {v: k for k, v in ROS_TYPES.items()}


def _rclpy_class(name: str) -> type:
  from rosidl_runtime_py.utilities import get_message  # type: ignore[import-not-found]

  return get_message(name)


class _RclpyPublisher:
  def __init__(self, pub, cls):
    self._pub, self._cls = pub, cls

  def publish(self, msg: Any) -> None:
    self._pub.publish(_to_rclpy(msg, self._cls))


class RclpyTransport:
  """The same interface through rclpy (a sourced ROS 2 installation); a spinning thread runs the
  callbacks. Messages are copied field by field between our types and the rclpy classes."""

  def __init__(self, node_name: str = "aslam"):
    import rclpy  # type: ignore[import-not-found]
    from rclpy.executors import SingleThreadedExecutor  # type: ignore[import-not-found]

    self._rclpy = rclpy
    if not rclpy.ok():
      rclpy.init()
    self._node = rclpy.create_node(node_name)
    self._exec = SingleThreadedExecutor()
    self._exec.add_node(self._node)
    self._thread = threading.Thread(target=self._exec.spin, daemon=True)
    self._thread.start()

  def _qos(self, qos: QosProfile):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # type: ignore[import-not-found]

    return QoSProfile(
      history=HistoryPolicy.KEEP_LAST,
      depth=qos.depth,
      reliability=ReliabilityPolicy.RELIABLE if qos.reliable else ReliabilityPolicy.BEST_EFFORT,
      durability=DurabilityPolicy.TRANSIENT_LOCAL if qos.transient_local else DurabilityPolicy.VOLATILE,
    )

  def publisher(self, topic: str, msg_type: type, qos: QosProfile) -> _RclpyPublisher:
    dds_topic(topic)
    cls = _rclpy_class(ros_type(msg_type))
    return _RclpyPublisher(self._node.create_publisher(cls, topic, self._qos(qos)), cls)

  def subscribe(self, topic: str, msg_type: type, qos: QosProfile, callback: Callback, on_error: ErrorCallback | None = None) -> None:
    dds_topic(topic)
    cls = _rclpy_class(ros_type(msg_type))

    def cb(m) -> None:
      try:
        callback(_from_rclpy(m, msg_type))
      except Exception as e:
        if on_error is not None:
          on_error(e)

    self._node.create_subscription(cls, topic, cb, self._qos(qos))

  def close(self) -> None:
    self._exec.shutdown()
    self._node.destroy_node()


def make_transport(kind: str = "cyclone", domain_id: int | None = None, node_name: str = "aslam", interface: str = "lo") -> Transport:
  """'cyclone' (DDS through cyclonedds, on ``interface``), 'rclpy' (needs a sourced ROS 2; its RMW's own
  configuration, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST set by default when ``interface`` is loopback),
  'auto' (rclpy when it imports, else cyclone) or 'memory' (in-process)."""
  if kind == "auto":
    try:
      import rclpy  # type: ignore[import-not-found]  # noqa: F401

      kind = "rclpy"
    except ImportError:
      kind = "cyclone"
  if kind == "cyclone":
    return CycloneTransport(domain_id, interface=interface)
  if kind == "rclpy":
    if interface in ("lo", "127.0.0.1"):  # the ROS 2 way to keep a node on this machine (Humble: ROS_LOCALHOST_ONLY)
      os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
      os.environ.setdefault("ROS_LOCALHOST_ONLY", "1")
    try:
      return RclpyTransport(node_name)
    except ImportError as e:
      raise ImportError(f"transport 'rclpy' needs a sourced ROS 2 installation (rclpy, rosidl_runtime_py): {e}") from e
  if kind == "memory":
    return MemoryTransport()
  raise ValueError(f"transport must be 'cyclone', 'rclpy', 'auto' or 'memory', got {kind!r}")
