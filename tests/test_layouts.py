"""Per-world layouts in one MJWarp model: lidar against each world's own layout, spawns, resets.

The geometry here is the test's own (numpy ray casting against the layout file's rectangles,
circles and triangles), not aslam.sim.layouts' records.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from aslam.lidar import LidarConfig
from aslam.scenes.maze import load_layouts, rough_bumps
from aslam.sim import BatchSim, SimConfig
from aslam.sim.layouts import LayoutPoolConfig, parse_procedural

MOUNT = (-0.032, 0.0)

SIMPLE = {
  "border_thickness": 0.2,
  "wall_height": 0.5,
  "room": {"arena": [6.0, 6.0], "rects": [], "difficulty": 0.0},
  "things": {
    "arena": [8.0, 5.0],
    "rects": [[5.0, 2.0, 1.0, 1.0]],
    "circles": [[2.0, 2.5, 0.3]],
    # the 'right' prototype (legs 1.0 x 0.6) with its right angle at layout (3.5, 3.6), rotated by 90 degrees
    "tris": [[3.5, 3.6, 3.5, 4.6, 2.9, 3.6]],
    "difficulty": 0.5,
  },
}


def _polys(L):
  """(convex CCW polygons, circles) of a MazeLayout in the world frame (arena centred)."""
  w, h, b = L.arena[0], L.arena[1], L.border
  ox, oy = w / 2, h / 2

  def rect(x, y, rw, rh):
    return np.array([[x, y], [x + rw, y], [x + rw, y + rh], [x, y + rh]]) - [ox, oy]

  polys = [rect(0, 0, w, b), rect(0, h - b, w, b), rect(0, b, b, h - 2 * b), rect(w - b, b, b, h - 2 * b)]
  polys += [rect(*r) for r in L.rects] + [p - [ox, oy] for p in rough_bumps(L)]
  for t in L.tris:
    p = np.asarray(t, dtype=float).reshape(3, 2)
    area = np.cross(p[1] - p[0], p[2] - p[0])
    polys.append((p if area > 0 else p[::-1]) - [ox, oy])
  circles = [(x - ox, y - oy, r) for x, y, r in L.circles]
  return polys, circles


def _cast(L, pose, angles):
  """Distances along the beams from the lidar of a robot at ``pose`` (the test's own ray casting)."""
  polys, circles = _polys(L)
  x, y, th = pose
  o = np.array([x + math.cos(th) * MOUNT[0], y + math.sin(th) * MOUNT[0]])
  out = []
  for a in angles:
    d = np.array([math.cos(th + a), math.sin(th + a)])
    best = np.inf
    for p in polys:
      for i in range(len(p)):
        q0, e = p[i], p[(i + 1) % len(p)] - p[i]
        den = d[0] * e[1] - d[1] * e[0]
        if abs(den) < 1e-12:
          continue
        w = q0 - o
        t = (w[0] * e[1] - w[1] * e[0]) / den
        u = (w[0] * d[1] - w[1] * d[0]) / den
        if t >= 0 and 0 <= u <= 1:
          best = min(best, t)
    for cx, cy, r in circles:
      f = o - [cx, cy]
      bq, cq = f @ d, f @ f - r * r
      disc = bq * bq - cq
      if disc >= 0 and -bq + math.sqrt(disc) >= 0:
        best = min(best, max(-bq - math.sqrt(disc), 0.0))
    out.append(best)
  return np.array(out)


def _clearance(L, point):
  polys, circles = _polys(L)
  best = np.inf
  for p in polys:
    inside = all(np.cross(p[(i + 1) % len(p)] - p[i], point - p[i]) >= 0 for i in range(len(p)))
    if inside:
      return 0.0
    for i in range(len(p)):
      a, e = p[i], p[(i + 1) % len(p)] - p[i]
      s = np.clip((point - a) @ e / (e @ e), 0, 1)
      best = min(best, float(np.linalg.norm(point - (a + s * e))))
  for cx, cy, r in circles:
    best = min(best, max(float(np.hypot(point[0] - cx, point[1] - cy)) - r, 0.0))
  return best


@pytest.fixture(scope="module")
def simple_file(tmp_path_factory):
  path = tmp_path_factory.mktemp("layouts") / "simple.json"
  path.write_text(json.dumps(SIMPLE))
  return path


def _simple_sim(path, n=2, **kw):
  cfg = SimConfig(scene="procedural", num_envs=n, device="cpu", layouts=LayoutPoolConfig(file=str(path), spawn_per_layout=16, redraw="cycle"), **kw)
  return BatchSim(cfg)


def test_lidar_analytic_two_layouts_side_by_side(simple_file):
  sim = _simple_sim(simple_file)
  names = sim.layouts.bank.names
  assert names == ["room", "things"]  # sorted by difficulty
  assert sim.layouts.layout.tolist() == [0, 1]  # cycle: world i shows layout i
  poses = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2]])
  sim.reset(torch.arange(2), poses)
  d = sim.true_dist.numpy()
  # closed form: world 0 (6 x 6 room) beam 0 points to -y: the south wall's inner face 2.8 m away
  assert abs(d[0, 0] - 2.8) < 1e-3 and abs(d[0, -1] - 2.8) < 1e-3
  # world 1 facing +y: beam 0 points to +x, the box face at x = 1 (lidar at y = -0.032); beam 127 to -x, the column
  assert abs(d[1, 0] - 1.0) < 1e-3
  assert abs(d[1, -1] - (2.0 - math.sqrt(0.09 - 0.032**2))) < 1e-3
  # every beam of both worlds against the test's own ray casting, at a few poses
  layouts = list(load_layouts(simple_file).values())
  rng = np.random.default_rng(0)
  for _ in range(3):
    p = np.array([[rng.uniform(-1.5, 1.5), rng.uniform(-1.5, -0.9), rng.uniform(-np.pi, np.pi)] for _ in range(2)])
    sim.reset(torch.arange(2), torch.as_tensor(p, dtype=torch.float32))
    d = sim.true_dist.numpy()
    for w in range(2):
      ref = _cast(layouts[w], p[w], sim.lidar.angles_np)
      np.testing.assert_allclose(d[w], ref, atol=1e-3)
  # the worlds differ: the same pose sees different walls
  same = torch.tensor([[0.5, -1.0, 0.3], [0.5, -1.0, 0.3]])
  sim.reset(torch.arange(2), same)
  assert np.abs(sim.true_dist.numpy()[0] - sim.true_dist.numpy()[1]).max() > 0.5


