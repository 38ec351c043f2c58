"""aslam.eval: metrics with known answers, the free-space raster, baselines, the CLI and figures (CPU)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from aslam import metrics as M
from aslam.agents import FrontierAgent, RandomAgent, descend, wavefront, wavefront_reference
from aslam.eval.raster import RasterConfig, build_raster, scene_key, scene_raster, slice_triangles
from aslam.eval.run import EvalOptions, evaluate_scene
from aslam.scenes.registry import compose_scene

ROOM = """<mujoco model="room">
  <default><default class="wall"><geom type="box" contype="1" conaffinity="2" condim="1" group="0"/></default></default>
  <worldbody>
    <geom name="floor" type="plane" size="3 3 0.1" contype="0" conaffinity="0" group="2"/>
    <geom class="wall" pos="0 {h} 0.25" size="{o} 0.1 0.25"/>
    <geom class="wall" pos="0 -{h} 0.25" size="{o} 0.1 0.25"/>
    <geom class="wall" pos="{h} 0 0.25" size="0.1 {o} 0.25"/>
    <geom class="wall" pos="-{h} 0 0.25" size="0.1 {o} 0.25"/>
    {extra}
    <site name="spawn_0" type="box" pos="{sx} {sy} 0.005" size="{ss} {ss} 0.005" group="5"/>
  </worldbody>
</mujoco>
"""

POCKET = """<geom class="wall" pos="3 3.35 0.25" size="0.45 0.05 0.25"/><geom class="wall" pos="3 2.65 0.25" size="0.45 0.05 0.25"/>
    <geom class="wall" pos="3.4 3 0.25" size="0.05 0.3 0.25"/><geom class="wall" pos="2.6 3 0.25" size="0.05 0.3 0.25"/>
    <geom type="cylinder" group="0" contype="1" conaffinity="2" pos="0.5 0.5 0.25" size="0.3 0.25"/>"""


def room(tmp_path: Path, half: float = 1.0, extra: str = "", spawn=(0.0, 0.0, 0.2), name: str = "room.xml") -> Path:
  """A square room with inner faces at +-half (walls 0.2 m thick, 0.5 m high)."""
  p = tmp_path / name
  h = half + 0.1
  p.write_text(ROOM.format(h=h, o=h + 0.1, extra=extra, sx=spawn[0], sy=spawn[1], ss=spawn[2]))
  return p


@pytest.fixture(autouse=True)
def _isolated(tmp_path, monkeypatch):
  """Raster cache in the test's folder; one torch thread (small tensors, shared cores)."""
  monkeypatch.setenv("ASLAM_CACHE_DIR", str(tmp_path / "cache"))
  n = torch.get_num_threads()
  torch.set_num_threads(1)
  yield
  torch.set_num_threads(n)


# --- metrics on crafted data ---------------------------------------------------------------------


def test_visited_cells_known_answers():
  x = np.arange(0.0, 0.95, 0.01)
  assert M.visited_cells(np.stack([x, np.full_like(x, 0.05)], 1)) == 10  # x in [0, 0.94]: cells 0..9
  assert M.visited_cells(np.array([[0.05, 0.05]] * 50)) == 1  # standing still: the start cell only
  assert M.visited_cells(np.array([[-0.05, 0.05], [0.05, 0.05], [0.05, -0.01]])) == 3  # floor: -0.05 and 0.05 differ
  loop = np.array([[0.05, 0.05], [0.15, 0.05], [0.15, 0.15], [0.05, 0.15], [0.05, 0.05]])
  assert M.visited_cells(loop) == 4 and M.visited_cells(loop, cell=0.5) == 1
  assert M.visited_cells(np.zeros((0, 2))) == 0


