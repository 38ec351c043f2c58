"""GtsamSlam against the Warp SLAM on the same env1 BatchSim rollout (same scans, same odometry).

``compare_backends`` runs one rollout (``rollout.run_rollout``, the ``wander`` policy on the CPU)
with ``GtsamSlam`` (in-process) and ``WarpSlam`` configurations side by side and returns, per
backend and for dead reckoning: ATE RMSE (all envs pooled, no alignment: every backend starts
at the known reset pose), per-env ATE, max position error, mean NEES, and the wall time per
``step`` call binned by trajectory length. ``ate_table`` / ``cost_table`` format them as
markdown. Run ``python -m aslam.validate.compare --help``.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from aslam.slam import SlamConfig
from aslam.validate.rollout import Rollout, run_rollout
from aslam.validate.suite import ate, nees

__all__ = ["default_backends", "summarize", "ate_table", "cost_table", "compare_backends", "main"]


def default_backends(gtsam_workers: int = 0) -> dict[str, object]:
  """GtsamSlam (its defaults: odometry sd twice the simulator's, ICP, loop closure), the Warp
  SLAM with the paper's configuration (anchor mode), and the Warp SLAM in marginalize mode."""
  from aslam.gtsam_backend.config import GtsamSlamConfig

  return {
    "GtsamSlam (iSAM2, loop closure)": replace(GtsamSlamConfig(), num_workers=gtsam_workers),
    "WarpSlam anchor (paper config)": SlamConfig(),
    "WarpSlam marginalize": SlamConfig(mode="marginalize"),
  }


def summarize(ro: Rollout, names: list[str] | None = None, bin_steps: int = 100) -> dict:
  """Per-backend accuracy and cost numbers of a rollout (plus dead reckoning)."""
  names = list(ro.traces) if names is None else names
  rows = {}
  for name in ["dead reckoning", *names]:
    est = ro.dead_reckoning if name == "dead reckoning" else ro.traces[name].poses
    err = np.linalg.norm(est[..., :2] - ro.truth[..., :2], axis=-1)  # (T + 1, N)
    row = {
      "ate_rmse_m": ate(ro.truth, est),
      "ate_per_env_m": [ate(ro.truth[:, e], est[:, e]) for e in range(ro.num_envs)],
      "max_err_m": float(err.max()),
      "final_err_m": float(err[-1].mean()),
    }
    if name != "dead reckoning":
      tr = ro.traces[name]
      row["nees_mean"] = float(np.mean(nees(ro.truth[1:], tr.poses[1:], tr.covs[1:])))
      ms = tr.step_ms
      edges = list(range(0, ro.steps, bin_steps)) + [ro.steps]
      row["ms_per_step_bins"] = [
        (a, b, float(ms[a:b].mean()), float(np.percentile(ms[a:b], 99)), float(ms[a:b].max())) for a, b in zip(edges[:-1], edges[1:])
      ]
      row["ms_per_step_mean"] = float(ms.mean())
      if "loop_closures_now" in tr.info:  # GtsamSlam: accepted loop closures (all envs) per bin, and in total
        lc = tr.info["loop_closures_now"].sum(axis=1)
        row["loop_closures_bins"] = [int(lc[a:b].sum()) for a, b in zip(edges[:-1], edges[1:])]
        row["loop_closures"] = int(lc.sum())
        row["keyframes"] = int(tr.info["keyframe"].sum())
    rows[name] = row
  return {
    "scene": ro.scene,
    "num_envs": ro.num_envs,
    "steps": ro.steps,
    "seed": ro.seed,
    "odom_noise": list(ro.odom_noise),
    "collided_envs": int(ro.collided.any(0).sum()),
    "path_length_m": float(np.linalg.norm(np.diff(ro.truth[..., :2], axis=0), axis=-1).sum(0).mean()),
    "rows": rows,
  }


def ate_table(summary: dict) -> str:
  """Markdown: ATE RMSE, per-env ATE, max error, NEES per backend."""
  lines = ["| | ATE RMSE (m) | ATE per env (m) | max error (m) | mean NEES (3 = consistent) |", "|---|---|---|---|---|"]
  for name, r in summary["rows"].items():
    per = ", ".join(f"{v:.3f}" for v in r["ate_per_env_m"])
    ne = f"{r['nees_mean']:.3g}" if "nees_mean" in r else ""
    lines.append(f"| {name} | {r['ate_rmse_m']:.4f} | {per} | {r['max_err_m']:.3f} | {ne} |")
  return "\n".join(lines)


def cost_table(summary: dict) -> str:
  """Markdown: mean wall ms per ``step`` call (all envs) by trajectory length, per backend."""
  names = [n for n in summary["rows"] if "ms_per_step_bins" in summary["rows"][n]]
  loops = [n for n in names if "loop_closures_bins" in summary["rows"][n]]
  bins = summary["rows"][names[0]]["ms_per_step_bins"]
  head = "| steps | " + " | ".join(f"{n}: mean / p99 / max ms" for n in names) + "".join(f" | {n}: loop closures" for n in loops) + " |"
  lines = [head, "|---|" + "---|" * (len(names) + len(loops))]
  for i, (a, b, *_) in enumerate(bins):
    cells = [
      f"{summary['rows'][n]['ms_per_step_bins'][i][2]:.2f} / {summary['rows'][n]['ms_per_step_bins'][i][3]:.1f} / {summary['rows'][n]['ms_per_step_bins'][i][4]:.1f}"
      for n in names
    ]
    cells += [str(summary["rows"][n]["loop_closures_bins"][i]) for n in loops]
    lines.append(f"| {a}-{b} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


def compare_backends(
  steps: int = 600, num_envs: int = 4, seed: int = 0, odom_noise: tuple[float, float, float, float] | None = None, gtsam_workers: int = 0
) -> dict:
  """Runs the rollout with ``default_backends`` and returns ``summarize``'s dict."""
  backends = default_backends(gtsam_workers)
  ro = run_rollout(backends, steps=steps, num_envs=num_envs, seed=seed, odom_noise=odom_noise, progress=True)
  return summarize(ro, list(backends))


def main(steps: int = 600, num_envs: int = 4, seed: int = 0, gtsam_workers: int = 0) -> None:
  """Prints the ATE and cost tables of GtsamSlam and the Warp SLAM on one env1 rollout (CPU).

  Args:
    steps: control steps of the wander policy.
    num_envs: parallel envs (BatchSim worlds).
    seed: BatchSim seed.
    gtsam_workers: GtsamSlam worker processes (0: in-process, the timing of the graph work only).
  """
  t0 = time.perf_counter()
  s = compare_backends(steps, num_envs, seed, gtsam_workers=gtsam_workers)
  print(
    f"\n{s['scene']}, {s['num_envs']} envs x {s['steps']} steps (wander policy, seed {s['seed']}, odometry noise {tuple(s['odom_noise'])}), "
    f"mean path {s['path_length_m']:.1f} m, {s['collided_envs']} envs collided; date {time.strftime('%Y-%m-%d')}, {time.perf_counter() - t0:.0f} s\n"
  )
  print(ate_table(s))
  print()
  print(cost_table(s))
  for name, r in s["rows"].items():
    if "keyframes" in r:
      print(f"\n{name}: {r['keyframes']} keyframes, {r['loop_closures']} accepted loop closures (all envs)")


if __name__ == "__main__":
  import tyro

  tyro.cli(main)
