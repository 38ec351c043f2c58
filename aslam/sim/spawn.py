"""Spawn poses that never start in or touching an obstacle.

At scene load, candidate poses (x, y uniform over the scene's spawn regions, yaw uniform)
are checked with MuJoCo's own collision detection on the CPU, with the robot's collision
geoms inflated by ``margin``: a candidate is kept only when no contact is found, i.e. every
obstacle is at least ``margin`` away from the robot's footprint (confirmed with
``mj_geomDistance`` for the nearby obstacles, as the margin test alone misses some corner
near misses). Sampling at reset picks kept candidates on the device (no host round trip).
"""

from __future__ import annotations

import copy
import warnings

import mujoco
import numpy as np

from aslam.scenes.registry import RobotIndex, spawn_regions

__all__ = ["SpawnError", "spawn_candidates"]


class SpawnError(RuntimeError):
  """No collision-free spawn pose could be found."""


def _scene_bounds(model: mujoco.MjModel, robot: RobotIndex) -> np.ndarray:
  """Fallback region: the x-y extent of the static obstacles."""
  data = mujoco.MjData(model)
  mujoco.mj_kinematics(model, data)
  lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
  for g in range(model.ngeom):
    if model.geom_bodyid[g] == robot.body_id or model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
      continue
    r = model.geom_rbound[g]
    lo = np.minimum(lo, data.geom_xpos[g, :2] - r)
    hi = np.maximum(hi, data.geom_xpos[g, :2] + r)
  if not np.all(np.isfinite(lo)):
    raise SpawnError("scene has no spawn sites and no obstacles to bound a spawn region")
  return np.array([[lo[0], lo[1], hi[0], hi[1]]])


def _world_aabb(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """World-frame AABBs (lo, hi) of geoms: their geom-frame boxes ``geom_aabb`` rotated by ``geom_xmat``."""
  rot = data.geom_xmat[geoms].reshape(-1, 3, 3)
  c = data.geom_xpos[geoms] + np.einsum("kij,kj->ki", rot, model.geom_aabb[geoms, :3])
  h = np.einsum("kij,kj->ki", np.abs(rot), model.geom_aabb[geoms, 3:])
  return c - h, c + h


def _clear(model, data, robot_geoms: list[int], reach: float, static: np.ndarray, slo: np.ndarray, shi: np.ndarray, margin: float, fromto) -> bool:
  """Every robot geom is at least ``margin`` from every static geom, by ``mj_geomDistance``.

  mj_collision's margin test misses some near misses (its box-box test finds no contact point
  for two box corners closer than the margin), so the distance is checked directly for the
  static geoms whose x-y AABBs come within ``reach`` (robot radius + margin) of the robot's origin.
  """
  p = data.xpos[model.geom_bodyid[robot_geoms[0]], :2]
  near = static[((slo[:, 0] < p[0] + reach) & (shi[:, 0] > p[0] - reach) & (slo[:, 1] < p[1] + reach) & (shi[:, 1] > p[1] - reach))].tolist()
  for gr in robot_geoms:
    for g in near:
      if mujoco.mj_geomDistance(model, data, gr, g, margin, fromto) < margin:
        return False
  return True


def spawn_candidates(
  model: mujoco.MjModel,
  robot: RobotIndex,
  count: int,
  margin: float,
  seed: int = 0,
  max_tries: int = 200,
) -> np.ndarray:
  """``count`` collision-free poses (x, y, yaw) as a float64 array of shape (count, 3).

  Raises SpawnError if fewer than ``count`` are found within ``max_tries * count`` draws.
  """
  regions = spawn_regions(model)
  if len(regions) == 0:
    warnings.warn("scene has no 'spawn*' box sites: spawning anywhere within the obstacles' extent", stacklevel=2)
    regions = _scene_bounds(model, robot)
  area = np.prod(regions[:, 2:] - regions[:, :2], axis=1)
  if np.any(area <= 0):
    raise SpawnError(f"spawn regions must have positive area, got {regions.tolist()}")
  m = copy.copy(model)
  for g in robot.collision_geoms:
    m.geom_margin[g] = max(float(m.geom_margin[g]), margin)
  # The midphase BVH holds AABBs from compile time (margin 0): with it, a pair of geoms closer
  # than the runtime margin but with disjoint AABBs is culled and the margin is ignored.
  m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE
  d = mujoco.MjData(m)
  mujoco.mj_kinematics(m, d)
  robot_geoms = np.asarray(robot.collision_geoms, dtype=int)
  static = np.array(
    [g for g in range(m.ngeom) if m.geom_bodyid[g] != robot.body_id and m.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE
     and any((m.geom_contype[g] & m.geom_conaffinity[r]) or (m.geom_contype[r] & m.geom_conaffinity[g]) for r in robot_geoms)],
    dtype=int,
  )  # fmt: skip
  slo, shi = _world_aabb(m, d, static)
  reach = float(np.max(np.linalg.norm(m.geom_pos[robot_geoms, :2], axis=1) + m.geom_rbound[robot_geoms])) + margin
  fromto = np.zeros(6)
  rng = np.random.default_rng(seed)
  out = np.zeros((count, 3))
  n, tries = 0, 0
  qx, qy, qt = robot.qpos_adr
  while n < count:
    if tries >= max_tries * count:
      raise SpawnError(f"found only {n} of {count} spawn poses with {margin} m clearance after {tries} draws")
    k = rng.choice(len(regions), p=area / area.sum())
    r = regions[k]
    pose = (rng.uniform(r[0], r[2]), rng.uniform(r[1], r[3]), rng.uniform(-np.pi, np.pi))
    tries += 1
    d.qpos[qx], d.qpos[qy], d.qpos[qt] = pose
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    if d.ncon == 0 and _clear(m, d, robot_geoms.tolist(), reach, static, slo, shi, margin, fromto):
      out[n] = pose
      n += 1
  return out