def test_episode_end_and_ate():
  contact = np.zeros((10, 3), dtype=bool)
  contact[3, 1] = contact[7, 1] = True
  contact[9, 2] = True
  collided, length = M.episode_end(contact)
  assert collided.tolist() == [False, True, True] and length.tolist() == [10, 4, 10]
  _, length = M.episode_end(contact, steps=3000)
  assert length.tolist() == [3000, 4, 10]
  gt = np.zeros((5, 3))
  est = gt + np.array([0.3, 0.4, 1.0])
  assert M.ate_rmse(gt, est) == pytest.approx(0.5)  # yaw does not count
  est[::2, :2] = 0.0  # 3 of 5 steps exact, 2 off by 0.5 m
  assert M.ate_rmse(gt, est) == pytest.approx(math.sqrt(2 * 0.25 / 5))
  s = M.summarize([1.0, 2.0, 3.0, float("nan")], better="min")
  assert (s["mean"], s["best"], s["n"]) == (2.0, 1.0, 3) and s["sd"] == pytest.approx(math.sqrt(2 / 3))


def test_beam_tracing_known_cells_and_device_matches_reference():
  shape, origin, res = (20, 20), (0.0, 0.0), 0.1
  seen = M.trace_beams(shape, origin, res, np.array([0.05, 0.05]), np.array([0.0]), np.array([1.0]))
  assert seen.sum() == 11 and seen[0, :11].all()  # the start cell, 10 crossed, end cell (1.05, 0.05) included
  seen = M.trace_beams(shape, origin, res, np.array([0.05, 0.05]), np.array([math.pi / 2]), np.array([25.0]), max_range=0.5)
  assert seen.sum() == 6 and seen[:6, 0].all()  # clipped to max_range
  seen = M.trace_beams(shape, origin, res, np.array([0.05, 0.05]), np.array([math.pi / 4]), np.array([0.5]))
  assert seen[0, 0] and seen[3, 3] and seen.sum() >= 4  # diagonal: a 4-connected staircase
  # the Warp kernel against the reference: random poses and scans, an inactive world untouched
  rng = np.random.default_rng(0)
  n, b = 3, 64
  shape, origin, res = (80, 90), (-2.0, -1.5), 0.05
  angles = np.linspace(-math.pi / 2, math.pi / 2, b).astype(np.float32)
  mount = (-0.032, 0.0, 0.182)
  pose = np.stack([rng.uniform(-1, 2, n), rng.uniform(-1, 2, n), rng.uniform(-math.pi, math.pi, n)], 1).astype(np.float32)
  ranges = rng.uniform(0.1, 3.0, (n, b)).astype(np.float32)
  ranges[:, ::7] = 10.0  # no return: traced to max_range
  acc = M.SeenCells(n, shape, origin, res, angles, mount, max_range=10.0, device="cpu")
  acc.update(torch.from_numpy(pose), torch.from_numpy(ranges), torch.tensor([True, True, False]))
  got = acc.seen.numpy().astype(bool)
  for i in range(2):
    c, s = math.cos(pose[i, 2]), math.sin(pose[i, 2])
    start = np.array([pose[i, 0] + c * mount[0], pose[i, 1] + s * mount[0]])
    ref = M.trace_beams(shape, origin, res, start, pose[i, 2] + angles, ranges[i])
    assert (got[i] != ref).sum() <= 2, "device and reference traversals disagree"  # float32 vs float64 at cell corners
    assert ref.sum() > 500
  assert not got[2].any(), "an inactive world was updated"


# --- the free-space raster -------------------------------------------------------------------------


def test_slice_triangles_box():
  from aslam.lidar import static_scene_triangles

  m, _ = compose_scene("env2")
  v, f, g = static_scene_triangles(m)
  seg, idx = slice_triangles(v, f, 0.182)
  assert len(seg) and np.all(np.isfinite(seg))
  assert slice_triangles(v, f, 0.6)[0].shape == (0, 4)  # above the 0.5 m walls: nothing


