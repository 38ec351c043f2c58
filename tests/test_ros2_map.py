"""aslam ros2 explore with a map-variant policy: the node builds the crops from its own SLAM with the
env's ``map_crops`` and feeds them to the policy (checkpoint and exported ONNX), in-process (no DDS)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from aslam.env.map_obs import MapObsConfig, VisitedGrid, map_crops
from aslam.lidar import LidarConfig
from aslam.ros2 import msgs as M
from aslam.ros2.convert import ScanResampler, make_scan, wrap
from aslam.ros2.explore import ExploreConfig, ExploreNode
from aslam.ros2.policy import load_explorer
from aslam.ros2.transport import RELIABLE_QOS, SENSOR_QOS, MemoryTransport

LID = LidarConfig()


@pytest.fixture(scope="module")
def map_checkpoint(tmp_path_factory, make_checkpoint) -> Path:
  """A random map-variant checkpoint (8 x 32 x 32 crops)."""
  return make_checkpoint(tmp_path_factory.mktemp("map_policy") / "model_1.pt", "map")


@pytest.fixture(scope="module")
def map_export(map_checkpoint) -> Path:
  """Its export's policy.onnx (policy.json beside it); about 4 s on 2 cores, so the tests that take it are slow."""
  pytest.importorskip("onnxruntime")
  from aslam.rl.export import export

  export(map_checkpoint, map_checkpoint.parent / "exported", onnx=True, torchscript=False, slim=False)
  return map_checkpoint.parent / "exported" / "policy.onnx"


@pytest.fixture(scope="module")
def reference(map_checkpoint):
  """The checkpoint's actor as exported (normalizer, CNN, GRU, MLP, action mapping): what the node's commands must equal."""
  from aslam.rl.export import ExportedMapActor, load_policy

  actor, cfg, _ = load_policy(map_checkpoint)
  return ExportedMapActor(actor, cfg.env.action).eval(), cfg.env.map_obs


def _odom(x: float, y: float, yaw: float, t: float) -> M.Odometry:
  return M.Odometry(
    header=M.Header(stamp=M.stamp(t), frame_id="odom"),
    child_frame_id="base_footprint",
    pose=M.PoseWithCovariance(pose=M.Pose(position=M.Point(x=x, y=y), orientation=M.yaw_quaternion(yaw))),
  )


def _room_scan(x: float, y: float, yaw: float, t: float) -> M.LaserScan:
  """The 128 policy beams in a 6 x 4 m room centred at the origin (walls at |x| = 3, |y| = 2), from (x, y, yaw)."""
  a = yaw + ScanResampler(LID).angles
  c, s = np.cos(a), np.sin(a)
  with np.errstate(divide="ignore", invalid="ignore"):
    tx = np.where(c > 0, (3.0 - x) / c, np.where(c < 0, (-3.0 - x) / c, np.inf))
    ty = np.where(s > 0, (2.0 - y) / s, np.where(s < 0, (-2.0 - y) / s, np.inf))
  r = np.clip(np.round(np.minimum(tx, ty), 2), LID.min_range, LID.max_range).astype(np.float32)
  return make_scan(r, LID, t)


@pytest.mark.parametrize("kind", ["torch", pytest.param("onnx", marks=pytest.mark.slow)])
def test_map_policy_gets_the_envs_crops_of_the_nodes_own_slam(request, map_checkpoint, reference, kind):
  """Every control step the node's crops equal ``map_crops`` of its SLAM state (log-odds, grid, pose estimate)
  and a visited grid marked at those estimates from the run's start; its command equals the exported actor's
  on (observation, crops) with the GRU state carried; the visited grid starts empty with the SLAM."""
  from aslam.env.env import policy_observation

  model, map_cfg = reference
  pol = load_explorer(map_checkpoint if kind == "torch" else request.getfixturevalue("map_export"))
  assert pol.map_obs == map_cfg == MapObsConfig() and pol.map_shape == (8, 32, 32) and pol.use_uncertainty
  tr = MemoryTransport()
  node = ExploreNode(
    ExploreConfig(transport="memory", stop_twist_interval=0.0, stop_distance=0.0, scan_timeout=60.0, odom_timeout=60.0), pol, tr, log=lambda s: None
  )
  node.start()
  cmds: list[tuple[float, float]] = []
  tr.subscribe("/cmd_vel", M.Twist, RELIABLE_QOS, lambda m: cmds.append((m.linear.x, m.angular.z)))
  scan, odom = tr.publisher("/scan", M.LaserScan, SENSOR_QOS), tr.publisher("/odom", M.Odometry, SENSOR_QOS)
  h = model.initial_state(1)
  visited = None
  try:
    for k in range(4):
      x, y, yaw = -1.0 + 0.1 * k, -0.5 + 0.02 * k, 0.3 + 0.15 * k
      t = 1.0 + 0.1 * k
      odom.publish(_odom(x, y, yaw, t))
      scan.publish(_room_scan(x, y, yaw, t))
      node.tick()
      slam = node._slam
      if visited is None:  # the run starts with the SLAM: nothing visited yet
        visited = VisitedGrid(1, tuple(slam.logodds.shape[1:]), slam.grid_origin, slam.resolution, torch.device("cpu"))
        assert node._visited.cells.sum() == 1, "a fresh visited grid with the start cell alone"
      est = torch.as_tensor(node.pose, dtype=torch.float32)[None]
      visited.mark(est)
      want = map_crops(slam.logodds, slam.grid_origin, slam.resolution, est, map_cfg, visited.cells)
      assert node.crops.dtype == torch.uint8 and torch.equal(node.crops, want), f"step {k}"
      ranges = torch.as_tensor(np.asarray(node.resampler(_room_scan(x, y, yaw, t))))[None]
      obs = policy_observation(ranges, torch.tensor([wrap(yaw)]), torch.tensor([node.stats()["u"]]))
      with torch.inference_mode():
        blank, _, _ = model(obs, torch.zeros_like(want), h)
        cmd, _, h = model(obs, want, h)
      np.testing.assert_allclose(cmds[-1], cmd[0].numpy(), atol=1e-5, err_msg=f"step {k}")
      assert np.abs(blank - cmd).max() > 1e-3, "the command depends on the crops (the comparison means something)"
    assert node.stats()["slam_steps"] == 3
    fine_occ = node.crops[0, 1].float().sum().item()
    assert fine_occ > 0 and node.crops[0, 3].sum() > 0, "the walls and the visited cells show in the fine crop"
  finally:
    node.shutdown()
  obs = np.zeros(pol.obs_dim, np.float32)
  with pytest.raises(ValueError, match="map crops"):
    pol.step(obs)
  with pytest.raises(ValueError, match=r"\(8, 32, 32\)"):
    pol.step(obs, np.zeros((8, 16, 16), np.uint8))


