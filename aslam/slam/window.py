"""Sliding-window pose graph: factors, Gauss-Newton on a block-tridiagonal Hessian, covariance.

Per env the window holds ``count`` <= L poses, index 0 the oldest. Factors (gtsam
conventions, see ``se2``):

- gauge on pose 0. ``anchor`` mode: PriorFactorPose2(prior_mean, prior_info^-1) (a weak
  prior at the estimate the pose had when it became the oldest). ``marginalize`` mode: the
  linear Gaussian left by marginalizing the poses that left the window, kept in gtsam's
  LinearContainerFactor form at its linearization point xbar = prior_mean:
  cost 1/2 d^T Lambda d + g^T d with d = Log(xbar^-1 x0), so it adds Lambda to H_00 and
  Lambda d + g to g_0.
- scan-match unary factors: PriorFactorPose2(meas_i, meas_cov_i) where meas_ok_i.
- odometry: BetweenFactorPose2(x_{i-1}, x_i, odo_i, odo_cov_i) for i >= 1.

The Hessian of the window is block tridiagonal (odometry links only neighbours), so one
forward elimination from the oldest to the newest pose gives both the Gauss-Newton step
(with back substitution) and the newest pose's marginal information S_{n-1} (the Schur
complement of all older poses): its covariance is S_{n-1}^-1, the last 3x3 block of H^-1.
All of it in float64.
"""

from __future__ import annotations

import warp as wp

from aslam.slam.se2 import adjoint, between, compose, expmap, inverse, logmap, right_jacobian_inv

MODE_ANCHOR = wp.constant(0)
MODE_MARGINALIZE = wp.constant(1)


@wp.func
def _sym_inv(a: wp.mat33d) -> wp.mat33d:
  inv = wp.inverse(a)
  return wp.float64(0.5) * (inv + wp.transpose(inv))


@wp.func
def _prior_lin(x: wp.vec3d, mean: wp.vec3d, info: wp.mat33d, h: wp.mat33d, g: wp.vec3d):
  """PriorFactorPose2: r = Log(mean^-1 x), J = Jr^-1(r); returns (H + J'WJ, g + J'Wr, cost)."""
  r = logmap(between(mean, x))
  j = right_jacobian_inv(r)
  jtw = wp.transpose(j) @ info
  return h + jtw @ j, g + jtw @ r, wp.float64(0.5) * wp.dot(r, info @ r)


@wp.func
def _between_lin(xp: wp.vec3d, x: wp.vec3d, odo: wp.vec3d, w: wp.mat33d):
  """BetweenFactorPose2: r = Log(odo^-1 xp^-1 x), J1 = -Jr^-1(r) Ad(d^-1), J2 = Jr^-1(r) with
  d = xp^-1 x; returns (J1'WJ1, J1'WJ2, J2'WJ2, J1'Wr, J2'Wr, cost)."""
  dd = between(xp, x)
  r = logmap(between(odo, dd))
  jb = right_jacobian_inv(r)
  j1 = -(jb @ adjoint(inverse(dd)))
  j1tw = wp.transpose(j1) @ w
  j2tw = wp.transpose(jb) @ w
  return j1tw @ j1, j1tw @ jb, j2tw @ jb, j1tw @ r, j2tw @ r, wp.float64(0.5) * wp.dot(r, w @ r)


@wp.kernel
def linearize_kernel(
  # Model:
  mode: int,
  # Data in:
  count_in: wp.array[int],
  pose_in: wp.array2d[wp.vec3d],
  prior_mean_in: wp.array[wp.vec3d],
  prior_info_in: wp.array[wp.mat33d],
  prior_grad_in: wp.array[wp.vec3d],
  meas_in: wp.array2d[wp.vec3d],
  meas_info_in: wp.array2d[wp.mat33d],
  meas_ok_in: wp.array2d[int],
  odo_in: wp.array2d[wp.vec3d],
  odo_info_in: wp.array2d[wp.mat33d],
  # Data out:
  hd_out: wp.array2d[wp.mat33d],
  ho_out: wp.array2d[wp.mat33d],
  g_out: wp.array2d[wp.vec3d],
  cost_out: wp.array[wp.float64],
):
  """Block-tridiagonal H (diagonal hd, hd[i] = H_ii; ho[i] = H_{i-1,i}) and gradient g = J'Wr."""
  e = wp.tid()
  n = count_in[e]
  zero3 = wp.mat33d()
  cost = wp.float64(0.0)
  for i in range(n):
    hd_out[e, i] = zero3
    ho_out[e, i] = zero3
    g_out[e, i] = wp.vec3d()
  # gauge on the oldest pose
  x0 = pose_in[e, 0]
  h0 = wp.mat33d()
  g0 = wp.vec3d()
  if mode == MODE_ANCHOR:
    h0, g0, c0 = _prior_lin(x0, prior_mean_in[e], prior_info_in[e], h0, g0)
    cost += c0
  else:
    d = logmap(between(prior_mean_in[e], x0))
    lam = prior_info_in[e]
    gl = prior_grad_in[e]
    h0 = lam
    g0 = lam @ d + gl
    cost += wp.float64(0.5) * wp.dot(d, lam @ d) + wp.dot(gl, d)
  hd_out[e, 0] = h0
  g_out[e, 0] = g0
  for i in range(n):
    x = pose_in[e, i]
    if meas_ok_in[e, i] != 0:
      h, g, c = _prior_lin(x, meas_in[e, i], meas_info_in[e, i], hd_out[e, i], g_out[e, i])
      hd_out[e, i] = h
      g_out[e, i] = g
      cost += c
    if i > 0:
      h11, h12, h22, g1, g2, c = _between_lin(pose_in[e, i - 1], x, odo_in[e, i], odo_info_in[e, i])
      hd_out[e, i - 1] = hd_out[e, i - 1] + h11
      hd_out[e, i] = hd_out[e, i] + h22
      ho_out[e, i] = h12
      g_out[e, i - 1] = g_out[e, i - 1] + g1
      g_out[e, i] = g_out[e, i] + g2
      cost += c
  cost_out[e] = cost


