"""``aslam demo``: robots wander in a scene; one PNG of the walls, their trajectories and last scans.

At this stage the robots follow a scripted reactive policy (``wander``): drive forward, slow
down and turn toward the more open side when the front of the scan closes in. Later issues
run the trained policy with the SLAM estimate through the same ``rollout`` / ``plot_demo``.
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


def rollout(sim: BatchSim, steps: int, cfg: WanderConfig, seed: int = 0) -> Rollout:
  """Runs ``steps`` control steps of the wander policy from the current state of ``sim``."""
  dev = sim.torch_device
  gen = torch.Generator(device=dev)
  gen.manual_seed(seed)
  angles = torch.as_tensor(sim.lidar.angles_np, device=dev)
  poses = torch.empty(steps + 1, sim.nworld, 3, device=dev)
  collisions = torch.zeros(sim.nworld, dtype=torch.int64, device=dev)
  poses[0].copy_(sim.pose)
  t0 = time.perf_counter()
  for k in range(steps):
    if k == 1:
      if dev.type == "cuda":
        torch.cuda.synchronize(dev)
      t0 = time.perf_counter()
    v, w = wander(sim.ranges, angles, cfg, gen)
    sim.step(v, w)
    poses[k + 1].copy_(sim.pose)
    collisions += sim.collided
  if dev.type == "cuda":
    torch.cuda.synchronize(dev)
  seconds = time.perf_counter() - t0
  sim.check()
  return Rollout(poses.cpu().numpy(), sim.ranges.cpu().numpy(), collisions.cpu().numpy(), seconds)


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
  fig, ax = plt.subplots(figsize=(8, 8), dpi=120)
  ax.add_collection(PolyCollection(tris, facecolors="0.45", edgecolors="0.45", linewidths=0.2))
  colours = plt.get_cmap("tab10")
  pts = lidar_points(run.poses[-1], run.ranges, sim.lidar.angles_np, sim.robot.lidar_pos, sim.cfg.lidar.max_range)
  for i in range(sim.nworld):
    col = colours(i % 10)
    xy = run.poses[:, i, :2]
    ax.plot(xy[:, 0], xy[:, 1], "-", color=col, lw=1.6, label=f"robot {i}" + (f" ({run.collisions[i]} contact steps)" if run.collisions[i] else ""))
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
  ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, framealpha=0.9)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, bbox_inches="tight")
  plt.close(fig)
  return path


def demo(
  out: Path = Path("results/demo"), scene: str = "env1", num_worlds: int = 4, steps: int = 300, seed: int = 0, device: str | None = None
) -> Path:
  """Runs robots with the scripted wander policy and writes ``<out>/demo.png``.

  Args:
    out: output folder.
    scene: built-in scene name or a path to an MJCF scene.
    num_worlds: number of robots (one per parallel world).
    steps: control steps of 0.1 s.
    seed: seeds the spawn poses, the sensor noise and the policy's jitter.
    device: 'cpu' or 'cuda:0'; default: CUDA when present.

  Returns:
    The path of the PNG.
  """
  if steps < 1:
    raise ValueError(f"steps must be >= 1, got {steps}")
  import warp as wp

  wp.config.log_level = wp.LOG_WARNING  # no line per kernel module load
  sim = BatchSim(SimConfig(scene=scene, num_worlds=num_worlds, device=device, seed=seed))
  open_start(sim)
  run = rollout(sim, steps, WanderConfig(), seed=seed)
  rate = (steps - 1) / run.seconds if steps > 1 and run.seconds > 0 else float("nan")
  touching = int((run.collisions > 0).sum())
  title = f"{Path(scene).stem}: {num_worlds} robots, {steps} steps ({steps * sim.cfg.control_dt:.0f} s), scripted wander"
  png = plot_demo(Path(out) / "demo.png", sim, run, title)
  print(f"wrote {png}")
  print(
    f"demo: {num_worlds} robots x {steps} steps in {scene} on {sim.device}: {rate:.1f} steps/s ({rate * num_worlds:.0f} robot-steps/s), "
    f"collisions: {touching} of {num_worlds} robots touched an obstacle ({int(run.collisions.sum())} contact steps)"
  )
  return png
