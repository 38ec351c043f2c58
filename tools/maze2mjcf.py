#!/usr/bin/env python3
"""Maze layout JSON -> MJCF scenes. Same as `aslam maze2mjcf`.

python tools/maze2mjcf.py assets/layouts/paper_mazes.json --out-dir assets/mjcf
python tools/maze2mjcf.py my_layouts.json --names mymaze --out-dir scenes/
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aslam.cli import main  # noqa: E402

if __name__ == "__main__":
  main(["maze2mjcf", *sys.argv[1:]])
