"""Correlative scan matching against the per-env log-odds map, coarse to fine.

Score of a candidate pose c: the mean, over the used beams (every ``stride``-th beam with a
real return), of the occupancy probability p = sigmoid(l) of the map, bilinearly
interpolated at the beam's endpoint c * (mount + r (cos a, sin a)). Normalized score
s = clip(2 mean_p - 1, 0, 1): 0 on an unknown (l = 0) or free map, 1 when every endpoint
lands on a confidently occupied cell. (Leaving endpoints on unknown cells out of the mean, so
that a candidate shifted back along a corridor gains nothing from pulling newly seen wall
onto mapped cells, made env2 worse: ATE 0.15-0.3 m instead of 0.02-0.03 m on recorded runs.)

Coarse level: the full (nx, ny, nt) grid of world-frame offsets around the prediction
(default +-0.5 m in 7 steps per axis, +-0.5 rad in 9 steps: 441 candidates). It gives
- the best candidate and its score s_best;
- the second best s_2nd among candidates that are not neighbours of the best (a distinct
  mode: the ambiguity of the match), margin m = s_best - s_2nd;
- the spread covariance of the candidates weighted by exp((s_k - s_best) / T) (Olson's
  correlative covariance with temperature T): long along a featureless corridor.
Exact ties go to the candidate nearest the prediction.
Fine levels: 3 x 3 x 3 candidates around the current best at a third of the previous step.
"""

from __future__ import annotations

import warp as wp

from aslam.slam.grid import lidar_origin


@wp.func
def _bilinear_cell(gx: float, gy: float):
  """Lower-left cell (ix, iy) of the 2x2 cells around grid coordinates (gx, gy) (cell centres at
  integer + 0.5) and the interpolation weights (tx, ty) in [0, 1)."""
  fx = gx - 0.5
  fy = gy - 0.5
  ix = int(wp.floor(fx))
  iy = int(wp.floor(fy))
  return ix, iy, fx - float(ix), fy - float(iy)


@wp.func
def occupancy(logodds: wp.array3d[float], e: int, gx: float, gy: float) -> float:
  """Bilinear occupancy probability at grid coordinates (gx, gy) in cells (cell centres at
  integer + 0.5); 0.5 outside the grid."""
  ix, iy, tx, ty = _bilinear_cell(gx, gy)
  if ix < 0 or iy < 0 or ix + 1 >= logodds.shape[2] or iy + 1 >= logodds.shape[1]:
    return 0.5
  p00 = 1.0 / (1.0 + wp.exp(-logodds[e, iy, ix]))
  p01 = 1.0 / (1.0 + wp.exp(-logodds[e, iy, ix + 1]))
  p10 = 1.0 / (1.0 + wp.exp(-logodds[e, iy + 1, ix]))
  p11 = 1.0 / (1.0 + wp.exp(-logodds[e, iy + 1, ix + 1]))
  return (1.0 - ty) * ((1.0 - tx) * p00 + tx * p01) + ty * ((1.0 - tx) * p10 + tx * p11)


@wp.func
def occupancy_nearest(logodds: wp.array3d[float], e: int, gx: float, gy: float) -> float:
  """Occupancy probability of the cell containing grid coordinates (gx, gy); 0.5 outside the grid.
  One read and one exp instead of bilinear's four: the coarse level's steps span 1.7 cells."""
  ix = int(wp.floor(gx))
  iy = int(wp.floor(gy))
  if ix < 0 or iy < 0 or ix >= logodds.shape[2] or iy >= logodds.shape[1]:
    return 0.5
  return 1.0 / (1.0 + wp.exp(-logodds[e, iy, ix]))


