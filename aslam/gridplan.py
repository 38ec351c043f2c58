"""Batched planning on occupancy grids in Warp, for the frontier explorer (``aslam.agents.FrontierAgent``).

N worlds of (H, W) cells at once, on the CPU or a CUDA device. ``GridPlanner`` holds one plan's
buffers and runs its stages for the worlds of a ``need`` (N,) bool mask only (the other worlds'
buffers keep their values; a stage costs nothing for them), without host syncs except where noted:

- ``known box``: the bounding box of each world's known (free or occupied) cells, grown
  monotonically: one pass over the grid. Every later stage works inside it; cells outside have
  never been known, so they keep their initial values (cost and field +inf, no label).
- ``costmap``: the traversal cost from the log-odds grid. An exact Euclidean distance transform
  truncated at the largest inflation radius r (a column pass, then on free cells a row pass over
  the 2 r + 1 columns around) gives the squared distance to the nearest occupied cell; the cost
  follows from it with the same disk tests as a dilation by those disks (``disk_d2``).
- ``sources``: frontier cells (traversable, with an unknown 8-neighbour) clustered into 8-connected
  components by a lock-free union-find (atomic min: correct with any number of threads); the cells
  of a cluster of s >= min_cluster cells become wavefront sources with value
  -utility_weight * min(s resolution, utility_cap).
- ``wavefront``: multi-source shortest path costs on the 8-connected grid, by Dijkstra (one thread
  per world, an indexed binary heap, each cell settled once, no host sync: the CPU's method) or by
  fast sweeping (row and column Gauss-Seidel sweeps, a thread per row or column, one host check per
  round: the CUDA method, where a thread per world is too serial). Both reach the fixed point of
  ``wavefront_reference`` (torch Bellman-Ford, for tests).

``descend`` follows a field's steepest descent; ``mark_disk`` sets disks in a mask. The functions
``obstacle_cost``, ``cluster_sizes`` and ``wavefront`` run one stage on whole grids (tests, the
legacy planner).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
import warp as wp

__all__ = [
  "disk_d2",
  "GridPlanner",
  "obstacle_cost",
  "cluster_sizes",
  "wavefront",
  "wavefront_reference",
  "descend",
  "descend_from",
  "nearest_reached",
  "mark_disk",
  "resolve_method",
]

_NB = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
_NB_LEN = [math.sqrt(dy * dy + dx * dx) for dy, dx in _NB]
_BIG = 1 << 30

WavefrontMethod = Literal["auto", "dijkstra", "sweep"]


def _stream(device: torch.device):
  return wp.stream_from_torch(torch.cuda.current_stream(device)) if device.type == "cuda" else None


def _launch(kernel, dim, inputs, device: torch.device) -> None:
  wp.launch(kernel, dim=dim, inputs=inputs, device=wp.device_from_torch(device), stream=_stream(device))


def disk_d2(radius_cells: float) -> int:
  """The largest squared cell offset dy^2 + dx^2 inside a disk of ``radius_cells``, under the test
  dy^2 + dx^2 <= radius^2 + 1e-9 in float32 (the disk kernel of the explorer's original conv2d
  dilation); -1 for an empty disk."""
  r = int(math.floor(radius_cells))
  if r < 0:
    return -1
  yy, xx = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
  d2 = (yy * yy + xx * xx).astype(np.float32)
  inside = d2 <= np.float32(radius_cells * radius_cells + 1e-9)
  return int(d2[inside].max()) if inside.any() else -1


def resolve_method(method: str, device: torch.device) -> str:
  """'auto': Dijkstra on the CPU, sweeping on CUDA."""
  if method == "auto":
    return "sweep" if torch.device(device).type == "cuda" else "dijkstra"
  if method not in ("dijkstra", "sweep"):
    raise ValueError(f"wavefront method must be auto, dijkstra or sweep, got {method!r}")
  return method


# --- known box -------------------------------------------------------------------------------------


@wp.func
def _known(v: float, ft: float, ot: float) -> bool:
  return v < -ft or v > ot


@wp.kernel
def _known_box_kernel(lo: wp.array3d[float], ft: float, ot: float, need: wp.array[wp.bool], block: int, box: wp.array2d[int]):
  """Grows box[e] = (i0, i1, j0, j1) to hold every known cell of row i in the columns of block b.
  Cells inside the box are skipped (the box only grows: a box read while other threads grow it
  still holds what it held), and each scan stops at the first known cell from either end."""
  e, i, b = wp.tid()
  if not need[e]:
    return
  ja = b * block
  jb = wp.min(lo.shape[2], (b + 1) * block)
  i0 = box[e, 0]
  i1 = box[e, 1]
  j0 = box[e, 2]
  j1 = box[e, 3]
  inside = i >= i0 and i <= i1
  lo_end = jb
  hi_end = ja
  if inside:  # the row is covered: only cells left of j0 or right of j1 can grow the box
    lo_end = wp.min(jb, j0)
    hi_end = wp.max(ja, j1 + 1)
  first = int(-1)
  j = ja
  while j < lo_end:
    if _known(lo[e, i, j], ft, ot):
      first = j
      j = lo_end
    j += 1
  last = int(-1)
  j = jb - 1
  if not inside and first < 0:  # an unknown row outside the box
    j = -1
  while j >= wp.max(hi_end, first):
    if _known(lo[e, i, j], ft, ot):
      last = j
      j = -1
    j -= 1
  if first >= 0 or last >= 0:
    wp.atomic_min(box, e, 0, i)
    wp.atomic_max(box, e, 1, i)
  if first >= 0:
    wp.atomic_min(box, e, 2, first)
  if last >= 0:
    wp.atomic_max(box, e, 3, last)


# --- cost: truncated exact EDT ---------------------------------------------------------------------


@wp.kernel
def _column_distance_kernel(
  lo: wp.array3d[float], ot: float, need: wp.array[wp.bool], box: wp.array2d[int], cap: int, block: int, g: wp.array3d[int]
):
  """g[e, i, j] = min(|i - i'| over occupied cells (i', j) of column j, cap) inside the box, for the
  columns of block b (rows outer, columns inner: one block of all columns on the CPU, cache-friendly;
  one column per thread on CUDA, coalesced)."""
  e, b = wp.tid()
  if not need[e]:
    return
  i0 = box[e, 0]
  i1 = box[e, 1]
  j0 = wp.max(box[e, 2], b * block)
  j1 = wp.min(box[e, 3] + 1, (b + 1) * block)
  for i in range(i0, i1 + 1):
    for j in range(j0, j1):
      v = cap
      if lo[e, i, j] > ot:
        v = 0
      elif i > i0:
        v = wp.min(g[e, i - 1, j] + 1, cap)
      g[e, i, j] = v
  for k in range(1, i1 - i0 + 1):
    i = i1 - k
    for j in range(j0, j1):
      g[e, i, j] = wp.min(g[e, i, j], g[e, i + 1, j] + 1)


@wp.kernel
def _cost_kernel(
  g: wp.array3d[int],
  lo: wp.array3d[float],
  ft: float,
  need: wp.array[wp.bool],
  box: wp.array2d[int],
  block: int,
  reach: int,
  lethal_d2: int,
  soft_d2: wp.array[int],
  ns: int,
  res: float,
  soft_cost: float,
  soft_div: float,
  cost: wp.array3d[float],
):
  """Row pass: d2 = min over |dx| <= reach of dx^2 + g^2 (exact where d2 <= reach^2; columns outside
  the box hold no occupied cell), on free cells; the cost from d2 (+inf on cells that are not free
  or within the lethal disk)."""
  e, i, bl = wp.tid()
  if not need[e]:
    return
  if i < box[e, 0] or i > box[e, 1]:
    return
  j0 = box[e, 2]
  j1 = box[e, 3]
  for j in range(wp.max(j0, bl * block), wp.min(j1 + 1, (bl + 1) * block)):
    c = float(wp.inf)
    if lo[e, i, j] < -ft:
      best = int(_BIG)
      for x in range(wp.max(j0, j - reach), wp.min(j1, j + reach) + 1):
        gg = g[e, i, x]
        best = wp.min(best, (x - j) * (x - j) + gg * gg)
      if best > lethal_d2:
        s = int(0)
        for k in range(ns):
          if best <= soft_d2[k]:
            s += 1
        c = res * (1.0 + soft_cost * float(s) / soft_div)
    cost[e, i, j] = c


# --- frontier clusters: union-find -----------------------------------------------------------------


@wp.func
def _find(lab: wp.array2d[int], e: int, x: int) -> int:
  r = x
  while lab[e, r] != r:
    r = lab[e, r]
  return r


@wp.func
def _union(lab: wp.array2d[int], e: int, a0: int, b0: int):
  """Joins the trees of a0 and b0 (the smaller root wins; Playne and Hawick's atomic-min union)."""
  a = a0
  b = b0
  done = int(0)
  while done == 0:
    a = _find(lab, e, a)
    b = _find(lab, e, b)
    if a < b:
      old = wp.atomic_min(lab, e, b, a)
      if old == b:
        done = 1
      b = old
    elif b < a:
      old = wp.atomic_min(lab, e, a, b)
      if old == a:
        done = 1
      a = old
    else:
      done = 1


@wp.kernel
def _frontier_kernel(
  cost: wp.array3d[float],
  lo: wp.array3d[float],
  ft: float,
  ot: float,
  blocked: wp.array3d[wp.bool],
  cells: wp.array2d[int],
  near_d2: int,
  need: wp.array[wp.bool],
  box: wp.array2d[int],
  block: int,
  lab: wp.array2d[int],
  size: wp.array2d[int],
):
  """In the box: lab = own index on frontier cells (finite cost, not blocked, farther than near_d2
  from the world's cell ``cells[e]``, with an unknown 8-neighbour inside the grid), -1 elsewhere;
  size = 0."""
  e, i, bl = wp.tid()
  if not need[e]:
    return
  if i < box[e, 0] or i > box[e, 1]:
    return
  h = cost.shape[1]
  w = cost.shape[2]
  ry = cells[e, 0]
  rx = cells[e, 1]
  for j in range(wp.max(box[e, 2], bl * block), wp.min(box[e, 3] + 1, (bl + 1) * block)):
    c = i * w + j
    size[e, c] = 0
    lab[e, c] = -1
    if wp.isfinite(cost[e, i, j]) and not blocked[e, i, j]:
      dy = i - ry
      dx = j - rx
      if dy * dy + dx * dx > near_d2:
        unknown = int(0)
        for a in range(-1, 2):
          for b in range(-1, 2):
            y = i + a
            x = j + b
            if y >= 0 and y < h and x >= 0 and x < w:
              v = lo[e, y, x]
              if not (v < -ft) and not (v > ot):
                unknown = 1
        if unknown == 1:
          lab[e, c] = c


@wp.kernel
def _union_kernel(need: wp.array[wp.bool], box: wp.array2d[int], block: int, w: int, lab: wp.array2d[int]):
  """Unions every labelled cell with its labelled W, NW, N and NE neighbours (8-connectivity);
  cells outside the box are never labelled."""
  e, i, bl = wp.tid()
  if not need[e]:
    return
  if i < box[e, 0] or i > box[e, 1]:
    return
  for j in range(wp.max(box[e, 2], bl * block), wp.min(box[e, 3] + 1, (bl + 1) * block)):
    c = i * w + j
    if lab[e, c] >= 0:
      if j > 0:
        if lab[e, c - 1] >= 0:
          _union(lab, e, c, c - 1)
      if i > 0:
        if j > 0:
          if lab[e, c - w - 1] >= 0:
            _union(lab, e, c, c - w - 1)
        if lab[e, c - w] >= 0:
          _union(lab, e, c, c - w)
        if j + 1 < w:
          if lab[e, c - w + 1] >= 0:
            _union(lab, e, c, c - w + 1)


@wp.kernel
def _count_kernel(need: wp.array[wp.bool], box: wp.array2d[int], block: int, w: int, lab: wp.array2d[int], size: wp.array2d[int]):
  e, i, bl = wp.tid()
  if not need[e]:
    return
  if i < box[e, 0] or i > box[e, 1]:
    return
  for j in range(wp.max(box[e, 2], bl * block), wp.min(box[e, 3] + 1, (bl + 1) * block)):
    c = i * w + j
    if lab[e, c] >= 0:
      wp.atomic_add(size, e, _find(lab, e, c), 1)


@wp.kernel
def _source_kernel(
  need: wp.array[wp.bool],
  box: wp.array2d[int],
  block: int,
  lab: wp.array2d[int],
  size: wp.array2d[int],
  min_cluster: int,
  res: float,
  weight: float,
  cap: float,
  src: wp.array3d[float],
  has: wp.array[int],
):
  """In the box: src = -weight * min(cluster size * res, cap) on the cells of clusters of at least
  min_cluster cells, +inf elsewhere; has[e] = 1 if there is one."""
  e, i, bl = wp.tid()
  if not need[e]:
    return
  if i < box[e, 0] or i > box[e, 1]:
    return
  w = src.shape[2]
  for j in range(wp.max(box[e, 2], bl * block), wp.min(box[e, 3] + 1, (bl + 1) * block)):
    c = i * w + j
    v = float(wp.inf)
    if lab[e, c] >= 0:
      s = size[e, _find(lab, e, c)]
      if s >= min_cluster:
        v = -weight * wp.min(float(s) * res, cap)
        has[e] = 1
    src[e, i, j] = v


@wp.kernel
def _sizes_kernel(block: int, w: int, lab: wp.array2d[int], size: wp.array2d[int], out: wp.array3d[int]):
  e, i, bl = wp.tid()
  for j in range(bl * block, wp.min(w, (bl + 1) * block)):
    c = i * w + j
    s = int(0)
    if lab[e, c] >= 0:
      s = size[e, _find(lab, e, c)]
    out[e, i, j] = s


# --- wavefront -------------------------------------------------------------------------------------


@wp.func
def _best_neighbour(field: wp.array3d[float], e: int, i: int, j: int, h: int, w: int, c: float):
  """The smallest field[n] + |step| c over the 8 neighbours n of (i, j) (field[n] alone where c is
  not finite) and that neighbour's (row, column); (1e30, i, j) when there is none."""
  best = wp.float32(1.0e30)
  bi = i
  bj = j
  for dy in range(-1, 2):
    for dx in range(-1, 2):
      y = i + dy
      x = j + dx
      if (dy != 0 or dx != 0) and y >= 0 and y < h and x >= 0 and x < w:
        ln = 1.0
        if dy != 0 and dx != 0:
          ln = 1.41421356
        score = field[e, y, x] + ln * c
        if not wp.isfinite(c):
          score = field[e, y, x]
        if score < best:
          best = score
          bi = y
          bj = x
  return best, bi, bj


@wp.func
def _relax(d: wp.array3d[float], cost: wp.array3d[float], e: int, i: int, j: int, h: int, w: int) -> int:
  """d[e, i, j] = min over the 8 neighbours n of d[n] + |step| cost[e, i, j]; returns 1 if it fell.
  A cell none of whose neighbours is reached stays unreached (+inf, as in Dijkstra; the sweeping of
  the original explorer wrote its 1e30 sentinel there, which counted as reachable)."""
  c = cost[e, i, j]
  if not wp.isfinite(c):
    return 0
  old = d[e, i, j]
  cand, bi, bj = _best_neighbour(d, e, i, j, h, w, c)
  if cand >= 1.0e30:
    return 0
  best = wp.min(old, cand)
  if best < old - 1.0e-6:
    d[e, i, j] = best
    return 1
  return 0


@wp.kernel
def _sweep_rows_kernel(cost: wp.array3d[float], need: wp.array[wp.bool], box: wp.array2d[int], d: wp.array3d[float], changed: wp.array[int]):
  e, i = wp.tid()
  if not need[e]:
    return
  if i < box[e, 0] or i > box[e, 1]:
    return
  h = d.shape[1]
  w = d.shape[2]
  j0 = box[e, 2]
  j1 = box[e, 3]
  n = wp.int32(0)
  for j in range(j0, j1 + 1):
    n += _relax(d, cost, e, i, j, h, w)
  for k in range(j1 - j0 + 1):
    n += _relax(d, cost, e, i, j1 - k, h, w)
  if n > 0:
    changed[e] = 1


@wp.kernel
def _sweep_cols_kernel(cost: wp.array3d[float], need: wp.array[wp.bool], box: wp.array2d[int], d: wp.array3d[float], changed: wp.array[int]):
  e, j = wp.tid()
  if not need[e]:
    return
  if j < box[e, 2] or j > box[e, 3]:
    return
  h = d.shape[1]
  w = d.shape[2]
  i0 = box[e, 0]
  i1 = box[e, 1]
  n = wp.int32(0)
  for i in range(i0, i1 + 1):
    n += _relax(d, cost, e, i, j, h, w)
  for k in range(i1 - i0 + 1):
    n += _relax(d, cost, e, i1 - k, j, h, w)
  if n > 0:
    changed[e] = 1


@wp.func
def _sift_up(hkey: wp.array2d[float], hcell: wp.array2d[int], hpos: wp.array2d[int], e: int, k0: int):
  k = k0
  key = hkey[e, k]
  c = hcell[e, k]
  while k > 0:
    p = (k - 1) // 2
    if hkey[e, p] <= key:
      break
    hkey[e, k] = hkey[e, p]
    hcell[e, k] = hcell[e, p]
    hpos[e, hcell[e, k]] = k
    k = p
  hkey[e, k] = key
  hcell[e, k] = c
  hpos[e, c] = k


@wp.func
def _sift_down(hkey: wp.array2d[float], hcell: wp.array2d[int], hpos: wp.array2d[int], e: int, k0: int, n: int):
  k = k0
  key = hkey[e, k]
  c = hcell[e, k]
  while 2 * k + 1 < n:
    m = 2 * k + 1
    if m + 1 < n:
      if hkey[e, m + 1] < hkey[e, m]:
        m = m + 1
    if hkey[e, m] >= key:
      break
    hkey[e, k] = hkey[e, m]
    hcell[e, k] = hcell[e, m]
    hpos[e, hcell[e, k]] = k
    k = m
  hkey[e, k] = key
  hcell[e, k] = c
  hpos[e, c] = k


@wp.kernel
def _dijkstra_kernel(
  cost: wp.array3d[float],
  need: wp.array[wp.bool],
  box: wp.array2d[int],
  d: wp.array3d[float],
  hkey: wp.array2d[float],
  hcell: wp.array2d[int],
  hpos: wp.array2d[int],
):
  """Dijkstra from every finite cell of ``d`` (its initial value) over the cells of finite ``cost``
  (all inside the box); moving onto cell x costs |step| cost[x]. One thread per world; hpos: heap
  slot, -1 not queued, -2 settled."""
  e = wp.tid()
  if not need[e]:
    return
  h = d.shape[1]
  w = d.shape[2]
  n = int(0)
  for i in range(box[e, 0], box[e, 1] + 1):
    for j in range(box[e, 2], box[e, 3] + 1):
      c = i * w + j
      hpos[e, c] = -1
      v = d[e, i, j]
      if wp.isfinite(cost[e, i, j]) and v < 1.0e30:
        hkey[e, n] = v
        hcell[e, n] = c
        hpos[e, c] = n
        n += 1
  k = n // 2 - 1
  while k >= 0:
    _sift_down(hkey, hcell, hpos, e, k, n)
    k -= 1
  while n > 0:
    c = hcell[e, 0]
    key = hkey[e, 0]
    hpos[e, c] = -2
    n -= 1
    if n > 0:
      hkey[e, 0] = hkey[e, n]
      hcell[e, 0] = hcell[e, n]
      _sift_down(hkey, hcell, hpos, e, 0, n)
    i = c // w
    j = c - i * w
    for dy in range(-1, 2):
      for dx in range(-1, 2):
        y = i + dy
        x = j + dx
        if (dy != 0 or dx != 0) and y >= 0 and y < h and x >= 0 and x < w:
          cy = cost[e, y, x]
          yc = y * w + x
          if wp.isfinite(cy):
            if hpos[e, yc] != -2:
              ln = 1.0
              if dy != 0 and dx != 0:
                ln = 1.41421356
              cand = key + ln * cy
              if cand < d[e, y, x]:
                d[e, y, x] = cand
                p = hpos[e, yc]
                if p == -1:
                  p = n
                  n += 1
                  hcell[e, p] = yc
                  hpos[e, yc] = p
                hkey[e, p] = cand
                _sift_up(hkey, hcell, hpos, e, p)


# --- descent and disks -----------------------------------------------------------------------------


@wp.func
def descend_from(field: wp.array3d[float], cost: wp.array3d[float], e: int, i0: int, j0: int, steps: int):
  """The cell reached from (i0, j0) after up to ``steps`` moves down the steepest descent of
  ``field`` (path cost included: ``_best_neighbour``); (i0, j0) itself if i0 < 0."""
  i = i0
  j = j0
  if i >= 0:
    h = field.shape[1]
    w = field.shape[2]
    for _ in range(steps):
      here = field[e, i, j]
      best, bi, bj = _best_neighbour(field, e, i, j, h, w, cost[e, i, j])
      if not (field[e, bi, bj] < here - 1.0e-6):
        break
      i = bi
      j = bj
  return i, j


@wp.func
def nearest_reached(field: wp.array3d[float], e: int, i: int, j: int, r: int):
  """The cell of finite ``field`` nearest to (i, j) in the (2 r + 1)^2 window around it (offsets
  clamped to the grid; squared offset distance, the first in row-major order on ties); (-1, -1)
  if there is none."""
  h = field.shape[1]
  w = field.shape[2]
  best = int(_BIG)
  bi = int(-1)
  bj = int(-1)
  for dy in range(-r, r + 1):
    for dx in range(-r, r + 1):
      y = wp.clamp(i + dy, 0, h - 1)
      x = wp.clamp(j + dx, 0, w - 1)
      if wp.isfinite(field[e, y, x]):
        d2 = dy * dy + dx * dx
        if d2 < best:
          best = d2
          bi = y
          bj = x
  return bi, bj


@wp.kernel
def _descend_kernel(field: wp.array3d[float], cost: wp.array3d[float], steps: int, start: wp.array2d[int], out: wp.array2d[int]):
  """Follows the steepest descent of ``field`` (path cost included) for up to ``steps`` moves."""
  e = wp.tid()
  i, j = descend_from(field, cost, e, start[e, 0], start[e, 1], steps)
  out[e, 0] = i
  out[e, 1] = j


def descend(field: torch.Tensor, cost: torch.Tensor, start: torch.Tensor, steps: int) -> torch.Tensor:
  """(N, 2) cells reached from ``start`` (N, 2) (row, col; -1 = none) after up to ``steps`` moves down ``field``."""
  wp.init()
  start = start.to(torch.int32).contiguous()
  out = torch.empty_like(start)
  _launch(
    _descend_kernel,
    len(start),
    [wp.from_torch(field.contiguous()), wp.from_torch(cost.float().contiguous()), int(steps), wp.from_torch(start), wp.from_torch(out)],
    field.device,
  )
  return out.long()


@wp.kernel
def _disk_kernel(centre: wp.array2d[int], active: wp.array[wp.bool], r: int, d2: int, mask: wp.array3d[wp.bool]):
  e, a, b = wp.tid()
  if not active[e]:
    return
  dy = a - r
  dx = b - r
  y = centre[e, 0] + dy
  x = centre[e, 1] + dx
  if dy * dy + dx * dx <= d2 and y >= 0 and y < mask.shape[1] and x >= 0 and x < mask.shape[2]:
    mask[e, y, x] = True


def mark_disk(mask: torch.Tensor, centre: torch.Tensor, d2: int, active: torch.Tensor) -> None:
  """Sets ``mask`` (N, H, W) bool in place on the cells within squared cell distance ``d2`` of
  ``centre`` (N, 2) (row, col) for the ``active`` (N,) worlds; (2 r + 1)^2 threads per world, no
  host sync."""
  wp.init()
  if d2 < 0:
    return
  n = mask.shape[0]
  r = int(math.isqrt(d2))
  c = centre.to(torch.int32).contiguous()
  a = active.to(mask.device, torch.bool).contiguous()
  _launch(_disk_kernel, (n, 2 * r + 1, 2 * r + 1), [wp.from_torch(c), wp.from_torch(a), r, int(d2), wp.from_torch(mask)], mask.device)


# --- the planner -----------------------------------------------------------------------------------


class GridPlanner:
  """One plan's stages and buffers for N worlds of (H, W) cells (see the module docstring).

  Buffers (torch, on ``device``): ``cost`` (N, H, W) float32 (+inf: not traversable), ``field``
  (N, H, W) float32 (the sources, then the wavefront), ``box`` (N, 4) int32 (i0, i1, j0, j1 of the
  known cells; empty while i1 < i0) and scratch. Radii are in cells; ``near_d2`` is the squared cell
  distance from the robot within which frontier cells are ignored.
  """

  def __init__(
    self,
    n: int,
    h: int,
    w: int,
    device: torch.device | str,
    *,
    res: float,
    free_threshold: float,
    occupied_threshold: float,
    lethal_radius: float,
    soft_radii: list[float] | tuple[float, ...],
    soft_cost: float,
    near_d2: int,
    min_cluster: int,
    utility_weight: float,
    utility_cap: float,
    method: WavefrontMethod = "auto",
    max_rounds: int = 200,
    block: int | None = None,
  ):
    wp.init()
    dev = torch.device(device)
    self.device, self.n, self.h, self.w = dev, n, h, w
    self.method = resolve_method(method, dev)
    self.res, self.ft, self.ot = float(res), float(free_threshold), float(occupied_threshold)
    self.lethal_d2 = disk_d2(lethal_radius)
    self.soft_d2 = [disk_d2(r) for r in soft_radii]
    self.reach = int(math.isqrt(max([self.lethal_d2, 0, *self.soft_d2])))
    self.soft_cost, self.near_d2 = float(soft_cost), int(near_d2)
    self.min_cluster, self.utility_weight, self.utility_cap = int(min_cluster), float(utility_weight), float(utility_cap)
    self.max_rounds = max_rounds
    self.block = block if block is not None else (1 if dev.type == "cuda" else w)
    """Columns per thread of the cell kernels: a thread per cell on CUDA, per row on the CPU (where
    every thread costs a call); tests set 1 on the CPU to run the CUDA decomposition."""
    self.cost = torch.full((n, h, w), math.inf, device=dev)
    self.field = torch.full((n, h, w), math.inf, device=dev)
    self.box = torch.tensor([[h, -1, w, -1]] * n, dtype=torch.int32, device=dev)
    self.work = torch.zeros((n, h, w), dtype=torch.int32, device=dev)
    self.lab = torch.full((n, h * w), -1, dtype=torch.int32, device=dev)
    self.size = torch.zeros((n, h * w), dtype=torch.int32, device=dev)
    self.has = torch.zeros(n, dtype=torch.int32, device=dev)
    self._soft = torch.tensor([*self.soft_d2, -1], dtype=torch.int32, device=dev)  # a spare entry: never empty
    self.heap = None
    if self.method == "dijkstra":
      self.heap = tuple(torch.zeros((n, h * w), dtype=t, device=dev) for t in (torch.float32, torch.int32, torch.int32))
    self._changed = torch.zeros(n, dtype=torch.int32, device=dev)
    self.rounds = 0
    """Sweeping rounds of the last wavefront (0 with Dijkstra)."""
    self._wp = {k: wp.from_torch(getattr(self, k)) for k in ("cost", "field", "box", "work", "lab", "size", "has", "_soft", "_changed")}
    self._wp_heap = [wp.from_torch(t) for t in self.heap] if self.heap is not None else None

  def reset(self, worlds: torch.Tensor | None = None) -> None:
    """Back to no known cell: every world (a new episode of all), or the ``worlds`` of an (N,) bool
    mask."""
    if worlds is None:
      worlds = torch.ones(self.n, dtype=torch.bool, device=self.device)
    m = worlds.to(self.device, torch.bool)
    for t, v in ((self.cost, math.inf), (self.field, math.inf), (self.lab, -1), (self.size, 0)):
      t.masked_fill_(m.view(-1, *([1] * (t.dim() - 1))), v)
    empty = torch.tensor([self.h, -1, self.w, -1], dtype=torch.int32, device=self.device)
    self.box.copy_(torch.where(m[:, None], empty, self.box))

  def _run(self, kernel, dim, inputs) -> None:
    _launch(kernel, dim, inputs, self.device)

  def _rows(self) -> tuple[tuple[int, int, int], int]:
    """Launch dims and columns per thread (``block``) of the cell kernels."""
    return (self.n, self.h, (self.w + self.block - 1) // self.block), self.block

  def plan(self, lo: torch.Tensor, cells: torch.Tensor, blocked: torch.Tensor, need: torch.Tensor) -> torch.Tensor:
    """All stages for the ``need`` worlds on the log-odds grid ``lo`` (N, H, W), robot cells ``cells``
    (N, 2) and excluded cells ``blocked`` (N, H, W) bool: ``cost`` and ``field`` updated; returns
    (N,) bool, whether each ``need`` world has a frontier source (False for the others)."""
    wlo = wp.from_torch(lo.float().contiguous())
    wneed = wp.from_torch(need.to(self.device, torch.bool).contiguous())
    self.known_box(wlo, wneed)
    self.costmap(wlo, wneed)
    has = self.sources(wlo, cells, blocked, wneed)
    self.wavefront(wneed)
    return has

  def known_box(self, wlo, wneed) -> None:
    dim, block = self._rows()
    self._run(_known_box_kernel, dim, [wlo, self.ft, self.ot, wneed, block, self._wp["box"]])

  def costmap(self, wlo, wneed) -> None:
    W = self._wp
    dim, block = self._rows()
    self._run(_column_distance_kernel, (dim[0], dim[2]), [wlo, self.ot, wneed, W["box"], self.reach + 1, block, W["work"]])
    inputs = [W["work"], wlo, self.ft, wneed, W["box"], block, self.reach, self.lethal_d2, W["_soft"], len(self.soft_d2)]
    inputs += [self.res, self.soft_cost, float(max(len(self.soft_d2), 1)), W["cost"]]
    self._run(_cost_kernel, dim, inputs)

  def sources(self, wlo, cells: torch.Tensor, blocked: torch.Tensor, wneed) -> torch.Tensor:
    W = self._wp
    self.has.zero_()
    wcells = wp.from_torch(cells.to(self.device, torch.int32).contiguous())
    wblocked = wp.from_torch(blocked.to(torch.bool).contiguous())
    dim, block = self._rows()
    self._run(_frontier_kernel, dim, [W["cost"], wlo, self.ft, self.ot, wblocked, wcells, self.near_d2, wneed, W["box"], block, W["lab"], W["size"]])
    self._cluster(wneed)
    inputs = [wneed, W["box"], block, W["lab"], W["size"], self.min_cluster, self.res, self.utility_weight, self.utility_cap, W["field"], W["has"]]
    self._run(_source_kernel, dim, inputs)
    return self.has > 0

  def _cluster(self, wneed) -> None:
    """Union-find over the labelled cells, then the cluster sizes at the roots."""
    dim, block = self._rows()
    W = self._wp
    self._run(_union_kernel, dim, [wneed, W["box"], block, self.w, W["lab"]])
    self._run(_count_kernel, dim, [wneed, W["box"], block, self.w, W["lab"], W["size"]])

  def wavefront(self, wneed) -> None:
    """The wavefront on ``field`` (holding the sources) in place."""
    W = self._wp
    if self.method == "dijkstra":
      self._run(_dijkstra_kernel, self.n, [W["cost"], wneed, W["box"], W["field"], *self._wp_heap])
      self.rounds = 0
      return
    for r in range(1, self.max_rounds + 1):
      self._changed.zero_()
      self._run(_sweep_rows_kernel, (self.n, self.h), [W["cost"], wneed, W["box"], W["field"], W["_changed"]])
      self._run(_sweep_cols_kernel, (self.n, self.w), [W["cost"], wneed, W["box"], W["field"], W["_changed"]])
      self.rounds = r
      if not bool(self._changed.any()):  # host sync: one per round
        break


# --- whole-grid functions (tests, the legacy planner) ----------------------------------------------


def _whole(n: int, h: int, w: int, device, method: WavefrontMethod = "auto", **kw) -> GridPlanner:
  args = dict(res=1.0, free_threshold=0.0, occupied_threshold=0.0, lethal_radius=-1.0, soft_radii=(), soft_cost=0.0)
  args.update(near_d2=-1, min_cluster=1, utility_weight=0.0, utility_cap=0.0)
  args.update(kw)
  pl = GridPlanner(n, h, w, device, method=method, **args)  # block from kw, if any
  pl.box.copy_(torch.tensor([[0, h - 1, 0, w - 1]] * n, dtype=torch.int32))
  return pl


def _need_wp(need: torch.Tensor | None, n: int, device) -> wp.array:
  t = torch.ones(n, dtype=torch.bool, device=device) if need is None else need.to(device, torch.bool).contiguous()
  return wp.from_torch(t)


def obstacle_cost(
  lo: torch.Tensor,
  free_threshold: float,
  occupied_threshold: float,
  res: float,
  lethal_radius: float,
  soft_radii: list[float] | tuple[float, ...],
  soft_cost: float,
) -> torch.Tensor:
  """Traversal cost (N, H, W) float32, metres per cell crossed straight, from a log-odds grid ``lo``
  (free: lo < -free_threshold, occupied: lo > occupied_threshold): +inf on cells that are not free
  or lie within ``lethal_radius`` (cells) of an occupied cell, else res * (1 + soft_cost * k /
  len(soft_radii)) with k the number of ``soft_radii`` (cells) within which an occupied cell lies
  (``GridPlanner.costmap`` on the whole grid)."""
  n, h, w = lo.shape
  pl = _whole(
    n,
    h,
    w,
    lo.device,
    res=res,
    free_threshold=free_threshold,
    occupied_threshold=occupied_threshold,
    lethal_radius=lethal_radius,
    soft_radii=soft_radii,
    soft_cost=soft_cost,
  )
  pl.costmap(wp.from_torch(lo.float().contiguous()), _need_wp(None, n, lo.device))
  return pl.cost


def cluster_sizes(mask: torch.Tensor) -> torch.Tensor:
  """(N, H, W) int32: the number of cells of each True cell's 8-connected component of ``mask`` (0
  elsewhere), by the union-find of ``GridPlanner.sources`` (tests compare it with scipy.ndimage.label)."""
  wp.init()
  n, h, w = mask.shape
  dev = mask.device
  pl = _whole(n, h, w, dev)
  idx = torch.arange(h * w, dtype=torch.int32, device=dev).expand(n, -1)
  pl.lab.copy_(torch.where(mask.reshape(n, -1).to(torch.bool), idx, torch.full_like(idx, -1)))
  pl._cluster(_need_wp(None, n, dev))
  out = torch.empty((n, h, w), dtype=torch.int32, device=dev)
  dim, block = pl._rows()
  pl._run(_sizes_kernel, dim, [block, w, pl._wp["lab"], pl._wp["size"], wp.from_torch(out)])
  return out


def wavefront(
  src: torch.Tensor, cost: torch.Tensor, max_rounds: int = 200, method: WavefrontMethod = "auto", need: torch.Tensor | None = None
) -> torch.Tensor:
  """Multi-source shortest path costs on an 8-connected grid, batched: (N, H, W).

  ``src`` holds each source cell's initial value (+inf elsewhere), ``cost`` the cost of crossing one cell
  straight (+inf: not traversable; a diagonal move costs sqrt(2) times as much). ``method``:
  'dijkstra' (one thread per world, no host sync), 'sweep' (fast sweeping: each round relaxes every
  row left-to-right and back, then every column up and back, until a round changes nothing, one
  host check per round, at most ``max_rounds``) or 'auto' (Dijkstra on the CPU, sweeping on CUDA).
  Same fixed point as ``wavefront_reference``. Worlds outside ``need`` are returned as initialised.
  """
  n, h, w = src.shape
  pl = _whole(n, h, w, src.device, method=method, max_rounds=max_rounds)
  pl.cost.copy_(cost)
  pl.field.copy_(torch.where(torch.isfinite(cost), src, torch.full_like(src, math.inf)))
  pl.wavefront(_need_wp(need, n, src.device))
  return pl.field


def wavefront_reference(src: torch.Tensor, cost: torch.Tensor, max_iters: int | None = None, check_every: int = 16) -> torch.Tensor:
  """Multi-source shortest path costs on an 8-connected grid, batched: (N, H, W) (torch reference of ``wavefront``).

  ``src`` holds each source cell's initial value (+inf elsewhere), ``cost`` the cost of crossing one cell
  straight (+inf: not traversable; a diagonal move costs sqrt(2) times as much). Bellman-Ford relaxation
  d(x) = min(d(x), min_n d(n) + |x n| cost(x)) until nothing changes (checked every ``check_every``
  sweeps) or ``max_iters`` sweeps.
  """
  n, h, w = src.shape
  d = torch.where(torch.isfinite(cost), src, torch.full_like(src, math.inf))
  iters = max_iters if max_iters is not None else 2 * (h + w)
  lens = [c * cost for c in (1.0, math.sqrt(2.0))]
  for it in range(iters):
    p = F.pad(d, (1, 1, 1, 1), value=math.inf)
    best = d
    for (dy, dx), ln in zip(_NB, _NB_LEN):
      nb = p[:, 1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
      best = torch.minimum(best, nb + lens[0 if ln == 1.0 else 1])
    if (it + 1) % check_every == 0 and torch.equal(best, d):
      return best
    d = best
  return d
