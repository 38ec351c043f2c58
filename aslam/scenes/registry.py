"""Scene resolution (a built-in name or an MJCF path) and composition with the robot.

Scene conventions (docs/scenes.md): static obstacles are geoms of the world body (or of
bodies welded to it); geom group 0 is what the lidar sees; contype 1 / conaffinity 2 is
what the robot touches; box sites whose names start with ``spawn`` are spawn regions.

Any MJCF that MuJoCo compiles is accepted when it is static (no joints outside the robot):
the ground (planes facing up, and geoms whose top is at most ``GROUND_TOP`` above z = 0) is
made contact-free when the scene is composed, whatever contype / conaffinity it was written
with, so the robot's wheels resting on a floor never count as touching an obstacle.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

__all__ = ["BUILTIN_SCENES", "SceneError", "SceneLimits", "RobotIndex", "assets_dir", "resolve_scene", "compose_scene"]

BUILTIN_SCENES = ("env1", "env2", "env3", "warehouse")
ROBOT_PREFIX = "robot/"
GROUND_TOP = 0.01
"""Geoms whose top is at most this high (m) are ground: no contacts with the robot (its wheels rest at z = 0)."""
GROUND_DEPTH = 1.0
"""... and at least this deep (m): a geom whose top lies further below is no floor but something
parked out of reach (the per-world layout pool parks unused geoms 100 m down); it keeps its
contacts and, like every geom below the ground, is no obstacle for the spawn region or the limits."""


class SceneError(ValueError):
  """An unknown scene name, a missing file, or a scene that does not compile."""


@dataclass(frozen=True)
class SceneLimits:
  """Size limits of an MJCF scene (a scene is untrusted input: these bound the work of the
  spawn sampler, the lidar's scene mesh and the raster). Options ``--env.sim.limits.*``."""

  max_geoms: int = 100_000
  """Most geoms of the scene."""
  max_mesh_faces: int = 5_000_000
  """Most mesh triangles over the scene."""
  max_extent: float = 1000.0
  """Largest width or depth (m) of the obstacles' bounding box."""


def assets_dir() -> Path:
  """The asset folder: ``assets/`` of a source checkout, else the installed copy."""
  here = Path(__file__).resolve().parent.parent  # .../aslam
  for cand in (here.parent / "assets", here / "_assets"):
    if (cand / "mjcf" / "turtlebot3_burger.xml").exists():
      return cand
  raise SceneError(f"aslam's assets are missing (looked in {here.parent / 'assets'} and {here / '_assets'})")


def resolve_scene(scene: str | Path) -> Path:
  """A built-in scene name (``env1``, ``env2``, ``env3``, ``warehouse``) or a path to MJCF."""
  s = str(scene)
  if s in BUILTIN_SCENES:
    path = assets_dir() / "mjcf" / f"{s}.xml"
    if not path.exists():
      raise SceneError(f"built-in scene '{s}' is not installed (expected {path})")
    return path
  path = Path(s).expanduser()
  if path.suffix.lower() == ".xml" or path.exists():
    if not path.exists():
      raise SceneError(f"scene file not found: {path}")
    if path.is_dir():
      raise SceneError(f"scene path is a folder, not an MJCF file: {path}")
    return path.resolve()
  raise SceneError(f"unknown scene '{s}': use one of {', '.join(BUILTIN_SCENES)} or a path to an MJCF file")


@dataclass(frozen=True)
class RobotIndex:
  """Where the robot lives inside the composed model."""

  qpos_adr: tuple[int, int, int]
  """qpos addresses of the x, y and yaw joints."""
  dof_adr: tuple[int, int, int]
  """qvel addresses of the x, y and yaw joints."""
  act_ids: tuple[int, int, int]
  """actuator ids of the x, y and yaw velocity servos."""
  body_id: int
  collision_geoms: tuple[int, ...]
  """Robot geoms that make contacts."""
  lidar_pos: tuple[float, float, float]
  """Lidar optical centre in the robot frame (m)."""


def robot_path() -> Path:
  return assets_dir() / "mjcf" / "turtlebot3_burger.xml"


def _load_spec(path: Path, what: str) -> mujoco.MjSpec:
  try:
    return mujoco.MjSpec.from_file(str(path))
  except Exception as e:  # mujoco raises ValueError with the parser's message
    raise SceneError(f"{what} {path} does not load: {e}") from None


def compose_scene(
  scene: str | Path,
  timestep: float = 0.02,
  solver_iterations: int = 20,
  ls_iterations: int = 10,
  robot: str | Path | None = None,
  limits: SceneLimits | None = None,
) -> tuple[mujoco.MjModel, RobotIndex]:
  """Loads a scene, attaches the robot at the origin and compiles the model.

  The robot is attached under the prefix ``robot/``. Physics options set here: the
  timestep, the implicitfast integrator (the servos' damping is integrated implicitly),
  solver iteration caps and contacts only between the robot and obstacles. The scene must be
  static and within ``limits`` (default ``SceneLimits()``); its ground is made contact-free.
  """
  path = resolve_scene(scene)
  spec = _load_spec(path, "scene file")
  rspec = _load_spec(Path(robot) if robot else robot_path(), "robot file")
  if any(b.name.startswith(ROBOT_PREFIX) for b in spec.bodies):
    raise SceneError(f"scene {path} already has bodies named '{ROBOT_PREFIX}*'")
  frame = spec.worldbody.add_frame()
  frame.attach_body(rspec.body("base"), ROBOT_PREFIX, "")
  spec.option.timestep = timestep
  spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
  spec.option.iterations = solver_iterations
  spec.option.ls_iterations = ls_iterations
  try:
    model = spec.compile()
  except Exception as e:
    raise SceneError(f"scene {path} does not compile with the robot: {e}") from None
  index = robot_index(model)
  _check_static(model, index.body_id, path)
  ground_geoms(model, index.body_id, neutralize=True)
  _check_size(model, index.body_id, path, limits or SceneLimits())
  return model, index


def _check_size(model: mujoco.MjModel, robot_body: int, path: Path, limits: SceneLimits) -> None:
  """SceneError when the scene exceeds ``limits`` (naming the count and the option)."""
  n_geom = int(sum(model.geom_bodyid != robot_body))
  faces = int(sum(int(model.mesh_facenum[model.geom_dataid[g]]) for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH))
  checks = [("max_geoms", n_geom, "geoms"), ("max_mesh_faces", faces, "mesh triangles")]
  ext = obstacle_extent(model, robot_body)
  if ext is not None:
    checks.append(("max_extent", float(max(ext[2] - ext[0], ext[3] - ext[1])), "m of obstacle extent"))
  for name, count, what in checks:
    limit = getattr(limits, name)
    if count > limit:
      raise SceneError(
        f"scene {path}: {count:,.6g} {what}, more than {name}={limit:,} (a size limit against hostile or runaway scenes; "
        f"raise it with --env.sim.limits.{name.replace('_', '-')})"
      )


def _check_static(model: mujoco.MjModel, robot_body: int, path: Path) -> None:
  """SceneError naming the first scene body that can move (aslam simulates only the robot)."""
  for b in range(1, model.nbody):
    if b == robot_body or model.body_rootid[b] == model.body_rootid[robot_body]:
      continue
    if model.body_weldid[b] != 0 or model.body_mocapid[b] >= 0:
      name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body {b}"
      raise SceneError(
        f"scene {path}: body '{name}' can move (it has a joint or is a mocap body); aslam's scenes are static: "
        "remove its joints (or freejoint) so that it is welded to the world"
      )


def ground_geoms(model: mujoco.MjModel, robot_body: int, neutralize: bool = False) -> list[int]:
  """The scene's ground geoms: planes whose normal points up (within 8 deg) at z <= GROUND_TOP and geoms
  whose world bounding box tops out between -GROUND_DEPTH and GROUND_TOP. With ``neutralize`` their contype and
  conaffinity are set to 0 in ``model`` (a floor written with MuJoCo's defaults would otherwise
  touch the robot's wheels on every step). Returns their ids."""
  data = mujoco.MjData(model)
  mujoco.mj_kinematics(model, data)
  out = []
  for g in range(model.ngeom):
    if model.geom_bodyid[g] == robot_body:
      continue
    xmat = data.geom_xmat[g].reshape(3, 3)
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
      ground = xmat[2, 2] > 0.99 and -GROUND_DEPTH <= data.geom_xpos[g, 2] <= GROUND_TOP
    else:
      ground = -GROUND_DEPTH <= _geom_top(model, data, g) <= GROUND_TOP
    if ground:
      out.append(g)
      if neutralize:
        model.geom_contype[g] = 0
        model.geom_conaffinity[g] = 0
  return out


def robot_index(model: mujoco.MjModel) -> RobotIndex:
  def jid(name: str) -> int:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, ROBOT_PREFIX + name)
    if i < 0:
      raise SceneError(f"robot joint '{ROBOT_PREFIX + name}' missing from the model")
    return i

  joints = [jid(n) for n in ("x", "y", "yaw")]
  acts = []
  for j in joints:
    ids = [a for a in range(model.nu) if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and model.actuator_trnid[a, 0] == j]
    if len(ids) != 1:
      raise SceneError(f"expected one velocity actuator on joint {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)}")
    acts.append(ids[0])
  body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, ROBOT_PREFIX + "base")
  col = tuple(int(g) for g in range(model.ngeom) if model.geom_bodyid[g] == body and (model.geom_contype[g] or model.geom_conaffinity[g]))
  site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, ROBOT_PREFIX + "lidar")
  if site < 0:
    raise SceneError("robot site 'lidar' missing from the robot model")
  return RobotIndex(
    qpos_adr=tuple(int(model.jnt_qposadr[j]) for j in joints),
    dof_adr=tuple(int(model.jnt_dofadr[j]) for j in joints),
    act_ids=tuple(acts),
    body_id=int(body),
    collision_geoms=col,
    lidar_pos=tuple(float(v) for v in model.site_pos[site]),
  )


