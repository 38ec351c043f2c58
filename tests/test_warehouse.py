"""The built-in warehouse scene (env4): reproducible from its USD, aslam's scene conventions, lidar and contacts.

Expected distances come from the USD stage itself (prim bounds via UsdGeom.BBoxCache), not
from the converted MJCF.
"""

from __future__ import annotations

import importlib.util
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from pxr import Usd, UsdGeom

from aslam.scenes import compose_scene, resolve_scene
from aslam.scenes.registry import spawn_regions
from aslam.usd import ConvertConfig, convert_usd

REPO = Path(__file__).resolve().parent.parent
USD_DIR = REPO / "assets" / "usd_import"
MJCF = REPO / "assets" / "mjcf" / "warehouse.xml"
ROBOT_TOP = 0.19
LIDAR_Z = 0.182
DEPTH_PAST = 1.0


def _tool():
  spec = importlib.util.spec_from_file_location("make_warehouse", REPO / "tools" / "make_warehouse.py")
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


@pytest.fixture(scope="module")
def tool():
  return _tool()


@pytest.fixture(scope="module")
def stage() -> Usd.Stage:
  return Usd.Stage.Open(str(USD_DIR / "warehouse.usda"))


def world_range(stage: Usd.Stage, path: str) -> tuple[np.ndarray, np.ndarray]:
  prim = stage.GetPrimAtPath(path)
  assert prim, f"{path} missing from the USD"
  r = UsdGeom.BBoxCache(Usd.TimeCode.Default(), [UsdGeom.Tokens.default_]).ComputeWorldBound(prim).ComputeAlignedRange()
  return np.array(r.GetMin()), np.array(r.GetMax())


def test_usd_layers_are_what_the_tool_writes(tool, tmp_path: Path) -> None:
  files = tool.build(tmp_path)
  assert {f.relative_to(tmp_path).as_posix() for f in files} == {p.relative_to(USD_DIR).as_posix() for p in USD_DIR.rglob("*.usda")}
  for f in files:
    committed = USD_DIR / f.relative_to(tmp_path)
    assert f.read_text() == committed.read_text(), f"{committed} is stale: run python tools/make_warehouse.py --convert"


def _geoms(path: Path) -> dict[str, dict[str, str]]:
  return {g.get("name"): g.attrib for g in ET.parse(path).getroot().find("worldbody").iter("geom")}


@pytest.mark.slow
def test_mjcf_is_what_the_converter_writes(tool, tmp_path: Path) -> None:
  out = tmp_path / "warehouse.xml"
  convert_usd(USD_DIR / "warehouse.usda", out, ConvertConfig(**tool.CONVERT_OPTIONS))
  new, old = _geoms(out), _geoms(MJCF)
  assert set(new) == set(old), f"{MJCF} is stale: run python tools/make_warehouse.py --convert"
  for name, attrs in new.items():
    if "#c" in name and "Guard" in name:  # fitted boxes of CoACD parts: allow 5 mm of solver drift
      assert attrs["type"] == old[name]["type"]
      for key in ("pos", "size"):
        np.testing.assert_allclose(np.fromstring(attrs[key], sep=" "), np.fromstring(old[name][key], sep=" "), atol=5e-3, err_msg=name)
    else:
      assert attrs == old[name], name
  for obj in (tmp_path / "warehouse_assets").glob("*.obj"):
    assert obj.read_text() == (MJCF.parent / "warehouse_assets" / obj.name).read_text()


def test_size_budget_and_layers() -> None:
  files = [*USD_DIR.rglob("*.usda"), MJCF, *(MJCF.parent / "warehouse_assets").iterdir()]
  assert sum(f.stat().st_size for f in files) < 1 << 20
  stage = Usd.Stage.Open(str(USD_DIR / "warehouse.usda"))
  layers = {Path(layer.identifier).name for layer in stage.GetUsedLayers()}
  assert {"warehouse.usda", "rack.usda", "loads.usda", "pallet.usda", "guard.usda"} <= layers


@pytest.fixture(scope="module")
def composed():
  model, robot = compose_scene("warehouse")
  return model, robot


def _name(m: mujoco.MjModel, g: int) -> str:
  return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""


def _z_range(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> tuple[float, float]:
  if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
    mid = m.geom_dataid[g]
    v = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + m.mesh_vertnum[mid]] @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
    return float(v[:, 2].min()), float(v[:, 2].max())
  r = d.geom_xmat[g].reshape(3, 3)
  t = int(m.geom_type[g])
  s = m.geom_size[g]
  if t == mujoco.mjtGeom.mjGEOM_BOX:
    h = float(np.abs(r[2]) @ s)
  elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
    h = s[1] * abs(r[2, 2]) + s[0] * math.hypot(r[2, 0], r[2, 1])
  else:
    h = float(m.geom_rbound[g])
  return float(d.geom_xpos[g, 2] - h), float(d.geom_xpos[g, 2] + h)