def test_raster_matches_a_simple_room(tmp_path):
  # inner faces at +-1 on cell boundaries: exactly 40 x 40 free cells of 0.05 m = 4 m^2
  m, _ = compose_scene(room(tmp_path))
  r = build_raster(m, RasterConfig(resolution=0.05))
  assert r.free.sum() == 1600 and r.free_area == pytest.approx(4.0)
  rows, cols = r.cell_of(np.array([[0.0, 0.0], [0.99, -0.99], [1.01, 0.0], [1.5, 1.5]]))
  assert r.free[rows[:2], cols[:2]].all() and not r.free[rows[2:], cols[2:]].any()
  assert r.occupied[rows[2], cols[2]] and not r.occupied[rows[3], cols[3]]  # inside the wall / outside the arena
  # unaligned room with a round obstacle and a closed free pocket outside it: the centre rule is off by at
  # most half a cell along the outlines, and converges with the resolution
  path = room(tmp_path, half=1.23, extra=POCKET, spawn=(-0.6, -0.6, 0.2), name="room2.xml")
  m, _ = compose_scene(path)
  free_true = (2 * 1.23) ** 2 - math.pi * 0.3**2
  walls_true = ((2 * 1.43) ** 2 - (2 * 1.23) ** 2) + 2 * (0.9 * 0.1 + 0.6 * 0.1) + math.pi * 0.3**2
  outline = 4 * 2.46 + 2 * math.pi * 0.3
  for res in (0.05, 0.01):
    r = build_raster(m, RasterConfig(resolution=res))
    assert abs(r.free_area - free_true) <= outline * res / 2 + 1e-9, (res, r.free_area, free_true)
    assert abs(r.occupied.sum() * res**2 - walls_true) <= (outline + 4 * 2.86 + 2 * 3.0) * res / 2, res
  assert r.free_area == pytest.approx(free_true, rel=0.01)
  pocket = r.cell_of(np.array([[3.0, 3.0], [1.6, 0.0]]))
  assert not r.free[pocket[0], pocket[1]].any() and not r.occupied[pocket[0], pocket[1]].any()  # free, but not reachable
  assert r.occupied[r.cell_of(np.array([0.5, 0.5]))]  # the cylinder


def test_raster_cache(tmp_path):
  path = room(tmp_path)
  cfg = RasterConfig(cache_dir=str(tmp_path / "c"))
  a = scene_raster(path, cfg)
  files = list((tmp_path / "c").glob("*.npz"))
  assert len(files) == 1 and a.key
  b = scene_raster(path, cfg)
  assert np.array_equal(a.free, b.free) and b.key == a.key
  assert scene_key(path, RasterConfig(resolution=0.1)) != a.key
  path.write_text(path.read_text().replace('size="0.2 0.2 0.005"', 'size="0.3 0.3 0.005"'))
  assert scene_key(path, cfg) != a.key  # a changed scene file gets a new key


def test_explored_is_100_when_the_lidar_saw_all_free_space(tmp_path):
  m, _ = compose_scene(room(tmp_path))
  r = build_raster(m, RasterConfig(resolution=0.05))
  acc = M.SeenCells(1, r.shape, r.origin, r.resolution, np.linspace(-math.pi / 2, math.pi / 2, 128), (0.0, 0.0, 0.182), device="cpu")
  free = torch.from_numpy(r.free)

  def scan(yaw: float) -> torch.Tensor:
    """Exact ranges from the centre to the inner faces at +-1."""
    a = yaw + np.linspace(-math.pi / 2, math.pi / 2, 128)
    with np.errstate(divide="ignore"):
      d = np.minimum(1.0 / np.abs(np.cos(a)), 1.0 / np.abs(np.sin(a)))
    return torch.tensor(d[None], dtype=torch.float32)

  acc.update(torch.tensor([[0.0, 0.0, 0.0]]), scan(0.0))
  half = float(acc.explored(free)[0])
  assert 0.4 < half < 0.6, "a forward 180-degree scan sees about half of the room"
  for k in range(1, 100):
    yaw = k * 2 * math.pi / 99
    acc.update(torch.tensor([[0.0, 0.0, yaw]]), scan(yaw))
  assert float(acc.explored(free)[0]) == 1.0


