"""BatchSim: motion vs unicycle integration, wheel limits, odometry, walls, resets, determinism,
spawn poses, bad input, overflow and zero-copy outputs (CPU, N <= 8).

Expected values are computed here: the exact unicycle arc, SE(2) composition, the robot's
footprint from its published dimensions, a 2D polygon clearance of spawn poses.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from aslam.scenes import SceneError
from aslam.scenes.registry import assets_dir
from aslam.sim import BatchSim, SimConfig, SimOverflowError

DT = 0.1
R_WHEEL, SEP, WHEEL_MAX = 0.033, 0.160, 15.0
# TurtleBot3 Burger footprint in the robot frame, [x_min, x_max, y_min, y_max]: base box
# 0.14 x 0.14 centred at x = -0.032; wheels r = 0.033 (side view 0.066 long), 0.018 wide at y = +-0.080.
FOOTPRINT = np.array([[-0.102, 0.038, -0.070, 0.070], [-0.033, 0.033, 0.071, 0.089], [-0.033, 0.033, -0.089, -0.071]])


# --- the test's own reference maths ----------------------------------------------------------


def wrap(a):
  """Angle(s) to [-pi, pi)."""
  return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def unicycle(pose: np.ndarray, v: np.ndarray, w: np.ndarray, t: float) -> np.ndarray:
  """Exact unicycle motion at constant (v, w) for time t from poses (k, 3):

  x(t) = x0 + v/w (sin(th0 + w t) - sin th0),  y(t) = y0 - v/w (cos(th0 + w t) - cos th0);
  for w -> 0 the chord is v t along th0 (the limit of the same formula).
  """
  x, y, th = pose[:, 0], pose[:, 1], pose[:, 2]
  v, w = np.broadcast_to(v, x.shape).astype(np.float64), np.broadcast_to(w, x.shape).astype(np.float64)
  small = np.abs(w) < 1e-9
  ws = np.where(small, 1.0, w)
  dx = np.where(small, v * t * np.cos(th), v / ws * (np.sin(th + w * t) - np.sin(th)))
  dy = np.where(small, v * t * np.sin(th), -v / ws * (np.cos(th + w * t) - np.cos(th)))
  return np.stack([x + dx, y + dy, th + w * t], axis=1)


def compose(pose: np.ndarray, inc: np.ndarray) -> np.ndarray:
  """SE(2) composition pose (+) inc, inc in the body frame of pose."""
  x, y, th = pose[:, 0], pose[:, 1], pose[:, 2]
  c, s = np.cos(th), np.sin(th)
  return np.stack([x + c * inc[:, 0] - s * inc[:, 1], y + s * inc[:, 0] + c * inc[:, 1], th + inc[:, 2]], axis=1)


def limited(v: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The differential-drive limit: wheel speeds (v -+ w L/2) / r scaled down together to |.| <= 15 rad/s."""
  wl, wr = (v - w * SEP / 2) / R_WHEEL, (v + w * SEP / 2) / R_WHEEL
  scale = np.maximum(1.0, np.maximum(np.abs(wl), np.abs(wr)) / WHEEL_MAX)
  return v / scale, w / scale


def footprint_corners(pose: np.ndarray) -> np.ndarray:
  """(k, 3 parts, 4 corners, 2) world-frame corners of the footprint rectangles at poses (k, 3)."""
  r = FOOTPRINT
  local = np.stack([r[:, [0, 2]], r[:, [1, 2]], r[:, [1, 3]], r[:, [0, 3]]], axis=1)  # CCW, (3, 4, 2)
  c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
  rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (k, 2, 2)
  return np.einsum("kij,pcj->kpci", rot, local) + pose[:, None, None, :2]


def t32(a) -> torch.Tensor:
  return torch.as_tensor(np.asarray(a), dtype=torch.float32)


def f32(a) -> np.ndarray:
  return np.asarray(a, dtype=np.float32).astype(np.float64)


# --- scenes and fixtures ----------------------------------------------------------------------

ROOM_X, ROOM_Y = 2.0, 1.5  # inner faces of a closed room at x = +-2, y = +-1.5


def room_xml() -> str:
  walls = {"north": (0, ROOM_Y + 0.05, ROOM_X + 0.1, 0.05), "south": (0, -ROOM_Y - 0.05, ROOM_X + 0.1, 0.05),
           "east": (ROOM_X + 0.05, 0, 0.05, ROOM_Y), "west": (-ROOM_X - 0.05, 0, 0.05, ROOM_Y)}  # fmt: skip
  geoms = [
    f'    <geom name="{n}" type="box" pos="{x} {y} 0.25" size="{hx} {hy} 0.25" contype="1" conaffinity="2" group="0"/>'
    for n, (x, y, hx, hy) in walls.items()
  ]
  return "\n".join(
    ['<mujoco model="room">', "  <worldbody>", '    <geom name="floor" type="plane" size="5 5 0.1" contype="0" conaffinity="0" group="2"/>']
    + geoms
    + ['    <site name="spawn_0" type="box" pos="0 0 0.005" size="1.5 1.0 0.005"/>', "  </worldbody>", "</mujoco>", ""]
  )


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
  path = tmp_path_factory.mktemp("sim_room") / "room.xml"
  path.write_text(room_xml())
  return path


