"""aslam.gridplan (the frontier explorer's planner) against independent references on random grids:
conv2d disk dilations for the cost, scipy.ndimage.label for the clusters, torch Bellman-Ford and
SciPy's Dijkstra for the wavefront; the ``need`` mask and the known box (CPU)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy import ndimage

from aslam import gridplan as gp

RES, LETHAL, SOFT = 0.05, 0.22, 0.5
SOFT_RADII = [float(r) / RES for r in np.arange(LETHAL + RES, SOFT + 1e-9, RES)]


@pytest.fixture(autouse=True)
def _one_thread():
  n = torch.get_num_threads()
  torch.set_num_threads(1)
  yield
  torch.set_num_threads(n)


def _random_logodds(rng, n: int, h: int, w: int, p_occ: float = 0.04, p_unknown: float = 0.1) -> torch.Tensor:
  """Log-odds grids: a random known rectangle per world (free, occupied or unknown cells), unknown outside."""
  lo = torch.zeros(n, h, w)
  for e in range(n):
    i0, j0 = rng.integers(0, h // 4), rng.integers(0, w // 4)
    i1, j1 = rng.integers(h // 2, h + 1), rng.integers(w // 2, w + 1)
    u = rng.random((i1 - i0, j1 - j0))
    lo[e, i0:i1, j0:j1] = torch.from_numpy(np.where(u < p_occ, 2.0, np.where(u < 1 - p_unknown, -1.0, 0.0))).float()
  return lo


def _disk(radius_cells: float) -> torch.Tensor:
  r = int(math.floor(radius_cells))
  yy, xx = torch.meshgrid(torch.arange(-r, r + 1), torch.arange(-r, r + 1), indexing="ij")
  return ((yy * yy + xx * xx) <= radius_cells * radius_cells + 1e-9).float()[None, None]


def _dilate(mask: torch.Tensor, radius_cells: float) -> torch.Tensor:
  k = _disk(radius_cells)
  return F.conv2d(mask.float()[:, None], k, padding=k.shape[-1] // 2)[:, 0] > 0.5


def _reference_cost(lo: torch.Tensor) -> torch.Tensor:
  """The explorer's original cost: conv2d dilations by the lethal disk and each soft disk."""
  free, occ = lo < -0.3, lo > 0.5
  soft = sum(_dilate(occ, r).float() for r in SOFT_RADII)
  cost = RES * (1.0 + 3.0 * soft / len(SOFT_RADII))
  return torch.where(free & ~_dilate(occ, LETHAL / RES), cost, torch.full_like(cost, math.inf))


def _fin(x: torch.Tensor) -> torch.Tensor:
  return torch.where(torch.isfinite(x), x, torch.zeros_like(x))


def test_disk_d2_is_the_disk_kernel():
  for r in (0.0, 0.5, 1.0, 2.2, 4.4, 5.4, 9.4, 10.0):
    k = _disk(r)[0, 0]
    c = k.shape[-1] // 2
    yy, xx = torch.meshgrid(torch.arange(-c, c + 1), torch.arange(-c, c + 1), indexing="ij")
    assert gp.disk_d2(r) == int((yy * yy + xx * xx)[k > 0].max())


@pytest.mark.parametrize("seed", [0, 1])
def test_obstacle_cost_equals_the_disk_dilations(seed):
  rng = np.random.default_rng(seed)
  lo = _random_logodds(rng, 3, 41, 67, p_occ=0.03 + 0.05 * seed)
  cost = gp.obstacle_cost(lo, 0.3, 0.5, RES, LETHAL / RES, SOFT_RADII, 3.0)
  ref = _reference_cost(lo)
  assert torch.equal(torch.isfinite(cost), torch.isfinite(ref))
  assert torch.equal(_fin(cost), _fin(ref))  # same float32 operations: bit for bit


def test_cluster_sizes_match_scipy_label():
  rng = np.random.default_rng(2)
  mask = torch.from_numpy(rng.random((3, 37, 53)) < 0.35)
  structure = np.zeros((3, 3, 3), dtype=bool)
  structure[1] = True
  labels, _ = ndimage.label(mask.numpy(), structure=structure)
  sizes = np.bincount(labels.ravel())
  sizes[0] = 0
  assert np.array_equal(gp.cluster_sizes(mask).numpy(), sizes[labels] * mask.numpy())


