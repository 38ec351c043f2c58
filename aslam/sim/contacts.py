"""The contact budget of a scene: how many contacts one world's robot can make at once.

MJWarp keeps the contacts of all worlds in one pool (``naconmax`` slots) and the constraint
rows of each world in ``njmax`` slots; a full buffer drops what does not fit. ``budget`` sizes
both from the scene, so that a robot pushed into a wall, a corner or a junction never fills them:

- reach: the radius around the robot's body origin that its collision geoms cover, plus
  ``REACH_MARGIN`` (the penetration of a crash and the broadphase margin);
- nearby: the largest number of obstacles (geoms the robot can touch) whose bounding boxes come
  within the reach of one point of the floor, an upper bound found on a grid (a cell counts
  every box that comes within the reach of any of its points);
- per pair: at most 8 contacts for box-box, 50 (``mjMAXCONPAIR``) for height fields and SDFs,
  4 for every other pair (primitive pairs make 1 to 4, the convex multi-contact at most 4).

The worst case of one world is ``nearby x sum over robot geoms of the per-pair maximum``, plus the
same per pair for every collidable plane that is not a floor. The pool holds at least that,
and ``floor`` slots per world (``SimConfig.contact_floor``): a batch rarely has more than a few
worlds in contact at once, so the pool is shared. Each world gets the constraint rows for its
share of the pool and at least for ``3 floor`` contacts, never more than for its worst case.
When a buffer is full all the same, the simulator ends the worlds concerned as collisions
instead of failing (``SimConfig.on_overflow``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from aslam.scenes.registry import RobotIndex

__all__ = ["ContactBudget", "REACH_MARGIN", "budget", "max_nearby", "obstacle_geoms"]

REACH_MARGIN = 0.05
"""Added to the robot's reach (m): the deepest crash penetration (about 3 cm at 2 substeps) and the contact margins."""

_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_MANY = (int(mujoco.mjtGeom.mjGEOM_HFIELD), int(mujoco.mjtGeom.mjGEOM_SDF))


