"""CLI of the maze generator."""

from __future__ import annotations

from pathlib import Path

from tyro.conf import Positional

from aslam.scenes.maze import write_scenes


def maze2mjcf(layout: Positional[Path], out_dir: Path = Path("assets/mjcf"), names: tuple[str, ...] = ()) -> None:
  """Writes one MJCF scene per layout of LAYOUT (a JSON file in the paper_mazes.json schema).

  Args:
    layout: the layout file.
    out_dir: folder for <name>.xml.
    names: scenes to write (default: all in the file).
  """
  for p in write_scenes(layout, out_dir, list(names) or None):
    print(f"wrote {p}")