@pytest.fixture(scope="module")
def sim(device) -> BatchSim:
  """Env1, 8 worlds, default configuration (odometry noise on, IMU noise off)."""
  return BatchSim(SimConfig(scene="env1", num_envs=8, device=device, seed=0))


# Env1's free band north of the three top blocks: y in [2.34, 4.64] (bumps included), x in [-4.64, 4.64];
# west of the blocks x < -2.36 is free for y in [-1.14, 4.64].
MOTION_POSES = np.array(
  [
    [-3.5, 3.5, 0.0],  # straight east, 1 m
    [3.5, 3.5, math.pi],  # straight west (heading at the wrap point)
    [-3.0, 3.3, 0.3],
    [-3.6, 0.5, math.pi / 2],  # straight north in the western corridor
    [-1.5, 3.1, 0.0],  # arc w +0.5: centre (-1.5, 3.5), radius 0.4
    [0.1, 3.5, -math.pi / 2],  # arc w +0.5: centre (0.5, 3.5)
    [2.5, 3.9, 0.0],  # arc w -0.5: centre (2.5, 3.5)
    [-2.936, 0.166, 2.0],  # arc w +0.5 through the heading wrap: centre (-3.3, 0.0)
  ]
)
MOTION_W = np.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.5, -0.5, 0.5])


# --- motion -----------------------------------------------------------------------------------


@pytest.mark.slow
def test_motion_matches_unicycle(sim):
  """0.2 m/s straight and (0.2, +-0.5) arcs for 5 s: within 2 cm and 0.02 rad of the exact unicycle at every step."""
  sim.reset(torch.arange(8), t32(MOTION_POSES))
  start = f32(MOTION_POSES)
  start[:, 2] = wrap(start[:, 2])
  v = np.full(8, 0.2)
  pos_err, yaw_err = 0.0, 0.0
  for k in range(1, 51):
    sim.step(t32(v), t32(MOTION_W))
    assert not sim.collided.any(), "the motion test poses must stay clear of walls"
    ref = unicycle(start, v, MOTION_W, k * DT)
    got = sim.pose.numpy().astype(np.float64)
    pos_err = max(pos_err, float(np.hypot(*(got[:, :2] - ref[:, :2]).T).max()))
    yaw_err = max(yaw_err, float(np.abs(wrap(got[:, 2] - ref[:, 2])).max()))
  assert pos_err < 0.02 and yaw_err < 0.02, f"max error {pos_err:.4f} m, {yaw_err:.4f} rad"
  # the arcs really turned 2.5 rad and the straight runs covered 1 m
  end = sim.pose.numpy()
  assert np.hypot(*(end[:4, :2] - start[:4, :2]).T) == pytest.approx(1.0, abs=0.02)
  assert wrap(end[4:, 2] - start[4:, 2]) == pytest.approx(wrap(MOTION_W[4:] * 5.0), abs=0.02)
  # the pose yaw is wrapped to [-pi, pi)
  assert np.all(end[:, 2] >= -math.pi) and np.all(end[:, 2] < math.pi)


