"""Figures of ``aslam eval`` (PNG) and ``aslam plot-training``.

- ``plot_maps``: per scene, the SLAM occupancy grid of each agent's best run with its start and
  its ground-truth and estimated trajectories, the scene's true outlines on top (the paper's
  occupancy-grid figure);
- ``plot_error_u``: SLAM position error and U_t over an episode, U also drawn shifted by the lag
  that maximizes the Pearson correlation, with that lag and r (the paper's correlation figure);
- ``plot_coverage``: explored % against steps (mean and sd band per agent);
- ``plot_training``: training curves from tensorboard event files of one or more run folders.

Every function raises ValueError on empty data, so a figure that is written has something in it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

__all__ = [
  "draw_map",
  "draw_coverage",
  "best_run_panel",
  "plot_maps",
  "plot_side_by_side",
  "plot_error_u",
  "plot_coverage",
  "write_figures",
  "training_scalars",
  "plot_training",
  "DEFAULT_TAGS",
]

DEFAULT_TAGS = (
  "Episode/return",
  "Episode/new_cells",
  "Episode/length",
  "Episode/collision",
  "Episode/ate",
  "Episode/u_mean",
  "U/mean",
  "SLAM/pos_err",
  "Loss/value",
  "Loss/surrogate",
  "Policy/mean_std",
  "Perf/env_steps_per_s",
)
"""Tags plotted by default when present (else every scalar tag, up to 16)."""


def _plt():
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  return plt


def _save(fig, path: Path) -> Path:
  path = Path(path)
  from aslam.safety import atomic_savefig

  path.parent.mkdir(parents=True, exist_ok=True)
  atomic_savefig(fig, path)
  _plt().close(fig)
  return path


def draw_map(ax, p: dict) -> None:
  """One map panel on ``ax``: ``logodds`` (H, W) over ``extent`` (x0, x1, y0, y1), trajectories ``gt`` and
  optional ``est`` (T, >=2), optional ``segments`` (S, 4) of the true scene, ``title``, ``collided``."""
  from matplotlib.collections import LineCollection

  lo, gt = np.asarray(p["logodds"]), np.asarray(p["gt"])
  if lo.size == 0 or len(gt) == 0:
    raise ValueError("plot_maps: a panel has an empty map or trajectory")
  occ = 1.0 / (1.0 + np.exp(-np.clip(lo, -50, 50)))
  ax.imshow(occ, origin="lower", extent=p["extent"], cmap="gray_r", vmin=0.0, vmax=1.0, interpolation="nearest")
  seg = p.get("segments")
  if seg is not None and len(seg):
    ax.add_collection(LineCollection(np.asarray(seg).reshape(-1, 2, 2), colors="tab:blue", linewidths=0.5, alpha=0.6, label="true walls"))
  if p.get("est") is not None:
    est = np.asarray(p["est"])
    ax.plot(est[:, 0], est[:, 1], "--", color="tab:red", lw=0.9, label="SLAM estimate")
  ax.plot(gt[:, 0], gt[:, 1], "-", color="tab:green", lw=1.2, label="ground truth")
  ax.plot(gt[0, 0], gt[0, 1], "o", color="tab:orange", ms=9, mec="k", label="start")
  ax.plot(gt[-1, 0], gt[-1, 1], "X" if p.get("collided") else "s", color="k", ms=8, label="collision" if p.get("collided") else "end")
  if seg is not None and len(seg):
    pts = np.asarray(seg).reshape(-1, 2)
    lo_xy, hi_xy = pts.min(0) - 0.3, pts.max(0) + 0.3
    ax.set_xlim(lo_xy[0], hi_xy[0])
    ax.set_ylim(lo_xy[1], hi_xy[1])
  ax.set_aspect("equal")
  ax.set_xlabel("x (m)")
  ax.set_ylabel("y (m)")
  ax.set_title(p.get("title", ""), fontsize=9)
  ax.legend(loc="upper right", fontsize=7)


def plot_maps(path: Path, panels: list[dict], title: str = "") -> Path:
  """One ``draw_map`` panel per dict, side by side."""
  if not panels:
    raise ValueError("plot_maps: no panels")
  plt = _plt()
  k = len(panels)
  fig, axes = plt.subplots(1, k, figsize=(6 * k, 6.2), dpi=110, squeeze=False)
  for ax, p in zip(axes[0], panels):
    draw_map(ax, p)
  if title:
    fig.suptitle(title, fontsize=11)
  fig.tight_layout(rect=(0, 0, 1, 0.95) if title else None)
  return _save(fig, path)


def best_run_panel(r, segments=None) -> dict | None:
  """The ``draw_map`` panel of a SceneResult's best run (None without a map)."""
  b = r.best_run
  n = int(r.length[b])
  if r.best_map.size == 0:
    return None
  return {
    "logodds": r.best_map,
    "extent": r.map_extent,
    "gt": r.gt[: n + 1, b],
    "est": r.est[: n + 1, b],
    "segments": segments,
    "collided": bool(r.collided[b]),
    "title": f"{r.agent}: best of {r.runs} runs (run {b}), {n} steps\nexplored {r.explored_pct[b]:.1f}%, {r.cells[b]} cells, ATE {r.ate_rmse[b]:.3f} m",
  }


