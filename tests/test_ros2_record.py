"""aslam.ros2.record: rosbag2 (MCAP) bags of simulated runs read back with rosbags, the eval/play
hooks, and the live Foxglove view on loopback."""

from __future__ import annotations

import json
import math
import os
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


# --- issue 25: the open-file limit, interrupted recordings, clashing names ----------------------------


def test_the_open_file_limit_fails_before_the_run(tmp_path, monkeypatch, capsys):
  """Issue 25 item 6: with ``ulimit -n 256`` and ``--runs 300`` the recording hit EMFILE half-way (an
  AttributeError followed, 251 bags without metadata.yaml). Now one line names the limit before anything runs."""
  import resource

  from aslam.cli import main

  monkeypatch.setattr(resource, "getrlimit", lambda which: (256, 256))  # what `ulimit -n 256` gives
  args = ["eval", "--agent", "random", "--scenes", "env2", "--runs", "300", "--steps", "2", "--device", "cpu"]
  with pytest.raises(SystemExit) as e:
    main([*args, "--record", str(tmp_path / "bags"), "--out-root", str(tmp_path / "out")])
  err = capsys.readouterr().err.strip().splitlines()
  assert e.value.code == 2 and len(err) == 1 and "open files" in err[0] and "256" in err[0] and "ulimit -n" in err[0], err
  assert not (tmp_path / "bags").exists() and not (tmp_path / "out").exists()


def test_an_existing_bag_refuses_the_evaluation_before_it_runs(tmp_path, capsys):
  """A clash with an earlier recording (of the second scene) is found before the first run, not after it:
  nothing is recorded for the first scene either."""
  from aslam.cli import main

  (tmp_path / "bags" / "random_env3_run001").mkdir(parents=True)
  args = ["eval", "--agent", "random", "--scenes", "env2,env3", "--runs", "2", "--steps", "2", "--device", "cpu", "--slam", "toy"]
  with pytest.raises(SystemExit) as e:
    main([*args, "--record", str(tmp_path / "bags"), "--out-root", str(tmp_path / "out")])
  err = capsys.readouterr().err
  assert e.value.code == 2 and "random_env3_run001 exists already" in err and len(err.strip().splitlines()) == 1, err
  assert [p.name for p in (tmp_path / "bags").iterdir()] == ["random_env3_run001"], "env2 was evaluated and recorded first"


@pytest.mark.slow
def test_the_open_file_limit_in_a_shell_with_ulimit(tmp_path, warm_python):
  """Issue 25 item 6: with ``ulimit -n 256`` and ``--runs 300`` the recording hit EMFILE half-way (an
  AttributeError followed, 251 bags without metadata.yaml). Now one line names the limit before anything runs.
  `aslam eval` runs in the warm Python (tests/warm_python.py), which gives it the shell's open-file limit."""
  import subprocess

  root = Path(__file__).resolve().parent.parent
  env = {**os.environ, "PYTHONPATH": str(root) + os.pathsep + os.environ.get("PYTHONPATH", "")}
  cmd = (
    f"ulimit -n 256 && exec {warm_python} -m aslam eval --agent random --scenes env2 --runs 300 --steps 2 --device cpu "
    f"--record {tmp_path / 'bags'} --out-root {tmp_path / 'out'}"
  )
  p = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, env=env, timeout=300)
  err = [ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith("Warp")]
  assert p.returncode == 2 and len(err) == 1 and "open files" in err[0] and "256" in err[0] and "ulimit -n" in err[0], p.stderr[-2000:]
  assert not (tmp_path / "bags").exists() and not (tmp_path / "out").exists()


def test_the_soft_open_file_limit_is_raised_when_the_hard_one_allows():
  import resource

  from aslam.ros2.record import FILE_MARGIN, FILES_PER_BAG, check_file_budget

  soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
  open_now = len(os.listdir("/proc/self/fd"))
  need = open_now + FILES_PER_BAG * 300 + FILE_MARGIN
  if hard != resource.RLIM_INFINITY and hard < need + 10:
    pytest.skip(f"the hard open-file limit {hard} is below what the test needs")
  try:
    resource.setrlimit(resource.RLIMIT_NOFILE, (open_now + 20, hard))
    check_file_budget(300)
    assert resource.getrlimit(resource.RLIMIT_NOFILE)[0] >= need - 5
  finally:
    resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


class _Interrupting:
  """A random agent whose user presses Ctrl-C at step ``at``."""

  def __init__(self, at: int):
    from aslam.agents import RandomAgent

    self.inner, self.at, self.t = RandomAgent(seed=0), at, 0
    self.name = "random"

  def base_env_config(self):
    return self.inner.base_env_config()

  def reset(self, env):
    self.inner.reset(env)

  def act(self, env):
    self.t += 1
    if self.t == self.at:
      raise KeyboardInterrupt
    return self.inner.act(env)


