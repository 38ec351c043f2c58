"""CLI of the maze generator."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path
from typing import Literal

from tyro.conf import Positional

from aslam.scenes.maze import LayoutLimits, LayoutWarning, write_scenes
from aslam.scenes.procedural import ProceduralConfig

_PROC = ProceduralConfig()
_LIMITS = LayoutLimits()


def maze2mjcf(layout: Positional[Path], out_dir: Path = Path("assets/mjcf"), names: tuple[str, ...] = (), limits: LayoutLimits = _LIMITS) -> None:
  """Writes one MJCF scene per layout of LAYOUT (a JSON file in the paper_mazes.json schema).

  Args:
    layout: the layout file.
    out_dir: folder for <name>.xml (a name's characters outside [A-Za-z0-9_.-] become '_').
    names: scenes to write (default: all in the file).
    limits: size limits of a layout (arena, obstacles, geoms).
  """
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always", LayoutWarning)
    written = write_scenes(layout, out_dir, list(names) or None, limits)
  for w in caught:
    print(f"warning: {w.message}", file=sys.stderr)
  for p in written:
    print(f"wrote {p}")


def procgen(
  out: Path = Path("layouts/procedural.json"),
  split: Literal["train", "test"] = "test",
  count: int = 10,
  start: int = 0,
  difficulty: tuple[float, float] = (0.0, 1.0),
  mjcf_dir: Path | None = None,
  png: Path | None = None,
  cfg: ProceduralConfig = _PROC,
) -> None:
  """Writes procedural layouts (aslam.scenes.procedural) as one layout file in the paper_mazes.json
  schema; `aslam maze2mjcf OUT` turns them into MJCF scenes.

  Args:
    out: the layout file (JSON) to write.
    split: 'test' (the held-out TEST_SEEDS, layout i at difficulty heldout_difficulty(i)) or 'train'
      (TRAIN_SEEDS, difficulties spread evenly over --difficulty).
    count: layouts to write.
    start: index of the first layout in the split.
    difficulty: (lo, hi) difficulty range of the train split.
    mjcf_dir: also write <name>.xml per layout into this folder.
    png: also draw the layouts into this PNG.
    cfg: generator settings.
  """
  import json

  from aslam.safety import atomic_write_text, check_writable, require, require_int
  from aslam.scenes.procedural import MAX_COUNT, heldout_specs, layouts_to_json, train_specs

  require_int("--count", count)
  require(count <= MAX_COUNT, f"--count must be at most {MAX_COUNT:,} layouts (about 10 kB of JSON each), got {count:,}")
  require_int("--start", start, minimum=0)
  require(0.0 <= difficulty[0] <= difficulty[1] <= 1.0, f"--difficulty must be lo hi with 0 <= lo <= hi <= 1, got {difficulty}")
  check_writable(out, "--out", is_file=True)
  for p, flag in ((mjcf_dir, "--mjcf-dir"), (png, "--png")):
    if p is not None:
      check_writable(p, flag, is_file=flag == "--png")

  specs = heldout_specs(count, start) if split == "test" else train_specs(count, start, difficulty)
  data = layouts_to_json(specs, cfg, meta={"split": split, "start": start, "count": count})
  out.parent.mkdir(parents=True, exist_ok=True)
  atomic_write_text(out, json.dumps(data, indent=1))
  print(f"wrote {len(specs)} {split} layouts to {out}")
  if mjcf_dir is not None:
    for p in write_scenes(out, mjcf_dir):
      print(f"wrote {p}")
  if png is not None:
    from aslam.scenes.maze import load_layouts

    draw_layouts(list(load_layouts(out).values()), png)
    print(f"wrote {png}")


def draw_layouts(layouts, path: Path, cols: int = 5) -> None:
  """A PNG grid of layouts (walls black, rough-wall bumps red)."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from matplotlib.patches import Polygon

  from aslam.scenes.maze import obstacle_polys, rough_bumps

  rows = (len(layouts) + cols - 1) // cols
  fig, axs = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
  for ax in axs.ravel():
    ax.axis("off")
  for ax, L in zip(axs.ravel(), layouts):
    for p in obstacle_polys(L):
      ax.add_patch(Polygon(p, color="k", lw=0))
    for p in rough_bumps(L):
      ax.add_patch(Polygon(p, color="tab:red", lw=0))
    ax.set_xlim(0, L.arena[0])
    ax.set_ylim(0, L.arena[1])
    ax.set_aspect("equal")
    ax.set_title(f"{L.name} {L.arena[0]:.1f} x {L.arena[1]:.1f} m", fontsize=8)
  path.parent.mkdir(parents=True, exist_ok=True)
  from aslam.safety import atomic_savefig

  atomic_savefig(fig, path, dpi=80, bbox_inches="tight")
  plt.close(fig)