def test_scene_conventions(composed, stage) -> None:
  m, robot = composed
  assert resolve_scene("warehouse").samefile(MJCF)
  d = mujoco.MjData(m)
  mujoco.mj_kinematics(m, d)
  static = [g for g in range(m.ngeom) if m.geom_bodyid[g] != robot.body_id]
  lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
  for g in static:
    if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE and m.geom_group[g] in (0, 3):
      lo, hi = np.minimum(lo, d.geom_xpos[g, :2]), np.maximum(hi, d.geom_xpos[g, :2])
  size = hi - lo
  assert 19.5 < size[0] < 23 and 14.5 < size[1] < 18, size  # about 20 x 15 m (plus dock recesses and vestibule)
  names = {_name(m, g) for g in static}
  for g in static:
    contact = (int(m.geom_contype[g]), int(m.geom_conaffinity[g]))
    assert contact in ((0, 0), (1, 2)), (_name(m, g), contact)
    if m.geom_group[g] == 3:
      assert contact == (1, 2)
    if m.geom_group[g] == 2:
      assert contact == (0, 0)
  # nothing low is passable: every seen geom reaching below the robot's top collides or has collision parts
  for g in static:
    if m.geom_group[g] != 0:
      continue
    z0, _ = _z_range(m, d, g)
    if z0 < ROBOT_TOP:
      assert m.geom_contype[g] == 1 or f"{_name(m, g)}#c0" in names, _name(m, g)
  # beams at several heights, low ones collide
  beams = [g for g in static if "/Beam" in _name(m, g)]
  heights = sorted({round(_z_range(m, d, g)[0], 3) for g in beams})
  assert len(heights) >= 4 and heights[0] < LIDAR_Z < heights[0] + 0.1 and any(h > 0.5 for h in heights)
  for g in beams:
    if _z_range(m, d, g)[0] < ROBOT_TOP:
      assert m.geom_contype[g] == 1 and m.geom_conaffinity[g] == 2
  # spawn regions: several, inside the hall
  regions = spawn_regions(m)
  assert len(regions) >= 5
  wmin, wmax = world_range(stage, "/World/Building/Walls/West_0"), world_range(stage, "/World/Building/Walls/East")
  assert np.all(regions[:, 0] >= wmin[1][0]) and np.all(regions[:, 2] <= wmax[0][0])


@pytest.fixture(scope="module")
def sim():
  from aslam.sim import BatchSim, SimConfig

  return BatchSim(SimConfig(scene="warehouse", num_envs=2, device="cpu", spawn_candidates=256))


def _lidar_origin(sim, x: float, y: float, yaw: float) -> np.ndarray:
  mx, my = sim.robot.lidar_pos[:2]
  return np.array([x + math.cos(yaw) * mx - math.sin(yaw) * my, y + math.sin(yaw) * mx + math.cos(yaw) * my])


def test_lidar_hits_low_beam_and_passes_under_high_beam(sim, stage, tool) -> None:
  """Facing rack row A from aisle 1: a low-beam bay stops the scan at its front beam; an empty
  high-beam bay lets it pass under both beams to the hall's north wall."""
  low_lo, low_hi = world_range(stage, "/World/Racks/RowA/Bay_0/BeamFront_0")
  high_lo, _ = world_range(stage, "/World/Racks/RowA/Bay_1/BeamFront_0")
  wall_lo, _ = world_range(stage, "/World/Building/Walls/North")
  assert low_lo[2] < LIDAR_Z < low_hi[2] and high_lo[2] > LIDAR_Z
  assert not stage.GetPrimAtPath("/World/Racks/RowA/Load_1_0_0")  # the empty floor slot of bay 1
  x_low = tool.X0 + 0.5 * tool.W_BAY
  x_high = tool.X0 + 1.25 * tool.W_BAY
  poses = torch.tensor([[x_low, 5.0, math.pi / 2], [x_high, 5.0, math.pi / 2]])
  sim.reset(torch.tensor([0, 1]), poses)
  got = sim.true_dist.cpu().numpy()
  mid = np.argsort(np.abs(sim.lidar.angles_np))[:2]  # the two beams nearest the heading
  for w, target in ((0, low_lo[1]), (1, wall_lo[1])):
    o = _lidar_origin(sim, *poses[w].tolist())
    for b in mid:
      want = (target - o[1]) / math.cos(float(sim.lidar.angles_np[b]))
      assert got[w, b] == pytest.approx(want, abs=0.01), (w, b)
  o = _lidar_origin(sim, *poses[1].tolist())
  assert got[1, mid].min() > (low_lo[1] - o[1]) + DEPTH_PAST  # well past the line of the bay's front beams


def test_robot_collides_with_low_beam_and_fits_under_high_beam(composed, stage, tool) -> None:
  m, robot = composed
  d = mujoco.MjData(m)
  beam_lo, beam_hi = world_range(stage, "/World/Racks/RowA/Bay_0/BeamFront_0")

  def contacts(x: float, y: float, yaw: float = math.pi / 2) -> int:
    d.qpos[list(robot.qpos_adr)] = (x, y, yaw)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    return int(d.ncon)

  x_low = tool.X0 + 0.5 * tool.W_BAY
  assert contacts(x_low, beam_lo[1] - 0.3) == 0
  assert contacts(x_low, (beam_lo[1] + beam_hi[1]) / 2) > 0  # driving into the low beam
  x_high = tool.X0 + 1.25 * tool.W_BAY
  assert contacts(x_high, beam_lo[1] + 0.4) == 0  # under the 0.6 m beam, in the empty slot


def test_sim_spawns_and_steps(sim) -> None:
  regions = spawn_regions(sim.mjm)
  p = sim.spawn_poses_np
  inside = np.zeros(len(p), dtype=bool)
  for x0, y0, x1, y1 in regions:
    inside |= (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
  assert inside.all()
  sim.reset()
  for _ in range(5):
    sim.step(torch.full((2,), 0.2), torch.full((2,), 0.3))
  sim.check()
  assert torch.isfinite(sim.pose).all()
  assert (sim.ranges > 0).all()