@wp.func
def scan_score(
  logodds: wp.array3d[float],
  e: int,
  ranges: wp.array2d[float],
  angles: wp.array[float],
  mount: wp.vec3,
  stride: int,
  rmin: float,
  rmax: float,
  origin: wp.vec2,
  inv_res: float,
  nearest: int,
  x: float,
  y: float,
  th: float,
) -> float:
  o = lidar_origin(x, y, th, mount)
  total = float(0.0)
  used = int(0)
  for b in range(0, angles.shape[0], stride):
    r = ranges[e, b]
    if r > rmin and r < rmax:
      a = th + angles[b]
      px = o[0] + r * wp.cos(a)
      py = o[1] + r * wp.sin(a)
      gx = (px - origin[0]) * inv_res
      gy = (py - origin[1]) * inv_res
      if nearest != 0:
        total += occupancy_nearest(logodds, e, gx, gy)
      else:
        total += occupancy(logodds, e, gx, gy)
      used += 1
  if used == 0:
    return 0.0
  return wp.clamp(2.0 * total / float(used) - 1.0, 0.0, 1.0)


@wp.kernel
def count_beams_kernel(
  # Model:
  stride: int,
  rmin: float,
  rmax: float,
  # Data in:
  ranges_in: wp.array2d[float],
  # Data out:
  used_out: wp.array[int],
):
  """Beams with a real return among those the matcher uses (NaN and out-of-range excluded)."""
  e = wp.tid()
  n = int(0)
  for b in range(0, ranges_in.shape[1], stride):
    r = ranges_in[e, b]
    if r > rmin and r < rmax:
      n += 1
  used_out[e] = n


@wp.kernel
def coarse_scores_kernel(
  # Model:
  angles: wp.array[float],
  mount: wp.vec3,
  stride: int,
  rmin: float,
  rmax: float,
  origin: wp.vec2,
  inv_res: float,
  nearest: int,
  dims: wp.vec3i,
  step: wp.vec3,
  # Data in:
  logodds_in: wp.array3d[float],
  ranges_in: wp.array2d[float],
  center_in: wp.array[wp.vec3d],
  # Data out:
  scores_out: wp.array2d[float],
):
  """scores_out[e, k] for candidate k = (it * ny + iy) * nx + ix, offsets centred on 0; ``nearest``
  != 0 reads the cell containing each endpoint instead of interpolating."""
  e, k = wp.tid()
  nx = dims[0]
  ny = dims[1]
  ix = k % nx
  iy = (k / nx) % ny
  it = k / (nx * ny)
  c = center_in[e]
  x = float(c[0]) + (float(ix) - 0.5 * float(nx - 1)) * step[0]
  y = float(c[1]) + (float(iy) - 0.5 * float(ny - 1)) * step[1]
  th = float(c[2]) + (float(it) - 0.5 * float(dims[2] - 1)) * step[2]
  scores_out[e, k] = scan_score(logodds_in, e, ranges_in, angles, mount, stride, rmin, rmax, origin, inv_res, nearest, x, y, th)


@wp.kernel
def coarse_select_kernel(
  # Model:
  dims: wp.vec3i,
  step: wp.vec3,
  temperature: float,
  # Data in:
  scores_in: wp.array2d[float],
  center_in: wp.array[wp.vec3d],
  # Data out:
  best_out: wp.array[wp.vec3d],
  stats_out: wp.array[wp.vec3],
  spread_out: wp.array[wp.mat33d],
):
  """Best candidate, (s_best, s_2nd, unused) and the weighted spread covariance (world frame)."""
  e = wp.tid()
  nx = dims[0]
  ny = dims[1]
  nt = dims[2]
  ncand = nx * ny * nt
  # best candidate; exact ties (a featureless direction) go to the candidate nearest the
  # prediction, so an ambiguous match does not pull the pose to the edge of the window
  kbest = int(0)
  sbest = float(-1.0)
  dbest = int(1 << 30)
  for k in range(ncand):
    s = scores_in[e, k]
    cx = 2 * (k % nx) - (nx - 1)
    cy = 2 * ((k / nx) % ny) - (ny - 1)
    ct = 2 * (k / (nx * ny)) - (nt - 1)
    d = cx * cx + cy * cy + ct * ct
    if s > sbest or (s == sbest and d < dbest):
      sbest = s
      kbest = k
      dbest = d
  bx = kbest % nx
  by = (kbest / nx) % ny
  bt = kbest / (nx * ny)
  s2 = float(0.0)
  wsum = float(0.0)
  m = wp.vec3()
  mm = wp.mat33()
  for k in range(ncand):
    s = scores_in[e, k]
    ix = k % nx
    iy = (k / nx) % ny
    it = k / (nx * ny)
    if wp.abs(ix - bx) > 1 or wp.abs(iy - by) > 1 or wp.abs(it - bt) > 1:
      s2 = wp.max(s2, s)
    off = wp.vec3(
      (float(ix) - 0.5 * float(nx - 1)) * step[0],
      (float(iy) - 0.5 * float(ny - 1)) * step[1],
      (float(it) - 0.5 * float(nt - 1)) * step[2],
    )
    w = wp.exp((s - sbest) / temperature)
    wsum += w
    m += w * off
    mm += w * wp.outer(off, off)
  m = m / wsum
  cov = mm / wsum - wp.outer(m, m)
  c = center_in[e]
  best_out[e] = wp.vec3d(
    c[0] + wp.float64((float(bx) - 0.5 * float(nx - 1)) * step[0]),
    c[1] + wp.float64((float(by) - 0.5 * float(ny - 1)) * step[1]),
    c[2] + wp.float64((float(bt) - 0.5 * float(nt - 1)) * step[2]),
  )
  stats_out[e] = wp.vec3(wp.max(sbest, 0.0), s2, 0.0)
  spread_out[e] = wp.mat33d(cov)