def test_wheel_speed_limit(sim):
  """Applied (v, w): unchanged inside the limit, scaled with the curvature kept outside it, a stop for non-finite."""
  cmd_v = np.array([0.2, 0.4, 1.0, 0.0, 1.0, -0.5, np.nan, 0.3])
  cmd_w = np.array([0.5, 1.0, 0.0, 10.0, 3.0, 0.5, 0.3, np.inf])
  poses = np.array([[-3.8 + 0.2 * i, 3.5, 0.0] for i in range(8)])
  poses[5, 2] = math.pi  # reversing: drive backwards toward the east
  sim.reset(torch.arange(8), t32(poses))
  sim.step(t32(cmd_v), t32(cmd_w))
  applied = sim.applied.numpy().astype(np.float64)
  ev, ew = limited(np.nan_to_num(cmd_v[:6]), cmd_w[:6])
  # hand-worked: (1.0, 0) -> 30.3 rad/s -> v = 15 * 0.033 = 0.495; (0, 10) -> 24.2 rad/s -> w = 15 * 0.033 / 0.08 = 6.1875
  assert ev[2] == pytest.approx(0.495) and ew[3] == pytest.approx(6.1875)
  assert applied[:6, 0] == pytest.approx(ev, abs=1e-5) and applied[:6, 1] == pytest.approx(ew, abs=1e-5)
  assert applied[:2] == pytest.approx(np.stack([cmd_v[:2], cmd_w[:2]], 1), abs=1e-6)  # the paper's box is inside the limit
  wl, wr = (applied[:, 0] - applied[:, 1] * SEP / 2) / R_WHEEL, (applied[:, 0] + applied[:, 1] * SEP / 2) / R_WHEEL
  assert np.abs(wl).max() <= WHEEL_MAX + 1e-3 and np.abs(wr).max() <= WHEEL_MAX + 1e-3
  assert applied[4, 1] / applied[4, 0] == pytest.approx(3.0, rel=1e-5)  # curvature w / v kept
  assert np.all(applied[6:] == 0.0)
  # the robot moved by the applied command (servo lag from rest: about 5 ms of motion)
  ref = unicycle(f32(poses), applied[:, 0], applied[:, 1], DT)
  got = sim.pose.numpy().astype(np.float64)
  assert np.hypot(*(got[:, :2] - ref[:, :2]).T).max() < 0.005
  assert np.abs(wrap(got[:, 2] - ref[:, 2])).max() < 0.01
  assert np.array_equal(got[6:], f32(poses[6:]))  # the stopped worlds did not move


# --- odometry and IMU ---------------------------------------------------------------------------


@pytest.mark.slow
def test_odometry_composes_to_pose(sim):
  """Composing odom_gt over 40 steps of random commands reproduces the pose; noisy odom follows its sd model."""
  rng = np.random.default_rng(7)
  sim.reset(torch.arange(8), t32(MOTION_POSES))
  est = f32(MOTION_POSES)
  z = []
  a, b, c, d = sim.cfg.odom_noise
  for _ in range(40):
    v, w = rng.uniform(0.0, 0.4, 8), rng.uniform(-1.0, 1.0, 8)
    sim.step(t32(v), t32(w))
    gt = sim.odom_gt.numpy().astype(np.float64)
    est = compose(est, gt)
    # sd per step: xy a + b * |translation|, yaw c + d * |rotation|
    sxy = a + b * np.hypot(gt[:, 0], gt[:, 1])
    sth = c + d * np.abs(gt[:, 2])
    z.append((sim.odom.numpy() - gt) / np.stack([sxy, sxy, sth], 1))
    # IMU: yaw equals the true yaw (IMU noise 0 by default); yaw rate ~ the applied w off the walls
    imu = sim.imu.numpy()
    assert np.array_equal(imu[:, 0], sim.pose.numpy()[:, 2])
    free = sim.collided.numpy() == 0
    assert np.abs(imu[free, 1] - sim.applied.numpy()[free, 1]).max() < 0.01
  pose = sim.pose.numpy().astype(np.float64)
  assert np.abs(est[:, :2] - pose[:, :2]).max() < 1e-4
  assert np.abs(wrap(est[:, 2] - pose[:, 2])).max() < 1e-4
  z = np.concatenate(z).ravel()  # 960 standardized residuals
  assert abs(z.std() - 1.0) < 0.1 and abs(z.mean()) < 0.1


# --- walls --------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("substeps", [5, 2])
def test_wall_collision_never_passes_through(room, device, substeps):
  """Driving into walls and a corner: the footprint's penetration stays under 2 cm at every step,
  the collision flag is 0 while clear and 1 while touching. With 2 substeps a robot can touch a
  wall at the first substep and bounce clear by the second (the flag then rightly says 1), so
  'clear' must hold before the step by more than one step of travel (0.5 m/s x 0.1 s)."""
  sim = BatchSim(SimConfig(scene=str(room), num_envs=4, device=device, spawn_candidates=64, substeps=substeps))
  margin_before = 0.005 if substeps == 5 else 0.055
  # deepest penetration: what one substep travels at the wheel-speed limit (0.495 m/s x 0.05 s with
  # 2 substeps), measured 0.7 cm / 2.4 cm; walls are at least 0.1 m thick
  max_pen = 0.02 if substeps == 5 else 0.03
  poses = np.array([[0.0, 1.0, math.pi / 2], [1.0, 0.9, math.pi / 3], [1.5, 0.0, 0.0], [-1.5, -1.0, -3 * math.pi / 4]])
  v = np.array([0.4, 0.4, 1.0, 0.4])  # world 2 at the wheel limit (0.495 m/s)
  sim.reset(torch.arange(4), t32(poses))

  def gap(p: np.ndarray) -> np.ndarray:
    """Smallest distance from the footprint's corners to the inner faces (negative: penetration)."""
    cr = footprint_corners(p.astype(np.float64))
    return np.min(np.stack([ROOM_X - cr[..., 0], cr[..., 0] + ROOM_X, ROOM_Y - cr[..., 1], cr[..., 1] + ROOM_Y]), axis=(0, 2, 3))

  before = gap(sim.pose.numpy())
  touched = np.zeros(4, dtype=bool)
  for _ in range(40):
    sim.step(t32(v), 0.0)
    after = gap(sim.pose.numpy())
    col = sim.collided.numpy().astype(bool)
    assert after.min() > -max_pen, f"penetration {-after.min():.4f} m"
    assert sim.penetration.numpy().max() < max_pen
    clear = (before > margin_before) & (after > 0.005)
    assert not col[clear].any(), "collision flagged while clear of every wall"
    assert col[after < 0].all(), "overlapping a wall without the collision flag"
    touched |= col
    before = after
  assert touched.all()
  p = sim.pose.numpy()
  assert np.all(np.abs(p[:, 0]) < ROOM_X) and np.all(np.abs(p[:, 1]) < ROOM_Y)  # still inside
  sim.check()  # 4 robots pushing walls and a corner fit the default contact buffer


