"""Spawn poses that never start in or touching an obstacle.

At scene load, candidate poses (x, y uniform over the scene's spawn regions, yaw uniform)
are checked with MuJoCo's own collision detection on the CPU, with the robot's collision
geoms inflated by ``margin``: a candidate is kept only when no contact is found, i.e. every
obstacle is at least ``margin`` away from the robot's footprint (confirmed with
``mj_geomDistance`` for the nearby obstacles, as the margin test alone misses some corner
near misses). Sampling at reset picks kept candidates on the device (no host round trip). The candidates of a
model are remembered per process (keyed by the compiled model's bytes and the arguments), so
building another simulator of the same scene does not sample them again.
"""

from __future__ import annotations

import copy
import hashlib
import warnings

import mujoco
import numpy as np

from aslam.scenes.registry import RobotIndex, obstacle_extent, spawn_regions

__all__ = ["SpawnError", "spawn_candidates"]


class SpawnError(RuntimeError):
  """No collision-free spawn pose could be found (a problem of the scene: the CLI reports it as a user error)."""

  user_error = True


def _scene_bounds(model: mujoco.MjModel, robot: RobotIndex) -> np.ndarray:
  """Fallback spawn region of a scene without spawn sites: the bounding box of its static
  obstacles (``obstacle_extent``: the ground left out), i.e. the space the walls enclose, or the
  space around the obstacles of an open scene. Candidates inside obstacles are rejected by the
  collision test."""
  ext = obstacle_extent(model, robot.body_id)
  if ext is None:
    raise SpawnError("scene has no spawn sites and no obstacles that bound an area: add box sites named 'spawn*' where robots may start")
  return ext[None, :]


def _check_regions_in_scene(model: mujoco.MjModel, robot: RobotIndex, regions: np.ndarray) -> None:
  """SpawnError for a spawn region that lies entirely outside the obstacles' extent (a site in
  the wrong frame or units would spawn robots far from the scene)."""
  try:
    ((x0, y0, x1, y1),) = _scene_bounds(model, robot)
  except SpawnError:
    return  # nothing to compare with: an empty scene with spawn sites is allowed
  pad = 1.0
  for i, (a, b, c, d) in enumerate(regions):
    if c < x0 - pad or a > x1 + pad or d < y0 - pad or b > y1 + pad:
      raise SpawnError(
        f"spawn region {i} [{a:.3g}, {b:.3g}, {c:.3g}, {d:.3g}] lies outside the scene's obstacles "
        f"[{x0:.3g}, {y0:.3g}, {x1:.3g}, {y1:.3g}] (x_min, y_min, x_max, y_max, m): move the 'spawn*' site into the scene"
      )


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


_CACHE: dict[tuple, np.ndarray] = {}
_CACHE_SIZE = 32


def _model_digest(model: mujoco.MjModel) -> str:
  """A digest of the compiled model (its MJB bytes)."""
  buf = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
  mujoco.mj_saveModel(model, None, buf)
  return hashlib.blake2b(buf.data, digest_size=20).hexdigest()


def spawn_candidates(
  model: mujoco.MjModel,
  robot: RobotIndex,
  count: int,
  margin: float,
  seed: int = 0,
  max_tries: int = 200,
) -> np.ndarray:
  """``count`` collision-free poses (x, y, yaw) as a float64 array of shape (count, 3) (a fresh copy of
  the remembered ones when this model was sampled with these arguments before in this process).

  Raises SpawnError if fewer than ``count`` are found within ``max_tries * count`` draws.
  """
  key = (
    _model_digest(model),
    robot.body_id,
    tuple(robot.collision_geoms),
    tuple(robot.qpos_adr),
    int(count),
    float(margin),
    int(seed),
    int(max_tries),
  )
  if key not in _CACHE:
    if len(_CACHE) >= _CACHE_SIZE:
      _CACHE.pop(next(iter(_CACHE)))
    _CACHE[key] = _sample(model, robot, count, margin, seed, max_tries)
  return _CACHE[key].copy()


def _sample(model: mujoco.MjModel, robot: RobotIndex, count: int, margin: float, seed: int, max_tries: int) -> np.ndarray:
  regions = spawn_regions(model)
  if len(regions) == 0:
    warnings.warn("scene has no 'spawn*' box sites: spawning anywhere within the obstacles' extent", stacklevel=2)
    regions = _scene_bounds(model, robot)
  else:
    _check_regions_in_scene(model, robot, regions)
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
  # the draws of rng.choice(len(regions), p=area / area.sum()) and three rng.uniform per try, made in
  # batches: the same stream of doubles, so the same poses as drawing them one by one
  cdf = (area / area.sum()).cumsum()
  cdf /= cdf[-1]
  out = np.zeros((count, 3))
  n, tries = 0, 0
  qx, qy, qt = robot.qpos_adr
  while n < count:
    for u in rng.random((256, 4)):
      if tries >= max_tries * count:
        raise SpawnError(
          f"found only {n} of {count} spawn poses with {margin} m clearance after {tries} draws in the spawn regions "
          f"{np.round(regions, 3).tolist()}: they lie inside obstacles or the robot touches something everywhere there; "
          "put 'spawn*' box sites over free floor, or lower --spawn-margin"
        )
      r = regions[int(cdf.searchsorted(u[0], side="right"))]
      pose = (r[0] + (r[2] - r[0]) * u[1], r[1] + (r[3] - r[1]) * u[2], -np.pi + 2 * np.pi * u[3])
      tries += 1
      d.qpos[qx], d.qpos[qy], d.qpos[qt] = pose
      mujoco.mj_kinematics(m, d)
      mujoco.mj_collision(m, d)
      if d.ncon == 0 and _clear(m, d, robot_geoms.tolist(), reach, static, slo, shi, margin, fromto):
        out[n] = pose
        n += 1
        if n == count:
          break
  return out