class _Spin:
  """Turns in place."""

  name = "spin"

  def base_env_config(self):
    from aslam.env import EnvConfig

    return EnvConfig()

  def reset(self, env):
    pass

  def act(self, env):
    return torch.tensor([[0.0, 1.0]]).expand(env.num_envs, 2)


@pytest.mark.slow
def test_sim_rotation_in_a_room_sees_everything(tmp_path):
  # the whole pipeline with the simulated (noisy, quantized) lidar: a full turn in a 2 x 2 m room
  res = evaluate_scene(_Spin(), str(room(tmp_path)), EvalOptions(runs=1, steps=70, device="cpu", curve_every=10))
  assert not res.collided[0] and res.length[0] == 70
  assert res.explored_pct[0] == pytest.approx(100.0)
  assert res.cells[0] <= 2 and res.curve[0, 0] < 70.0 and np.all(np.diff(res.curve[:, 0]) >= 0)
  assert np.isfinite(res.ate_rmse[0]) and 0.0 <= res.u_mean[0] <= 1.0


# --- agents ----------------------------------------------------------------------------------------


def test_wavefront_matches_reference_and_dijkstra():
  from scipy.sparse import coo_matrix
  from scipy.sparse.csgraph import dijkstra

  rng = np.random.default_rng(1)
  n, h, w = 2, 23, 31
  cost = torch.from_numpy(rng.uniform(0.1, 0.3, (n, h, w)).astype(np.float32))
  cost[torch.from_numpy(rng.random((n, h, w)) < 0.2)] = math.inf
  src = torch.full((n, h, w), math.inf)
  src[0, 3, 4], src[0, 20, 25], src[1, 11, 15] = 0.0, -0.5, 0.0
  cost[0, 3, 4] = cost[0, 20, 25] = cost[1, 11, 15] = 0.2
  d = wavefront(src, cost)
  ref = wavefront_reference(src, cost)
  assert torch.allclose(torch.where(torch.isfinite(ref), ref, 0), torch.where(torch.isfinite(d), d, 0), atol=1e-4)
  assert torch.equal(torch.isfinite(ref), torch.isfinite(d))
  # independent check on world 0: Dijkstra from a super-source, edges n -> x weighted |step| cost(x)
  c = cost[0].numpy().astype(np.float64)
  idx = np.arange(h * w).reshape(h, w)
  rows, cols, vals = [], [], []
  for dy in (-1, 0, 1):
    for dx in (-1, 0, 1):
      if dy == dx == 0:
        continue
      ys, xs = np.mgrid[max(0, -dy) : h - max(0, dy), max(0, -dx) : w - max(0, dx)]
      ok = np.isfinite(c[ys, xs])
      rows += [idx[ys + dy, xs + dx][ok]]
      cols += [idx[ys, xs][ok]]
      vals += [math.hypot(dy, dx) * c[ys, xs][ok]]
  s = h * w
  rows += [np.array([s, s])]
  cols += [np.array([idx[3, 4], idx[20, 25]])]
  vals += [np.array([0.5, 0.0])]  # offsets shifted by +0.5 so they are non-negative
  g = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(s + 1, s + 1)).tocsr()
  dj = dijkstra(g, indices=s)[:s].reshape(h, w) - 0.5
  fin = np.isfinite(dj)
  assert np.array_equal(fin, torch.isfinite(d[0]).numpy())
  assert np.allclose(dj[fin], d[0].numpy()[fin], atol=1e-4)
  # descending the field from any reachable cell ends at a source
  start = torch.tensor([[15, 5], [2, 2]])
  start[1] = torch.nonzero(torch.isfinite(d[1]))[0]
  end = descend(d, cost, start, 500)
  assert torch.isfinite(src[0, end[0, 0], end[0, 1]]) and tuple(end[1].tolist()) == (11, 15)