# --- resets and determinism -----------------------------------------------------------------------

TWIN_POSES = np.array([[0.0, 4.5, math.pi / 2], [-3.5, 3.5, 0.3], [3.0, 3.6, 2.5], [-3.6, 0.5, 1.2]])  # world 0 pushes the north border
RESET_POSES = np.array([[0.5, 3.4, -0.7], [-4.5, 2.0, math.pi]])  # for worlds 1, 2; world 2 then pushes the west border


@pytest.fixture(scope="module")
def twins(device) -> tuple[BatchSim, BatchSim, BatchSim]:
  """Two env1 simulators with seed 0 and one with seed 1."""
  return tuple(BatchSim(SimConfig(scene="env1", num_envs=4, device=device, seed=s)) for s in (0, 0, 1))


def outputs(sim: BatchSim) -> dict[str, np.ndarray]:
  names = ["ranges", "true_dist", "min_range", "pose", "odom", "odom_gt", "imu", "collided", "penetration", "applied"]
  out = {n: getattr(sim, n).numpy().copy() for n in names}
  out["qpos"], out["qvel"] = sim.d.qpos.numpy().copy(), sim.d.qvel.numpy().copy()
  return out


@pytest.mark.slow
def test_same_seed_same_run_and_partial_reset(twins):
  """Same seed -> bit-identical; resetting worlds 1, 2 of one twin leaves worlds 0, 3 bit-identical to the other."""
  a, b, c = twins
  rng = np.random.default_rng(11)
  cmds = [(np.r_[0.3, rng.uniform(0, 0.4, 3)], np.r_[0.0, rng.uniform(-1, 1, 3)]) for _ in range(16)]
  for s in twins:
    s.reset(torch.arange(4), t32(TWIN_POSES))
  for v, w in cmds[:8]:
    for s in twins:
      s.step(t32(v), t32(w))
  oa, ob, oc = outputs(a), outputs(b), outputs(c)
  for k in oa:
    assert np.array_equal(oa[k], ob[k]), f"same seed, different {k}"
  assert oa["collided"][0] == 1  # world 0 is pushing the wall: the pooled contact buffer is in use
  # another seed: the same physics and true distances, other noise
  assert np.array_equal(oa["qpos"], oc["qpos"]) and np.array_equal(oa["true_dist"], oc["true_dist"])
  assert np.mean(oa["ranges"] != oc["ranges"]) > 0.5 and not np.array_equal(oa["odom"], oc["odom"])

  a.reset(torch.tensor([1, 2]), t32(RESET_POSES))
  ra = outputs(a)
  assert ra["pose"][1:3] == pytest.approx(f32(np.c_[RESET_POSES[:, :2], wrap(RESET_POSES[:, 2])]), abs=1e-6)
  assert np.all(ra["odom"][1:3] == 0) and np.all(ra["collided"][1:3] == 0) and np.all(ra["applied"][1:3] == 0)
  assert np.all(ra["qvel"][1:3] == 0)
  assert not np.array_equal(ra["true_dist"][1:3], oa["true_dist"][1:3])  # rescanned at the new poses
  for k in ra:
    assert np.array_equal(ra[k][[0, 3]], oa[k][[0, 3]]), f"reset changed {k} of another world"
  for v, w in cmds[8:]:
    for s in (a, b):
      s.step(t32(v), t32(w))
  oa, ob = outputs(a), outputs(b)
  for k in oa:
    assert np.array_equal(oa[k][[0, 3]], ob[k][[0, 3]]), f"{k} of an untouched world diverged after a partial reset"
  assert oa["collided"][2] == 1  # the reset world is pushing a wall too
  assert not np.array_equal(oa["pose"][1:3], ob["pose"][1:3])


