"""Warp kernels of the batched simulator: commands, contacts, overflow, state read-out."""

from __future__ import annotations

import warp as wp

from aslam.lidar.lidar import hash_seed

PI = wp.constant(3.14159265358979323846)


@wp.func
def wrap_angle(a: float) -> float:
  """Wraps an angle to [-pi, pi)."""
  return a - 2.0 * PI * wp.floor((a + PI) / (2.0 * PI))


@wp.func
def sinc(x: float) -> float:
  if wp.abs(x) < 1.0e-4:
    return 1.0 - x * x / 6.0
  return wp.sin(x) / x


@wp.kernel
def command_kernel(
  # Model:
  qadr: wp.vec3i,
  act: wp.vec3i,
  wheel_radius: float,
  wheel_sep: float,
  wheel_max: float,
  control_dt: float,
  # Data in:
  qpos_in: wp.array2d[float],
  cmd_in: wp.array2d[float],
  # Data out:
  ctrl_out: wp.array2d[float],
  applied_out: wp.array2d[float],
):
  """(v, w) -> wheel speeds -> limit -> (v, w) -> world-frame chord velocity servo targets."""
  w = wp.tid()
  v = cmd_in[w, 0]
  om = cmd_in[w, 1]
  if not (wp.isfinite(v) and wp.isfinite(om)):
    v = 0.0
    om = 0.0
  wl = (v - 0.5 * om * wheel_sep) / wheel_radius
  wr = (v + 0.5 * om * wheel_sep) / wheel_radius
  scale = wp.max(1.0, wp.max(wp.abs(wl), wp.abs(wr)) / wheel_max)
  wl = wl / scale
  wr = wr / scale
  v = 0.5 * wheel_radius * (wl + wr)
  om = wheel_radius * (wr - wl) / wheel_sep
  applied_out[w, 0] = v
  applied_out[w, 1] = om
  half = 0.5 * om * control_dt
  th = qpos_in[w, qadr[2]] + half
  vc = v * sinc(half)
  ctrl_out[w, act[0]] = vc * wp.cos(th)
  ctrl_out[w, act[1]] = vc * wp.sin(th)
  ctrl_out[w, act[2]] = om


@wp.kernel
def contact_kernel(
  # Model:
  naconmax: int,
  robot_geom: wp.array[int],
  # Data in:
  nacon_in: wp.array[int],
  contact_geom_in: wp.array[wp.vec2i],
  contact_worldid_in: wp.array[int],
  contact_dist_in: wp.array[float],
  # Data out:
  collided_out: wp.array[int],
  depth_out: wp.array[float],
):
  """Flags worlds whose robot touches an obstacle; keeps the deepest penetration."""
  c = wp.tid()
  if c >= wp.min(nacon_in[0], naconmax):
    return
  g = contact_geom_in[c]
  if robot_geom[g[0]] != 0 or robot_geom[g[1]] != 0:
    w = contact_worldid_in[c]
    collided_out[w] = 1
    wp.atomic_max(depth_out, w, -contact_dist_in[c])


@wp.kernel
def overflow_kernel(
  # Model:
  naconmax: int,
  njmax: int,
  reach: float,
  robot_body: int,
  obstacles: wp.array[int],
  geom_aabb: wp.array3d[wp.vec3],
  # Data in:
  nacon_in: wp.array[int],
  ncollision_in: wp.array[int],
  nefc_in: wp.array[int],
  xpos_in: wp.array2d[wp.vec3],
  geom_xpos_in: wp.array2d[wp.vec3],
  geom_xmat_in: wp.array2d[wp.mat33],
  # Data out:
  overflow_out: wp.array[int],
  overflowed_out: wp.array[int],
  collided_out: wp.array[int],
):
  """Records the substep's buffer use and flags the worlds whose contacts may have been cut.

  overflow_out: [0] |= 1 for a full contact pool (contacts or broadphase pairs), [1] = most contacts
  in one substep, [2] |= 1 for a world with more constraint rows than njmax, [3] = most rows, [4] +=
  worlds flagged. A world is flagged (overflowed_out and collided_out set to 1) when its rows did not
  fit, or when the pool was full while its robot was within ``reach`` of an obstacle's bounding box
  (the pool is shared: which world's contacts were dropped is not known, so every world that could
  have had some is flagged). The obstacle loop runs only in a substep whose pool overflowed."""
  w = wp.tid()
  n = nacon_in[0]
  pool = n > naconmax or ncollision_in[0] > naconmax
  if w == 0:
    wp.atomic_max(overflow_out, 1, n)
    if pool:
      overflow_out[0] = 1
  hit = False
  if nefc_in[w] > njmax:
    overflow_out[2] = 1
    wp.atomic_max(overflow_out, 3, nefc_in[w])
    hit = True
  if pool and not hit:
    p = xpos_in[w, robot_body]
    b = w % geom_aabb.shape[0]
    for i in range(obstacles.shape[0]):
      g = obstacles[i]
      q = wp.transpose(geom_xmat_in[w, g]) * (p - geom_xpos_in[w, g]) - geom_aabb[b, g, 0]
      h = geom_aabb[b, g, 1]
      gap = wp.vec3(wp.max(wp.abs(q[0]) - h[0], 0.0), wp.max(wp.abs(q[1]) - h[1], 0.0), wp.max(wp.abs(q[2]) - h[2], 0.0))
      if wp.length(gap) < reach:
        hit = True
        break
  if hit:
    overflowed_out[w] = 1
    collided_out[w] = 1
    wp.atomic_add(overflow_out, 4, 1)


