"""``aslam demo``: the product in one command. The shipped policies explore env2, a scene they never
saw in training, beside the frontier explorer from the same start, on the CPU when there is no GPU:
the map policy (``MAP_POLICY``, egocentric crops of its own SLAM map; when it is shipped), the
paper's policy (``env1_uncertainty``) and the frontier explorer.

Every agent goes through the evaluation's path (``aslam.eval.run.evaluate_scene``: an
``ActiveSlamEnv`` with the Warp SLAM, stepped by ``aslam.agents.drive``), so a policy sees exactly
the env's observation. When the agents' environments agree (the map variant's 'policy' group is the
uncertainty variant's observation), they run side by side in one env, one block of worlds each
(``aslam.agents.MixedAgent``): on the CPU that costs about what one agent alone costs. Otherwise
(or with ``--separate``) each runs in an env of its own, from the same starts.

One PNG (``<out>/demo.png``): each agent's SLAM occupancy map with its true and estimated
trajectories, and the explored % over time; a printed summary per agent. ``--gif PATH`` instead
animates the map policy (the paper policy when no map policy is shipped) and the frontier explorer
mapping a held-out procedural layout (``GIF_LAYOUT``), frames recorded during the rollout
(``aslam.eval.animation``), drawn with matplotlib and Pillow (no GL).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

__all__ = ["demo", "summary_line", "gif_scene", "MAP_POLICY", "GIF_LAYOUT"]

MAP_POLICY = "procedural_map"
"""The shipped map policy's name (``assets/policies/<name>.pt``); while it is not shipped the demo
shows the paper policy and the frontier explorer only."""

GIF_LAYOUT = 4
"""The held-out procedural layout (``procedural:test`` index) ``--gif`` animates when no --scene is
given: test_004, rooms with doors and a few obstacles, 13.5 x 10.9 m (test_000, the first, is an
almost empty room). It is written as MJCF (``aslam.eval.procedural.layout_scene_file``), never
trained on: the training seeds are disjoint from the test seeds."""

MAX_GIF_FRAMES = 300
"""Most frames ``--gif`` draws (--steps / --gif-every)."""


def summary_line(r) -> str:
  """One line per agent of a SceneResult: explored %, cells, collisions, ATE, mean U, wall time."""
  agg = r.aggregate()
  return (
    f"{r.agent:<40} explored {agg['explored_pct']['mean']:5.1f}%  cells {agg['cells']['mean']:5.0f}  "
    f"collisions {agg['collision_pct']:3.0f}%  steps {agg['length']['mean']:5.0f}  ATE {agg['ate_rmse']['mean']:.3f} m  "
    f"mean U {agg['u_mean']['mean']:.3f}  ({r.wall_s:.0f} s)"
  )


def gif_scene(index: int = GIF_LAYOUT) -> tuple[str, str]:
  """(MJCF path, name) of held-out procedural layout ``index`` (cached beside the rasters)."""
  from aslam.eval.procedural import layout_scene_file
  from aslam.scenes.procedural import heldout_layouts

  layout = heldout_layouts(1, start=index)[0]
  return str(layout_scene_file(layout)), f"held-out layout {layout.name}"


def _map_policy(spec: str) -> str | None:
  """The map policy to show: None for '' / 'none', or for the default name while it is not shipped."""
  from aslam.rl.runner import shipped_policies

  if spec.strip().lower() in ("", "none"):
    return None
  if spec == MAP_POLICY and MAP_POLICY not in shipped_policies():
    return None
  return spec


_EVAL_SET = ("episode_length", "auto_reset", "collision_range", "terminate_on_contact", "spawn_clearance", "curriculum", "reward")
"""EnvConfig fields the evaluation sets itself or that do not reach an agent (the reward)."""


def _comparable(cfg):
  """``cfg`` with everything that may differ between agents sharing one evaluation env blanked: what
  the evaluation sets (scene, worlds, seed, device, layouts, randomization, contact capacity, SLAM grid, episode rules),
  the reward, the action mapping (each agent maps its own actions to the commands the env is given) and
  the variant's own additions (map crops, privileged critic group)."""
  from aslam.env.config import EnvConfig

  d = EnvConfig()
  sim = dataclasses.replace(
    cfg.sim,
    scene="",
    num_envs=1,
    seed=0,
    device="cpu",
    randomize=d.sim.randomize,
    layouts=d.sim.layouts,
    spawn_margin=d.sim.spawn_margin,
    nconmax=None,
    njmax=None,
  )
  slam = dataclasses.replace(cfg.warp_slam, grid_size=d.warp_slam.grid_size, grid_origin=d.warp_slam.grid_origin)
  blank = {k: getattr(d, k) for k in _EVAL_SET}
  return dataclasses.replace(
    cfg, sim=sim, warp_slam=slam, variant="uncertainty", map_obs=d.map_obs, privileged_critic=False, action=d.action, **blank
  )