def test_reset_sampling_is_seeded(twins):
  """reset() with no poses draws spawn poses from the seeded generator: equal for equal seeds."""
  a, b, c = twins
  for s in twins:
    s.reset()
  assert np.array_equal(a.pose.numpy(), b.pose.numpy())
  assert not np.array_equal(a.pose.numpy(), c.pose.numpy())


def test_reset_masked_equals_reset(device):
  """reset_masked(mask, poses) does what reset(ids, poses[ids]) does; rows of unmasked worlds are ignored."""
  a, b = (BatchSim(SimConfig(scene="env1", num_envs=4, device=device, seed=2, spawn_candidates=256)) for _ in range(2))
  for s in (a, b):
    s.reset(torch.arange(4), t32(TWIN_POSES))
    for _ in range(3):
      s.step(0.3, 0.4)
  poses = np.full((4, 3), 99.0)  # garbage in the rows that must be ignored
  poses[[1, 3]] = RESET_POSES
  a.reset_masked(torch.tensor([0, 1, 0, 1]), t32(poses))
  b.reset(torch.tensor([1, 3]), t32(RESET_POSES))
  oa, ob = outputs(a), outputs(b)
  for k in oa:
    assert np.array_equal(oa[k], ob[k]), f"reset_masked and reset differ in {k}"


# --- spawn poses ----------------------------------------------------------------------------------

SPAWN_SCENES = ["env1", "env2", "env3", "warehouse"]


def scene_available(name: str) -> bool:
  return (assets_dir() / "mjcf" / f"{name}.xml").exists()


def obstacle_polygons(sim: BatchSim) -> list[np.ndarray]:
  """Footprints (CCW, x-y) of the scene's static colliding boxes and meshes (meshes: convex hull)."""
  import mujoco

  m = sim.mjm
  d = mujoco.MjData(m)
  mujoco.mj_kinematics(m, d)
  polys = []
  for g in range(m.ngeom):
    if m.geom_bodyid[g] == sim.robot.body_id or not (m.geom_contype[g] or m.geom_conaffinity[g]):
      continue
    rot = d.geom_xmat[g].reshape(3, 3)
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
      hx, hy, hz = m.geom_size[g]
      local = np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    elif m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
      mid = m.geom_dataid[g]
      local = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
    else:
      raise AssertionError(f"geom {g} type {m.geom_type[g]} is not handled by the test's 2D check")
    polys.append(hull((local @ rot.T + d.geom_xpos[g])[:, :2]))
  return polys


def hull(pts: np.ndarray) -> np.ndarray:
  """2D convex hull, CCW (Andrew's monotone chain)."""
  pts = np.unique(np.round(pts, 9), axis=0)

  def half(seq):
    out = []
    for p in seq:
      while len(out) >= 2 and np.cross(out[-1] - out[-2], p - out[-2]) <= 0:
        out.pop()
      out.append(p)
    return out[:-1]

  return np.array(half(pts) + half(pts[::-1]))


def poly_clearance(p: np.ndarray, q: np.ndarray) -> np.ndarray:
  """Distance between convex polygons p (k, n, 2) and q (k, m, 2), 0 where they overlap.

  Overlap: no separating axis among the edge normals of either polygon. Distance of disjoint
  convex polygons: the smallest vertex-to-edge distance, taken both ways.
  """

  def separated(a, b):
    e = np.roll(a, -1, axis=1) - a
    n = np.stack([-e[..., 1], e[..., 0]], -1)  # (k, n, 2) edge normals
    pa = np.einsum("kne,kve->knv", n, a)
    pb = np.einsum("kne,kve->knv", n, b)
    return np.any((pa.max(2) < pb.min(2)) | (pb.max(2) < pa.min(2)), axis=1)

  def vertex_edge(a, b):
    s0, s1 = b, np.roll(b, -1, axis=1)  # edges of b
    e = s1 - s0
    rel = a[:, :, None, :] - s0[:, None, :, :]  # (k, na, nb, 2)
    t = np.clip(np.einsum("kvbe,kbe->kvb", rel, e) / np.maximum(np.einsum("kbe,kbe->kb", e, e), 1e-18)[:, None, :], 0, 1)
    closest = s0[:, None] + t[..., None] * e[:, None]
    return np.linalg.norm(a[:, :, None, :] - closest, axis=-1).min(axis=(1, 2))

  sep = separated(p, q) | separated(q, p)
  return np.where(sep, np.minimum(vertex_edge(p, q), vertex_edge(q, p)), 0.0)