def test_wavefront_methods_match_scipy_dijkstra():
  from scipy.sparse import coo_matrix
  from scipy.sparse.csgraph import dijkstra

  rng = np.random.default_rng(3)
  n, h, w = 2, 29, 37
  cost = torch.from_numpy(rng.uniform(0.05, 0.2, (n, h, w)).astype(np.float32))
  cost[torch.from_numpy(rng.random((n, h, w)) < 0.25)] = math.inf
  src = torch.full((n, h, w), math.inf)
  for e, (i, j, v) in enumerate([(4, 5, -0.3), (20, 30, 0.0)]):
    src[e, i, j] = v
    cost[e, i, j] = 0.1
  src[0, 25, 2], cost[0, 25, 2] = -1.0, 0.1
  ref = gp.wavefront_reference(src, cost)
  for method in ("dijkstra", "sweep"):
    d = gp.wavefront(src, cost, method=method)
    assert torch.equal(torch.isfinite(d), torch.isfinite(ref)), method  # unreached cells stay +inf
    assert torch.allclose(_fin(d), _fin(ref), atol=1e-5), method
  # world 0 against SciPy: edges n -> x weighted |step| cost(x), a super-source with the offsets + 1.5
  c = cost[0].double().numpy()
  idx = np.arange(h * w).reshape(h, w)
  rows, cols, vals = [], [], []
  for dy in (-1, 0, 1):
    for dx in (-1, 0, 1):
      if dy or dx:
        ys, xs = np.mgrid[max(0, -dy) : h - max(0, dy), max(0, -dx) : w - max(0, dx)]
        ok = np.isfinite(c[ys, xs]) & np.isfinite(c[ys + dy, xs + dx])
        rows.append(idx[ys + dy, xs + dx][ok])
        cols.append(idx[ys, xs][ok])
        vals.append(math.hypot(dy, dx) * c[ys, xs][ok])
  s0 = np.isfinite(src[0].numpy())
  rows.append(np.full(s0.sum(), h * w))
  cols.append(idx[s0])
  vals.append(src[0].numpy()[s0] + 1.5)  # > 0: an explicit zero would be no edge
  g = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(h * w + 1, h * w + 1)).tocsr()
  dj = dijkstra(g, indices=h * w)[: h * w].reshape(h, w) - 1.5
  d = gp.wavefront(src, cost, method="dijkstra")[0].numpy()
  assert np.array_equal(np.isfinite(dj), np.isfinite(d))
  assert np.allclose(dj[np.isfinite(dj)], d[np.isfinite(d)], atol=1e-4)


def _planner(n, h, w, method="dijkstra", block=None):
  return gp.GridPlanner(
    n,
    h,
    w,
    "cpu",
    res=RES,
    free_threshold=0.3,
    occupied_threshold=0.5,
    lethal_radius=LETHAL / RES,
    soft_radii=SOFT_RADII,
    soft_cost=3.0,
    near_d2=64,
    min_cluster=4,
    utility_weight=1.0,
    utility_cap=2.0,
    method=method,
    block=block,
  )


