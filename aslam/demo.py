"""``aslam demo``: robots explore a scene while the Warp SLAM maps it; one PNG of the walls,
the true and estimated trajectories, the last scans, and one robot's SLAM map.

The robots follow a scripted reactive policy (``wander``: drive forward, slow down and turn
toward the more open side when the front of the scan closes in), or a trained policy
(``--checkpoint``, an ``aslam train`` checkpoint), through the same ``rollout`` / ``plot_demo``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from aslam.sim import BatchSim, SimConfig

__all__ = ["WanderConfig", "Rollout", "wander", "open_start", "rollout", "lidar_points", "plot_demo", "demo"]


@dataclass(frozen=True)
class WanderConfig:
  cruise: float = 0.3
  """Forward speed with a clear front (m/s); the paper's action box is v in (0, 0.4)."""
  slow_range: float = 1.0
  """Front reading below which the robot slows down and turns (m)."""
  stop_range: float = 0.45
  """Front reading at which forward speed reaches zero: turn in place (m). The lidar sits
  0.07 m behind the robot's front face, so this keeps about 0.38 m of room."""
  front_half_angle: float = math.radians(35.0)
  """Beams within this angle of the heading form the front sector (rad)."""
  turn_rate: float = 1.0
  """Turn rate when blocked (rad/s); the paper's box is w in (-1, 1)."""
  steer_gain: float = 0.5
  """Steering toward the more open side while cruising (rad/s per m of clearance difference)."""
  jitter: float = 0.3
  """sd of a random turn rate added while cruising, so the robots wander (rad/s)."""


