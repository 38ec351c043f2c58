"""aslam.ros2.record: rosbag2 (MCAP) bags of simulated runs read back with rosbags, the eval/play
hooks, and the live Foxglove view on loopback."""

from __future__ import annotations

import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from rosbags.highlevel import AnyReader

from aslam.env import ActiveSlamEnv, EnvConfig
from aslam.ros2.convert import pose_covariance_body
from aslam.ros2.msgs import quaternion_yaw
from aslam.ros2.record import TOPICS, EnvRecorder, LiveView
from aslam.sim import SimConfig


def _read(bag):
  """{topic: [(bag time ns, message)]} of a bag, through rosbags' reader and deserializer."""
  out: dict[str, list] = {}
  with AnyReader([bag]) as r:
    for conn, t, raw in r.messages():
      out.setdefault(conn.topic, []).append((t, r.deserialize(raw, conn.msgtype)))
    types = {c.topic: c.msgtype for c in r.connections}
  return out, types


@pytest.fixture(scope="module")
def env():
  torch.set_num_threads(1)
  return ActiveSlamEnv(EnvConfig(sim=SimConfig(scene="env2", num_envs=2, device="cpu", seed=3), auto_reset=False))


@pytest.mark.slow
def test_bags_read_back_with_expected_counts_and_contents(env, tmp_path):
  env.reset()
  rec = EnvRecorder(tmp_path, env, "t", map_every=5)
  steps, end1 = 12, 6  # run 1 stops after 6 steps
  ranges, true, est, cov = [env.sim.ranges.clone()], [env.sim.pose.clone()], [env.est_pose.clone()], [None]
  cmd = torch.tensor([[0.5, 0.3], [0.0, -0.5]])
  for k in range(steps):
    env.step(cmd)
    rec.step(torch.tensor([True, k < end1]))
    ranges.append(env.sim.ranges.clone())
    true.append(env.sim.pose.clone())
    est.append(env.est_pose.clone())
    cov.append(env.slam.cov.clone())
  paths = rec.close()
  assert [p.name for p in paths] == ["t_run000", "t_run001"]
  for i, n in ((0, steps), (1, end1)):
    msgs, types = _read(paths[i])
    assert set(types) == set(TOPICS)
    counts = {k: len(v) for k, v in msgs.items()}
    # every step plus t = 0; maps at steps 0, 5, 10 and the final one
    maps = len(range(0, n + 1, 5)) + (n % 5 != 0)
    assert counts == {"/scan": n + 1, "/odom": n + 1, "/tf": n + 1, "/ground_truth": n + 1, "/pose": n + 1, "/tf_static": 1, "/map": maps}
    for topic, items in msgs.items():
      for t, m in items:
        hdr = m.transforms[0].header if topic.startswith("/tf") else m.header
        assert hdr.stamp.sec * 10**9 + hdr.stamp.nanosec == t, f"{topic}: header stamp = bag time"
    for k, (t, scan) in enumerate(msgs["/scan"]):
      assert t == round(k * 0.1 * 1e9)
      want = ranges[k][i].numpy().copy()
      want[want >= 10.0] = np.inf
      np.testing.assert_array_equal(scan.ranges, want)
    _, gt = msgs["/ground_truth"][-1]
    p = gt.pose.pose
    np.testing.assert_allclose([p.position.x, p.position.y, quaternion_yaw(p.orientation)], true[n][i].numpy(), atol=1e-6)
    _, pose = msgs["/pose"][-1]
    th = quaternion_yaw(pose.pose.pose.orientation)
    np.testing.assert_allclose([pose.pose.pose.position.x, pose.pose.pose.position.y, th], est[n][i].numpy(), atol=1e-6)
    np.testing.assert_allclose(pose_covariance_body(pose.pose.covariance, th), cov[n][i].numpy(), rtol=1e-5, atol=1e-9)
    _, tf = msgs["/tf"][-1]
    assert [(x.header.frame_id, x.child_frame_id) for x in tf.transforms] == [("odom", "base_footprint"), ("map", "odom")]
    _, og = msgs["/map"][-1]
    assert og.info.width * og.info.height == len(og.data) and (og.data >= 0).sum() > 100
  moved = float(np.hypot(*(true[-1][0, :2] - true[0][0, :2]).numpy()))
  assert moved > 0.1, "run 0 drove"


def test_an_existing_bag_is_never_overwritten(env, tmp_path):
  (tmp_path / "x_run000").mkdir()
  with pytest.raises(FileExistsError, match="never overwritten"):
    EnvRecorder(tmp_path, env, "x")


@pytest.mark.slow
def test_eval_record_writes_one_bag_per_run(tmp_path):
  from aslam.agents import RandomAgent
  from aslam.eval.run import EvalOptions, evaluate_scene

  res = evaluate_scene(RandomAgent(seed=0), "env2", EvalOptions(runs=2, steps=8, device="cpu", record=tmp_path / "bags"))
  bags = sorted((tmp_path / "bags").iterdir())
  assert [b.name for b in bags] == ["random_env2_run000", "random_env2_run001"]
  for i, b in enumerate(bags):
    msgs, _ = _read(b)
    n = int(res.length[i])
    assert len(msgs["/scan"]) == n + 1
    _, gt = msgs["/ground_truth"][-1]
    np.testing.assert_allclose([gt.pose.pose.position.x, gt.pose.pose.position.y], res.gt[n, i, :2], atol=1e-5)


@pytest.mark.slow
def test_play_record_writes_the_rollout(tmp_path):
  from aslam.eval.play import play

  s = play("env1_uncertainty", steps=6, scene="env2", device="cpu", out=tmp_path / "p.png", record=tmp_path / "bags")
  msgs, _ = _read(Path(s["bag"]))
  assert len(msgs["/scan"]) == s["steps"] + 1 and len(msgs["/map"]) >= 2


def _listening(port: int) -> list[str]:
  """Local addresses (hex, /proc/net/tcp{,6}) listening on ``port``."""
  out = []
  for f in ("/proc/net/tcp", "/proc/net/tcp6"):
    try:
      lines = open(f).read().splitlines()[1:]
    except OSError:
      continue
    for ln in lines:
      local, state = ln.split()[1], ln.split()[3]
      addr, p = local.split(":")
      if int(p, 16) == port and state == "0A":
        out.append(addr)
  return out


def test_live_view_listens_on_loopback_only_and_stops():
  lv = LiveView(port=0)
  try:
    port = lv.port
    assert port > 0
    assert _listening(port) == ["0100007F"], "bound to 127.0.0.1 only"
    with socket.create_connection(("127.0.0.1", port), timeout=2):
      pass
    lv.log("/odom", b"\x00\x01\x00\x00", 0)
  finally:
    lv.close()
  for _ in range(20):
    if not _listening(port):
      break
    time.sleep(0.1)
  assert not _listening(port), "the server stopped"
  assert math.isfinite(port)