def _geom_top(model: mujoco.MjModel, data: mujoco.MjData, g: int) -> float:
  """World z of the top of geom ``g``'s bounding box."""
  xmat = data.geom_xmat[g].reshape(3, 3)
  return float(data.geom_xpos[g, 2] + np.abs(xmat[2]) @ model.geom_aabb[g, 3:] + xmat[2] @ model.geom_aabb[g, :3])


def obstacle_extent(model: mujoco.MjModel, robot_body: int = -1) -> np.ndarray | None:
  """[x_min, y_min, x_max, y_max] of the world-axis-aligned bounding box of the scene's static
  geoms that rise above the ground (top > GROUND_TOP), the robot's (``robot_body``) and planes
  left out; None when there is nothing or it has no area."""
  data = mujoco.MjData(model)
  mujoco.mj_kinematics(model, data)
  lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
  for g in range(model.ngeom):
    if model.geom_bodyid[g] == robot_body or model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE or _geom_top(model, data, g) <= GROUND_TOP:
      continue
    rot = data.geom_xmat[g].reshape(3, 3)
    c = data.geom_xpos[g] + rot @ model.geom_aabb[g, :3]
    h = np.abs(rot) @ model.geom_aabb[g, 3:]
    lo, hi = np.minimum(lo, (c - h)[:2]), np.maximum(hi, (c + h)[:2])
  if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi - lo <= 0):
    return None
  return np.array([lo[0], lo[1], hi[0], hi[1]])


def spawn_regions(model: mujoco.MjModel) -> np.ndarray:
  """Spawn boxes as an (n, 4) array of [x_min, y_min, x_max, y_max] in the world frame.

  From box sites named ``spawn*`` (their world-axis-aligned extent); empty when none.
  """
  data = mujoco.MjData(model)
  mujoco.mj_kinematics(model, data)
  out = []
  for s in range(model.nsite):
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, s) or ""
    if not name.startswith("spawn") or model.site_type[s] != mujoco.mjtGeom.mjGEOM_BOX:
      continue
    c = data.site_xpos[s]
    r = data.site_xmat[s].reshape(3, 3)
    half = np.abs(r[:2, :2]) @ model.site_size[s, :2]
    out.append([c[0] - half[0], c[1] - half[1], c[0] + half[0], c[1] + half[1]])
  return np.asarray(out, dtype=np.float64).reshape(-1, 4)
