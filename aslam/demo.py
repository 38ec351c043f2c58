"""``aslam demo``: the product in one command. The shipped policy explores env2, a scene it never saw
in training, beside the frontier explorer from the same start, on the CPU when there is no GPU.

Both agents go through the evaluation's path (``aslam.eval.run.evaluate_scene``: an ``ActiveSlamEnv``
with the Warp SLAM, stepped by ``aslam.agents.drive``), so the policy sees exactly the env's
observation. One PNG (``<out>/demo.png``): each agent's SLAM occupancy map with its true and
estimated trajectories, and the explored % over time; a printed summary per agent.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

__all__ = ["demo", "summary_line"]


def summary_line(r) -> str:
  """One line per agent of a SceneResult: explored %, cells, collisions, ATE, mean U, wall time."""
  agg = r.aggregate()
  return (
    f"{r.agent:<40} explored {agg['explored_pct']['mean']:5.1f}%  cells {agg['cells']['mean']:5.0f}  "
    f"collisions {agg['collision_pct']:3.0f}%  steps {agg['length']['mean']:5.0f}  ATE {agg['ate_rmse']['mean']:.3f} m  "
    f"mean U {agg['u_mean']['mean']:.3f}  ({r.wall_s:.0f} s)"
  )


def demo(
  out: Path = Path("results/demo"),
  scene: str = "env2",
  checkpoint: str = "env1_uncertainty",
  baseline: str = "frontier",
  steps: int = 600,
  num_envs: int = 1,
  seed: int = 0,
  device: str | None = None,
) -> Path:
  """The shipped policy and the frontier explorer from the same start in an unseen scene; writes ``<out>/demo.png``.

  Args:
    out: output folder.
    scene: built-in scene name or a path to an MJCF scene (default env2: not seen in training).
    checkpoint: the policy: a shipped policy's name (assets/policies), a model_<k>.pt or a run folder.
    baseline: the agent beside it ('frontier', 'random' or 'wander').
    steps: control steps of 0.1 s per run (a run also ends at the first contact).
    num_envs: runs per agent, in parallel envs (run i of both agents starts from the same pose).
    seed: seeds the start poses and the sensor noise.
    device: 'cpu' or 'cuda:0'; default: CUDA when present.

  Returns:
    The path of the PNG.
  """
  from aslam.safety import check_writable, require_int

  require_int("--steps", steps)
  require_int("--num-envs", num_envs)
  check_writable(out, "--out")
  import torch
  import warp as wp

  from aslam.agents import make_agent
  from aslam.eval.figures import plot_side_by_side
  from aslam.eval.procedural import scene_segments
  from aslam.eval.raster import RasterConfig
  from aslam.eval.run import EvalOptions, evaluate_scene
  from aslam.warp_util import default_device

  wp.config.quiet = True
  dev = device or default_device()
  if not dev.startswith("cuda"):
    torch.set_num_threads(1)  # small tensors: a thread pool only adds overhead on shared cores
  opts = EvalOptions(runs=num_envs, steps=steps, seed=seed, device=dev)
  agents = [make_agent(checkpoint, device=dev), make_agent(baseline, device=dev, seed=seed)]
  t0 = time.perf_counter()
  results, starts = [], None
  for a in agents:
    r = evaluate_scene(a, scene, opts, starts=starts, log=lambda s: None)
    starts = r.starts  # the baseline starts where the policy did
    results.append(r)
  segments = scene_segments(scene, RasterConfig())  # procedural scenes: world 0's layout
  name = Path(scene).stem
  title = f"{name}: {results[0].agent} beside {results[1].agent}, same start, {steps} steps ({steps * 0.1:.0f} s) on {dev}"
  png = plot_side_by_side(Path(out) / "demo.png", results, segments, title=title)
  start = np.round(results[0].starts[0], 2).tolist()
  print(f"demo: {name}, {num_envs} run(s) per agent from {start} (x, y, yaw), {steps} steps, {time.perf_counter() - t0:.0f} s on {dev}")
  for r in results:
    print("  " + summary_line(r))
  print(f"wrote {png}")
  return png