@pytest.mark.slow
def test_physics_per_world(simple_file):
  sim = _simple_sim(simple_file)
  # facing +x at x = 0.55: world 1 has the box face at x = 1 ahead, world 0 open space to x = 2.8
  sim.reset(torch.arange(2), torch.tensor([[0.55, 0.0, 0.0], [0.55, 0.0, 0.0]]))
  hit = np.zeros(2, dtype=bool)
  for _ in range(25):
    sim.step(0.3, 0.0)
    hit |= sim.collided.numpy() > 0
  assert hit.tolist() == [False, True]
  assert sim.pose[1, 0] < 1.0 - 0.07 + 0.02  # stopped at the box (front of the base 0.038 m ahead of the origin)
  assert sim.pose[0, 0] > 1.2


@pytest.mark.slow
def test_pool_lidar_matches_mjwarp_rays():
  kw = dict(scene="procedural:test:4", num_envs=4, device="cpu", seed=1, layouts=LayoutPoolConfig(spawn_per_layout=8, redraw="cycle"))
  a = BatchSim(SimConfig(**kw))
  b = BatchSim(SimConfig(**kw, lidar=LidarConfig(backend="mjwarp", mjwarp_bvh=False)))
  assert a.layouts.layout.tolist() == b.layouts.layout.tolist() == [0, 1, 2, 3]
  torch.testing.assert_close(a.pose, b.pose)
  da, db = a.true_dist.numpy(), b.true_dist.numpy()
  ok = (da >= 0) & (db >= 0)
  assert ok.mean() > 0.9
  np.testing.assert_allclose(da[ok], db[ok], atol=1e-4)
  # and against the test's own casting of each world's layout
  layouts = a.layouts.world_layouts()
  for w in range(4):
    ref = _cast(layouts[w], a.pose[w].numpy().astype(float), a.lidar.angles_np)
    fin = np.isfinite(ref) & (ref < 20)
    np.testing.assert_allclose(da[w][fin], ref[fin], atol=1e-3)