@pytest.mark.parametrize("method,block", [("dijkstra", None), ("sweep", 1)])
def test_planner_matches_the_original_pipeline(method, block):
  """Cost, sources and field of a plan equal conv2d dilation + SciPy labels + Bellman-Ford, inside and
  outside the known box; worlds outside ``need`` are left as they were. ('sweep', block 1: the CUDA
  configuration, a thread per cell, run on the CPU.)"""
  rng = np.random.default_rng(4)
  n, h, w = 3, 47, 61
  lo = _random_logodds(rng, n, h, w)
  cells = torch.tensor([[25, 30], [20, 40], [30, 20]])
  blocked = torch.zeros(n, h, w, dtype=torch.bool)
  blocked[0, 5:15, 5:25] = True
  pl = _planner(n, h, w, method, block)
  need = torch.tensor([True, False, True])
  has = pl.plan(lo, cells, blocked, need)
  # the reference
  cost = _reference_cost(lo)
  free, occ = lo < -0.3, lo > 0.5
  yy, xx = torch.arange(h).view(1, -1, 1), torch.arange(w).view(1, 1, -1)
  near = (yy - cells[:, 0].view(-1, 1, 1)) ** 2 + (xx - cells[:, 1].view(-1, 1, 1)) ** 2 <= 64
  unknown_nb = F.max_pool2d((~free & ~occ).float()[:, None], 3, stride=1, padding=1)[:, 0] > 0
  fr = (torch.isfinite(cost) & ~blocked & ~near & unknown_nb).numpy()
  structure = np.zeros((3, 3, 3), dtype=bool)
  structure[1] = True
  labels, _ = ndimage.label(fr, structure=structure)
  sizes = np.bincount(labels.ravel())
  sizes[0] = 0
  sc = sizes[labels]
  src = torch.from_numpy(np.where(fr & (sc >= 4), -np.minimum(sc * RES, 2.0), np.inf).astype(np.float32))
  field = gp.wavefront_reference(src, cost)
  for e in (0, 2):
    assert torch.equal(_fin(pl.cost[e]), _fin(cost[e])) and torch.equal(torch.isfinite(pl.cost[e]), torch.isfinite(cost[e]))
    assert torch.equal(torch.isfinite(pl.field[e]), torch.isfinite(field[e]))
    assert torch.allclose(_fin(pl.field[e]), _fin(field[e]), atol=1e-5)
    assert bool(has[e]) == bool(torch.isfinite(src[e]).any()) and bool(has[e])
  assert not has[1] and torch.isinf(pl.cost[1]).all() and torch.isinf(pl.field[1]).all()  # never planned
  assert pl.box[1].tolist() == [h, -1, w, -1]
  # the known box of a planned world holds every known cell
  known = torch.nonzero((lo[0] < -0.3) | (lo[0] > 0.5))
  assert pl.box[0].tolist() == [int(known[:, 0].min()), int(known[:, 0].max()), int(known[:, 1].min()), int(known[:, 1].max())]
  # the box grows: a known cell in a row of the box right of it, and one outside every row of it
  lo2 = lo.clone()
  lo2[0, int(pl.box[0, 0]) + 1, w - 1], lo2[0, h - 1, 0] = 2.0, -1.0
  pl.plan(lo2, cells, blocked, torch.tensor([True, False, False]))
  known = torch.nonzero((lo2[0] < -0.3) | (lo2[0] > 0.5))
  assert pl.box[0].tolist() == [int(known[:, 0].min()), int(known[:, 0].max()), int(known[:, 1].min()), int(known[:, 1].max())]
  pl.plan(lo, cells, blocked, torch.tensor([True, False, True]))
  # replanning world 1 alone leaves worlds 0 and 2 as they were
  before = pl.field.clone()
  pl.plan(lo, cells, blocked, torch.tensor([False, True, False]))
  assert torch.equal(pl.field[[0, 2]], before[[0, 2]]) and torch.isfinite(pl.field[1]).any()


def test_descend_ends_at_a_source_and_mark_disk():
  rng = np.random.default_rng(5)
  cost = torch.from_numpy(rng.uniform(0.05, 0.1, (1, 30, 30)).astype(np.float32))
  src = torch.full((1, 30, 30), math.inf)
  src[0, 3, 27] = 0.0
  d = gp.wavefront(src, cost)
  assert tuple(gp.descend(d, cost, torch.tensor([[25, 2]]), 500)[0].tolist()) == (3, 27)
  assert tuple(gp.descend(d, cost, torch.tensor([[-1, -1]]), 500)[0].tolist()) == (-1, -1)
  mask = torch.zeros(2, 20, 20, dtype=torch.bool)
  gp.mark_disk(mask, torch.tensor([[10, 10], [0, 0]]), 4, torch.tensor([True, True]))
  yy, xx = torch.meshgrid(torch.arange(20), torch.arange(20), indexing="ij")
  assert torch.equal(mask[0], (yy - 10) ** 2 + (xx - 10) ** 2 <= 4) and torch.equal(mask[1], yy**2 + xx**2 <= 4)
