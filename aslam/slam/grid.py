"""Per-env 2D log-odds occupancy grid: beam traversal integration.

Grid: ``logodds`` (N, H, W) float32; cell (i, j) (row i along y, column j along x) covers
[origin + (j, i) * res, origin + (j + 1, i + 1) * res). Integration of one scan from the
optimized newest pose, beam by beam (one thread per beam): the cells the beam crosses
(Amanatides-Woo traversal) get ``weight * miss``, the end cell ``weight * hit``; a no-return
beam (range >= max_range) frees cells up to max_range and marks none; beams at or below
min_range, or NaN, are skipped. Values are clamped to [-clamp, clamp]: beams update cells
concurrently with atomic adds, each then removes the part of its own increment that
overshot the clamp, which is exact for same-sign concurrent updates.
"""

from __future__ import annotations

import warp as wp


@wp.func
def lidar_origin(x: float, y: float, th: float, mount: wp.vec3) -> wp.vec2:
  c = wp.cos(th)
  s = wp.sin(th)
  return wp.vec2(x + c * mount[0] - s * mount[1], y + s * mount[0] + c * mount[1])


@wp.struct
class CellWalk:
  """State of an Amanatides-Woo traversal of a grid (coordinates in cells)."""

  cx: int
  cy: int
  step_x: int
  step_y: int
  tdx: float
  """Ray length (in cells) between two x cell boundaries."""
  tdy: float
  tmx: float
  """Ray length (in cells) to the next x cell boundary."""
  tmy: float


@wp.func
def cell_walk(gx: float, gy: float, dx: float, dy: float) -> CellWalk:
  """A traversal from grid point (gx, gy) along the unit direction (dx, dy)."""
  wk = CellWalk()
  wk.cx = int(wp.floor(gx))
  wk.cy = int(wp.floor(gy))
  wk.step_x = 1
  if dx < 0.0:
    wk.step_x = -1
  wk.step_y = 1
  if dy < 0.0:
    wk.step_y = -1
  big = 1.0e30
  wk.tdx = big
  wk.tdy = big
  wk.tmx = big
  wk.tmy = big
  if wp.abs(dx) > 1.0e-9:
    wk.tdx = wp.abs(1.0 / dx)
    nx = float(wk.cx + 1) - gx
    if dx < 0.0:
      nx = gx - float(wk.cx)
    wk.tmx = nx * wk.tdx
  if wp.abs(dy) > 1.0e-9:
    wk.tdy = wp.abs(1.0 / dy)
    ny = float(wk.cy + 1) - gy
    if dy < 0.0:
      ny = gy - float(wk.cy)
    wk.tmy = ny * wk.tdy
  return wk


@wp.func
def cell_walk_next(wk: CellWalk) -> CellWalk:
  """The traversal moved into the next cell the ray enters."""
  out = wk
  if wk.tmx < wk.tmy:
    out.tmx = wk.tmx + wk.tdx
    out.cx = wk.cx + wk.step_x
  else:
    out.tmy = wk.tmy + wk.tdy
    out.cy = wk.cy + wk.step_y
  return out


@wp.func
def _add_clamped(logodds: wp.array3d[float], e: int, i: int, j: int, delta: float, clamp: float):
  old = wp.atomic_add(logodds, e, i, j, delta)
  new = old + delta
  if delta > 0.0 and new > clamp:
    wp.atomic_add(logodds, e, i, j, -wp.min(delta, new - clamp))
  elif delta < 0.0 and new < -clamp:
    wp.atomic_add(logodds, e, i, j, wp.min(-delta, -clamp - new))