def test_random_agent_in_the_action_box():
  class _Env:
    num_envs, device = 64, torch.device("cpu")

  a, b = RandomAgent(seed=3), RandomAgent(seed=3)
  a.reset(_Env)
  b.reset(_Env)
  cmds = torch.stack([a.act(_Env) for _ in range(50)])
  assert torch.equal(cmds[-1], torch.stack([b.act(_Env) for _ in range(50)])[-1])
  assert (cmds[..., 0] >= 0).all() and (cmds[..., 0] <= 0.4).all() and (cmds[..., 1].abs() <= 1.0).all()
  assert cmds[..., 0].std() > 0.08 and cmds[..., 1].std() > 0.4  # spread over the box, not constant


@pytest.mark.slow
def test_frontier_explores_env2():
  # measured bound (docs/evaluation.md): with these starts the two worlds pass 80 % of env2 at steps 275
  # and 325 and are complete by 450; explored % never decreases, so this also bounds 3000 steps
  res = evaluate_scene(FrontierAgent(), "env2", EvalOptions(runs=2, steps=450, seed=0, device="cpu"))
  assert not res.collided.any(), f"frontier agent collided: lengths {res.length}"
  assert (res.explored_pct >= 80.0).all(), f"explored {res.explored_pct}"
  assert (res.cells > 100).all()


PILLAR = '<geom type="cylinder" group="0" contype="1" conaffinity="2" pos="0.4 0.4 0.25" size="0.25 0.25"/>'


@pytest.mark.slow
def test_frontier_maps_a_room_stops_and_resets_worlds(tmp_path):
  # a 2.4 m room with a pillar: both runs map it, stop for good (no frontier left for 70 steps)
  # without a collision; then a reset of world 1 alone clears its plan and counters, not world 0's
  agent = FrontierAgent()
  opts = EvalOptions(runs=2, steps=300, seed=0, device="cpu", curve_every=50)
  res = evaluate_scene(agent, str(room(tmp_path, half=1.2, extra=PILLAR)), opts)
  assert not res.collided.any() and (res.explored_pct >= 95.0).all(), f"explored {res.explored_pct}"
  assert agent.finished.all() and agent.world_plan_count >= 4
  from aslam.eval.run import eval_env

  env, _, _, _ = eval_env(agent.base_env_config(), str(room(tmp_path, half=1.2, extra=PILLAR)), opts)
  agent.reset(env)
  for _ in range(20):
    env.step_command(agent.act(env))
  agent.blacklist[:, :3, :3] = True
  field0, box0 = agent.field[0].clone(), agent.planner.box[0].clone()
  agent.reset(env, torch.tensor([1]))
  assert torch.isinf(agent.field[1]).all() and agent.planner.box[1, 1] < 0 and not agent.blacklist[1].any()
  assert torch.equal(agent.field[0], field0) and torch.equal(agent.planner.box[0], box0) and agent.blacklist[0, :3, :3].all()
  plans = agent.world_plan_count
  agent.act(env)
  assert agent.world_plan_count > plans and torch.isfinite(agent.field[1]).any()


