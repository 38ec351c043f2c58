"""Procedural layouts: determinism, seed sets, bounds, connectivity, the schema round trip."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import ndimage

from aslam.scenes import load_layouts, write_scenes
from aslam.scenes.maze import obstacle_polys, rough_bumps
from aslam.scenes.procedural import (
  TEST_SEEDS,
  TRAIN_SEEDS,
  ProceduralConfig,
  generate_layout,
  heldout_difficulty,
  heldout_specs,
  layout_counts,
  layout_kind,
  layout_seed,
  layouts_to_json,
  match_prototype,
  train_specs,
)

CFG = ProceduralConfig()


def test_same_seed_same_layout_and_seeds_differ():
  a, b = generate_layout(7, 0.6), generate_layout(7, 0.6)
  assert a == b
  assert generate_layout(8, 0.6) != a
  assert generate_layout(7, 0.2) != a


def test_train_and_test_seeds_never_overlap():
  assert TRAIN_SEEDS.stop <= TEST_SEEDS.start or TEST_SEEDS.stop <= TRAIN_SEEDS.start
  assert not set(range(TRAIN_SEEDS.stop - 50, TRAIN_SEEDS.stop)) & set(TEST_SEEDS)
  # every spec of either split maps into its own range; an index past a split's end is refused
  assert all(sp.seed in TEST_SEEDS and sp.seed not in TRAIN_SEEDS for sp in heldout_specs(100))
  assert all(sp.seed in TRAIN_SEEDS and sp.seed not in TEST_SEEDS for sp in train_specs(50, start=TRAIN_SEEDS.stop - 50))
  with pytest.raises(ValueError, match="train layout index"):
    layout_seed("train", len(TRAIN_SEEDS))
  with pytest.raises(ValueError, match="train layout index"):
    train_specs(3, start=len(TRAIN_SEEDS) - 2)
  with pytest.raises(ValueError, match="test layouts"):
    heldout_specs(2, start=len(TEST_SEEDS) - 1)
  with pytest.raises(ValueError, match="unknown layout split"):
    layout_seed("val", 0)


def test_test_set_is_fixed():
  specs = heldout_specs(100)
  assert [s.name for s in specs[:3]] == ["test_000", "test_001", "test_002"]
  assert heldout_specs(5, start=10)[0] == specs[10]  # a layout never depends on how many are used
  d = np.array([s.difficulty for s in specs])
  assert d.min() >= 0 and d.max() < 1 and np.histogram(d, bins=4, range=(0, 1))[0].min() >= 20
  assert heldout_difficulty(3) == specs[3].difficulty


def _raster(layout, res=0.05):
  """Occupancy of the cell centres (ny, nx): inside a (convex, CCW) obstacle polygon or circle. Each shape is
  tested on the cells of its bounding box only."""
  w, h = layout.arena
  nx, ny = int(math.ceil(w / res)), int(math.ceil(h / res))
  xc = (np.arange(nx) + 0.5) * res
  yc = (np.arange(ny) + 0.5) * res
  occ = np.zeros((ny, nx), dtype=bool)

  def box(lo_x, hi_x, lo_y, hi_y):  # index ranges of the cell centres within [lo, hi] (with a cell of margin)
    i0, i1 = np.searchsorted(xc, lo_x - res), np.searchsorted(xc, hi_x + res, side="right")
    j0, j1 = np.searchsorted(yc, lo_y - res), np.searchsorted(yc, hi_y + res, side="right")
    X, Y = np.meshgrid(xc[i0:i1], yc[j0:j1])
    return (slice(j0, j1), slice(i0, i1)), X, Y

  for poly in obstacle_polys(layout) + rough_bumps(layout):
    poly = np.asarray(poly)
    cells, X, Y = box(poly[:, 0].min(), poly[:, 0].max(), poly[:, 1].min(), poly[:, 1].max())
    inside = np.ones(X.shape, dtype=bool)
    for i in range(len(poly)):
      a, b = poly[i], poly[(i + 1) % len(poly)]
      inside &= (b[0] - a[0]) * (Y - a[1]) - (b[1] - a[1]) * (X - a[0]) >= -1e-9
    occ[cells] |= inside
  for x, y, r in layout.circles:
    cells, X, Y = box(x - r, x + r, y - r, y + r)
    occ[cells] |= (X - x) ** 2 + (Y - y) ** 2 <= r * r
  return occ


@pytest.mark.parametrize("seed", range(12))
def test_layout_bounds_and_connected_free_space(seed):
  d = (seed % 4) / 3
  L = generate_layout(seed + 100, d)
  w, h = L.arena
  assert CFG.min_size[0] - 1e-6 <= w <= CFG.max_size[0] + 1e-6 and CFG.min_size[1] - 1e-6 <= h <= CFG.max_size[1] + 1e-6
  counts = layout_counts(L)
  assert counts["boxes"] <= CFG.max_boxes and counts["circles"] <= CFG.max_circles and counts.get("tri:other", 0) == 0
  assert all(match_prototype(t) for t in L.tris)
  occ = _raster(L)
  # free space the robot (radius 0.12 m) can reach is one piece: erode by the radius, label
  r = int(math.ceil(0.12 / 0.05))
  disc = np.hypot(*np.mgrid[-r : r + 1, -r : r + 1]) <= r
  room = ~ndimage.binary_dilation(occ, structure=disc)
  labels, n = ndimage.label(room)
  sizes = np.bincount(labels.ravel())[1:]
  assert n >= 1
  # the largest piece holds (nearly) all robot-reachable area: no closed pockets
  assert sizes.max() >= 0.97 * sizes.sum(), (layout_kind(seed + 100), sorted(sizes)[-5:])


@pytest.mark.slow
def test_corridor_widths_follow_difficulty():
  cfg = ProceduralConfig(kinds=("maze",))
  for d, lo, hi in ((0.0, 2.0, 2.5), (1.0, 0.8, 0.95)):
    L = generate_layout(3, d, cfg)
    occ = _raster(L, res=0.02)
    # the most common free run along the rows and columns is one corridor across
    runs = []
    for line in [*occ, *occ.T]:
      edges = np.flatnonzero(np.diff(np.concatenate([[1], line.astype(np.int8), [1]])))
      runs += list((edges[1::2] - edges[::2]) * 0.02)
    vals, cnt = np.unique(np.round(runs, 1), return_counts=True)
    mode = vals[cnt.argmax()]
    assert lo - 0.05 <= mode <= hi + 0.05, (d, mode)


@pytest.mark.slow
def test_schema_round_trip_and_mjcf(tmp_path):
  specs = heldout_specs(6)
  path = tmp_path / "layouts.json"
  path.write_text(json.dumps(layouts_to_json(specs)))
  loaded = load_layouts(path)
  assert list(loaded) == [s.name for s in specs]
  for sp in specs:
    assert loaded[sp.name] == sp.build()
  raw = json.loads(path.read_text())
  assert raw["test_001"]["seed"] == TEST_SEEDS[1] and raw["test_001"]["kind"] in ("maze", "rooms", "hall")
  written = write_scenes(path, tmp_path / "mjcf")
  assert len(written) == 6 and all(p.stat().st_size > 0 for p in written)


def test_bad_config_and_difficulty_refused():
  with pytest.raises(ValueError, match="difficulty"):
    generate_layout(0, 1.5)
  with pytest.raises(ValueError, match="corridor"):
    ProceduralConfig(corridor=(0.3, 1.0))
  with pytest.raises(ValueError, match="kinds"):
    ProceduralConfig(kinds=("castle",))
  with pytest.raises(ValueError, match="wall_height"):
    ProceduralConfig(wall_height=0.1)


def test_procgen_cli(tmp_path):
  from aslam.cli import main

  out = tmp_path / "t.json"
  main(["procgen", "--out", str(out), "--split", "train", "--count", "3", "--start", "5", "--mjcf-dir", str(tmp_path / "x")])
  names = list(load_layouts(out))
  assert names == [f"train_{s}" for s in (5, 6, 7)]
  assert sorted(p.name for p in (tmp_path / "x").iterdir()) == sorted(f"{n}.xml" for n in names)
