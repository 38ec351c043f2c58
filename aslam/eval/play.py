"""``aslam play``: roll out a trained policy and draw what it did.

Headless by default: one robot (env 0 of ``num_envs``) runs the deterministic policy until its
episode ends (collision) or ``steps`` pass; a PNG shows the SLAM map of that episode (log-odds
as occupancy probability 1 / (1 + exp(-l))) with the ground-truth and estimated trajectories.
A backend without a map (the toy SLAM) gets the scene's obstacle outlines instead.
``--viewer`` mirrors the rollout in MuJoCo's interactive viewer (needs a display); ``--video``
writes an MP4 through ``mujoco.Renderer`` (needs an OpenGL backend, e.g. MUJOCO_GL=egl or
osmesa, and imageio or an ffmpeg binary).
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import subprocess
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from aslam.env import ActiveSlamEnv
from aslam.metrics import rmse
from aslam.rl.export import load_policy
from aslam.rl.runner import find_checkpoint, output_beside
from aslam.sim.clearance import obstacle_segments

__all__ = ["play", "plot_rollout"]


def plot_rollout(
  path: Path,
  gt: np.ndarray,
  est: np.ndarray,
  logodds: np.ndarray | None = None,
  extent: tuple[float, float, float, float] | None = None,
  segments: np.ndarray | None = None,
  title: str = "",
  collided: bool = False,
) -> None:
  """PNG of a map (log-odds grid over ``extent`` = (x0, x1, y0, y1), or obstacle ``segments`` (S, 4))
  with the ground-truth ``gt`` (T, 3) and estimated ``est`` (T, 3) trajectories."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from matplotlib.collections import LineCollection

  fig, ax = plt.subplots(figsize=(8, 8), dpi=120)
  if logodds is not None and extent is not None:
    occ = 1.0 / (1.0 + np.exp(-np.clip(logodds, -50, 50)))
    ax.imshow(occ, origin="lower", extent=extent, cmap="gray_r", vmin=0.0, vmax=1.0, interpolation="nearest")
  if segments is not None and len(segments):
    ax.add_collection(LineCollection(segments.reshape(-1, 2, 2), colors="0.2", linewidths=0.8))
  ax.plot(gt[:, 0], gt[:, 1], "-", color="tab:green", lw=1.5, label="ground truth")
  ax.plot(est[:, 0], est[:, 1], "--", color="tab:red", lw=1.2, label="SLAM estimate")
  ax.plot(gt[0, 0], gt[0, 1], "o", color="tab:green", ms=7, label="start")
  ax.plot(gt[-1, 0], gt[-1, 1], "x" if collided else "s", color="k", ms=8, label="collision" if collided else "end")
  pts = np.concatenate([gt[:, :2], est[:, :2]])
  if segments is not None and len(segments):
    pts = np.concatenate([pts, segments.reshape(-1, 2)])
  if logodds is None or extent is None:
    lo, hi = pts.min(0) - 0.5, pts.max(0) + 0.5
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
  else:
    # zoom on what was mapped or travelled
    known = np.abs(logodds) > 1e-3
    if known.any():
      h, w = logodds.shape
      rows, cols = np.nonzero(known)
      x0, x1, y0, y1 = extent
      xs = x0 + (np.array([cols.min(), cols.max() + 1]) / w) * (x1 - x0)
      ys = y0 + (np.array([rows.min(), rows.max() + 1]) / h) * (y1 - y0)
      lo = np.minimum([xs[0], ys[0]], pts.min(0)) - 0.3
      hi = np.maximum([xs[1], ys[1]], pts.max(0)) + 0.3
      ax.set_xlim(lo[0], hi[0])
      ax.set_ylim(lo[1], hi[1])
  ax.set_aspect("equal")
  ax.set_xlabel("x (m)")
  ax.set_ylabel("y (m)")
  ax.set_title(title, fontsize=9)
  ax.legend(loc="upper right", fontsize=8)
  fig.tight_layout()
  from aslam.safety import atomic_savefig

  path.parent.mkdir(parents=True, exist_ok=True)
  atomic_savefig(fig, path)
  plt.close(fig)