@pytest.mark.parametrize(
  "scene", [pytest.param(s, marks=pytest.mark.skipif(not scene_available(s), reason=f"{s}.xml not built yet")) for s in SPAWN_SCENES]
)
@pytest.mark.slow
def test_spawn_poses_never_in_collision(scene, device):
  """1000 spawn samples: MJWarp finds no contact at any, every beam hits at a positive distance,
  and (maze scenes) the footprint keeps the spawn margin from every obstacle in 2D."""
  sim = BatchSim(SimConfig(scene=scene, num_envs=8, device=device, seed=0, substeps=1))
  poses = sim.sample_spawn(1000)
  assert len(torch.unique(poses, dim=0)) > 700  # 1000 draws among 4096 candidates: ~890 distinct expected
  for k in range(0, 1000, 8):
    batch = poses[k : k + 8]
    sim.reset(torch.arange(len(batch)), batch)
    assert (sim.true_dist > 0).all(), f"{scene}: a beam without a hit at a spawn pose"
    sim.step(0.0, 0.0)  # contacts of the reset pose are detected in the first substep
    assert not sim.collided.any(), f"{scene}: contact at spawn poses {batch[sim.collided.bool()].tolist()}"
    assert torch.equal(sim.pose[:, :2], batch[:, :2])  # a zero command does not move the robot
  sim.check()
  if scene == "warehouse":
    return  # arbitrary geometry: the MJWarp check above is the reference
  obstacles = obstacle_polygons(sim)
  pts = poses.numpy().astype(np.float64)
  robot = footprint_corners(pts).reshape(-1, 4, 2)  # (1000 * 3, 4, 2)
  m = max(len(o) for o in obstacles)
  obs = np.stack([np.concatenate([o, np.repeat(o[-1:], m - len(o), 0)]) for o in obstacles])
  ci, oi = np.meshgrid(np.arange(len(robot)), np.arange(len(obs)), indexing="ij")
  ci, oi = ci.ravel(), oi.ravel()
  # broad phase: bounding circles
  rc, oc = robot.mean(1), obs.mean(1)
  rr = np.linalg.norm(robot - rc[:, None], axis=-1).max(1)
  orr = np.linalg.norm(obs - oc[:, None], axis=-1).max(1)
  near = np.linalg.norm(rc[ci] - oc[oi], axis=1) < rr[ci] + orr[oi] + 0.2
  clear = poly_clearance(robot[ci[near]], obs[oi[near]])
  assert clear.min() >= sim.cfg.spawn_margin - 1e-3, f"{scene}: a spawn pose only {clear.min():.4f} m from an obstacle"


def test_poly_clearance_reference():
  """The test's own 2D distance on hand-worked cases."""
  sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
  cases = [(sq + [2, 0], 1.0), (sq + [1.5, 1.5], math.sqrt(0.5)), (sq + [0.5, 0.5], 0.0), (hull(np.array([[1.1, 0.5], [2, 0], [2, 1]])), 0.1)]
  for other, want in cases:
    got = poly_clearance(sq[None], np.concatenate([other, np.repeat(other[-1:], 4 - len(other), 0)])[None])
    assert got[0] == pytest.approx(want, abs=1e-9)


# --- bad input and overflow -----------------------------------------------------------------------


def test_bad_scene_input(tmp_path, device):
  with pytest.raises(SceneError, match="unknown scene 'env9'"):
    BatchSim(SimConfig(scene="env9", num_envs=1, device=device))
  with pytest.raises(SceneError, match="not found"):
    BatchSim(SimConfig(scene=str(tmp_path / "absent.xml"), num_envs=1, device=device))
  with pytest.raises(SceneError, match="folder"):
    BatchSim(SimConfig(scene=str(tmp_path), num_envs=1, device=device))
  broken = tmp_path / "broken.xml"
  broken.write_text('<mujoco><worldbody><geom type="box" size="1 1 1"></worldbody>')
  with pytest.raises(SceneError, match="broken.xml"):
    BatchSim(SimConfig(scene=str(broken), num_envs=1, device=device))
  bad_ref = tmp_path / "bad_ref.xml"
  bad_ref.write_text('<mujoco><worldbody><geom type="mesh" mesh="nope"/></worldbody></mujoco>')
  with pytest.raises(SceneError, match="bad_ref.xml"):
    BatchSim(SimConfig(scene=str(bad_ref), num_envs=1, device=device))


@pytest.mark.parametrize("n", [0, -3])
def test_num_envs_must_be_positive(n, device):
  with pytest.raises(ValueError, match="num_envs"):
    BatchSim(SimConfig(scene="env1", num_envs=n, device=device))


CORNER_POSES = np.array([[1.8, 1.3, math.pi / 4], [-1.8, -1.3, -3 * math.pi / 4]])


