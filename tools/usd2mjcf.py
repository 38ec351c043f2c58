#!/usr/bin/env python3
"""USD scene -> MJCF (+ mesh assets). Same as `aslam usd2mjcf`.

python tools/usd2mjcf.py assets/usd_import/warehouse.usda -o assets/mjcf/warehouse.xml --collision boxes
python tools/usd2mjcf.py my_scene.usdz -o scenes/my_scene.xml
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aslam.cli import main  # noqa: E402

if __name__ == "__main__":
  main(["usd2mjcf", *sys.argv[1:]])