@wp.kernel
def refine_kernel(
  # Model:
  angles: wp.array[float],
  mount: wp.vec3,
  stride: int,
  rmin: float,
  rmax: float,
  origin: wp.vec2,
  inv_res: float,
  step: wp.vec3,
  # Data in:
  logodds_in: wp.array3d[float],
  ranges_in: wp.array2d[float],
  center_in: wp.array[wp.vec3d],
  # Data out:
  scores_out: wp.array2d[float],
):
  """27 candidates at offsets {-1, 0, 1} * step around the current best."""
  e, k = wp.tid()
  ix = k % 3 - 1
  iy = (k / 3) % 3 - 1
  it = k / 9 - 1
  c = center_in[e]
  x = float(c[0]) + float(ix) * step[0]
  y = float(c[1]) + float(iy) * step[1]
  th = float(c[2]) + float(it) * step[2]
  scores_out[e, k] = scan_score(logodds_in, e, ranges_in, angles, mount, stride, rmin, rmax, origin, inv_res, 0, x, y, th)


@wp.kernel
def refine_select_kernel(
  # Model:
  step: wp.vec3,
  # Data in:
  scores_in: wp.array2d[float],
  # Data in/out:
  best_io: wp.array[wp.vec3d],
  stats_io: wp.array[wp.vec3],
):
  """Moves the best to the top refine candidate when it scores at least the centre."""
  e = wp.tid()
  kbest = int(13)  # the centre (0, 0, 0)
  sbest = scores_in[e, 13]
  for k in range(27):
    s = scores_in[e, k]
    if s > sbest:
      sbest = s
      kbest = k
  c = best_io[e]
  best_io[e] = wp.vec3d(
    c[0] + wp.float64(float(kbest % 3 - 1) * step[0]),
    c[1] + wp.float64(float((kbest / 3) % 3 - 1) * step[1]),
    c[2] + wp.float64(float(kbest / 9 - 1) * step[2]),
  )
  st = stats_io[e]
  stats_io[e] = wp.vec3(wp.max(st[0], sbest), st[1], st[2])


@wp.func
def occupancy_gradient(logodds: wp.array3d[float], e: int, gx: float, gy: float) -> wp.vec2:
  """Gradient of the bilinear occupancy probability (``occupancy``) w.r.t. grid coordinates
  (per cell), counting only cell pairs across a wall's surface (one free, one occupied: ``_edge``);
  zero outside the grid and where one of the four cells is unknown (|l| <= 0.1). The edge between a
  mapped wall and the unmapped cells beyond its end, or between wall cells of different evidence,
  is no wall: in a corridor it would pretend to observe the along-corridor position."""
  ix, iy, tx, ty = _bilinear_cell(gx, gy)
  if ix < 0 or iy < 0 or ix + 1 >= logodds.shape[2] or iy + 1 >= logodds.shape[1]:
    return wp.vec2(0.0, 0.0)
  l00 = logodds[e, iy, ix]
  l01 = logodds[e, iy, ix + 1]
  l10 = logodds[e, iy + 1, ix]
  l11 = logodds[e, iy + 1, ix + 1]
  if wp.min(wp.min(wp.abs(l00), wp.abs(l01)), wp.min(wp.abs(l10), wp.abs(l11))) <= 0.1:
    return wp.vec2(0.0, 0.0)
  p00 = 1.0 / (1.0 + wp.exp(-l00))
  p01 = 1.0 / (1.0 + wp.exp(-l01))
  p10 = 1.0 / (1.0 + wp.exp(-l10))
  p11 = 1.0 / (1.0 + wp.exp(-l11))
  return wp.vec2(
    (1.0 - ty) * _edge(l00, l01, p01 - p00) + ty * _edge(l10, l11, p11 - p10),
    (1.0 - tx) * _edge(l00, l10, p10 - p00) + tx * _edge(l01, l11, p11 - p01),
  )


