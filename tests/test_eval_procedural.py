"""Evaluation on per-world procedural test layouts: each world against its own raster."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from aslam.eval.procedural import layout_raster, procedural_rasters, procedural_starts
from aslam.eval.raster import RasterConfig
from aslam.metrics import explored_fraction
from aslam.scenes.procedural import heldout_layouts


def test_per_world_rasters_embed_each_layouts_own_raster(tmp_path):
  cfg = RasterConfig(cache_dir=str(tmp_path / "raster"))
  layouts = heldout_layouts(2)
  multi = procedural_rasters(layouts, cfg)
  assert multi.free.shape[0] == 2 and multi.names == ["test_000", "test_001"]
  for i, L in enumerate(layouts):
    r = layout_raster(L, cfg)
    assert multi.free[i].sum() == r.free.sum()
    # the same world point is free in both
    rows, cols = np.nonzero(r.free)
    xy = np.stack([r.origin[0] + (cols + 0.5) * r.resolution, r.origin[1] + (rows + 0.5) * r.resolution], 1)
    mr = np.floor((xy[:, 1] - multi.origin[1]) / multi.resolution).astype(int)
    mc = np.floor((xy[:, 0] - multi.origin[0]) / multi.resolution).astype(int)
    assert multi.free[i][mr, mc].all()
  # explored share per world against its own free space
  seen = torch.zeros((2, *multi.shape), dtype=torch.uint8)
  seen[0] = torch.as_tensor(multi.free[0])
  ex = explored_fraction(seen, torch.as_tensor(multi.free))
  assert float(ex[0]) == pytest.approx(1.0) and float(ex[1]) < 0.9


@pytest.mark.slow
def test_eval_cli_on_procedural_test_layouts(tmp_path):
  from aslam.cli import main

  main(
    [
      "eval",
      "--agent",
      "random",
      "--scenes",
      "procedural:test:2",
      "--steps",
      "20",
      "--device",
      "cpu",
      "--out-root",
      str(tmp_path),
      "--name",
      "p",
      "--no-figures",
    ]
  )
  data = json.loads((tmp_path / "p" / "metrics.json").read_text())
  (res,) = data["results"]
  assert res["runs"] == 2 and res["scene"] == "procedural:test:2"
  assert all(0 <= e <= 100 for e in res["per_run"]["explored_pct"])


def test_procedural_starts_come_from_each_worlds_layout():
  from aslam.env import ActiveSlamEnv, EnvConfig
  from aslam.sim import SimConfig
  from aslam.sim.layouts import LayoutPoolConfig

  sim = SimConfig(scene="procedural:test:3", num_envs=3, device="cpu", layouts=LayoutPoolConfig(redraw="cycle", spawn_per_layout=8))
  env = ActiveSlamEnv(EnvConfig(sim=sim, slam="toy", auto_reset=False))
  starts = procedural_starts(env, seed=0)
  env.reset(poses=torch.as_tensor(starts, dtype=torch.float32))
  assert env.sim.layouts.layout.tolist() == [0, 1, 2]
  for i in range(3):
    assert np.isclose(env.sim.layouts.bank.spawn[i], starts[i]).all(1).any()


def test_scene_segments_of_a_procedural_scene_are_world_0s(tmp_path):
  from aslam.eval.procedural import scene_segments

  cfg = RasterConfig(cache_dir=str(tmp_path / "raster"))
  np.testing.assert_array_equal(scene_segments("procedural:test:1", cfg), layout_raster(heldout_layouts(1)[0], cfg).segments)
