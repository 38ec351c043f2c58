"""aslam.ros2.msgs against rosbags' independent ROS 2 CDR serializer, for every message type:
same fields in the same order, byte-identical CDR, and each side decodes the other's bytes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from aslam.ros2 import msgs as M
from aslam.ros2.convert import pose_covariance_body, pose_covariance_ros

STORES = {"humble": get_typestore(Stores.ROS2_HUMBLE), "jazzy": get_typestore(Stores.ROS2_JAZZY)}
_INT = {"int8": (-128, 127), "uint8": (0, 255), "int32": (-(2**31), 2**31 - 1), "uint32": (0, 2**32 - 1)}
_FLOAT = {"float32": np.float32, "float64": np.float64}


def _value(rng: np.random.Generator, base: str, n: int | None):
  """A random value of a base type (a list/array of n when n is not None): (ours, rosbags')."""
  shape = () if n is None else (n,)
  if base in _INT:
    lo, hi = _INT[base]
    v = rng.integers(lo, hi, size=shape, endpoint=True, dtype=np.int64)
    return (v.tolist(), v.astype(base)) if n is not None else (int(v), int(v))
  if base in _FLOAT:
    v = (rng.standard_normal(shape) * 10.0).astype(_FLOAT[base])
    if n is not None and n > 2:
      v[1], v[2] = np.inf, -np.inf  # REP 117 specials survive the wire
    return (v.astype(np.float64).tolist(), v) if n is not None else (float(v), float(v))
  if base == "string":
    s = "".join(rng.choice(list("abcdefghij_/"), size=int(rng.integers(0, 12))))
    return s, s
  raise AssertionError(f"unhandled base type {base}")


def _random(ts, name: str, rng: np.random.Generator):
  """A random message of ROS type ``name``: (our object, the rosbags object)."""
  ours_cls = {v: k for k, v in M.ROS_TYPES.items()}[name]
  fields = ts.fielddefs[name][1]
  assert [f.name for f in dataclasses.fields(ours_cls)] == [f[0] for f in fields], f"{name}: field names or order differ from ROS"
  ours, theirs = {}, {}
  for fname, (node, spec) in fields:
    kind = node.name
    if kind == "NAME":
      ours[fname], theirs[fname] = _random(ts, spec, rng)
    elif kind == "BASE":
      ours[fname], theirs[fname] = _value(rng, spec[0], None)
    elif kind in ("ARRAY", "SEQUENCE"):
      (sub_node, sub_spec), count = spec
      n = count if kind == "ARRAY" else int(rng.integers(0, 6))
      if sub_node.name == "NAME":
        pairs = [_random(ts, sub_spec, rng) for _ in range(n)]
        ours[fname], theirs[fname] = [p[0] for p in pairs], [p[1] for p in pairs]
      else:
        ours[fname], theirs[fname] = _value(rng, sub_spec[0], n)
        if name == "nav_msgs/msg/OccupancyGrid" and fname == "data":  # declared byte here (see msgs.OccupancyGrid)
          ours[fname] = [v & 0xFF for v in ours[fname]]
    else:
      raise AssertionError(f"{name}.{fname}: unhandled node type {kind}")
  return ours_cls(**ours), ts.types[name](**theirs)


@pytest.mark.parametrize("distro", sorted(STORES))
@pytest.mark.parametrize("name", sorted(M.ROS_TYPES.values()))
def test_cdr_is_byte_exact_against_rosbags(distro, name):
  ts = STORES[distro]
  rng = np.random.default_rng(abs(hash((distro, name))) % 2**32)
  for _ in range(5):
    ours, theirs = _random(ts, name, rng)
    ref = bytes(ts.serialize_cdr(theirs, name))
    got = ours.serialize()
    assert got[:4] == b"\x00\x01\x00\x00", "plain CDR, little endian (XCDR1)"
    assert got == ref, f"{name}: CDR differs from rosbags' serializer"
    # each side decodes the other's bytes to the same message
    back = type(ours).deserialize(ref)
    assert back.serialize() == ref
    assert bytes(ts.serialize_cdr(ts.deserialize_cdr(got, name), name)) == ref


def test_every_dds_type_name_follows_the_ros_convention():
  for cls, name in M.ROS_TYPES.items():
    pkg, _, typ = name.split("/")
    assert cls.__idl_typename__.replace(".", "::") == f"{pkg}::msg::dds_::{typ}_"
    assert cls.__name__ == typ


def test_stamp_and_yaw_helpers():
  t = M.stamp(12.25)
  assert (t.sec, t.nanosec) == (12, 250_000_000) and M.stamp_seconds(t) == 12.25
  for yaw in (-3.0, -1.0, 0.0, 0.5, 3.1):
    assert math.isclose(M.quaternion_yaw(M.yaw_quaternion(yaw)), yaw, abs_tol=1e-12)
  with pytest.raises(ValueError, match="finite"):
    M.stamp(float("nan"))


def test_pose_covariance_to_parent_frame_matches_sampling():
  """The ROS (parent-frame) covariance of a body-frame right-perturbation covariance: sample
  x_true = x_est * Exp(xi) with gtsam and compare the sample covariance of (x, y, yaw)."""
  gtsam = pytest.importorskip("gtsam")
  rng = np.random.default_rng(3)
  theta = 1.1
  est = gtsam.Pose2(2.0, -1.0, theta)
  A = rng.standard_normal((3, 3)) * np.array([0.02, 0.01, 0.01])
  cov_b = A @ A.T + np.diag([1e-4, 4e-4, 1e-4])  # anisotropic, correlated
  xi = rng.multivariate_normal(np.zeros(3), cov_b, size=20000)
  s = np.array([[p.x(), p.y(), p.theta()] for p in (est.compose(gtsam.Pose2.Expmap(v)) for v in xi)])
  s[:, 2] = (s[:, 2] - theta + np.pi) % (2 * np.pi) - np.pi
  emp = np.cov(s.T)
  ros = np.array(pose_covariance_ros(cov_b, theta)).reshape(6, 6)
  idx = (0, 1, 5)
  np.testing.assert_allclose(ros[np.ix_(idx, idx)], emp, atol=5e-5, rtol=0.05)
  assert np.all(ros[2:5] == 0) and np.all(ros[:, 2:5] == 0), "z, roll, pitch: fixed for a planar robot"
  assert not np.allclose(ros[np.ix_(idx, idx)], cov_b, atol=5e-5), "the frame change matters at this heading"
  np.testing.assert_allclose(pose_covariance_body(ros.ravel(), theta), cov_b, atol=1e-15)
