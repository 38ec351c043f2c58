"""``aslam demo --gif``: an animated GIF of agents mapping a scene side by side, made on the CPU with
matplotlib (Agg, no OpenGL) and Pillow.

``FrameRecorder`` is an ``evaluate_scene`` ``on_step`` hook: every ``every`` steps of the rollout
itself it keeps the SLAM occupancy of the chosen worlds (uint8, 255 = occupied, 128 = unknown).
``write_gif`` then draws one frame per snapshot (each agent's SLAM map with its true and estimated
trajectory so far and the robot, and the explored % of every agent over time) and writes the GIF
through a temporary file renamed into place: an error or Ctrl-C leaves no half-written GIF.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

__all__ = ["FrameRecorder", "write_gif"]


class FrameRecorder:
  """``on_step(t, env, active)`` hook of ``evaluate_scene``: the SLAM occupancy of ``worlds`` every ``every`` steps."""

  def __init__(self, worlds: Sequence[int], every: int):
    if every < 1:
      raise ValueError(f"FrameRecorder: every must be >= 1, got {every}")
    self.worlds, self.every = [int(w) for w in worlds], int(every)
    self.steps: list[int] = []
    """The steps of the snapshots."""
    self.maps: list[np.ndarray] = []
    """One (len(worlds), H, W) uint8 occupancy 255 / (1 + exp(-log-odds)) per snapshot."""

  def __call__(self, t: int, env, active: torch.Tensor) -> None:
    if t % self.every:
      return
    self.maps.append(self._occupancy(env.slam.logodds[self.worlds]))
    self.steps.append(int(t))

  @staticmethod
  def _occupancy(logodds) -> np.ndarray:
    lo = torch.as_tensor(logodds).float().clamp(-50.0, 50.0)
    return torch.round(255.0 * torch.sigmoid(lo)).to(torch.uint8).cpu().numpy()

  def complete(self, steps: int, final_logodds) -> None:
    """Snapshots up to step ``steps``: a rollout that stopped early (every run had ended) holds its
    final maps ``final_logodds`` (len(worlds), H, W) from then on."""
    last = self.steps[-1] if self.steps else 0
    missing = list(range(last + self.every, steps + 1, self.every))  # the steps are multiples of every
    if missing:
      occ = self._occupancy(final_logodds)
      self.maps += [occ] * len(missing)
      self.steps += missing

  def frames(self, k: int) -> np.ndarray:
    """(F, H, W) snapshots of the k-th recorded world."""
    if not self.maps:
      raise ValueError("FrameRecorder: no snapshot was taken (fewer steps than one frame interval)")
    return np.stack([m[k] for m in self.maps])


def _limits(extent, segments) -> tuple[tuple[float, float], tuple[float, float]]:
  if segments is not None and len(segments):
    pts = np.asarray(segments, dtype=np.float64).reshape(-1, 2)
    lo, hi = pts.min(0) - 0.3, pts.max(0) + 0.3
    return (lo[0], hi[0]), (lo[1], hi[1])
  return (extent[0], extent[1]), (extent[2], extent[3])


def write_gif(
  path: str | Path,
  steps: Sequence[int],
  panels: list[dict],
  extent: tuple[float, float, float, float],
  segments=None,
  title: str = "",
  dt: float = 0.1,
  dpi: int = 100,
  frame_ms: int = 100,
  last_ms: int = 2500,
) -> Path:
  """One GIF frame per step of ``steps`` (F,): per panel (agent) its SLAM map at that step and its
  trajectories up to it, beside the explored-% curves of all panels.

  Each panel is a dict: ``name``; ``maps`` (F, H, W) uint8 occupancy over ``extent`` (x0, x1, y0,
  y1); ``gt`` and ``est`` (T + 1, >= 2) true and estimated poses, row t after step t;
  ``curve`` = (steps (K,), explored % (K,)); optional ``end`` (the step its run ended, None: ran to the end)
  and ``collided``. ``segments`` (S, 4): the scene's true walls. Written atomically; returns ``path``.
  """
  import matplotlib

  matplotlib.use("Agg")  # no display, no OpenGL
  import matplotlib.pyplot as plt
  from matplotlib.collections import LineCollection
  from PIL import Image

  from aslam.safety import atomic_path

  steps = [int(t) for t in steps]
  if not steps or not panels:
    raise ValueError("write_gif: no frames or no panels")
  for p in panels:
    if len(p["maps"]) != len(steps):
      raise ValueError(f"write_gif: panel {p['name']!r} has {len(p['maps'])} maps for {len(steps)} frames")
  k = len(panels)
  fig, axes = plt.subplots(1, k + 1, figsize=(4.2 * k + 4.4, 4.4), dpi=dpi, squeeze=False, gridspec_kw={"width_ratios": [1] * k + [1.05]})
  axes = axes[0]
  xlim, ylim = _limits(extent, segments)
  colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
  art = []
  for j, (ax, p) in enumerate(zip(axes, panels)):
    im = ax.imshow(p["maps"][0], origin="lower", extent=extent, cmap="gray_r", vmin=0, vmax=255, interpolation="nearest")
    if segments is not None and len(segments):
      ax.add_collection(LineCollection(np.asarray(segments).reshape(-1, 2, 2), colors="tab:blue", linewidths=0.5, alpha=0.5))
    (est,) = ax.plot([], [], "--", color="tab:red", lw=0.9, label="SLAM estimate")
    (gt,) = ax.plot([], [], "-", color="tab:green", lw=1.2, label="ground truth")
    g0 = np.asarray(p["gt"])
    ax.plot(g0[0, 0], g0[0, 1], "s", color="w", ms=6, mec="k", label="start")
    (robot,) = ax.plot([], [], "o", color=colors[j % len(colors)], ms=8, mec="k", label="robot (its curve's colour)")
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(p["name"], fontsize=8)
    if j == 0:
      ax.legend(loc="lower left", fontsize=6, framealpha=0.8)
    art.append((im, gt, est, robot))
  cax = axes[-1]
  curves = []
  for j, p in enumerate(panels):
    (ln,) = cax.plot([], [], lw=1.6, color=colors[j % len(colors)], label=p["name"])
    curves.append(ln)
  cax.set_xlim(0, steps[-1])
  cax.set_ylim(0, 100)
  cax.set_xlabel("step", fontsize=8)
  cax.set_ylabel("map explored (%)", fontsize=8)
  cax.tick_params(labelsize=7)
  cax.grid(alpha=0.3)
  cax.legend(loc="lower right", fontsize=6)
  now = cax.axvline(0, color="k", lw=0.6, alpha=0.4)
  head = fig.suptitle(title, fontsize=9)
  fig.tight_layout(rect=(0, 0, 1, 0.93))

  def render(f: int) -> Image.Image:
    t = steps[f]
    for p, (im, gt, est, robot), ln in zip(panels, art, curves):
      im.set_data(p["maps"][f])
      g, e = np.asarray(p["gt"]), np.asarray(p["est"])
      n = min(t, len(g) - 1) + 1
      gt.set_data(g[:n, 0], g[:n, 1])
      est.set_data(e[:n, 0], e[:n, 1])
      robot.set_data([g[n - 1, 0]], [g[n - 1, 1]])
      end = p.get("end")
      robot.set_marker("X" if p.get("collided") and end is not None and t >= end else "o")
      cs, cv = (np.asarray(a, dtype=np.float64) for a in p["curve"])
      keep = cs <= t
      ln.set_data(cs[keep], cv[keep])
    now.set_xdata([t, t])
    head.set_text(f"{title}  |  step {t} ({t * dt:.0f} s)" if title else f"step {t} ({t * dt:.0f} s)")
    fig.canvas.draw()
    return Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())

  try:
    # one palette for every frame, from the last (it holds every colour the others use): no flicker
    palette = render(len(steps) - 1).quantize(colors=64, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    frames = [render(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in range(len(steps))]
  finally:
    plt.close(fig)
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  with atomic_path(path) as tmp:
    durations = [frame_ms] * (len(frames) - 1) + [last_ms]
    frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=durations, loop=0)
  return path