def plot_error_u(path: Path, err: np.ndarray, u: np.ndarray, lag: int, r: float, dt: float = 0.1, title: str = "") -> Path:
  """SLAM position error err (T,) and U (T,) against time, U also shifted back by ``lag`` steps."""
  err, u = np.asarray(err, dtype=np.float64), np.asarray(u, dtype=np.float64)
  if len(err) == 0 or len(err) != len(u):
    raise ValueError(f"plot_error_u: need equal, non-empty series, got {len(err)} and {len(u)}")
  plt = _plt()
  t = np.arange(len(err)) * dt
  fig, ax = plt.subplots(figsize=(10, 4.2), dpi=110)
  ax.plot(t, err, color="tab:red", lw=1.0, label="SLAM position error (m)")
  ax.set_xlabel("time (s)")
  ax.set_ylabel("position error (m)", color="tab:red")
  ax2 = ax.twinx()
  ax2.plot(t, u, color="tab:blue", lw=0.8, alpha=0.45, label="U_t")
  if lag > 0:
    ax2.plot(t[: len(t) - lag], u[lag:], color="tab:blue", lw=1.1, label=f"U_(t+{lag})")
  ax2.set_ylabel("U", color="tab:blue")
  ax2.set_ylim(-0.02, max(1.02, float(np.nanmax(u)) + 0.02))
  h1, l1 = ax.get_legend_handles_labels()
  h2, l2 = ax2.get_legend_handles_labels()
  ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=8)
  lag_txt = (
    f"best lag {lag} steps ({lag * dt:.1f} s), Pearson r = {r:.2f}" if lag >= 0 and np.isfinite(r) else "correlation undefined (constant series)"
  )
  ax.set_title(f"{title}\n{lag_txt}" if title else lag_txt, fontsize=9)
  fig.tight_layout()
  return _save(fig, path)


def draw_coverage(ax, curves: dict[str, tuple[np.ndarray, np.ndarray]], title: str = "") -> None:
  """Explored % against steps on ``ax``: ``curves[agent] = (steps (K,), explored (K, N))``, mean and sd over runs."""
  if not curves:
    raise ValueError("plot_coverage: no curves")
  for name, (steps, val) in curves.items():
    val = np.asarray(val, dtype=np.float64).reshape(len(steps), -1)
    if val.size == 0:
      raise ValueError(f"plot_coverage: empty curve for {name}")
    m, s = val.mean(1), val.std(1)
    (line,) = ax.plot(steps, m, lw=1.5, label=f"{name} ({val.shape[1]} runs)")
    ax.fill_between(steps, m - s, m + s, color=line.get_color(), alpha=0.2)
  ax.set_xlabel("step")
  ax.set_ylabel("map explored (%)")
  ax.set_ylim(0, 100)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8)
  ax.set_title(title, fontsize=10)


def plot_coverage(path: Path, curves: dict[str, tuple[np.ndarray, np.ndarray]], title: str = "") -> Path:
  """``draw_coverage`` in its own figure."""
  if not curves:
    raise ValueError("plot_coverage: no curves")
  plt = _plt()
  fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
  draw_coverage(ax, curves, title)
  fig.tight_layout()
  return _save(fig, path)


def plot_side_by_side(path: Path, results: list, segments=None, title: str = "") -> Path:
  """One figure: the best run's SLAM map and trajectories of every SceneResult, and their explored-%
  curves (``aslam demo``)."""
  panels = [p for p in (best_run_panel(r, segments) for r in results) if p is not None]
  if not panels:
    raise ValueError("plot_side_by_side: no result has a map")
  plt = _plt()
  k = len(panels)
  fig, axes = plt.subplots(1, k + 1, figsize=(6 * k + 7, 6.2), dpi=110, squeeze=False, gridspec_kw={"width_ratios": [1] * k + [1.1]})
  for ax, p in zip(axes[0], panels):
    draw_map(ax, p)
  draw_coverage(axes[0, -1], {r.agent: (r.curve_steps, r.curve) for r in results}, title="explored area over time")
  if title:
    fig.suptitle(title, fontsize=11)
  fig.tight_layout(rect=(0, 0, 1, 0.95) if title else None)
  return _save(fig, path)