@wp.kernel
def clear_step_kernel(collided_out: wp.array[int], depth_out: wp.array[float], overflowed_out: wp.array[int]):
  w = wp.tid()
  collided_out[w] = 0
  depth_out[w] = 0.0
  overflowed_out[w] = 0


@wp.kernel
def readout_kernel(
  # Model:
  qadr: wp.vec3i,
  dadr: wp.vec3i,
  seed: int,
  odom_noise: wp.vec4,
  imu_noise: wp.vec2,
  # Data in:
  qpos_in: wp.array2d[float],
  qvel_in: wp.array2d[float],
  prev_in: wp.array2d[float],
  # Data out:
  counter_out: wp.array[int],
  pose_out: wp.array2d[float],
  odom_gt_out: wp.array2d[float],
  odom_out: wp.array2d[float],
  imu_out: wp.array2d[float],
  prev_out: wp.array2d[float],
):
  """Pose, body-frame odometry increment (gtsam Pose2 between), noisy odometry and IMU."""
  w = wp.tid()
  x = qpos_in[w, qadr[0]]
  y = qpos_in[w, qadr[1]]
  th = qpos_in[w, qadr[2]]
  px = prev_in[w, 0]
  py = prev_in[w, 1]
  pth = prev_in[w, 2]
  c = wp.cos(pth)
  s = wp.sin(pth)
  dx = c * (x - px) + s * (y - py)
  dy = -s * (x - px) + c * (y - py)
  dth = wrap_angle(th - pth)
  counter = counter_out[w] + 1
  counter_out[w] = counter
  rng = wp.rand_init(hash_seed(seed ^ 0x5BD1E995, w), counter * 5)
  trans = wp.sqrt(dx * dx + dy * dy)
  sxy = odom_noise[0] + odom_noise[1] * trans
  sth = odom_noise[2] + odom_noise[3] * wp.abs(dth)
  odom_gt_out[w, 0] = dx
  odom_gt_out[w, 1] = dy
  odom_gt_out[w, 2] = dth
  odom_out[w, 0] = dx + sxy * wp.randn(rng)
  odom_out[w, 1] = dy + sxy * wp.randn(rng)
  odom_out[w, 2] = dth + sth * wp.randn(rng)
  yaw = wrap_angle(th)
  pose_out[w, 0] = x
  pose_out[w, 1] = y
  pose_out[w, 2] = yaw
  imu_out[w, 0] = wrap_angle(yaw + imu_noise[0] * wp.randn(rng))
  imu_out[w, 1] = qvel_in[w, dadr[2]] + imu_noise[1] * wp.randn(rng)
  prev_out[w, 0] = x
  prev_out[w, 1] = y
  prev_out[w, 2] = th


@wp.kernel
def reset_kernel(
  # Model:
  qadr: wp.vec3i,
  dadr: wp.vec3i,
  # Data in:
  mask_in: wp.array[int],
  pose_in: wp.array2d[float],
  # Data out:
  qpos_out: wp.array2d[float],
  qvel_out: wp.array2d[float],
  qacc_warmstart_out: wp.array2d[float],
  ctrl_out: wp.array2d[float],
  counter_out: wp.array[int],
  pose_out: wp.array2d[float],
  prev_out: wp.array2d[float],
  odom_gt_out: wp.array2d[float],
  odom_out: wp.array2d[float],
  imu_out: wp.array2d[float],
  collided_out: wp.array[int],
  depth_out: wp.array[float],
  applied_out: wp.array2d[float],
  overflowed_out: wp.array[int],
):
  w = wp.tid()
  if mask_in[w] == 0:
    return
  x = pose_in[w, 0]
  y = pose_in[w, 1]
  th = wrap_angle(pose_in[w, 2])
  qpos_out[w, qadr[0]] = x
  qpos_out[w, qadr[1]] = y
  qpos_out[w, qadr[2]] = th
  for k in range(qvel_out.shape[1]):
    qvel_out[w, k] = 0.0
    qacc_warmstart_out[w, k] = 0.0
  for k in range(ctrl_out.shape[1]):
    ctrl_out[w, k] = 0.0
  counter_out[w] = counter_out[w] + 1
  for k in range(3):
    odom_gt_out[w, k] = 0.0
    odom_out[w, k] = 0.0
  pose_out[w, 0] = x
  pose_out[w, 1] = y
  pose_out[w, 2] = th
  prev_out[w, 0] = x
  prev_out[w, 1] = y
  prev_out[w, 2] = th
  imu_out[w, 0] = th
  imu_out[w, 1] = 0.0
  collided_out[w] = 0
  depth_out[w] = 0.0
  applied_out[w, 0] = 0.0
  applied_out[w, 1] = 0.0
  overflowed_out[w] = 0