@wp.kernel
def solve_kernel(
  # Model:
  damping: wp.float64,
  apply: int,
  # Data in:
  count_in: wp.array[int],
  hd_in: wp.array2d[wp.mat33d],
  ho_in: wp.array2d[wp.mat33d],
  g_in: wp.array2d[wp.vec3d],
  # Data out:
  s_out: wp.array2d[wp.mat33d],
  y_out: wp.array2d[wp.vec3d],
  pose_out: wp.array2d[wp.vec3d],
  cov_out: wp.array[wp.mat33d],
):
  """Solves (H + damping I) delta = -g by block forward elimination and back substitution.

  S_0 = H_00, y_0 = -g_0; S_i = H_ii - B_i' S_{i-1}^-1 B_i, y_i = -g_i - B_i' S_{i-1}^-1 y_{i-1}
  with B_i = H_{i-1,i}; then delta_{n-1} = S_{n-1}^-1 y_{n-1},
  delta_i = S_i^-1 (y_i - B_{i+1} delta_{i+1}). With ``apply`` the poses are retracted,
  x_i <- x_i * Exp(delta_i); cov_out gets S_{n-1}^-1 (the newest pose's marginal covariance
  of the damped system; call with damping 0 for the covariance of H itself).
  """
  e = wp.tid()
  n = count_in[e]
  eye = wp.identity(n=3, dtype=wp.float64)
  s_prev = hd_in[e, 0] + damping * eye
  y_prev = -g_in[e, 0]
  s_out[e, 0] = s_prev
  y_out[e, 0] = y_prev
  for i in range(1, n):
    b = ho_in[e, i]
    bt_sinv = wp.transpose(b) @ wp.inverse(s_prev)
    s_prev = hd_in[e, i] + damping * eye - bt_sinv @ b
    y_prev = -g_in[e, i] - bt_sinv @ y_prev
    s_out[e, i] = s_prev
    y_out[e, i] = y_prev
  cov_out[e] = _sym_inv(s_prev)
  if apply == 0:
    return
  delta = wp.inverse(s_prev) @ y_prev
  pose_out[e, n - 1] = compose(pose_out[e, n - 1], expmap(delta))
  for k in range(n - 1):
    i = n - 2 - k
    delta = wp.inverse(s_out[e, i]) @ (y_out[e, i] - ho_in[e, i + 1] @ delta)
    pose_out[e, i] = compose(pose_out[e, i], expmap(delta))