@wp.func
def _edge(la: float, lb: float, dp: float) -> float:
  """A cell pair's occupancy difference where it crosses a wall's surface (one free, one occupied),
  else 0: two occupied cells of different evidence along a wall are no wall edge."""
  if la * lb < 0.0:
    return dp
  return 0.0


@wp.kernel
def gradient_information_kernel(
  # Model:
  angles: wp.array[float],
  mount: wp.vec3,
  stride: int,
  rmin: float,
  rmax: float,
  origin: wp.vec2,
  inv_res: float,
  grad_min: float,
  # Data in:
  logodds_in: wp.array3d[float],
  mapvar_in: wp.array3d[float],
  ranges_in: wp.array2d[float],
  best_in: wp.array[wp.vec3d],
  # Data out:
  info_out: wp.array[wp.mat33d],
  count_out: wp.array[int],
  mapvar_out: wp.array[wp.float64],
):
  """Point-to-wall information of the matched scan (``match_covariance='gradient'``): at the best
  pose, every used beam whose endpoint sees an occupancy gradient of at least ``grad_min`` (per
  cell) contributes j j' with j = (n_x, n_y, n . perp(p - t)) (world frame), n the unit gradient
  (the wall's normal), p the endpoint, t the pose's position: the Gauss-Newton information of unit
  point-to-wall residuals. Endpoints on flat map (free, unknown, the inside of a wall) carry no
  direction. ``count_out``: the contributing endpoints. ``mapvar_out``: the mean map variance
  (``grid.map_variance_kernel``) of the cells holding the contributing endpoints that the map
  holds as occupied (0 when ``mapvar_in`` has no cells: the term is off)."""
  e = wp.tid()
  c = best_in[e]
  x = float(c[0])
  y = float(c[1])
  th = float(c[2])
  o = lidar_origin(x, y, th, mount)
  h = wp.mat33d()
  m = int(0)
  track = mapvar_in.shape[1] > 1
  vsum = float(0.0)
  vn = int(0)
  for b in range(0, angles.shape[0], stride):
    r = ranges_in[e, b]
    if r > rmin and r < rmax:
      a = th + angles[b]
      px = o[0] + r * wp.cos(a)
      py = o[1] + r * wp.sin(a)
      g = occupancy_gradient(logodds_in, e, (px - origin[0]) * inv_res, (py - origin[1]) * inv_res)
      gn = wp.length(g)
      if gn >= grad_min:
        nx = g[0] / gn
        ny = g[1] / gn
        j = wp.vec3d(wp.float64(nx), wp.float64(ny), wp.float64(-nx * (py - y) + ny * (px - x)))
        h += wp.outer(j, j)
        m += 1
        if track:
          cx = int(wp.floor((px - origin[0]) * inv_res))
          cy = int(wp.floor((py - origin[1]) * inv_res))
          if cx >= 0 and cy >= 0 and cx < logodds_in.shape[2] and cy < logodds_in.shape[1]:
            if logodds_in[e, cy, cx] > 0.0:
              vsum += mapvar_in[e, cy, cx]
              vn += 1
  info_out[e] = h
  count_out[e] = m
  mv = wp.float64(0.0)
  if vn > 0:
    mv = wp.float64(vsum / float(vn))
  mapvar_out[e] = mv
