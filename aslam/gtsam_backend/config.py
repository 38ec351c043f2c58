"""Configuration of the gtsam external SLAM (no torch import: the worker processes load it)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from aslam.gtsam_backend.icp import IcpConfig

__all__ = ["GtsamSlamConfig", "PAPER_ODOM_SIGMA", "SIM_ODOM_SIGMA"]

PAPER_ODOM_SIGMA = (0.10, 0.30, 0.10, 0.30)
"""The paper's release odometry noise, sd = 0.10 + 0.30 |increment| for xy and yaw (very conservative)."""
SIM_ODOM_SIGMA = (0.001, 0.02, 0.001, 0.02)
"""BatchSim's actual odometry noise (SimConfig.odom_noise)."""


@dataclass(frozen=True)
class GtsamSlamConfig:
  # --- sensor --------------------------------------------------------------------------------
  min_range: float = 0.1
  """Readings <= min_range are invalid (too close to measure)."""
  max_range: float = 10.0
  """Readings >= max_range are "no return"."""
  # --- noise models ----------------------------------------------------------------------------
  odom_sigma: tuple[float, float, float, float] = (0.002, 0.04, 0.002, 0.04)
  """Odometry sd per control step: (xy base m, xy per metre travelled, yaw base rad, yaw per rad
  turned), i.e. sd_xy = a + b |(dx, dy)|, sd_yaw = c + d |dtheta|. The default is twice the
  simulator's noise (SIM_ODOM_SIGMA); PAPER_ODOM_SIGMA is the paper's."""
  prior_sigma: tuple[float, float] = (0.001, 0.001)
  """sd (m, rad) of the prior on the reset pose, which the caller knows."""
  icp: IcpConfig = field(default_factory=IcpConfig)
  """Scan matcher settings, its covariance model included."""
  # --- keyframes -------------------------------------------------------------------------------
  keyframe_distance: float = 0.2
  """A new keyframe once the robot travelled this far (m) since the last one ..."""
  keyframe_rotation: float = 0.25
  """... or turned this much (rad) ..."""
  keyframe_max_steps: int = 20
  """... or after this many steps (0: no limit; 1: every step is a keyframe)."""
  # --- sequential scan matching ----------------------------------------------------------------
  seq_submap: int = 1
  """Previous keyframes whose scans form the target of the sequential match (1: scan-to-scan)."""
  seq_min_fitness: float = 0.5
  """Sequential match accepted when its fitness reaches this ..."""
  seq_chi2_gate: float = 16.27
  """... and its disagreement with odometry passes this chi-square gate (3 dof, 99.9 %)."""
  # --- loop closure ----------------------------------------------------------------------------
  loop_closure: bool = True
  loop_radius: float = 1.5
  """Candidates: older keyframes whose estimate lies within this distance (m) ..."""
  loop_max_heading: float = math.pi / 2
  """... and heading difference (rad): a 180 degree lidar must face the same way to overlap ..."""
  loop_min_travel: float = 4.0
  """... and that lie at least this far back along the travelled path (m)."""
  loop_max_checks: int = 2
  """ICP verifications per keyframe at most (nearest candidates first): the per-step cost cap."""
  loop_cooldown: int = 3
  """Keyframes after an accepted closure before searching again."""
  loop_submap: int = 2
  """The candidate's target is its scan plus this many keyframes either side."""
  loop_min_fitness: float = 0.7
  """Verification: fitness at least this ..."""
  loop_max_rmse: float = 0.03
  """... inlier point-to-line RMS at most this (m) ..."""
  loop_max_correction: tuple[float, float] = (1.0, 0.5)
  """... correction of the current relative estimate at most this (m, rad) ..."""
  loop_max_sd: tuple[float, float] = (0.05, 0.03)
  """... and the match well constrained: largest sd at most this (m for xy, rad for yaw)."""
  loop_cov_scale: float = 4.0
  """Variance inflation of a loop-closure match's ICP covariance: scans far apart in time see
  the walls from farther apart than consecutive keyframes, which biases sparse point-to-line
  matching beyond what the Hessian says (first closure of a lap, 6 seeds: NEES 0.5-19 at 1x, 0.1-4.7 at 4x)."""
  loop_extra_updates: int = 1
  """Extra iSAM2 iterations after a loop closure (relinearization after a large correction)."""
  # --- iSAM2 -----------------------------------------------------------------------------------
  relinearize_threshold: float = 0.01
  relinearize_skip: int = 1
  keep_graph: bool = True
  """Keep a copy of every factor (for batch comparisons and export); O(1) per factor."""
  # --- workers ---------------------------------------------------------------------------------
  num_workers: int | None = None
  """Worker processes; None: min(num_envs, os.cpu_count()); 0: run in the calling process."""
  start_method: str = "spawn"
  """multiprocessing start method: 'spawn' is safe with a CUDA or multi-threaded parent."""
  start_timeout_s: float = 120.0
  """Time for a worker to start (imports) and report ready."""
  step_timeout_s: float = 60.0
  """Default per-call timeout of step/reset; past it, GtsamTimeout."""

  def __post_init__(self):
    if not 0 < self.min_range < self.max_range:
      raise ValueError(f"need 0 < min_range < max_range, got {self.min_range}, {self.max_range}")
    a, b, c, d = self.odom_sigma
    if a <= 0 or c <= 0 or b < 0 or d < 0:
      raise ValueError(f"odom_sigma needs positive base terms and non-negative slopes, got {self.odom_sigma}")
    if min(self.prior_sigma) <= 0:
      raise ValueError(f"prior_sigma must be positive, got {self.prior_sigma}")
    if self.keyframe_max_steps < 0 or self.seq_submap < 1 or self.loop_max_checks < 0 or self.loop_submap < 0:
      raise ValueError("keyframe_max_steps, loop_max_checks, loop_submap must be >= 0 and seq_submap >= 1")
    if self.num_workers is not None and self.num_workers < 0:
      raise ValueError(f"num_workers must be None or >= 0, got {self.num_workers}")
    if self.start_method not in ("spawn", "forkserver", "fork"):
      raise ValueError(f"start_method must be spawn, forkserver or fork, got {self.start_method!r}")