@pytest.mark.parametrize(("kw", "needle"), [({"nconmax": 1}, "contact buffer overflow"), ({"njmax": 2}, "constraint buffer overflow")])
def test_buffer_overflow_is_reported(room, device, kw, needle):
  """on_overflow='raise': robots pushed into corners need more contacts / rows than a tiny buffer holds: check() raises."""
  sim = BatchSim(SimConfig(scene=str(room), num_envs=2, device=device, spawn_candidates=16, overflow_check_every=1000, on_overflow="raise", **kw))
  sim.reset(torch.arange(2), t32(CORNER_POSES))
  sim.check()  # nothing has overflowed yet
  for _ in range(8):
    sim.step(0.4, 0.0)
  assert sim.collided.any()  # with the tiny buffer one world's contacts may be the ones dropped
  with pytest.raises(SimOverflowError, match=needle):
    sim.check()
  sim.check()  # reported once: nothing new has overflowed since
  for _ in range(8):  # still pushing into the corners: overflows again
    sim.step(0.4, 0.0)
  with pytest.raises(SimOverflowError, match=needle):
    sim.check()


def test_overflow_raises_from_step(room, device):
  """With the periodic check every 3 steps, step() itself raises once the buffer overflowed."""
  sim = BatchSim(SimConfig(scene=str(room), num_envs=2, device=device, spawn_candidates=16, nconmax=1, overflow_check_every=3, on_overflow="raise"))
  sim.reset(torch.arange(2), t32(CORNER_POSES))
  with pytest.raises(SimOverflowError):
    for _ in range(12):
      sim.step(0.4, 0.0)


@pytest.mark.parametrize("kw", [{"nconmax": 1}, {"njmax": 2}])
def test_a_full_buffer_ends_the_worlds_as_collisions(room, device, kw, capsys):
  """on_overflow='collide' (the default): the same tiny buffers never stop the run; the worlds whose
  contacts were cut read collided and overflowed, check() returns what overflowed and says it once on stderr."""
  sim = BatchSim(SimConfig(scene=str(room), num_envs=2, device=device, spawn_candidates=16, overflow_check_every=3, **kw))
  sim.reset(torch.arange(2), t32(CORNER_POSES))
  flagged = np.zeros(2, dtype=bool)
  for _ in range(12):
    sim.step(0.4, 0.0)  # the periodic check inside step() must not raise
    flagged |= sim.overflowed.numpy() > 0
    assert np.all(sim.collided.numpy()[sim.overflowed.numpy() > 0] == 1), "an overflowed world reads collided"
  assert flagged.all(), "both robots pushed into corners had contacts cut"
  assert sim.overflow_events >= 1  # the periodic checks of steps 3, 6, ... saw it
  err = capsys.readouterr().err
  assert err.count("buffer overflow") == 1 and "count as collisions" in err, err
  p = sim.pose.numpy()
  assert np.all(np.abs(p[:, 0]) < ROOM_X + 0.1) and np.all(np.abs(p[:, 1]) < ROOM_Y + 0.1)  # still in the room


def test_contact_budget_is_sized_from_the_scene(room, device):
  """The room: 4 walls, at most 2 (a corner) within the robot's reach of one point; 3 robot boxes
  x 2 walls x 8 box-box contacts = 48 per world; the walls' default condim 3 with MuJoCo's pyramidal
  cone: 4 rows per contact. One world gets its worst case, 8 worlds the floor of 16 each."""
  from aslam.scenes.registry import compose_scene
  from aslam.sim.contacts import budget

  mjm, robot = compose_scene(room)
  b = budget(mjm, robot)
  assert len(robot.collision_geoms) == 3 and len(b.obstacles) == 4
  assert 0.12 < b.reach < 0.25 and b.nearby == 2 and b.per_world == 48
  assert b.rows_per_contact == 4 and b.extra_rows == 0
  assert (b.pool(1, 16), b.rows(1, 16)) == (48, 4 * 48)
  assert (b.pool(8, 16), b.rows(8, 16)) == (128, 4 * 48)  # share 16, at least 3 floors = 48 contacts, at most the worst case
  one = BatchSim(SimConfig(scene=str(room), num_envs=1, device=device, spawn_candidates=16))
  assert (one.d.naconmax, one.d.njmax) == (48, 192)
  fixed = BatchSim(SimConfig(scene=str(room), num_envs=2, device=device, spawn_candidates=16, nconmax=8, njmax=48))
  assert (fixed.d.naconmax, fixed.d.njmax) == (16, 48)  # explicit sizes are kept