@pytest.mark.slow
def test_a_map_export_with_a_bad_map_obs_is_refused_naming_the_file(map_export, tmp_path):
  """policy.json's map_obs and map_input come from a file: a wrong crop size or a SLAM whose hit frees cells
  is one line naming the file, status 2."""
  import contextlib
  import io

  from aslam.cli import main

  onnx = map_export
  for what, edit in (("size", lambda m: m["map_obs"].update(size=64)), ("hit", lambda m: m["map_input"]["slam"].update(hit=-1.0))):
    d = tmp_path / what
    d.mkdir()
    shutil.copy(onnx, d / "policy.onnx")
    meta = json.loads(onnx.with_name("policy.json").read_text())
    edit(meta)
    (d / "policy.json").write_text(json.dumps(meta))
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as e:
      main(["ros2", "explore", "--transport", "memory", "--duration", "0.2", "--policy", str(d / "policy.onnx")])
    out = err.getvalue()
    assert e.value.code == 2 and len(out.strip().splitlines()) == 1 and str(d / "policy.json") in out and what in out, out


def test_a_hint_policy_plans_on_the_nodes_own_slam(make_checkpoint, tmp_path):
  """A map policy trained with the frontier hint: the node runs the frontier planner on its own SLAM map and
  pose estimate, and the observation's tail is that planner's hint."""
  from aslam.env.frontier import HINT_DIM, FrontierAgent

  pol = load_explorer(make_checkpoint(tmp_path / "model_1.pt", "map_hint"))
  assert pol.map_obs.frontier_hint and pol.obs_dim == 130 + HINT_DIM
  tr = MemoryTransport()
  node = ExploreNode(
    ExploreConfig(transport="memory", stop_twist_interval=0.0, stop_distance=0.0, scan_timeout=60.0, odom_timeout=60.0), pol, tr, log=lambda s: None
  )
  node.start()
  scan, odom = tr.publisher("/scan", M.LaserScan, SENSOR_QOS), tr.publisher("/odom", M.Odometry, SENSOR_QOS)
  seen = []
  orig = node.plan_hint

  def spy(s, p):
    h = orig(s, p)
    seen.append(h)
    return h

  node.plan_hint = spy
  try:
    for k in range(12):
      x, y, yaw = -1.0 + 0.05 * k, -0.5, 0.3
      t = 1.0 + 0.1 * k
      odom.publish(_odom(x, y, yaw, t))
      scan.publish(_room_scan(x, y, yaw, t))
      node.tick()
    planner, view = node._planner
    assert isinstance(planner, FrontierAgent) and view.slam is node._slam
  finally:
    node.shutdown()
  assert len(seen) == 12
  hints = torch.cat(seen)
  assert hints.shape == (12, HINT_DIM) and torch.all((hints[:, 2] > 0).float() + hints[:, 3] + hints[:, 4] == 1.0)
  assert bool((hints[:, 2] > 0).any()), "the planner found a frontier in the room and follows it"


@pytest.mark.slow
def test_a_hint_policy_exports_and_loads_from_onnx(make_checkpoint, tmp_path):
  """The ONNX export of a hint policy: policy.json names the planner's 5 values at the end of obs_layout, and
  the loader sizes obs_dim with them (135) and runs a step."""
  pytest.importorskip("onnxruntime")
  from aslam.env.frontier import HINT_DIM
  from aslam.rl.export import export

  ck = make_checkpoint(tmp_path / "model_1.pt", "map_hint")
  export(ck, tmp_path / "exported", onnx=True, torchscript=False, slim=False)
  meta = json.loads((tmp_path / "exported" / "policy.json").read_text())
  assert meta["obs_dim"] == 130 + HINT_DIM and meta["obs_layout"][-HINT_DIM:][0] == "plan_cos" and meta["map_obs"]["frontier_hint"] is True
  pol = load_explorer(tmp_path / "exported" / "policy.onnx")
  assert pol.obs_dim == 130 + HINT_DIM and pol.map_obs.frontier_hint
  v, w = pol.step(np.zeros(pol.obs_dim, np.float32), np.zeros(pol.map_shape, np.uint8))
  assert np.isfinite(v) and np.isfinite(w)
