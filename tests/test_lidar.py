"""Lidar vs analytic ray-box distances in a room built here, noise, quantization, clamping, no return.

The room's walls are boxes whose geometry the test knows; the expected distance of each
beam is computed in float64 from the beam angle (-pi/2 + i pi/127 from the heading), the
lidar mount (x = -0.032 m in the robot frame, z = 0.182 m) and a slab-method ray-box
intersection. ``sim.reset(ids, poses)`` rescans the reset worlds, so no physics step is
needed to read a scan at a chosen pose.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from aslam.lidar import LidarConfig
from aslam.sim import BatchSim, SimConfig

N_BEAMS = 128
MOUNT_X, MOUNT_Z = -0.032, 0.182  # lidar optical centre in the robot frame (TurtleBot3 LDS-01)
RMIN, RMAX, SD, RES = 0.1, 10.0, 0.01, 0.01
CAST_LIMIT = 20.0  # the mesh backend casts rays up to 2 * max_range
NW = 8
BEAM_ANGLES = -math.pi / 2 + np.arange(N_BEAMS) * math.pi / (N_BEAMS - 1)

# Room: name -> (centre x, y, z, half sizes x, y, z, yaw, group, visible). Walls are 0.5 m
# high; "visible" marks what the lidar's horizontal plane at z = 0.182 m must see: group 0 and
# spanning that height. West of x = -3 the room is open; a far wall stands at x = -13.
ROOM = {
  "south": (0.0, -1.55, 0.25, 3.1, 0.05, 0.25, 0.0, 0, True),
  "north": (0.0, 1.55, 0.25, 3.1, 0.05, 0.25, 0.0, 0, True),
  "east": (3.05, 0.0, 0.25, 0.05, 1.6, 0.25, 0.0, 0, True),
  "far_west": (-13.05, 0.0, 0.25, 0.05, 3.0, 0.25, 0.0, 0, True),
  "pillar": (1.0, 0.5, 0.25, 0.2, 0.1, 0.25, 0.5, 0, True),
  "low_block": (-1.0, -0.8, 0.05, 0.3, 0.3, 0.05, 0.0, 0, False),  # top at 0.10 m, under the beam plane
  "shelf": (-1.5, 0.8, 0.4, 0.2, 0.2, 0.1, 0.3, 0, False),  # from 0.30 m up, over the beam plane
  "visual_only": (0.0, -0.8, 0.25, 0.2, 0.2, 0.25, 0.0, 1, False),  # group 1: not a lidar target
}


def room_xml() -> str:
  lines = [
    '<mujoco model="lidar_room">',
    '  <compiler angle="radian"/>',
    "  <worldbody>",
    '    <geom name="floor" type="plane" size="20 20 0.1" contype="0" conaffinity="0" group="2"/>',
  ]
  for name, (x, y, z, hx, hy, hz, yaw, group, _) in ROOM.items():
    con = 'contype="1" conaffinity="2"' if group == 0 else 'contype="0" conaffinity="0"'
    lines.append(f'    <geom name="{name}" type="box" pos="{x} {y} {z}" size="{hx} {hy} {hz}" euler="0 0 {yaw}" {con} group="{group}"/>')
  lines += ['    <site name="spawn_0" type="box" pos="2.2 0 0.005" size="0.4 0.3 0.005"/>', "  </worldbody>", "</mujoco>", ""]
  return "\n".join(lines)


def ray_box(ox: np.ndarray, oy: np.ndarray, dx: np.ndarray, dy: np.ndarray, box) -> np.ndarray:
  """Distance along unit rays (o, d) to a z-extruded box footprint; inf for a miss.

  Slab method in the box frame: the ray enters slab |u| <= h at t = (-h - u0) / du and
  (h - u0) / du; it hits when the latest entry is before the earliest exit and the exit is
  ahead (t_exit > 0). From inside the box (entry < 0) the exit face is the hit.
  """
  x, y, _, hx, hy, _, yaw, _, _ = box
  c, s = math.cos(yaw), math.sin(yaw)
  u0, v0 = c * (ox - x) + s * (oy - y), -s * (ox - x) + c * (oy - y)
  du, dv = c * dx + s * dy, -s * dx + c * dy
  with np.errstate(divide="ignore", invalid="ignore"):
    t1u, t2u = (-hx - u0) / du, (hx - u0) / du
    t1v, t2v = (-hy - v0) / dv, (hy - v0) / dv
  # a ray parallel to a slab is inside it for all t, or never
  t1u = np.where(du == 0, np.where(np.abs(u0) <= hx, -np.inf, np.inf), t1u)
  t2u = np.where(du == 0, np.where(np.abs(u0) <= hx, np.inf, -np.inf), t2u)
  t1v = np.where(dv == 0, np.where(np.abs(v0) <= hy, -np.inf, np.inf), t1v)
  t2v = np.where(dv == 0, np.where(np.abs(v0) <= hy, np.inf, -np.inf), t2v)
  t_in = np.maximum(np.minimum(t1u, t2u), np.minimum(t1v, t2v))
  t_out = np.minimum(np.maximum(t1u, t2u), np.maximum(t1v, t2v))
  hit = (t_in <= t_out) & (t_out > 0)
  return np.where(hit, np.where(t_in > 0, t_in, t_out), np.inf)


def analytic_scan(poses: np.ndarray) -> np.ndarray:
  """(k, 128) distances from the lidar of robots at poses (k, 3) to the visible room boxes; -1: none within 20 m."""
  poses = np.asarray(poses, dtype=np.float64)
  x, y, th = poses[:, 0:1], poses[:, 1:2], poses[:, 2:3]
  ox, oy = x + MOUNT_X * np.cos(th), y + MOUNT_X * np.sin(th)  # lidar = p + R(th) (-0.032, 0)
  ang = th + BEAM_ANGLES[None, :]
  dx, dy = np.cos(ang), np.sin(ang)
  ox, oy = np.broadcast_to(ox, dx.shape), np.broadcast_to(oy, dx.shape)
  best = np.full(dx.shape, np.inf)
  for box in ROOM.values():
    z, hz, visible = box[2], box[5], box[8]
    assert visible == (box[7] == 0 and z - hz <= MOUNT_Z <= z + hz)  # the table's own bookkeeping
    if visible:
      best = np.minimum(best, ray_box(ox, oy, dx, dy, box))
  return np.where(best <= CAST_LIMIT, best, -1.0)


def set_poses(sim: BatchSim, poses: np.ndarray) -> None:
  sim.reset(torch.arange(sim.num_envs), torch.as_tensor(np.asarray(poses), dtype=torch.float32))


def f32_poses(poses) -> np.ndarray:
  """The poses as the simulator stores them (float32), for the analytic reference."""
  return np.asarray(poses, dtype=np.float32).astype(np.float64)


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
  path = tmp_path_factory.mktemp("lidar_room") / "room.xml"
  path.write_text(room_xml())
  return path


@pytest.fixture(scope="module")
def sim(room, device) -> BatchSim:
  return BatchSim(SimConfig(scene=str(room), num_envs=NW, device=device, seed=3, spawn_candidates=64))


def random_room_poses(rng: np.random.Generator, k: int) -> np.ndarray:
  """Poses inside the room (x in [-2.8, 2.8], y in [-1.3, 1.3]), any heading."""
  return np.stack([rng.uniform(-2.8, 2.8, k), rng.uniform(-1.3, 1.3, k), rng.uniform(-math.pi, math.pi, k)], axis=1)


# poses chosen for the special cases; the comments give the geometry
SPECIAL = np.array(
  [
    [0.0, 1.482, math.pi / 2],  # facing north, lidar at y = 1.482 - 0.032 = 1.45: north wall 0.05 m ahead (< min range)
    [2.0, -1.2, -math.pi / 2 + 0.3],  # lidar 0.27 m from the south wall at a slant
    [-2.0, 0.0, math.pi],  # facing west through the opening: far wall at 11 m (beyond max range)
    [-2.8, 0.3, math.pi],  # 0.23 m from the west opening: beams 16-82 deg off the heading pass it and the far wall
    [-2.9, -1.0, 3 * math.pi / 4],  # at the open end, looking out at a diagonal
    [2.9, 1.4, math.pi / 4],  # in the north-east corner
    [1.0, 0.0, math.pi / 2],  # facing the rotated pillar from 0.4 m
    [-1.0, -1.3, math.pi / 2],  # looking across the low block (unseen) toward the north wall
  ]
)


def test_room_distances_match_analytic(sim):
  """True distances equal the analytic ray-box distances at 40 poses (tolerance 0.02 m; float32 cast ~1e-5)."""
  rng = np.random.default_rng(0)
  batches = [SPECIAL] + [random_room_poses(rng, NW) for _ in range(4)]
  worst = 0.0
  for poses in batches:
    set_poses(sim, poses)
    expect = analytic_scan(f32_poses(poses))
    got = sim.true_dist.numpy().astype(np.float64)
    hit = expect > 0
    assert np.array_equal(got > 0, hit), "hit / no-hit pattern differs from the analytic room"
    err = np.abs(got[hit] - expect[hit])
    worst = max(worst, float(err.max()))
    assert err.max() < 0.02, f"beam off by {err.max():.4f} m"
  assert worst < 1e-3, f"worst beam error {worst:.2e} m: the cast should be exact up to float32 rounding"


def test_special_cases_present(sim):
  """The special poses do exercise clamping, beyond-range walls and no-return beams."""
  expect = analytic_scan(f32_poses(SPECIAL))
  assert (expect[0] > 0).all() and ((expect[0] > 0) & (expect[0] < RMIN)).sum() > 20
  assert ((expect[2] > RMAX) & (expect[2] < CAST_LIMIT)).sum() > 10
  assert (expect[3] < 0).sum() > 40


def test_readings_clamped_quantized_no_return(sim):
  """Below min range -> exactly 0.1; beyond 10 m or no hit -> exactly 10.0; else a multiple of 0.01 in [0.1, 10]."""
  rng = np.random.default_rng(1)
  for poses in [SPECIAL, random_room_poses(rng, NW), random_room_poses(rng, NW)]:
    set_poses(sim, poses)
    expect = analytic_scan(f32_poses(poses))
    r = sim.ranges.numpy().astype(np.float64)
    true = sim.true_dist.numpy()
    # below min range: exactly min_range, no noise (margin 1e-4 keeps clear of float32 ties at 0.1)
    near = (expect > 0) & (expect < RMIN - 1e-4)
    assert np.all(r[near] == np.float32(RMIN))
    # no hit within the cast: true_dist -1, reading exactly max_range
    none = expect < 0
    assert np.all(true[none] == -1.0) and np.all(r[none] == np.float32(RMAX))
    # a wall beyond max range still reads max_range, while true_dist keeps its distance
    far = expect > RMAX + 1e-4
    assert np.all(r[far] == np.float32(RMAX))
    assert np.all(true[far] > RMAX)
    # everything lies in [min, max] and on the 0.01 grid (float32: |r / 0.01 - k| < 1e-3)
    assert r.min() >= np.float32(RMIN) and r.max() <= np.float32(RMAX)
    steps = r / RES
    assert np.abs(steps - np.round(steps)).max() < 1e-3
    # the smallest reading per world is min_range's output
    assert np.array_equal(sim.min_range.numpy(), sim.ranges.numpy().min(axis=1))


def test_noise_statistics(sim):
  """Readings - true distance: mean ~ 0, sd within 20 % of 0.01 (0.0104 with the 0.01 quantization)."""
  rng = np.random.default_rng(2)
  poses = np.stack([rng.uniform(-2.5, 2.5, NW), rng.uniform(-1.0, 1.0, NW), rng.uniform(-1.0, 1.0, NW)], axis=1)  # facing east
  res = []
  for _ in range(25):  # each reset is a fresh scan with a new noise draw
    set_poses(sim, poses)
    true = sim.true_dist.numpy()
    keep = (true > RMIN + 0.05) & (true < RMAX - 0.05)  # away from the clamps
    res.append((sim.ranges.numpy() - true)[keep])
  res = np.concatenate(res).astype(np.float64)
  assert len(res) > 20000
  # sd of Gaussian(0.01) + uniform quantization error: sqrt(0.01^2 + 0.01^2 / 12) = 0.01041
  sd = res.std()
  assert abs(sd - SD) < 0.2 * SD, f"noise sd {sd:.5f}"
  assert abs(sd - math.sqrt(SD**2 + RES**2 / 12)) < 0.0005
  # mean: standard error 0.0104 / sqrt(20000) = 7e-5
  assert abs(res.mean()) < 5e-4, f"noise mean {res.mean():.2e}"
  # roughly Gaussian: about 68 % within one sd, nothing beyond 6 sd
  assert 0.62 < np.mean(np.abs(res) <= 0.0105) < 0.76 and np.abs(res).max() < 0.065


def test_noise_is_fresh_each_scan(sim):
  """Two scans at the same pose draw different noise; the true distances are identical."""
  poses = SPECIAL.copy()
  set_poses(sim, poses)
  r1, t1 = sim.ranges.numpy().copy(), sim.true_dist.numpy().copy()
  set_poses(sim, poses)
  r2, t2 = sim.ranges.numpy(), sim.true_dist.numpy()
  assert np.array_equal(t1, t2)
  noisy = (t1 > RMIN) & (t1 < RMAX - 0.05)
  assert np.mean(r1[noisy] != r2[noisy]) > 0.5  # P(same 0.01 bin twice) is about 0.3


def test_lidar_config_validation(room, device):
  # numbers are refused when the configuration is made (issue 25: --env.sim.lidar.fov nan, max-range inf), the backend by the sim
  for bad in ({"n_beams": 1}, {"min_range": 2.0, "max_range": 1.0}, {"fov": math.nan}, {"fov": 100.0}, {"max_range": math.inf}, {"backend": "optix"}):
    with pytest.raises(ValueError):
      BatchSim(SimConfig(scene=str(room), num_envs=1, device=device, lidar=LidarConfig(**bad), spawn_candidates=8))


@pytest.mark.slow
def test_backend_parity_env1(device):
  """MJWarp's own ``rays`` gives the same true distances as the shared-BVH mesh backend (1e-4 m)."""
  mesh = BatchSim(SimConfig(scene="env1", num_envs=NW, device=device, seed=5))
  ref = BatchSim(SimConfig(scene="env1", num_envs=NW, device=device, seed=5, lidar=LidarConfig(backend="mjwarp")))
  rng = np.random.default_rng(5)
  for _ in range(3):
    poses = mesh.spawn_poses_np[rng.choice(len(mesh.spawn_poses_np), NW, replace=False)]
    for s in (mesh, ref):
      set_poses(s, poses)
    a, b = mesh.true_dist.numpy(), ref.true_dist.numpy()
    assert (a > 0).all() and (b > 0).all()  # env1 is closed: every beam hits
    assert np.abs(a - b).max() < 1e-4
    # same seed and scan counter: the same noise draw, so readings agree up to a rounding tie
    assert np.abs(mesh.ranges.numpy() - ref.ranges.numpy()).max() <= RES + 1e-5
