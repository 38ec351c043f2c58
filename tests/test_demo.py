"""``aslam demo``: scripted and checkpoint-driven runs write a PNG with data."""

from __future__ import annotations

import numpy as np
from PIL import Image

from aslam.demo import demo
from aslam.rl.config import train_config
from aslam.rl.train import train


def _busy_png(path) -> None:
  img = np.asarray(Image.open(path).convert("L"), dtype=np.float32)
  assert img.shape[0] > 400 and img.shape[1] > 800, "two panels expected"
  assert img.std() > 20, "the figure looks empty"


def test_demo_with_slam_writes_png(tmp_path):
  png = demo(out=tmp_path, num_envs=2, steps=25, device="cpu")
  assert png.exists()
  _busy_png(png)


def test_demo_runs_a_checkpoint(tmp_path):
  run = train(train_config(device="cpu", num_envs=2, slam="toy", iterations=1, steps_per_env=4, log_root=str(tmp_path / "runs"), run_name="t"))
  png = demo(out=tmp_path / "demo", num_envs=2, steps=10, device="cpu", checkpoint=run / "model_1.pt")
  _busy_png(png)