@wp.kernel
def integrate_kernel(
  # Model:
  angles: wp.array[float],
  mount: wp.vec3,
  rmin: float,
  rmax: float,
  origin: wp.vec2,
  res: float,
  hit: float,
  miss: float,
  clamp: float,
  free_margin: float,
  # Data in:
  ranges_in: wp.array2d[float],
  pose_in: wp.array[wp.vec3d],
  weight_in: wp.array[float],
  # Data out:
  logodds_out: wp.array3d[float],
):
  e, b = wp.tid()
  w = weight_in[e]
  r = ranges_in[e, b]
  if w <= 0.0 or not (r > rmin):
    return
  is_hit = r < rmax
  if not is_hit:
    r = rmax
  p = pose_in[e]
  th = float(p[2])
  o = lidar_origin(float(p[0]), float(p[1]), th, mount)
  a = th + angles[b]
  dx = wp.cos(a)
  dy = wp.sin(a)
  # grid coordinates in cells
  gx = (o[0] - origin[0]) / res
  gy = (o[1] - origin[1]) / res
  h = logodds_out.shape[1]
  wd = logodds_out.shape[2]
  end_x = int(wp.floor(gx + r * dx / res))
  end_y = int(wp.floor(gy + r * dy / res))
  wk = cell_walk(gx, gy, dx, dy)
  max_cells = int(r / res) * 2 + 4
  # a hit frees only the cells the beam leaves at least ``free_margin`` (cells) before its end:
  # at grazing incidence a beam crosses the corners of wall cells just before it hits the wall,
  # and freeing them erodes the walls the matcher aligns to
  free_until = r / res
  if is_hit:
    free_until = r / res - free_margin
  for _ in range(max_cells):
    if wk.cx == end_x and wk.cy == end_y:
      break
    if wp.min(wk.tmx, wk.tmy) > free_until:
      break
    if wk.cx >= 0 and wk.cy >= 0 and wk.cx < wd and wk.cy < h:
      _add_clamped(logodds_out, e, wk.cy, wk.cx, w * miss, clamp)
    wk = cell_walk_next(wk)
  if is_hit and end_x >= 0 and end_y >= 0 and end_x < wd and end_y < h:
    _add_clamped(logodds_out, e, end_y, end_x, w * hit, clamp)


@wp.kernel
def clear_map_kernel(mask_in: wp.array[int], logodds_out: wp.array3d[float]):
  """One thread per (env, row): a masked-off env costs one read per row, not per cell (this
  runs at every auto-reset with a mostly-zero mask)."""
  e, i = wp.tid()
  if mask_in[e] == 0:
    return
  for j in range(logodds_out.shape[2]):
    logodds_out[e, i, j] = 0.0


@wp.kernel
def map_variance_kernel(
  # Model:
  angles: wp.array[float],
  mount: wp.vec3,
  rmin: float,
  rmax: float,
  origin: wp.vec2,
  res: float,
  hit: float,
  # Data in:
  ranges_in: wp.array2d[float],
  pose_in: wp.array[wp.vec3d],
  cov_in: wp.array[wp.mat33d],
  weight_in: wp.array[float],
  logodds_in: wp.array3d[float],
  # Data in/out:
  mapvar_io: wp.array3d[float],
):
  """The map's own position uncertainty (``SlamConfig.map_var_scale > 0``), after ``integrate_kernel``:
  each hit cell's variance moves towards the position variance of the pose that mapped it,
  v = (Sigma_xx + Sigma_yy) / 2, by the hit's share of the cell's evidence,
  mapvar += a (v - mapvar) with a = w hit / max(l, w hit). Concurrent hits on one cell blend in
  some order (an estimate, not a sum)."""
  e, b = wp.tid()
  w = weight_in[e]
  r = ranges_in[e, b]
  if w <= 0.0 or not (r > rmin and r < rmax):
    return
  p = pose_in[e]
  th = float(p[2])
  o = lidar_origin(float(p[0]), float(p[1]), th, mount)
  a = th + angles[b]
  ex = int(wp.floor((o[0] + r * wp.cos(a) - origin[0]) / res))
  ey = int(wp.floor((o[1] + r * wp.sin(a) - origin[1]) / res))
  if ex < 0 or ey < 0 or ex >= logodds_in.shape[2] or ey >= logodds_in.shape[1]:
    return
  c = cov_in[e]
  v = 0.5 * float(c[0, 0] + c[1, 1])
  inc = w * hit
  alpha = wp.clamp(inc / wp.max(logodds_in[e, ey, ex], inc), 0.0, 1.0)
  m = mapvar_io[e, ey, ex]
  mapvar_io[e, ey, ex] = m + alpha * (v - m)
