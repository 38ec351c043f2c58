"""Bring your own MJCF: a scene written the way MuJoCo users write them (a floor plane with MuJoCo's
default contype / conaffinity, bodies, an STL mesh, no spawn sites) works for the sim, the lidar,
spawning, eval and train; a scene aslam cannot simulate is refused with what to change."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from aslam.cli import main
from aslam.scenes.registry import SceneError, compose_scene, ground_geoms

_BOX_FACES = [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]


def write_stl(path: Path, half: tuple[float, float, float], z0: float) -> None:
  """A binary STL of a box with half sizes ``half`` standing on z = z0."""
  v = np.array([[sx * half[0], sy * half[1], sz * half[2]] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
  v[:, 2] += half[2] + z0
  with path.open("wb") as f:
    f.write(b"\0" * 80 + struct.pack("<I", len(_BOX_FACES)))
    for t in _BOX_FACES:
      a, b, c = v[t]
      n = np.cross(b - a, c - a)
      f.write(struct.pack("<12fH", *(n / np.linalg.norm(n)), *a, *b, *c, 0))


SCENE = """<mujoco model="byo">
  <asset><mesh name="pillar" file="pillar.stl"/></asset>
  <worldbody>
    <light pos="0 0 5" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="0 0 0.1" rgba="0.8 0.8 0.8 1"/>
    <body name="walls">
      <geom name="north" type="box" size="3 0.1 0.5" pos="0 3 0.5"/>
      <geom name="south" type="box" size="3 0.1 0.5" pos="0 -3 0.5"/>
      <geom name="east" type="box" size="0.1 3 0.5" pos="3 0 0.5"/>
      <geom name="west" type="box" size="0.1 3 0.5" pos="-3 0 0.5"/>
    </body>
    <body name="obstacle" pos="1 1 0"><geom name="pillar" type="mesh" mesh="pillar"/></body>
    <geom name="drum" type="cylinder" size="0.3 0.5" pos="-1 -1 0.5"/>
    EXTRA
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def byo(tmp_path_factory) -> Path:
  d = tmp_path_factory.mktemp("byo")
  write_stl(d / "pillar.stl", (0.25, 0.4, 0.5), 0.0)
  (d / "byo.xml").write_text(SCENE.replace("EXTRA", ""))
  return d / "byo.xml"


def _variant(byo: Path, extra: str, name: str) -> Path:
  p = byo.with_name(name)
  p.write_text(SCENE.replace("EXTRA", extra))
  return p


def test_floor_is_ground_and_walls_are_obstacles(byo: Path):
  model, robot = compose_scene(byo)
  floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
  assert ground_geoms(model, robot.body_id) == [floor]
  assert model.geom_contype[floor] == 0 and model.geom_conaffinity[floor] == 0
  for name in ("north", "pillar", "drum"):
    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    assert model.geom_contype[g] == 1 and model.geom_conaffinity[g] == 1  # as written


@pytest.mark.slow
def test_sim_spawns_inside_and_counts_only_obstacle_contacts(byo: Path):
  from aslam.sim import BatchSim, SimConfig

  with pytest.warns(UserWarning, match="no 'spawn"):
    sim = BatchSim(SimConfig(scene=str(byo), num_envs=2, device="cpu", spawn_candidates=64))
  # no spawn sites: the walls' extent; every candidate inside the arena, off the obstacles
  assert np.all(np.abs(sim.spawn_poses_np[:, :2]) < 2.9)
  # at rest on the floor: no contact
  for _ in range(3):
    sim.step(torch.zeros(2), torch.zeros(2))
  assert int(sim.collided.sum()) == 0
  # driving into the east wall: contact
  sim.reset(poses=torch.tensor([[2.5, 0.0, 0.0], [2.5, -1.5, 0.0]]))
  hit = False
  for _ in range(30):
    sim.step(torch.full((2,), 0.4), torch.zeros(2))
    hit |= bool(sim.collided.all())
  assert hit
  # the lidar sees the STL pillar: from (1, 0) facing +y the pillar's face at y = 0.6 is 0.6 m away
  sim.reset(poses=torch.tensor([[1.032, 0.0, np.pi / 2], [-2.0, 0.0, 0.0]]))
  sim.step(torch.zeros(2), torch.zeros(2))
  mid = sim.ranges.shape[1] // 2
  assert float(sim.ranges[0, mid - 1 : mid + 1].mean()) == pytest.approx(0.6, abs=0.05)