@pytest.fixture(scope="module")
def bank_sim():
  cfg = SimConfig(scene="procedural:train:12", num_envs=6, device="cpu", seed=3, layouts=LayoutPoolConfig(spawn_per_layout=32))
  return BatchSim(cfg)


@pytest.mark.slow
def test_spawns_clear_of_each_worlds_walls(bank_sim):
  sim = bank_sim
  seen = set()
  for k in range(5):
    sim.reset(torch.arange(6) if k == 0 else torch.tensor([0, 2, 3, 5]))
    layouts = sim.layouts.world_layouts()
    seen |= set(sim.layouts.layout.tolist())
    for w in range(6):
      x, y, th = sim.pose[w].numpy().astype(float)
      lidar = np.array([x + math.cos(th) * MOUNT[0], y + math.sin(th) * MOUNT[0]])
      assert _clearance(layouts[w], lidar) >= 0.35 - 1e-6
    td = sim.true_dist.numpy()
    assert ((td > 0.3) | (td == -1)).all()
    sim.step(0.0, 0.0)
    assert (sim.collided.numpy() == 0).all()
  assert len(seen) >= 6


def test_reset_redraws_only_reset_worlds(bank_sim):
  sim = bank_sim
  sim.reset()
  changed = np.zeros(6, dtype=bool)
  for _ in range(4):
    before = dict(
      layout=sim.layouts.layout.clone(),
      xpos=sim.d.geom_xpos.numpy().copy(),
      size=sim.m.geom_size.numpy().copy(),
      rec=sim.layouts.rec.numpy().copy(),
      ranges=sim.ranges.clone(),
    )
    sim.reset(torch.tensor([1, 4]))
    keep = [0, 2, 3, 5]
    assert torch.equal(sim.layouts.layout[keep], before["layout"][keep])
    np.testing.assert_array_equal(sim.d.geom_xpos.numpy()[keep], before["xpos"][keep])
    np.testing.assert_array_equal(sim.m.geom_size.numpy()[keep], before["size"][keep])
    np.testing.assert_array_equal(sim.layouts.rec.numpy()[keep], before["rec"][keep])
    assert torch.equal(sim.ranges[keep], before["ranges"][keep])
    changed |= (sim.layouts.layout != before["layout"]).numpy()
    # a redrawn world's border box has the new layout's size
    for w in (1, 4):
      L = sim.layouts.bank.layouts[int(sim.layouts.layout[w])]
      g = sim.layouts._slot_geom.numpy()[0]
      np.testing.assert_allclose(sim.m.geom_size.numpy()[w, g, :2], [L.arena[0] / 2, L.border / 2], atol=1e-5)
  assert changed[[1, 4]].all() and not changed[[0, 2, 3, 5]].any()


@pytest.mark.slow
def test_same_seed_same_layouts(bank_sim):
  cfg = bank_sim.cfg
  other = BatchSim(cfg)
  assert other.layouts.layout.tolist() == BatchSim(cfg).layouts.layout.tolist()
  a, b = BatchSim(cfg), BatchSim(cfg)
  for _ in range(2):
    a.reset(torch.tensor([0, 3]))
    b.reset(torch.tensor([0, 3]))
  assert torch.equal(a.layouts.layout, b.layouts.layout) and torch.equal(a.pose, b.pose) and torch.equal(a.ranges, b.ranges)


def test_scene_names_and_errors(simple_file):
  cfg = LayoutPoolConfig()
  assert parse_procedural("procedural", cfg) == ("train", cfg.count, 0)
  assert parse_procedural("procedural:test", cfg) == ("test", 100, 0)
  assert parse_procedural("procedural:train:7", cfg) == ("train", 7, 0)
  for bad, msg in (("procedural:val", "split"), ("procedural:test:x", "integer"), ("procedural:test:0", "at least 1")):
    with pytest.raises(ValueError, match=msg):
      parse_procedural(bad, cfg)
  with pytest.raises(ValueError, match="mjwarp_bvh"):
    _simple_sim(simple_file, lidar=LidarConfig(backend="mjwarp", mjwarp_bvh=True))