class _Mp4Writer:
  """Frames (H, W, 3) uint8 to an MP4 through imageio, else an ffmpeg binary."""

  def __init__(self, path: Path, fps: int):
    self.path, self.fps = path, fps
    self._imageio = self._proc = None
    try:
      import imageio.v2 as imageio  # type: ignore[import-not-found]

      self._imageio = imageio.get_writer(str(path), fps=fps)
    except Exception:
      ffmpeg = shutil.which("ffmpeg")
      if ffmpeg is None:
        raise RuntimeError("no MP4 encoder: install imageio with its ffmpeg plugin (pip install imageio[ffmpeg]) or an ffmpeg binary") from None
      self._ffmpeg = ffmpeg

  def add(self, frame: np.ndarray) -> None:
    if self._imageio is not None:
      self._imageio.append_data(frame)
      return
    if self._proc is None:
      h, w = frame.shape[:2]
      cmd = [self._ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", str(self.fps), "-i", "-"]
      cmd += ["-pix_fmt", "yuv420p", "-vcodec", "libx264", str(self.path)]
      self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
    self._proc.stdin.write(np.ascontiguousarray(frame).tobytes())  # type: ignore[union-attr]

  def close(self) -> None:
    if self._imageio is not None:
      self._imageio.close()
    elif self._proc is not None:
      self._proc.stdin.close()  # type: ignore[union-attr]
      self._proc.wait()


class _Mirror:
  """A CPU MjData that mirrors world 0 of the sim, for the viewer and the renderer."""

  def __init__(self, env: ActiveSlamEnv):
    import mujoco

    self.mujoco = mujoco
    self.sim = env.sim
    self.model = env.sim.mjm
    self.data = mujoco.MjData(self.model)

  def update(self) -> None:
    self.data.qpos[:] = self.sim.d.qpos.numpy()[0]
    self.mujoco.mj_forward(self.model, self.data)


@contextlib.contextmanager
def _aborting(rec):
  """Within the block an error, Ctrl-C or SIGTERM removes the recorder's bags (none is left half-written)."""
  try:
    yield
  except BaseException:
    rec.abort()
    raise


def play(
  checkpoint: Path,
  steps: int = 3000,
  scene: str | None = None,
  slam: Literal["warp", "toy"] | None = None,
  num_envs: int = 1,
  seed: int = 0,
  device: str | None = None,
  out: Path | None = None,
  viewer: bool = False,
  video: Path | None = None,
  video_size: tuple[int, int] = (640, 640),
  stochastic: bool = False,
  record: Path | None = None,
  live: bool = False,
  live_port: int = 8765,
) -> dict[str, Any]:
  """Roll out a trained policy headless and write a PNG of the SLAM map with the trajectories.

  Args:
    checkpoint: a model_<it>.pt, a run folder (its newest checkpoint) or 'latest'.
    steps: most steps of the rollout (the paper evaluates 3000).
    scene: scene to play in; default: the training scene.
    slam: SLAM backend; default: the training one.
    num_envs: robots simulated (env 0 is drawn).
    seed: spawn and noise seed.
    device: torch/Warp device; default: CUDA when present.
    out: PNG path; default: <checkpoint folder>/play_<checkpoint name>_<scene>.png, or
      results/play/... for a shipped policy (never inside the installed package) or a read-only folder.
    viewer: mirror the rollout in the interactive MuJoCo viewer.
    video: also write an MP4 of the rollout here.
    video_size: (width, height) of the video.
    stochastic: sample actions instead of taking the mean.
    record: write the rollout of env 0 as a rosbag2 (MCAP) under this folder (scan, odom, tf, ground
      truth, SLAM pose with covariance, map; docs/ros2.md).
    live: serve the rollout live to Foxglove on ws://127.0.0.1:<live_port> (needs foxglove-sdk).
    live_port: the live view's TCP port on 127.0.0.1 (0: any free one).
  """
  from aslam.safety import check_writable, require, require_int
  from aslam.warp_util import default_device

  require_int("--steps", steps)
  require_int("--num-envs", num_envs)
  require_int("--live-port", live_port, minimum=0)
  require(live_port <= 65535, f"--live-port must be a TCP port 0..65535, got {live_port}")
  path = find_checkpoint(str(checkpoint))
  dev = device or default_device()
  actor, cfg, _ = load_policy(path, device=dev)
  env_cfg = cfg.env
  sim_cfg = dataclasses.replace(env_cfg.sim, scene=scene or env_cfg.sim.scene, num_envs=num_envs, seed=seed, device=dev)
  env_cfg = dataclasses.replace(env_cfg, sim=sim_cfg, slam=slam or env_cfg.slam, episode_length=steps, auto_reset=False)
  scene_name = Path(sim_cfg.scene).stem
  png = f"play_{path.stem}_{scene_name}.png"
  out = Path(out) if out is not None else output_beside(path, png, Path("results") / "play" / png)
  check_writable(out, "--out", is_file=True)
  if video is not None:
    check_writable(video, "--video", is_file=True)
  env = ActiveSlamEnv(env_cfg)

  mirror = _Mirror(env) if (viewer or video is not None) else None
  view = renderer = writer = camera = None
  if viewer:
    try:
      import mujoco.viewer

      view = mujoco.viewer.launch_passive(mirror.model, mirror.data)  # type: ignore[union-attr]
    except Exception as e:
      print(f"viewer unavailable ({type(e).__name__}: {e}); is a display attached (DISPLAY / a desktop session)? continuing headless")
  if video is not None:
    import mujoco

    try:
      renderer = mujoco.Renderer(mirror.model, height=video_size[1], width=video_size[0])  # type: ignore[union-attr]
      writer = _Mp4Writer(Path(video), fps=max(1, round(1.0 / env_cfg.sim.control_dt)))
      camera = mujoco.MjvCamera()
      camera.lookat[:] = (0.0, 0.0, 0.0)
      camera.distance, camera.elevation, camera.azimuth = 14.0, -90.0, 90.0
    except Exception as e:
      renderer = writer = None
      print(
        f"no video ({type(e).__name__}: {e}). mujoco.Renderer needs an OpenGL backend: set MUJOCO_GL=egl (NVIDIA GPU) or "
        "MUJOCO_GL=osmesa (CPU, needs libosmesa) before starting; MP4 encoding needs imageio[ffmpeg] or ffmpeg"
      )

  obs = env.get_observations()
  actor.reset()
  from aslam.ros2.record import open_recorder

  rec = open_recorder(record, env, f"play_{path.stem}_{scene_name}", envs=[0], live=live, live_port=live_port)
  gt, est, us = [env.sim.pose[0].cpu().numpy().copy()], [env.est_pose[0].cpu().numpy().copy()], []
  ret, collided, taken = 0.0, False, 0
  with torch.inference_mode(), _aborting(rec):
    for _ in range(steps):
      taken += 1
      actions = actor(obs, stochastic_output=stochastic)
      obs, reward, done, _ = env.step(actions)
      rec.step()
      gt.append(env.true_pose[0].cpu().numpy().copy())
      est.append(env.est_pose[0].cpu().numpy().copy())
      us.append(float(env.u[0]))
      ret += float(reward[0])
      if mirror is not None:
        mirror.update()
        if view is not None and view.is_running():
          view.sync()
        if renderer is not None:
          renderer.update_scene(mirror.data, camera=camera)
          writer.add(renderer.render())  # type: ignore[union-attr]
      if bool(done[0]):
        collided = bool(env.terminated[0])
        break
  bags = rec.close()
  if writer is not None:
    writer.close()
  if view is not None:
    view.close()

  gt_a, est_a = np.array(gt), np.array(est)
  err = np.hypot(*(gt_a[:, :2] - est_a[:, :2]).T)
  cells = int(env.visited.count[0]) - 1
  summary = {
    "checkpoint": str(path),
    "scene": scene_name,
    "slam": env_cfg.slam,
    "steps": taken,
    "collided": collided,
    "new_cells": cells,
    "return": ret,
    "ate_rmse": rmse(err),
    "u_mean": float(np.mean(us)) if us else 0.0,
    "png": str(out),
  }
  title = (
    f"{scene_name} | {path.parent.name}/{path.name} | slam {env_cfg.slam} | {taken} steps{' (collision)' if collided else ''} | "
    f"{cells} new cells | ATE {summary['ate_rmse']:.3f} m | mean U {summary['u_mean']:.2f}"
  )
  logodds = getattr(env.slam, "logodds", None)
  if logodds is not None:
    grid = logodds[0].cpu().numpy()
    res = env.slam.cfg.resolution  # type: ignore[attr-defined]
    x0, y0 = env.slam.grid_origin  # type: ignore[attr-defined]
    extent = (x0, x0 + grid.shape[1] * res, y0, y0 + grid.shape[0] * res)
    plot_rollout(out, gt_a, est_a, logodds=grid, extent=extent, title=title, collided=collided)
  else:
    lay = env.sim.layouts  # per-world layouts: the walls of world 0's layout
    segs = lay.world_segments(0) if lay is not None else obstacle_segments(env.sim.mjm, env.sim.robot.body_id)
    plot_rollout(out, gt_a, est_a, segments=segs, title=title + "\n(no SLAM map from this backend: scene obstacles drawn)", collided=collided)
  if video is not None and writer is not None:
    summary["video"] = str(video)
  if bags:
    summary["bag"] = str(bags[0])
  print(" | ".join(f"{k} {v}" for k, v in summary.items()))
  return summary