def write_figures(out: Path, results, opts) -> list[Path]:
  """All figures of one evaluation (``aslam.eval.run.SceneResult`` list) into ``out``."""
  from aslam.eval.raster import scene_raster

  written = []
  slug = lambda s: "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in s)
  for scene in dict.fromkeys(r.scene for r in results):
    rows = [r for r in results if r.scene == scene]
    seg = None
    try:
      seg = scene_raster(scene, opts.raster).segments
    except Exception:
      pass
    panels = [p for p in (best_run_panel(r, seg) for r in rows) if p is not None]
    if panels:
      written.append(plot_maps(out / f"map_{slug(scene)}.png", panels, title=f"{scene}: SLAM occupancy grid, start and trajectory"))
    written.append(
      plot_coverage(out / f"coverage_{slug(scene)}.png", {r.agent: (r.curve_steps, r.curve) for r in rows}, title=f"{scene}: explored area")
    )
    for r in rows:
      full = np.nonzero(r.length == r.steps)[0]
      run = int(full[np.argmax(r.explored_pct[full])]) if len(full) else int(np.argmax(r.length))
      n = int(r.length[run])
      if n < 2:
        continue
      written.append(
        plot_error_u(
          out / f"error_u_{slug(scene)}_{slug(r.agent)}.png",
          r.err[1 : n + 1, run],
          r.u[1 : n + 1, run],
          r.lag,
          r.pearson,
          title=f"{r.agent} on {scene}, run {run}; lag and r pooled over {r.corr_runs} runs",
        )
      )
  return written


# --- training curves ---------------------------------------------------------------------------


def training_scalars(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
  """Every scalar tag of the tensorboard event files in ``run_dir``: tag -> (steps, values)."""
  from tensorboard.backend.event_processing.event_accumulator import SCALARS, EventAccumulator

  run_dir = Path(run_dir)
  if not run_dir.is_dir():
    raise FileNotFoundError(f"run folder not found: {run_dir.resolve()}")
  if not list(run_dir.glob("events.out.tfevents.*")):
    raise FileNotFoundError(f"no tensorboard event files (events.out.tfevents.*) in {run_dir.resolve()}")
  acc = EventAccumulator(str(run_dir), size_guidance={SCALARS: 0})
  acc.Reload()
  out = {}
  for tag in acc.Tags().get("scalars", []):
    ev = acc.Scalars(tag)
    steps = np.array([e.step for e in ev], dtype=np.int64)
    vals = np.array([e.value for e in ev], dtype=np.float64)
    order = np.argsort(steps, kind="stable")
    out[tag] = (steps[order], vals[order])
  return out


def plot_training(
  run_dir: Annotated[tuple[Path, ...], tyro.conf.Positional],
  out: Path | None = None,
  tags: tuple[str, ...] = (),
  smooth: int = 1,
) -> Path:
  """Plot training curves from tensorboard run folders (several folders: one line each).

  Args:
    run_dir: run folders holding events.out.tfevents.* (e.g. runs/<name>).
    out: PNG path; default <first run folder>/training_curves.png.
    tags: scalar tags to plot; default: the main episode, SLAM, loss and throughput tags present.
    smooth: moving-average window (iterations).
  """
  from aslam.safety import check_writable, require_int

  dirs = [Path(d) for d in (run_dir if isinstance(run_dir, (tuple, list)) else (run_dir,))]
  if not dirs:
    raise ValueError("plot-training: give at least one run folder")
  require_int("--smooth", smooth)
  for d in dirs:
    if not d.is_dir():
      raise FileNotFoundError(f"plot-training: run folder not found: {d}")
  check_writable(Path(out) if out is not None else dirs[0] / "training_curves.png", "--out", is_file=True)
  data = {d: training_scalars(d) for d in dirs}
  present = [t for t in dict.fromkeys(t for v in data.values() for t in v)]
  chosen = list(tags) if tags else [t for t in DEFAULT_TAGS if t in present] or present[:16]
  chosen = [t for t in chosen if any(t in v for v in data.values())]
  if not chosen:
    raise ValueError(f"plot-training: none of the tags {list(tags)} found; present: {present}")
  plt = _plt()
  cols = min(4, len(chosen))
  rows = (len(chosen) + cols - 1) // cols
  fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), dpi=110, squeeze=False)
  for ax, tag in zip(axes.ravel(), chosen):
    for d, scal in data.items():
      if tag not in scal:
        continue
      steps, vals = scal[tag]
      if smooth > 1 and len(vals) >= smooth:
        vals = np.convolve(vals, np.ones(smooth) / smooth, mode="valid")
        steps = steps[smooth - 1 :]
      ax.plot(steps, vals, lw=1.2, label=d.name)
    ax.set_title(tag, fontsize=9)
    ax.set_xlabel("iteration", fontsize=8)
    ax.grid(alpha=0.3)
    if len(dirs) > 1:
      ax.legend(fontsize=7)
  for ax in axes.ravel()[len(chosen) :]:
    ax.axis("off")
  fig.suptitle(", ".join(d.name for d in dirs), fontsize=10)
  fig.tight_layout()
  path = Path(out) if out is not None else dirs[0] / "training_curves.png"
  _save(fig, path)
  print(f"wrote {path} ({len(chosen)} tags)")
  return path