def test_env_auto_reset_draws_new_layouts_and_slam_grid_covers_them():
  from aslam.env import ActiveSlamEnv, EnvConfig

  sim = SimConfig(scene="procedural:train:6", num_envs=4, device="cpu", layouts=LayoutPoolConfig(spawn_per_layout=16, redraw="cycle"))
  env = ActiveSlamEnv(EnvConfig(sim=sim, slam="warp", episode_length=3, collision_range=0.0, terminate_on_contact=False))
  ex, ey = env.sim.layouts.bank.half_extent
  x0, x1, y0, y1 = env.slam.grid_extent
  assert x0 <= -ex and x1 >= ex and y0 <= -ey and y1 >= ey
  start = env.sim.layouts.layout.clone()
  for _ in range(3):
    env.step(torch.zeros(4, 2))
  assert env.sim.layouts.layout.tolist() == ((start + 4) % 6).tolist()  # time-out of every env: the next layouts
  # spawn poses of the new episode lie in the new layouts' own pools
  spawn = env.sim.layouts.spawn
  for w in range(4):
    pool = spawn[int(env.sim.layouts.layout[w])]
    assert torch.isclose(pool, env.sim.pose[w]).all(-1).any()


@pytest.mark.slow
def test_curriculum_widens_the_layout_window_easy_to_hard():
  from aslam.env import ActiveSlamEnv, EnvConfig
  from aslam.env.config import CurriculumConfig

  sim = SimConfig(scene="procedural:train:8", num_envs=6, device="cpu", layouts=LayoutPoolConfig(spawn_per_layout=8))
  env = ActiveSlamEnv(EnvConfig(sim=sim, slam="toy", curriculum=CurriculumConfig(enabled=True, start=0.25, ramp_iterations=4)))
  diff = env.sim.layouts.bank.difficulty
  assert (np.diff(diff) >= 0).all()  # the bank is sorted easy to hard
  drawn = set()
  for _ in range(6):
    env.reset()
    drawn |= set(env.sim.layouts.layout.tolist())
  assert drawn <= {0, 1}
  env.on_iteration(2)
  assert env.curriculum_fraction == pytest.approx(0.625)
  env.on_iteration(4)
  for _ in range(8):
    env.reset()
    drawn |= set(env.sim.layouts.layout.tolist())
  assert max(drawn) >= 6
  with pytest.raises(ValueError, match="procedural"):
    ActiveSlamEnv(
      EnvConfig(sim=SimConfig(scene="env1", num_envs=1, device="cpu", spawn_candidates=64), slam="toy", curriculum=CurriculumConfig(enabled=True))
    )


@pytest.mark.slow
def test_train_cli_on_procedural_layouts_with_curriculum(tmp_path):
  from aslam.cli import main

  args = ["train", "--scene", "procedural:train:4", "--num-envs", "2", "--device", "cpu", "--iterations", "2", "--steps-per-env", "4"]
  args += ["--env.curriculum.enabled", "--env.curriculum.ramp-iterations", "2", "--env.slam", "toy", "--log-root", str(tmp_path), "--run-name", "p"]
  main(args + ["--env.sim.layouts.spawn-per-layout", "8"])
  assert (tmp_path / "p" / "model_2.pt").is_file()
  cfg = json.loads((tmp_path / "p" / "config.json").read_text())
  assert cfg["env"]["sim"]["scene"] == "procedural:train:4" and cfg["env"]["curriculum"]["enabled"] is True


def test_world_segments_outline_the_worlds_layout(simple_file):
  sim = _simple_sim(simple_file)
  segs = sim.layouts.world_segments(1)  # 'things': 8 x 5 arena, a box, a column, a triangle
  assert segs.shape[1] == 4 and len(segs) == 4 * 4 + 4 + 3 + 32
  assert np.isclose(np.abs(segs[:, [0, 2]]).max(), 4.0) and np.isclose(np.abs(segs[:, [1, 3]]).max(), 2.5)