@wp.kernel
def advance_kernel(
  # Model:
  mode: int,
  window: int,
  anchor_info: wp.mat33d,
  odo_sd: wp.vec4d,
  # Data in:
  odom_in: wp.array2d[float],
  # Data in/out:
  count_io: wp.array[int],
  pose_io: wp.array2d[wp.vec3d],
  prior_mean_io: wp.array[wp.vec3d],
  prior_info_io: wp.array[wp.mat33d],
  prior_grad_io: wp.array[wp.vec3d],
  meas_io: wp.array2d[wp.vec3d],
  meas_info_io: wp.array2d[wp.mat33d],
  meas_ok_io: wp.array2d[int],
  odo_io: wp.array2d[wp.vec3d],
  odo_info_io: wp.array2d[wp.mat33d],
):
  """Appends the pose predicted by odometry; if the window is full, first drops the oldest.

  Dropping: ``anchor`` puts the weak anchor prior on the new oldest pose at its current
  estimate (the paper's gauge, no marginalization). ``marginalize`` forms the Schur
  complement of the old pose: with H_00, H_01, H_11' the Hessian blocks of the factors that
  touch the old pose x_0 (its gauge, its scan factor, the odometry to x_1) and g_0, g_1'
  their gradients at the current estimates, the new gauge on x_1 is
  Lambda = H_11' - H_01' H_00^-1 H_01, g = g_1' - H_01' H_00^-1 g_0, linearized at xbar = x_1.
  Odometry noise: sd_xy = a + b |(dx, dy)|, sd_theta = c + d |dtheta| (odo_sd = (a, b, c, d)).
  """
  e = wp.tid()
  n = count_io[e]
  if n >= window:
    x0 = pose_io[e, 0]
    x1 = pose_io[e, 1]
    if mode == MODE_ANCHOR:
      prior_mean_io[e] = x1
      prior_info_io[e] = anchor_info
      prior_grad_io[e] = wp.vec3d()
    else:
      # factors on x0 alone: gauge (linear container) + scan factor
      d = logmap(between(prior_mean_io[e], x0))
      h00 = prior_info_io[e]
      g0 = prior_info_io[e] @ d + prior_grad_io[e]
      if meas_ok_io[e, 0] != 0:
        h00, g0, c = _prior_lin(x0, meas_io[e, 0], meas_info_io[e, 0], h00, g0)
      # odometry x0 -> x1
      ha, h01, h11, ga, g1, c = _between_lin(x0, x1, odo_io[e, 1], odo_info_io[e, 1])
      h00 = h00 + ha
      g0 = g0 + ga
      k = wp.transpose(h01) @ wp.inverse(h00)
      lam = h11 - k @ h01
      prior_mean_io[e] = x1
      prior_info_io[e] = wp.float64(0.5) * (lam + wp.transpose(lam))
      prior_grad_io[e] = g1 - k @ g0
    for i in range(window - 1):
      pose_io[e, i] = pose_io[e, i + 1]
      meas_io[e, i] = meas_io[e, i + 1]
      meas_info_io[e, i] = meas_info_io[e, i + 1]
      meas_ok_io[e, i] = meas_ok_io[e, i + 1]
      odo_io[e, i] = odo_io[e, i + 1]
      odo_info_io[e, i] = odo_info_io[e, i + 1]
    n = window - 1
  u = wp.vec3d(wp.float64(odom_in[e, 0]), wp.float64(odom_in[e, 1]), wp.float64(odom_in[e, 2]))
  if not (wp.isfinite(u[0]) and wp.isfinite(u[1]) and wp.isfinite(u[2])):
    u = wp.vec3d()
  sxy = odo_sd[0] + odo_sd[1] * wp.sqrt(u[0] * u[0] + u[1] * u[1])
  sth = odo_sd[2] + odo_sd[3] * wp.abs(u[2])
  one = wp.float64(1.0)
  zero = wp.float64(0.0)
  pose_io[e, n] = compose(pose_io[e, n - 1], u)
  odo_io[e, n] = u
  odo_info_io[e, n] = wp.mat33d(one / (sxy * sxy), zero, zero, zero, one / (sxy * sxy), zero, zero, zero, one / (sth * sth))
  meas_ok_io[e, n] = 0
  count_io[e] = n + 1


@wp.kernel
def reset_window_kernel(
  # Model:
  anchor_info: wp.mat33d,
  # Data in:
  mask_in: wp.array[int],
  pose_in: wp.array2d[float],
  # Data out:
  count_out: wp.array[int],
  pose_out: wp.array2d[wp.vec3d],
  prior_mean_out: wp.array[wp.vec3d],
  prior_info_out: wp.array[wp.mat33d],
  prior_grad_out: wp.array[wp.vec3d],
  meas_ok_out: wp.array2d[int],
  cov_out: wp.array[wp.mat33d],
):
  """A window of one pose at the given start pose, gauged by the anchor prior."""
  e = wp.tid()
  if mask_in[e] == 0:
    return
  x = wp.vec3d(wp.float64(pose_in[e, 0]), wp.float64(pose_in[e, 1]), wp.float64(pose_in[e, 2]))
  count_out[e] = 1
  pose_out[e, 0] = x
  prior_mean_out[e] = x
  prior_info_out[e] = anchor_info
  prior_grad_out[e] = wp.vec3d()
  for i in range(meas_ok_out.shape[1]):
    meas_ok_out[e, i] = 0
  cov_out[e] = wp.inverse(anchor_info)


@wp.kernel
def newest_pose_kernel(count_in: wp.array[int], pose_in: wp.array2d[wp.vec3d], newest_out: wp.array[wp.vec3d]):
  e = wp.tid()
  newest_out[e] = pose_in[e, count_in[e] - 1]


@wp.kernel
def reset_aux_kernel(mask_in: wp.array[int], map_ready_out: wp.array[int], degenerate_out: wp.array[int], quality_out: wp.array[float]):
  e = wp.tid()
  if mask_in[e] != 0:
    map_ready_out[e] = 0
    degenerate_out[e] = 0
    quality_out[e] = 0.0