def test_unsupported_scenes_are_refused_with_what_to_change(byo: Path):
  free = _variant(byo, '<body name="crate" pos="0 2 0.2"><freejoint/><geom type="box" size="0.2 0.2 0.2"/></body>', "free.xml")
  with pytest.raises(SceneError, match="body 'crate' can move.*remove its joints"):
    compose_scene(free)
  from aslam.sim import BatchSim, SimConfig
  from aslam.sim.spawn import SpawnError

  far = _variant(byo, '<site name="spawn_far" type="box" pos="150 0 0.01" size="1 1 0.01"/>', "far.xml")
  with pytest.raises(SpawnError, match="outside the scene's obstacles.*move the 'spawn\\*' site"):
    BatchSim(SimConfig(scene=str(far), num_envs=1, device="cpu", spawn_candidates=8))
  empty = byo.with_name("empty.xml")
  empty.write_text('<mujoco><worldbody><geom type="plane" size="5 5 0.1"/></worldbody></mujoco>')
  with pytest.raises(SpawnError, match="add box sites named 'spawn\\*'"):
    BatchSim(SimConfig(scene=str(empty), num_envs=1, device="cpu", spawn_candidates=8))


def test_scene_mesh_casts_walls_as_planes_and_height_fields(tmp_path: Path):
  from aslam.lidar import static_scene_triangles

  xml = """<mujoco><asset><hfield name="hill" nrow="3" ncol="3" size="1 1 0.5 0.1" elevation="0 0 0 0 1 0 0 0 0"/></asset>
  <worldbody><geom name="floor" type="plane" size="0 0 1"/>
  <geom name="wall" type="plane" size="0 0 1" pos="4 0 0" zaxis="-1 0 0"/>
  <geom name="hill" type="hfield" hfield="hill" pos="0 -3 0"/></worldbody></mujoco>"""
  model = mujoco.MjModel.from_xml_string(xml)
  v, f, g = static_scene_triangles(model)
  names = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(k)) for k in np.unique(g)}
  assert names == {"wall", "hill"}  # the floor (facing up) is left out
  wall = v[f[g == mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "wall")].ravel()]
  assert np.allclose(wall[:, 0], 4.0) and np.ptp(wall[:, 1]) == pytest.approx(100.0)
  hill = v[f[g == mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "hill")].ravel()]
  assert hill[:, 2].max() == pytest.approx(0.5) and hill[:, 2].min() == pytest.approx(-0.1)


@pytest.mark.slow
def test_byo_scene_runs_eval_train_and_play(byo: Path, tmp_path: Path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  main(["eval", "--agent", "random", "--scenes", str(byo), "--runs", "2", "--steps", "20", "--device", "cpu", "--no-figures", "--name", "byo"])
  rep = json.loads((tmp_path / "results" / "byo" / "metrics.json").read_text())
  assert "byo" in json.dumps(rep)
  args = ["train", "--scene", str(byo), "--num-envs", "2", "--device", "cpu", "--steps-per-env", "8", "--iterations", "1", "--env.slam", "toy"]
  main([*args, "--ppo.num-mini-batches", "1", "--ppo.num-learning-epochs", "1", "--log-root", "runs", "--run-name", "byo"])
  assert (tmp_path / "runs" / "byo" / "model_1.pt").is_file()
  main(["play", "--checkpoint", "runs/byo", "--steps", "10", "--device", "cpu"])
  assert (tmp_path / "runs" / "byo" / "play_model_1_byo.png").is_file()


def test_scene_size_limits_are_options(byo: Path):
  from aslam.scenes.registry import SceneLimits

  with pytest.raises(SceneError, match=r"geoms, more than max_geoms=5 .*--env.sim.limits.max-geoms"):
    compose_scene(byo, limits=SceneLimits(max_geoms=5))
  with pytest.raises(SceneError, match="mesh triangles, more than max_mesh_faces=4"):
    compose_scene(byo, limits=SceneLimits(max_mesh_faces=4))
  with pytest.raises(SceneError, match="m of obstacle extent, more than max_extent=5"):
    compose_scene(byo, limits=SceneLimits(max_extent=5.0))
  with pytest.raises(SystemExit) as e:
    main(["train", "--scene", str(byo), "--device", "cpu", "--env.sim.limits.max-geoms", "5", "--log-root", str(byo.parent / "runs")])
  assert e.value.code == 2 and not (byo.parent / "runs").exists()