def wander(ranges: torch.Tensor, angles: torch.Tensor, cfg: WanderConfig, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
  """Reactive wander command (v, w) from a scan, for all worlds at once.

  Args:
    ranges: (N, n_beams) lidar readings (m).
    angles: (n_beams,) beam angles from the heading (rad), negative to the right.
    cfg: policy constants.
    gen: random generator for the wander jitter.

  Returns:
    v (N,) and w (N,): v = cruise * clip((front - stop) / (slow - stop), 0, 1); while the front
    is closer than slow_range, w = +-turn_rate toward the more open side, otherwise
    w = steer_gain * (left - right) + jitter, clipped to +-turn_rate.
  """
  front_mask = angles.abs() <= cfg.front_half_angle
  front = ranges[:, front_mask].min(dim=1).values
  # side clearance: the nearest reading of each half, capped so open space does not dominate
  left = ranges[:, angles > 0].min(dim=1).values.clamp(max=2.0)
  right = ranges[:, angles < 0].min(dim=1).values.clamp(max=2.0)
  v = cfg.cruise * ((front - cfg.stop_range) / (cfg.slow_range - cfg.stop_range)).clamp(0.0, 1.0)
  toward_open = torch.where(left >= right, 1.0, -1.0)
  noise = cfg.jitter * torch.randn(ranges.shape[0], generator=gen, device=gen.device).to(ranges.device)
  cruise_w = (cfg.steer_gain * (left - right) + noise).clamp(-cfg.turn_rate, cfg.turn_rate)
  w = torch.where(front < cfg.slow_range, cfg.turn_rate * toward_open, cruise_w)
  return v, w


@dataclass
class Rollout:
  """What a demo run records (host arrays)."""

  poses: np.ndarray
  """(steps + 1, N, 3) ground-truth poses, the start pose first."""
  ranges: np.ndarray
  """(N, n_beams) the last scan."""
  collisions: np.ndarray
  """(N,) number of control steps each robot spent touching an obstacle."""
  seconds: float
  """Wall time of the steps after the first (the first may compile kernels)."""
  estimates: np.ndarray | None = None
  """(steps + 1, N, 3) SLAM estimates (None without SLAM)."""
  u: np.ndarray | None = None
  """(steps + 1, N) uncertainty U_t of the SLAM estimate."""
  occupancy: np.ndarray | None = None
  """(H, W) occupancy probability of robot 0's SLAM map at the end."""
  map_extent: tuple[float, float, float, float] | None = None


def rollout(sim: BatchSim, steps: int, cfg: WanderConfig, seed: int = 0, slam=None, policy=None) -> Rollout:
  """Runs ``steps`` control steps from the current state of ``sim``.

  Args:
    sim: the simulator.
    steps: control steps.
    cfg: the wander policy's constants (used when ``policy`` is None).
    seed: seeds the wander jitter.
    slam: an optional ``WarpSlam`` for the same worlds, reset here to the start poses.
    policy: optional ``policy(sim, slam) -> (v, w)`` (e.g. a trained policy; ``slam`` may be None).
  """
  from aslam.uncertainty import u_fixed

  dev = sim.torch_device
  gen = torch.Generator(device=dev)
  gen.manual_seed(seed)
  angles = torch.as_tensor(sim.lidar.angles_np, device=dev)
  poses = torch.empty(steps + 1, sim.num_envs, 3, device=dev)
  est = torch.empty_like(poses) if slam is not None else None
  us = torch.zeros(steps + 1, sim.num_envs, device=dev)
  collisions = torch.zeros(sim.num_envs, dtype=torch.int64, device=dev)
  poses[0].copy_(sim.pose)
  if slam is not None:
    slam.reset(torch.arange(sim.num_envs, device=dev), sim.pose.clone())
    est[0].copy_(slam.pose)
    us[0] = u_fixed(slam.cov)
  t0 = time.perf_counter()
  for k in range(steps):
    if k == 1:
      if dev.type == "cuda":
        torch.cuda.synchronize(dev)
      t0 = time.perf_counter()
    v, w = wander(sim.ranges, angles, cfg, gen) if policy is None else policy(sim, slam)
    sim.step(v, w)
    poses[k + 1].copy_(sim.pose)
    collisions += sim.collided
    if slam is not None:
      p, cov = slam.step(sim.ranges, sim.odom)
      est[k + 1].copy_(p)
      us[k + 1] = u_fixed(cov)
  if dev.type == "cuda":
    torch.cuda.synchronize(dev)
  seconds = time.perf_counter() - t0
  sim.check()
  run = Rollout(poses.cpu().numpy(), sim.ranges.cpu().numpy(), collisions.cpu().numpy(), seconds)
  if slam is not None:
    run.estimates = est.cpu().numpy()
    run.u = us.cpu().numpy()
    run.occupancy = torch.sigmoid(slam.logodds[0]).cpu().numpy()
    run.map_extent = slam.grid_extent
  return run


def ate(run: Rollout) -> np.ndarray:
  """(N,) RMSE of the SLAM position error over the rollout."""
  if run.estimates is None:
    return np.full(run.poses.shape[1], np.nan)
  return np.sqrt(np.mean(np.sum((run.estimates[:, :, :2] - run.poses[:, :, :2]) ** 2, axis=-1), axis=0))


def open_start(sim: BatchSim, clearance: float = 0.6, tries: int = 50) -> None:
  """Resets every world to a spawn pose whose scan reads at least ``clearance`` on every beam.

  Spawn poses only keep the footprint clear of obstacles; a robot spawned facing a wall
  would have to turn in place first, and the lidar does not see the rear that swings.
  Worlds without such a pose after ``tries`` draws keep their last draw.
  """
  sim.reset()
  for _ in range(tries):
    bad = torch.nonzero(sim.min_range < clearance).flatten()
    if len(bad) == 0:
      return
    sim.reset(bad)


def _wall_triangles(sim: BatchSim) -> np.ndarray:
  """(F, 3, 2) x-y projections of the triangles of the static geoms in the lidar's groups (the walls)."""
  from aslam.lidar import static_scene_triangles

  verts, faces, _ = static_scene_triangles(sim.mjm, groups=sim.cfg.lidar.groups, exclude_body=sim.robot.body_id)
  return verts[faces][:, :, :2]


def lidar_points(pose: np.ndarray, ranges: np.ndarray, angles: np.ndarray, mount: tuple[float, float, float], max_range: float) -> list[np.ndarray]:
  """World-frame end points of each robot's returns (readings below max_range), one (k, 2) array per robot.

  The lidar sits at p + R(theta) (mount_x, mount_y); beam i points at theta + angles[i].
  """
  out = []
  for (x, y, th), r in zip(pose.astype(np.float64), ranges.astype(np.float64)):
    c, s = math.cos(th), math.sin(th)
    ox, oy = x + c * mount[0] - s * mount[1], y + s * mount[0] + c * mount[1]
    hit = r < max_range
    a = th + angles[hit]
    out.append(np.stack([ox + r[hit] * np.cos(a), oy + r[hit] * np.sin(a)], axis=1))
  return out


def plot_demo(path: Path, sim: BatchSim, run: Rollout, title: str) -> Path:
  """Writes the PNG: walls (filled footprints), each robot's trajectory and its last scan."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from matplotlib.collections import PolyCollection

  tris = _wall_triangles(sim)
  with_map = run.occupancy is not None
  fig, axes = plt.subplots(1, 2 if with_map else 1, figsize=(16 if with_map else 8, 8), dpi=110, squeeze=False)
  ax = axes[0, 0]
  ax.add_collection(PolyCollection(tris, facecolors="0.45", edgecolors="0.45", linewidths=0.2))
  colours = plt.get_cmap("tab10")
  pts = lidar_points(run.poses[-1], run.ranges, sim.lidar.angles_np, sim.robot.lidar_pos, sim.cfg.lidar.max_range)
  for i in range(sim.num_envs):
    col = colours(i % 10)
    xy = run.poses[:, i, :2]
    ax.plot(xy[:, 0], xy[:, 1], "-", color=col, lw=1.6, label=f"robot {i}" + (f" ({run.collisions[i]} contact steps)" if run.collisions[i] else ""))
    if run.estimates is not None:
      ax.plot(run.estimates[:, i, 0], run.estimates[:, i, 1], "--", color=col, lw=1.0, alpha=0.9)
    ax.scatter(pts[i][:, 0], pts[i][:, 1], s=4, color=col, alpha=0.8, zorder=3)
    ax.plot(*xy[0], "o", color=col, ms=8, mec="k", zorder=4)
    x, y, th = run.poses[-1, i]
    ax.annotate(
      "", xy=(x + 0.3 * math.cos(th), y + 0.3 * math.sin(th)), xytext=(x, y), arrowprops={"arrowstyle": "-|>", "color": col, "lw": 2}, zorder=5
    )
  lo, hi = tris.reshape(-1, 2).min(0), tris.reshape(-1, 2).max(0)
  pad = 0.2
  ax.set_xlim(lo[0] - pad, hi[0] + pad)
  ax.set_ylim(lo[1] - pad, hi[1] + pad)
  ax.set_aspect("equal")
  ax.set_xlabel("x (m)")
  ax.set_ylabel("y (m)")
  ax.set_title(title)
  ax.plot([], [], "ko", ms=6, label="start")
  ax.plot([], [], "k.", ms=4, label="last scan")
  if run.estimates is not None:
    ax.plot([], [], "k--", lw=1.0, label="SLAM estimate")
  ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
  if with_map:
    mx = axes[0, 1]
    mx.imshow(run.occupancy, origin="lower", extent=run.map_extent, cmap="Greys", vmin=0.0, vmax=1.0, interpolation="nearest")
    mx.plot(run.poses[:, 0, 0], run.poses[:, 0, 1], "-", color=colours(0), lw=1.6, label="ground truth")
    mx.plot(run.estimates[:, 0, 0], run.estimates[:, 0, 1], "--", color="tab:red", lw=1.2, label="SLAM estimate")
    mx.plot(*run.poses[0, 0, :2], "o", color=colours(0), ms=8, mec="k")
    mx.set_xlim(lo[0] - pad, hi[0] + pad)
    mx.set_ylim(lo[1] - pad, hi[1] + pad)
    mx.set_aspect("equal")
    mx.set_xlabel("x (m)")
    mx.set_title(f"robot 0: Warp SLAM occupancy map (ATE {ate(run)[0]:.3f} m, final U {run.u[-1, 0]:.2f})")
    mx.legend(loc="upper left", fontsize=8, framealpha=0.9)
  from aslam.safety import atomic_savefig

  path.parent.mkdir(parents=True, exist_ok=True)
  atomic_savefig(fig, path, bbox_inches="tight")
  plt.close(fig)
  return path


def demo(
  out: Path = Path("results/demo"),
  scene: str = "env1",
  num_envs: int = 4,
  steps: int = 300,
  seed: int = 0,
  device: str | None = None,
  slam: bool = True,
  checkpoint: Path | None = None,
) -> Path:
  """Runs robots (scripted wander, or a trained policy) with the Warp SLAM; writes ``<out>/demo.png``.

  Args:
    out: output folder.
    scene: built-in scene name or a path to an MJCF scene.
    num_envs: number of robots (one per parallel world).
    steps: control steps of 0.1 s.
    seed: seeds the spawn poses, the sensor noise and the policy's jitter.
    device: 'cpu' or 'cuda:0'; default: CUDA when present.
    slam: run the Warp SLAM and draw its estimates and robot 0's map.
    checkpoint: an ``aslam train`` checkpoint to drive the robots instead of the scripted policy.

  Returns:
    The path of the PNG.
  """
  from aslam.safety import check_writable, require_int

  require_int("--steps", steps)
  require_int("--num-envs", num_envs)
  check_writable(out, "--out")
  import warp as wp

  wp.config.log_level = wp.LOG_WARNING  # no line per kernel module load
  policy, who = None, "scripted wander"
  if checkpoint is not None:
    policy = _checkpoint_policy(Path(checkpoint))
    who = f"policy {Path(checkpoint).parent.name}/{Path(checkpoint).name}"
  sim = BatchSim(SimConfig(scene=scene, num_envs=num_envs, device=device, seed=seed))
  open_start(sim)
  mapper = None
  if slam:
    from aslam.slam import SlamConfig, WarpSlam

    mapper = WarpSlam.from_sim(SlamConfig(), sim)
  run = rollout(sim, steps, WanderConfig(), seed=seed, slam=mapper, policy=policy)
  rate = (steps - 1) / run.seconds if steps > 1 and run.seconds > 0 else float("nan")
  touching = int((run.collisions > 0).sum())
  title = f"{Path(scene).stem}: {num_envs} robots, {steps} steps ({steps * sim.cfg.control_dt:.0f} s), {who}"
  png = plot_demo(Path(out) / "demo.png", sim, run, title)
  print(f"wrote {png}")
  slam_txt = f", SLAM ATE RMSE {np.mean(ate(run)):.3f} m (mean over robots)" if mapper is not None else ""
  print(
    f"demo: {num_envs} robots x {steps} steps in {scene} on {sim.device}: {rate:.1f} steps/s ({rate * num_envs:.0f} robot-steps/s), "
    f"collisions: {touching} of {num_envs} robots touched an obstacle ({int(run.collisions.sum())} contact steps){slam_txt}"
  )
  return png


def _checkpoint_policy(path: Path):
  """``policy(sim, slam) -> (v, w)`` from an ``aslam train`` checkpoint: the exported actor
  (normalizer, GRU, MLP, action mapping) on [ranges, yaw, U] with the run's U normalization."""
  from aslam.rl.export import ExportedActor, load_policy
  from aslam.uncertainty import UncertaintySignal

  actor, cfg, _ = load_policy(path)
  model = ExportedActor(actor, cfg.env.action).eval()
  use_u = cfg.env.variant == "uncertainty"
  state: dict = {}

  def policy(sim: BatchSim, slam) -> tuple[torch.Tensor, torch.Tensor]:
    parts = [sim.ranges, sim.imu[:, :1]]
    if use_u:
      if slam is None:
        raise ValueError(f"{path} was trained with U in the observation: run the demo with the SLAM (--slam)")
      if "u" not in state:
        state["u"] = UncertaintySignal(cfg.env.uncertainty, sim.num_envs, sim.torch_device)
      parts.append(state["u"](slam.cov)[:, None])
    obs = torch.cat(parts, dim=-1).cpu()
    h = state.get("h", model.initial_state(obs.shape[0]))
    with torch.no_grad():
      cmd, _, h = model(obs, h)
    state["h"] = h
    cmd = cmd.to(sim.torch_device)
    return cmd[:, 0], cmd[:, 1]

  return policy