@pytest.mark.slow
def test_an_interrupted_recording_leaves_no_bag_and_a_rerun_works(tmp_path):
  """Issue 25 (low): Ctrl-C during ``eval --record`` left bags without metadata.yaml and a re-run failed
  with 'exists already'. Every bag left behind is complete or removed."""
  from aslam.agents import RandomAgent
  from aslam.eval.run import EvalOptions, evaluate_scene

  opts = EvalOptions(runs=2, steps=4, device="cpu", slam="toy", record=tmp_path / "bags")
  with pytest.raises(KeyboardInterrupt):
    evaluate_scene(_Interrupting(at=3), "env2", opts)
  assert list((tmp_path / "bags").iterdir()) == [], "nothing half-written is left"
  evaluate_scene(RandomAgent(seed=0), "env2", opts)
  bags = sorted((tmp_path / "bags").iterdir())
  assert [b.name for b in bags] == ["random_env2_run000", "random_env2_run001"]
  for b in bags:
    assert (b / "metadata.yaml").is_file() and len(_read(b)[0]["/scan"]) == 5


def test_a_recorder_that_fails_half_way_removes_its_bags(env, tmp_path, monkeypatch):
  """A failure while the bags are opened (EMFILE on the second, say) leaves none of them; no AttributeError."""
  from aslam.ros2 import record as R

  real, made = R.BagWriter, []

  def flaky(path, *a, **kw):
    if made:
      raise OSError(24, "Too many open files")
    made.append(path)
    return real(path, *a, **kw)

  monkeypatch.setattr(R, "BagWriter", flaky)
  env.reset()
  with pytest.raises(OSError, match="Too many open files"):
    EnvRecorder(tmp_path, env, "x")
  assert list(tmp_path.iterdir()) == []


def test_clashing_names_get_labels_of_their_own():
  from aslam.eval.run import bag_name, unique_labels

  assert unique_labels(["random", "random", "a b", "a-b", "x"]) == ["random", "random-2", "a b", "a-b-2", "x"]
  assert len({bag_name(a, s) for a in unique_labels(["ppo", "ppo"]) for s in unique_labels(["room", "room"])}) == 4


@pytest.mark.slow
def test_clashing_agent_and_scene_names_get_their_own_bags_and_figures(tmp_path):
  """Issue 25 (low): two agents or two scenes with the same name under --record aborted the evaluation
  ('exists already'); same-stem scenes from different folders overwrote each other's figures."""
  from aslam.cli import main

  room = (
    '<mujoco><worldbody><geom type="box" pos="0 1.2 .25" size="1.3 .1 .25" contype="1" conaffinity="2"/>'
    '<geom type="box" pos="0 -1.2 .25" size="1.3 .1 .25" contype="1" conaffinity="2"/><geom type="box" pos="1.2 0 .25" size=".1 1.3 .25" contype="1" conaffinity="2"/>'
    '<geom type="box" pos="-1.2 0 .25" size=".1 1.3 .25" contype="1" conaffinity="2"/>{extra}</worldbody></mujoco>'
  )
  for sub, extra in (("a", ""), ("b", '<geom type="box" pos="0.6 0.6 .25" size=".1 .1 .25" contype="1" conaffinity="2"/>')):
    (tmp_path / sub).mkdir()
    (tmp_path / sub / "room.xml").write_text(room.format(extra=extra))
  scenes = f"{tmp_path / 'a' / 'room.xml'},{tmp_path / 'b' / 'room.xml'}"
  args = ["eval", "--agent", "random,random", "--scenes", scenes, "--runs", "1", "--steps", "3", "--device", "cpu", "--slam", "toy"]
  main([*args, "--record", str(tmp_path / "bags"), "--out-root", str(tmp_path / "out"), "--name", "t", "--max-lag", "1"])
  bags = sorted(b.name for b in (tmp_path / "bags").iterdir())
  assert bags == ["random-2_room-2_run000", "random-2_room_run000", "random_room-2_run000", "random_room_run000"]
  out = tmp_path / "out" / "t"
  assert (out / "coverage_room.png").is_file() and (out / "coverage_room-2.png").is_file()
  data = json.loads((out / "metrics.json").read_text())
  assert [(r["agent"], r["scene"]) for r in data["results"]] == [
    ("random", "room"),
    ("random-2", "room"),
    ("random", "room-2"),
    ("random-2", "room-2"),
  ]


def test_live_with_the_port_taken_is_one_line_and_leaves_nothing(env, monkeypatch, tmp_path):
  """Issue 25 (low): ``play --live`` with port 8765 taken gave a traceback and left an empty /tmp/aslam_live_*;
  there was no port option. Now: a UserError naming the port and --live-port, no temporary folder left."""
  import tempfile

  from aslam.ros2.record import open_recorder
  from aslam.safety import UserError

  monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where mkdtemp puts aslam_live_*
  pytest.importorskip("foxglove")
  with socket.socket() as busy:
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    env.reset()
    with pytest.raises(UserError, match=f"127.0.0.1:{port}.*--live-port"):
      open_recorder(None, env, "play_x", envs=[0], live=True, live_port=port)
  assert list(tmp_path.iterdir()) == []
  rec = open_recorder(None, env, "play_x", envs=[0], live=True, live_port=0)  # any free port
  try:
    assert rec.live.port > 0
  finally:
    rec.abort()
  assert list(tmp_path.iterdir()) == []


def test_play_and_eval_have_a_live_port_option(tmp_path, capsys):
  from aslam.cli import main

  for cmd in (["play", "--checkpoint", "env1_uncertainty"], ["eval", "--agent", "random"]):
    with pytest.raises(SystemExit) as e:
      main([*cmd, "--live-port", "70000", "--steps", "1"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--live-port must be a TCP port" in err and len(err.strip().splitlines()) == 1, err