def shared_env_config(agents):
  """The one env all ``agents`` can run in side by side, or None: the map policy's env when there is
  one (its 'map' group added), else the first agent's, provided every agent's env equals it in
  everything an agent sees (``_comparable``) and the SLAM keeps a map (the frontier explorer's)."""
  cfgs = [a.base_env_config() for a in agents]
  ref = next((c for c in cfgs if c.use_map), cfgs[0])
  if ref.slam != "warp" or any(_comparable(c) != _comparable(ref) for c in cfgs):
    return None
  return dataclasses.replace(ref, privileged_critic=False)


def _run(agents, scene: str, opts, separate: bool, recorder_every: int = 0):
  """SceneResults of ``agents`` from the same starts (one env side by side, else one env each) and
  (with ``recorder_every``) each agent's frame recorder of its first run."""
  from aslam.agents import MixedAgent
  from aslam.eval.animation import FrameRecorder
  from aslam.eval.run import evaluate_scene, select_runs
  from aslam.sim.layouts import LayoutPoolConfig, is_procedural, parse_procedural

  shared = None if separate or len(agents) == 1 else shared_env_config(agents)
  if shared is not None:
    k = len(agents)
    # a procedural scene has one world per layout: the block size comes from the scene, not opts.runs
    block = parse_procedural(scene, LayoutPoolConfig())[1] if is_procedural(scene) else opts.runs
    mixed = MixedAgent(agents, block=block, env_config=shared)
    rec = FrameRecorder([j * block for j in range(k)], recorder_every) if recorder_every else None
    r = evaluate_scene(mixed, scene, opts, log=lambda s: None, blocks=k, on_step=rec, keep_maps=True)
    if rec is not None:
      rec.complete(opts.steps, r.maps[rec.worlds])
    results = [select_runs(r, list(mixed.worlds(j)), agent=a.name) for j, a in enumerate(agents)]
    frames = [rec.frames(j) for j in range(k)] if rec is not None else None
    return results, frames, rec.steps if rec is not None else None, True
  results, frames, steps, starts = [], [], None, None
  for a in agents:
    rec = FrameRecorder([0], recorder_every) if recorder_every else None
    r = evaluate_scene(a, scene, opts, starts=starts, log=lambda s: None, on_step=rec, keep_maps=rec is not None)
    starts = r.starts  # the others start where the first did
    results.append(r)
    if rec is not None:
      rec.complete(opts.steps, r.maps[rec.worlds])  # every agent's GIF has the same frames
      frames.append(rec.frames(0))
      steps = rec.steps
  return results, (frames if recorder_every else None), steps, False


