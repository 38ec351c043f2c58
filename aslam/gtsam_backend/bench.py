"""Cost per step of the gtsam external SLAM against trajectory length, on the synthetic
env1 world (synthetic.py): repeated laps around env1's block chain, so loop closures keep
coming as the history grows.

    python -m aslam.gtsam_backend.bench --laps 4            # one graph, in-process
    python -m aslam.gtsam_backend.bench --laps 1 --num-envs 4   # also GtsamSlam with workers

Timings are wall-clock of ``EnvGraph.step`` only (scans are ray-cast beforehand), and of
``GtsamSlam.step`` (all envs, inter-process transfer included) for the worker run.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import time
from dataclasses import dataclass

import numpy as np

from aslam import se2
from aslam.gtsam_backend import synthetic
from aslam.gtsam_backend.config import GtsamSlamConfig
from aslam.gtsam_backend.graph import EnvGraph
from aslam.gtsam_backend.slam import LIDAR_MOUNT, default_beam_angles

__all__ = ["GraphRun", "run_graph", "cost_table", "env1_rollout", "main"]


@dataclass
class GraphRun:
  step_ms: np.ndarray
  """(T,) wall time of each step (ms)."""
  keyframe: np.ndarray
  """(T,) whether the step added a keyframe."""
  loops: np.ndarray
  """(T,) loop closures accepted at the step."""
  poses: np.ndarray
  """(T, 3) returned poses."""
  covs: np.ndarray
  """(T, 3, 3) returned covariances."""
  graph: EnvGraph


def env1_rollout(laps: float, seed: int = 0) -> synthetic.SyntheticRun:
  """``laps`` laps of synthetic.ENV1_LOOP in env1, 128 beams, BatchSim-like noise."""
  world = synthetic.env1_world()
  start = np.array([-0.3, -3.3, 0.0])
  return synthetic.rollout(world, start, synthetic.ENV1_LOOP, default_beam_angles(), np.array(LIDAR_MOUNT), laps=laps, seed=seed)


def run_graph(ro: synthetic.SyntheticRun, cfg: GtsamSlamConfig | None = None) -> GraphRun:
  """Runs one EnvGraph over a rollout, timing each step."""
  g = EnvGraph(cfg or GtsamSlamConfig(), default_beam_angles(ro.scans.shape[1]), np.array(LIDAR_MOUNT))
  g.reset(ro.poses[0])
  n = len(ro.scans)
  ms, kf, lc = np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=int)
  poses, covs = np.zeros((n, 3)), np.zeros((n, 3, 3))
  for t in range(n):
    t0 = time.perf_counter()
    poses[t], covs[t], kf[t], lc[t] = g.step(ro.scans[t], ro.odom[t])
    ms[t] = 1e3 * (time.perf_counter() - t0)
  return GraphRun(ms, kf, lc, poses, covs, g)


def ate(poses: np.ndarray, gt: np.ndarray) -> float:
  """RMS of the position error (m), no alignment (``aslam.metrics.ate_rmse``)."""
  from aslam.metrics import ate_rmse

  return ate_rmse(gt, poses)


def cost_table(run: GraphRun, bin_steps: int = 500) -> str:
  """Markdown table of the step cost per bin of trajectory length."""
  rows = [
    "| steps | keyframes at bin end | loop closures in bin | mean ms/step | p50 | p99 | max | mean ms per keyframe step |",
    "|---|---|---|---|---|---|---|---|",
  ]
  kf_total = np.cumsum(run.keyframe)
  for lo in range(0, len(run.step_ms), bin_steps):
    hi = min(lo + bin_steps, len(run.step_ms))
    ms, kf = run.step_ms[lo:hi], run.keyframe[lo:hi]
    kf_ms = ms[kf].mean() if kf.any() else float("nan")
    rows.append(
      f"| {lo}-{hi} | {kf_total[hi - 1] + 1} | {run.loops[lo:hi].sum()} | {ms.mean():.2f} | {np.percentile(ms, 50):.2f} | "
      f"{np.percentile(ms, 99):.2f} | {ms.max():.1f} | {kf_ms:.2f} |"
    )
  return "\n".join(rows)


def profile_table(run: GraphRun, bin_keyframes: int = 100) -> str:
  """Markdown table of the mean time (ms) per keyframe of each part of a keyframe update,
  per bin of keyframe count (graph size)."""
  prof = 1e3 * np.asarray(run.graph.profile)
  rows = [
    "| keyframes | sequential ICP | iSAM2 update | loop search + ICP + update | newest marginal | max marginal |",
    "|---|---|---|---|---|---|",
  ]
  for lo in range(0, len(prof), bin_keyframes):
    p = prof[lo : lo + bin_keyframes]
    rows.append(
      f"| {lo + 1}-{lo + len(p)} | {p[:, 0].mean():.2f} | {p[:, 1].mean():.2f} | {p[:, 2].mean():.2f} | {p[:, 3].mean():.3f} | {p[:, 3].max():.3f} |"
    )
  return "\n".join(rows)


def nees(poses: np.ndarray, covs: np.ndarray, gt: np.ndarray) -> float:
  """Mean normalized estimation error squared (3 dof: 3 for a consistent estimator)."""
  e = np.array([se2.log(se2.between(p, g)) for p, g in zip(poses, gt)])
  return float(np.mean([x @ np.linalg.solve(c, x) for x, c in zip(e, covs)]))


def loop_errors(g: EnvGraph, gt_poses: np.ndarray) -> np.ndarray:
  """(L, 2) position (m) and heading (rad) error of each accepted loop-closure measurement
  against the ground-truth relative pose; ``gt_poses[s]`` is the pose after step s."""
  steps = g.keyframe_steps
  out = []
  for c, k, z, _ in g.loops:
    e = se2.between(se2.between(gt_poses[steps[c]], gt_poses[steps[k]]), z)
    out.append((np.hypot(e[0], e[1]), abs(e[2])))
  return np.array(out)


def bench_workers(ro: synthetic.SyntheticRun, num_envs: int, num_workers: int, steps: int) -> tuple[float, float]:
  """Mean and p99 wall ms of GtsamSlam.step for num_envs envs replaying the same rollout."""
  import torch

  from aslam.gtsam_backend.slam import GtsamSlam

  with GtsamSlam(num_envs, cfg=GtsamSlamConfig(num_workers=num_workers)) as slam:
    slam.reset(torch.arange(num_envs), torch.tensor(ro.poses[0]).repeat(num_envs, 1))
    ms = []
    for t in range(min(steps, len(ro.scans))):
      s = torch.tensor(ro.scans[t], dtype=torch.float32).repeat(num_envs, 1)
      u = torch.tensor(ro.odom[t], dtype=torch.float32).repeat(num_envs, 1)
      t0 = time.perf_counter()
      slam.step(s, u)
      ms.append(1e3 * (time.perf_counter() - t0))
  return float(np.mean(ms)), float(np.percentile(ms, 99))


def main(argv: list[str] | None = None) -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--laps", type=float, default=4.0)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--bin", type=int, default=500)
  ap.add_argument("--num-envs", type=int, default=0, help="also time GtsamSlam with this many envs (0: skip)")
  ap.add_argument("--workers", type=int, default=2)
  args = ap.parse_args(argv)
  t0 = time.time()
  ro = env1_rollout(args.laps, args.seed)
  print(f"# gtsam SLAM cost per step: env1 synthetic, {args.laps} laps, {len(ro.scans)} steps, seed {args.seed}")
  print(f"# {datetime.date.today()}, {platform.processor() or platform.machine()}, ray-casting took {time.time() - t0:.0f} s\n")
  for lc in (True, False):
    run = run_graph(ro, GtsamSlamConfig(loop_closure=lc))
    gt, st = ro.poses[1:], run.graph.stats
    print(f"## loop closure {'on' if lc else 'off'}: ATE {ate(run.poses, gt):.3f} m, NEES {nees(run.poses, run.covs, gt):.2f}, {st}\n")
    print(f"final sd (x, y, theta): {np.sqrt(np.diag(run.covs[-1])).round(4).tolist()}, total {run.step_ms.sum() / 1e3:.1f} s")
    if run.graph.loops:
      err = loop_errors(run.graph, ro.poses)
      print(f"accepted loop closures against ground truth: max |dxy| {err[:, 0].max():.3f} m, max |dtheta| {err[:, 1].max():.4f} rad")
    print()
    print(cost_table(run, args.bin) + "\n")
    print("mean ms per keyframe, by part:\n")
    print(profile_table(run) + "\n")
  dr = [ro.poses[0]]
  for u in ro.odom:
    dr.append(se2.compose(dr[-1], u))
  print(f"odometry-only ATE {ate(np.array(dr[1:]), ro.poses[1:]):.3f} m\n")
  if args.num_envs:
    mean, p99 = bench_workers(ro, args.num_envs, args.workers, len(ro.scans))
    print(f"GtsamSlam.step, {args.num_envs} envs on {args.workers} workers: mean {mean:.2f} ms, p99 {p99:.2f} ms per call")


if __name__ == "__main__":
  main()