def test_max_nearby_is_an_upper_bound():
  """Grid bound against a brute-force count over many points: never below it, exact for separated boxes."""
  from aslam.sim.contacts import max_nearby

  boxes = np.array([[0, 0, 1, 1], [2, 0, 3, 1], [0, 2, 1, 3], [5, 5, 6, 9]], dtype=float)
  assert max_nearby(boxes, 0.4) == 1  # gaps of 1 m: no point within 0.4 m of two boxes
  assert max_nearby(boxes[:0], 0.4) == 0
  rng = np.random.default_rng(0)
  pts = rng.uniform(-1, 4, size=(20000, 2))
  gap = np.maximum(np.maximum(boxes[None, :, :2] - pts[:, None], pts[:, None] - boxes[None, :, 2:]), 0.0)
  for reach in (0.55, 0.8, 1.2):
    brute = int((np.linalg.norm(gap, axis=-1) < reach).sum(1).max())
    assert brute >= 2 and max_nearby(boxes, reach) >= brute


@pytest.mark.parametrize("scene", ["env2"])
def test_one_robot_pushing_a_wall_keeps_running(scene, device):
  """Issue 25: one world driven into a wall at 0.4 m/s needed 12 contacts in a substep, more than the old
  8 per world, and the periodic check killed the run. The budget from the scene holds them: no overflow,
  the contact is flagged, the robot stays out of the wall."""
  sim = BatchSim(SimConfig(scene=scene, num_envs=1, device=device, spawn_candidates=64, overflow_check_every=10))
  assert sim.d.naconmax >= 12
  sim.reset(poses=t32([[-0.34, 4.6, math.pi / 2]]))  # env2's north border: inner face at y = 4.74, front face 0.038 m ahead
  touched = 0
  for _ in range(25):  # past two periodic checks (the old code raised at the first)
    sim.step(0.4, 0.0)
    touched += int(sim.collided[0])
    assert float(sim.pose[0, 1]) + 0.038 < 4.74 + 0.03, "through the wall"
  assert touched > 15 and sim.max_contacts_seen >= 12
  assert sim.check() is None and not sim.overflowed.any()


# --- outputs --------------------------------------------------------------------------------------

OUTPUTS = {"ranges": (128,), "true_dist": (128,), "min_range": (), "pose": (3,), "odom": (3,), "odom_gt": (3,), "imu": (2,),
           "collided": (), "penetration": (), "applied": (2,)}  # fmt: skip


def test_outputs_are_stable_views(sim):
  """Shapes and dtypes as documented; the tensors are the Warp buffers (no copy) and never move."""
  for name, shape in OUTPUTS.items():
    t = getattr(sim, name)
    assert tuple(t.shape) == (8, *shape) and t.device.type == "cpu", name
    assert t.dtype == (torch.int32 if name == "collided" else torch.float32), name
  assert sim.ranges.data_ptr() == sim.lidar.ranges.ptr and sim.true_dist.data_ptr() == sim.lidar.true_dist.ptr
  ptrs = {n: getattr(sim, n).data_ptr() for n in OUTPUTS}
  held = sim.pose  # a reference taken before stepping sees the new values
  before = held.clone()
  sim.reset(torch.arange(8), t32(MOTION_POSES))
  sim.step(0.2, 0.3)
  sim.step(torch.tensor([[0.1, 0.0]] * 8))  # the (N, 2) action form
  sim.reset(torch.tensor([3]))
  sim.reset()
  assert {n: getattr(sim, n).data_ptr() for n in OUTPUTS} == ptrs
  assert held.data_ptr() == ptrs["pose"] and not torch.equal(held, before)
  with pytest.raises(ValueError, match="shape"):
    sim.step(torch.zeros(8, 3))
  with pytest.raises(ValueError, match="poses"):
    sim.reset(torch.tensor([0, 1]), torch.zeros(3, 3))


def test_mjwarp_pair_lookup_runs_as_plain_python_with_the_same_indices():
  """aslam.sim.mjwarp_host: MuJoCo-Warp's host-side pair lookup calls the function's Python body."""
  from mujoco_warp._src import collision_convex, collision_primitive
  from mujoco_warp._src import math as mjmath
  from mujoco_warp._src.types import GeomType

  from aslam.sim import mjwarp_host

  assert sorted(mjwarp_host.installed()) == sorted(mjwarp_host._MODULES), "importing aslam.sim.sim installs it"
  assert mjwarp_host.install() == [], "a second install changes nothing"
  n = len(GeomType)
  for i in range(n):
    for j in range(n):
      want = mjmath.upper_trid_index(n, i, j)  # the wp.func, called from Python as before
      assert collision_convex.upper_trid_index(n, i, j) == want == collision_primitive.upper_trid_index(n, i, j)
  # the kernels' function is untouched: it is still the wp.func that MuJoCo-Warp's kernels compile
  assert type(mjmath.upper_trid_index).__name__ == "Function" and collision_convex.upper_trid_index is mjmath.upper_trid_index.func