def demo(
  out: Path = Path("results/demo"),
  scene: str | None = None,
  checkpoint: str = "env1_uncertainty",
  baseline: str = "frontier",
  map_policy: str = MAP_POLICY,
  steps: int = 600,
  num_envs: int = 1,
  seed: int = 0,
  device: str | None = None,
  gif: Path | None = None,
  gif_every: int = 10,
  separate: bool = False,
) -> Path:
  """The shipped policies and the frontier explorer from the same start in an unseen scene; writes ``<out>/demo.png`` (or ``--gif``).

  Args:
    out: output folder of demo.png.
    scene: built-in scene name, 'procedural:test[:N]' (the first layout is shown) or a path to an MJCF
      scene; default env2 (not seen in training), with --gif held-out procedural layout test_004 (GIF_LAYOUT).
    checkpoint: the paper policy: a shipped policy's name (assets/policies), a model_<k>.pt or a run folder.
    baseline: the agent beside them ('frontier', 'random' or 'wander').
    map_policy: the map policy (variant map) shown first: by default the shipped 'procedural_map'
      when it is shipped (else it is left out); any checkpoint; 'none' leaves it out.
    steps: control steps of 0.1 s per run (a run also ends at the first contact).
    num_envs: runs per agent, in parallel envs (run i of every agent starts from the same pose).
    seed: seeds the start poses and the sensor noise.
    device: 'cpu' or 'cuda:0'; default: CUDA when present.
    gif: write an animated GIF here instead of the PNG: the map policy (the paper policy without
      one) and the baseline side by side, each one's SLAM map, true and estimated trajectories and
      explored % over time (made on the CPU, no GL). Keep it small: ~60-100 frames.
    gif_every: steps between two GIF frames (frames recorded during the rollout).
    separate: run every agent in an env of its own (slower on the CPU) even when they could share one.

  Returns:
    The path of the PNG (or the GIF).
  """
  from aslam.safety import check_writable, require, require_int

  require_int("--steps", steps)
  require_int("--num-envs", num_envs)
  require_int("--gif-every", gif_every)
  if gif is not None:
    gif = Path(gif)
    require(gif.suffix.lower() == ".gif", f"--gif must name a .gif file, got {gif}")
    require(
      steps // gif_every <= MAX_GIF_FRAMES,
      f"--gif: {steps // gif_every} frames (--steps {steps} / --gif-every {gif_every}) is more than {MAX_GIF_FRAMES}; raise --gif-every",
    )
    require(steps >= gif_every, f"--gif needs --steps >= --gif-every ({gif_every}) for one frame, got {steps}")
    check_writable(gif, "--gif", is_file=True)
  else:
    check_writable(out, "--out")
  import torch
  import warp as wp

  from aslam.agents import make_agent
  from aslam.eval.procedural import scene_segments
  from aslam.eval.raster import RasterConfig
  from aslam.eval.run import EvalOptions
  from aslam.warp_util import default_device

  wp.config.quiet = True
  dev = device or default_device()
  if not dev.startswith("cuda"):
    torch.set_num_threads(1)  # small tensors: a thread pool only adds overhead on shared cores
  name = Path(scene).stem if scene else "env2"
  if scene is None:
    scene, name = gif_scene() if gif is not None else ("env2", "env2")
  mp = _map_policy(map_policy)
  if mp is None and map_policy == MAP_POLICY:
    print(f"demo: no map policy shipped ({MAP_POLICY}); showing {checkpoint} and {baseline}")
  # the PNG: [map policy, baseline, paper policy] (without a map policy: [paper policy, baseline]); the GIF: the first two
  agents = [make_agent(mp or checkpoint, device=dev), make_agent(baseline, device=dev, seed=seed)]
  if mp and gif is None:
    agents.append(make_agent(checkpoint, device=dev))
  opts = EvalOptions(runs=num_envs, steps=steps, seed=seed, device=dev, curve_every=gif_every if gif is not None else EvalOptions().curve_every)
  t0 = time.perf_counter()
  results, frames, frame_steps, shared = _run(agents, scene, opts, separate, recorder_every=gif_every if gif is not None else 0)
  segments = scene_segments(scene, RasterConfig())  # procedural scenes: world 0's layout
  names = ", ".join(r.agent for r in results[1:])
  if gif is not None:
    from aslam.eval.animation import write_gif

    panels = [
      {
        "name": r.agent,
        "maps": f,
        "gt": r.gt[:, 0],
        "est": r.est[:, 0],
        "curve": (r.curve_steps, r.curve[:, 0]),
        "end": int(r.length[0]) if r.terminated[0] else None,
        "collided": bool(r.collided[0]),
      }
      for r, f in zip(results, frames)
    ]
    title = f"{name}: {results[0].agent} beside {names}, same start"
    path = write_gif(gif, frame_steps, panels, results[0].map_extent, segments, title=title)
  else:
    from aslam.eval.figures import plot_side_by_side

    title = f"{name}: {results[0].agent} beside {names}, same start, {steps} steps ({steps * 0.1:.0f} s) on {dev}"
    path = plot_side_by_side(Path(out) / "demo.png", results, segments, title=title)
  start = np.round(results[0].starts[0], 2).tolist()
  how = "side by side in one env" if shared else "one env each"
  print(
    f"demo: {name}, {results[0].runs} run(s) per agent from {start} (x, y, yaw), {steps} steps, {len(agents)} agents {how}, "
    f"{time.perf_counter() - t0:.0f} s on {dev}"
  )
  for r in results:
    print("  " + summary_line(r))
  print(f"wrote {path}")
  return path