@pytest.mark.slow
def test_policy_agent_from_a_checkpoint(tmp_path):
  from rsl_rl.utils import resolve_class
  from tensordict import TensorDict

  from aslam.agents import PolicyAgent
  from aslam.rl.config import resolve, rsl_rl_cfg, to_dict, train_config

  # a freshly initialized actor saved the way `aslam train` does, then loaded through aslam.rl.export.load_policy
  cfg = resolve(train_config(device="cpu", num_envs=2, slam="toy"))
  tcfg = rsl_rl_cfg(cfg, privileged=False)
  cls, kw = resolve_class(tcfg["actor"])
  actor = cls(TensorDict({"policy": torch.zeros(1, 130)}, batch_size=[1]), tcfg["obs_groups"], "actor", 2, **kw)
  ck = tmp_path / "run" / "model_1.pt"
  ck.parent.mkdir()
  torch.save({"actor_state_dict": actor.state_dict(), "iter": 1, "infos": {"config": to_dict(cfg), "obs_dims": {"policy": 130}}}, ck)
  agent = PolicyAgent(ck.parent)
  assert agent.path == ck and agent.name.startswith("ppo_uncertainty:run/model_1")
  res = evaluate_scene(agent, "env2", EvalOptions(runs=1, steps=25, device="cpu"))
  assert res.length[0] > 0 and np.isfinite(res.explored_pct[0]) and res.explored_pct[0] > 0
  assert res.gt.shape == (26, 1, 3) and np.isfinite(res.u_mean[0])


def test_blocks_share_starts_and_select_runs_takes_a_block_apart():
  """evaluate_scene(blocks=2): world i of both blocks starts where a one-block evaluation's world i
  does; on_step sees every step; select_runs gives one block as its own result, with its own map."""
  from aslam.agents import WanderAgent
  from aslam.eval.run import select_runs

  calls = []
  opts = EvalOptions(runs=2, steps=6, seed=3, device="cpu", curve_every=3)
  res = evaluate_scene(
    WanderAgent(), "env2", opts, log=lambda s: None, blocks=2, on_step=lambda t, env, a: calls.append((t, env.num_envs)), keep_maps=True
  )
  assert res.runs == 4 and calls == [(t, 4) for t in range(1, 7)]
  np.testing.assert_array_equal(res.starts[:2], res.starts[2:])
  assert len({tuple(s) for s in res.starts[:2]}) == 2
  assert res.maps is not None and res.maps.shape[0] == 4
  b = select_runs(res, [2, 3], agent="second")
  assert b.agent == "second" and b.runs == 2 and b.gt.shape == (7, 2, 3) and b.curve.shape == (3, 2)
  np.testing.assert_array_equal(b.starts, res.starts[2:])
  np.testing.assert_array_equal(b.best_map, res.maps[2 + b.best_run])
  np.testing.assert_array_equal(b.explored_pct, res.explored_pct[2:])
  with pytest.raises(ValueError, match="outside"):
    select_runs(res, [4])


# --- CLI and figures ---------------------------------------------------------------------------------


def _png_has_content(path: Path) -> None:
  import matplotlib.image as mpimg

  assert path.is_file() and path.stat().st_size > 10_000, f"{path} missing or tiny"
  img = mpimg.imread(path)[..., :3]
  assert img.std() > 0.05, f"{path} is nearly blank"
  assert (np.abs(img - 1.0).sum(-1) > 0.3).mean() > 0.01, f"{path} has almost no drawn pixels"


@pytest.mark.slow
def test_cli_writes_table_metrics_and_figures(tmp_path, monkeypatch, capsys):
  from aslam.cli import main
  from aslam.eval import run as R
  from aslam.scenes.registry import SceneError

  real = R.resolve_scene

  def fake(s):
    if s == "warehouse":
      raise SceneError("built-in scene 'warehouse' is not installed (expected assets/mjcf/warehouse.xml)")
    return real(s)

  monkeypatch.setattr(R, "resolve_scene", fake)
  main(
    [
      "eval",
      "--agent",
      "random,frontier",
      "--scenes",
      "env2,warehouse",
      "--runs",
      "2",
      "--steps",
      "40",
      "--out-root",
      str(tmp_path),
      "--name",
      "t",
      "--max-lag",
      "10",
    ]
  )
  assert "skipping scene 'warehouse'" in capsys.readouterr().out
  out = tmp_path / "t"
  table = (out / "table.md").read_text()
  assert "## env2" in table and "| random |" in table and "| frontier |" in table and "warehouse" not in table.split("## Paper format")[0]
  rows = (out / "metrics.csv").read_text().strip().splitlines()
  assert rows[0].startswith("agent,scene,run") and len(rows) == 1 + 2 * 2
  header = rows[0].split(",")
  assert len(header) == len(set(header)) and {"cells", "explored_pct", "length", "collided", "ate_rmse", "u_mean"} <= set(header)
  data = json.loads((out / "metrics.json").read_text())
  assert [r["agent"] for r in data["results"]] == ["random", "frontier"]
  r0, r1 = data["results"]
  assert r0["per_run"]["start"] == r1["per_run"]["start"], "agents must start from the same poses"
  assert 0 < r1["aggregate"]["explored_pct"]["mean"] <= 100 and r1["aggregate"]["cells"]["n"] == 2
  assert len(r1["explored_curve"]["steps"]) == len(r1["explored_curve"]["explored_pct"][0])
  for name in ("map_env2.png", "coverage_env2.png", "error_u_env2_frontier.png"):
    _png_has_content(out / name)