@pytest.mark.slow
def test_bank_does_not_depend_on_the_worker_count():
  from aslam.sim.layouts import bank_from_scene, spawn_pools

  cfg = LayoutPoolConfig()
  one = bank_from_scene("procedural:train:16", dataclasses_replace(cfg, workers=1))
  two = bank_from_scene("procedural:train:16", dataclasses_replace(cfg, workers=2))
  assert one.names == two.names and np.array_equal(one.rec, two.rec) and np.array_equal(one.count, two.count)
  a = spawn_pools(one.layouts[:8], 8, 0.35, MOUNT, seed=1, workers=1)
  b = spawn_pools(one.layouts[:8], 8, 0.35, MOUNT, seed=1, workers=2)
  np.testing.assert_array_equal(a, b)


def dataclasses_replace(cfg, **kw):
  import dataclasses

  return dataclasses.replace(cfg, **kw)


def test_mjwarp_sees_the_column_and_triangle_where_the_pool_lidar_does(simple_file):
  """MJWarp's own ray cast on the per-world model fields (mesh prism pose with MuJoCo's mesh frame
  offset, cylinder, box) agrees with the pool lidar in the layout with all three kinds."""
  a = _simple_sim(simple_file)
  b = _simple_sim(simple_file, lidar=LidarConfig(backend="mjwarp", mjwarp_bvh=False))
  rng = np.random.default_rng(4)
  hits = 0
  for _ in range(4):
    p = torch.tensor([[0.0, 0.0, 0.0], [rng.uniform(-1.5, 0.5), rng.uniform(-1.8, -0.8), rng.uniform(0.5, 2.6)]], dtype=torch.float32)
    a.reset(torch.arange(2), p)
    b.reset(torch.arange(2), p)
    np.testing.assert_allclose(a.true_dist.numpy(), b.true_dist.numpy(), atol=1e-4)
    # beams of world 1 that end on the triangle (world corners (-0.5, 1.1), (-0.5, 2.1), (-1.1, 1.1))
    x, y, th = p[1].numpy().astype(float)
    o = np.array([x + math.cos(th) * MOUNT[0], y + math.sin(th) * MOUNT[0]])
    d = a.true_dist.numpy()[1]
    ang = th + a.lidar.angles_np
    end = o + d[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    tri = np.array([[-0.5, 1.1], [-0.5, 2.1], [-1.1, 1.1]])
    on = np.zeros(len(end), dtype=bool)
    for i in range(3):
      q0, e = tri[i], tri[(i + 1) % 3] - tri[i]
      s_ = np.clip(((end - q0) @ e) / (e @ e), 0, 1)
      on |= np.linalg.norm(end - (q0 + s_[:, None] * e), axis=1) < 1e-3
    hits += int((on & (d > 0)).sum())
  assert hits >= 5


@pytest.mark.slow
def test_robot_stops_at_a_triangle_of_its_own_world(simple_file):
  sim = _simple_sim(simple_file)
  sim.reset(torch.arange(2), torch.tensor([[-0.8, 0.4, math.pi / 2], [-0.8, 0.4, math.pi / 2]]))
  hit = np.zeros(2, dtype=bool)
  for _ in range(30):
    sim.step(0.3, 0.0)
    hit |= sim.collided.numpy() > 0
  assert hit.tolist() == [False, True]
  assert 0.9 < float(sim.pose[1, 1]) < 1.1 and float(sim.pose[0, 1]) > 1.2  # stopped at the edge y = 1.1


@pytest.mark.slow
def test_grid_lidar_reads_the_same_as_the_brute_force_lidar():
  kw = dict(scene="procedural:train:12", num_envs=6, device="cpu", seed=5)
  a = BatchSim(SimConfig(**kw, layouts=LayoutPoolConfig(spawn_per_layout=16)))
  b = BatchSim(SimConfig(**kw, layouts=LayoutPoolConfig(spawn_per_layout=16, lidar_grid=1.0)))
  assert b.layouts.grid is not None and b.layouts.grid.items.shape[0] == 12
  for k in range(4):
    if k:
      a.reset(torch.tensor([1, 3, 4]))
      b.reset(torch.tensor([1, 3, 4]))
    assert torch.equal(a.layouts.layout, b.layouts.layout)
    for _ in range(3):
      a.step(0.3, 0.5)
      b.step(0.3, 0.5)
      torch.testing.assert_close(a.pose, b.pose)
      np.testing.assert_array_equal(a.true_dist.numpy(), b.true_dist.numpy())
      np.testing.assert_array_equal(a.ranges.numpy(), b.ranges.numpy())