@dataclass(frozen=True)
class ContactBudget:
  """The sizes of one scene (see the module docstring)."""

  reach: float
  """Radius (m) around the robot's body origin within which an obstacle can touch it."""
  nearby: int
  """Most obstacles within the reach of one point."""
  per_world: int
  """Worst-case contacts of one world."""
  rows_per_contact: int
  """Constraint rows of one contact (pyramidal cone: 2 (condim - 1), elliptic: condim, condim 1: 1)."""
  extra_rows: int
  """Constraint rows that are no contacts (joint limits, friction loss, equalities)."""
  obstacles: np.ndarray
  """(G,) int32 geom ids of the obstacles (what the robot can touch)."""

  def pool(self, nworld: int, floor: int) -> int:
    """Contact slots of the pool of ``nworld`` worlds: one world's worst case, and ``floor`` per world."""
    return max(self.per_world, floor * nworld, 1)

  def rows(self, nworld: int, floor: int) -> int:
    """Constraint rows per world: for its share of the pool, and at least for ``3 floor`` contacts (a robot
    in a corner), but never more than its worst case."""
    share = min(self.per_world, max(self.pool(nworld, floor) // nworld, 3 * floor))
    return max(self.rows_per_contact * share + self.extra_rows, 1)


def _pair_max(t1: int, t2: int) -> int:
  if t1 in _MANY or t2 in _MANY:
    return int(mujoco.mjMAXCONPAIR)
  return 8 if t1 == _BOX and t2 == _BOX else 4


def _can_touch(mjm: mujoco.MjModel, g1: int, g2: int) -> bool:
  return bool((mjm.geom_contype[g1] & mjm.geom_conaffinity[g2]) or (mjm.geom_contype[g2] & mjm.geom_conaffinity[g1]))


def obstacle_geoms(mjm: mujoco.MjModel, robot: RobotIndex) -> np.ndarray:
  """Ids of the geoms outside the robot that one of its collision geoms can touch (contype / conaffinity)."""
  mine = set(robot.collision_geoms)
  out = [
    g for g in range(mjm.ngeom) if g not in mine and mjm.geom_bodyid[g] != robot.body_id and any(_can_touch(mjm, g, r) for r in robot.collision_geoms)
  ]
  return np.asarray(out, dtype=np.int32)


def robot_reach(mjm: mujoco.MjModel, robot: RobotIndex) -> float:
  """Radius (m) around the robot's body origin covering its collision geoms (bounding spheres), plus their margins."""
  r = 0.0
  for g in robot.collision_geoms:
    r = max(r, math.hypot(*mjm.geom_pos[g, :2]) + float(mjm.geom_rbound[g]) + float(mjm.geom_margin[g]))
  return r


def world_boxes(mjm: mujoco.MjModel, geoms: np.ndarray) -> np.ndarray:
  """(G, 4) xy bounding boxes (x0, y0, x1, y1) of ``geoms`` at the model's rest pose (the scene is static)."""
  d = mujoco.MjData(mjm)
  mujoco.mj_kinematics(mjm, d)
  out = np.zeros((len(geoms), 4))
  for i, g in enumerate(geoms):
    rot = d.geom_xmat[g].reshape(3, 3)
    c = d.geom_xpos[g] + rot @ mjm.geom_aabb[g, :3]
    h = np.abs(rot) @ mjm.geom_aabb[g, 3:] + float(mjm.geom_margin[g])
    out[i] = (c[0] - h[0], c[1] - h[1], c[0] + h[0], c[1] + h[1])
  return out


def max_nearby(boxes: np.ndarray, reach: float, cell: float = 0.05, max_cells: int = 4_000_000) -> int:
  """Upper bound on the number of ``boxes`` (G, 4: x0, y0, x1, y1) within ``reach`` of one point.

  Each box, grown by ``reach``, adds one to every grid cell it overlaps (a 2D difference array);
  a disk of radius ``reach`` around any point of a cell meets only boxes counted in that cell.
  The cell grows for large extents so that the grid stays within ``max_cells``."""
  boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
  if len(boxes) == 0:
    return 0
  lo = boxes[:, :2].min(0) - reach
  hi = boxes[:, 2:].max(0) + reach
  span = np.maximum(hi - lo, 1e-9)
  cell = max(cell, math.sqrt(float(span[0] * span[1]) / max_cells))
  i0 = np.floor((boxes[:, :2] - reach - lo) / cell).astype(np.int64)
  i1 = np.floor((boxes[:, 2:] + reach - lo) / cell).astype(np.int64)
  nx, ny = int(i1[:, 0].max()) + 2, int(i1[:, 1].max()) + 2
  diff = np.zeros((ny + 1, nx + 1), dtype=np.int32)
  np.add.at(diff, (i0[:, 1], i0[:, 0]), 1)
  np.add.at(diff, (i0[:, 1], i1[:, 0] + 1), -1)
  np.add.at(diff, (i1[:, 1] + 1, i0[:, 0]), -1)
  np.add.at(diff, (i1[:, 1] + 1, i1[:, 0] + 1), 1)
  return int(diff.cumsum(0).cumsum(1).max())


def _rows_per_contact(mjm: mujoco.MjModel, robot: RobotIndex, obstacles: np.ndarray) -> int:
  condim = 1
  for r in robot.collision_geoms:
    for g in obstacles:
      condim = max(condim, int(max(mjm.geom_condim[r], mjm.geom_condim[g])))
  for p in range(mjm.npair):
    condim = max(condim, int(mjm.pair_dim[p]))
  if condim == 1:
    return 1
  return condim if mjm.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC else 2 * (condim - 1)


def _extra_rows(mjm: mujoco.MjModel) -> int:
  eq_rows = {int(mujoco.mjtEq.mjEQ_CONNECT): 3, int(mujoco.mjtEq.mjEQ_WELD): 6}
  rows = int(np.sum(mjm.jnt_limited)) + int(np.sum(mjm.dof_frictionloss > 0)) + int(np.sum(mjm.tendon_limited))
  rows += int(np.sum(mjm.tendon_frictionloss > 0)) + sum(eq_rows.get(int(t), 1) for t in mjm.eq_type)
  return rows


def budget(mjm: mujoco.MjModel, robot: RobotIndex, boxes: list[np.ndarray] | None = None) -> ContactBudget:
  """The contact budget of a composed scene (see the module docstring). ``boxes``: the obstacles' xy
  bounding boxes of each layout where they move per world (a procedural pool), else taken from ``mjm``."""
  obstacles = obstacle_geoms(mjm, robot)
  reach = robot_reach(mjm, robot) + REACH_MARGIN
  planes = np.asarray([g for g in obstacles if mjm.geom_type[g] == _PLANE], dtype=np.int32)
  solid = np.asarray([g for g in obstacles if mjm.geom_type[g] != _PLANE], dtype=np.int32)
  if boxes is None:
    boxes = [world_boxes(mjm, solid)]
  nearby = max((max_nearby(b, reach) for b in boxes), default=0)
  types = {int(mjm.geom_type[g]) for g in solid}
  per_geom = [max((_pair_max(int(mjm.geom_type[r]), t) for t in types), default=0) for r in robot.collision_geoms]
  per_world = nearby * sum(per_geom)
  per_world += sum(_pair_max(int(mjm.geom_type[r]), _PLANE) for r in robot.collision_geoms) * len(planes)
  return ContactBudget(
    reach=reach,
    nearby=nearby,
    per_world=int(per_world),
    rows_per_contact=_rows_per_contact(mjm, robot, obstacles),
    extra_rows=_extra_rows(mjm),
    obstacles=obstacles,
  )