@pytest.mark.slow
def test_figures_contain_data(tmp_path):
  from aslam.eval.figures import plot_coverage, plot_error_u, plot_maps, plot_training, training_scalars

  t = np.arange(400)
  err = 0.05 + 0.04 * np.sin(t / 30.0)
  u = np.roll(err, 12) * 8
  from aslam.metrics import lagged_correlation

  lag, r = lagged_correlation(err[:, None], u[:, None])
  assert lag == 12 and r > 0.99
  _png_has_content(plot_error_u(tmp_path / "e.png", err, u, lag, r, title="synthetic"))
  lo = np.zeros((50, 60))
  lo[10:40, 10:50] = -2.0
  lo[10, 10:50] = 5.0
  _png_has_content(
    plot_maps(tmp_path / "m.png", [{"logodds": lo, "extent": (0, 6, 0, 5), "gt": np.c_[np.linspace(1, 4, 30), np.full(30, 2.0)], "title": "x"}])
  )
  _png_has_content(plot_coverage(tmp_path / "c.png", {"a": (np.arange(5) * 10, np.linspace(0, 90, 10).reshape(5, 2))}))
  with pytest.raises(ValueError):
    plot_error_u(tmp_path / "x.png", np.zeros(0), np.zeros(0), 0, 0.0)
  with pytest.raises(ValueError):
    plot_maps(tmp_path / "x.png", [])
  # training curves from a tensorboard run folder
  from torch.utils.tensorboard import SummaryWriter

  run = tmp_path / "runs" / "demo"
  wr = SummaryWriter(str(run))
  for it in range(30):
    wr.add_scalar("Episode/return", 10 * it + np.sin(it), it)
    wr.add_scalar("Episode/new_cells", 3 * it, it)
    wr.add_scalar("Loss/value", 1.0 / (it + 1), it)
  wr.close()
  scal = training_scalars(run)
  assert set(scal) >= {"Episode/return", "Episode/new_cells", "Loss/value"} and len(scal["Episode/return"][0]) == 30
  png = plot_training((run,))
  assert png == run / "training_curves.png"
  _png_has_content(png)
  with pytest.raises(FileNotFoundError):
    plot_training((tmp_path / "nothing",))


@pytest.mark.slow
def test_a_random_run_into_a_wall_writes_its_results(tmp_path):
  """Issue 25, as reported: one random run of 300 steps in env2 hits a wall (a 12-contact substep, more
  than the old 8 per world): the evaluation finishes, writes its results and counts the collision."""
  from aslam.cli import main

  main(["eval", "--agent", "random", "--scenes", "env2", "--runs", "1", "--steps", "300", "--device", "cpu", "--out-root", str(tmp_path)])
  data = json.loads((tmp_path / "random" / "metrics.json").read_text())
  r = data["results"][0]
  assert r["per_run"]["collided"] == [True] and r["per_run"]["length"][0] < 300
