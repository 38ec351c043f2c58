"""``aslam eval``: evaluate agents on scenes with the paper's protocol and more metrics.

For each agent and scene: one ``ActiveSlamEnv`` (BatchSim + Warp SLAM) with one world per run,
all runs in parallel; every agent of a scene starts from the same spawn poses (drawn with
``seed`` from the environment's collision-free spawn pool). Each run lasts ``steps`` control
steps or ends at the first physical contact. Metrics (``aslam.metrics``) per run and
aggregated (mean, sd, best); written to ``results/<name>/``: ``table.md``, ``metrics.csv``
(one row per run), ``metrics.json`` (configuration, aggregates, per-run values and explored-%
curves) and PNG figures (``aslam.eval.figures``).
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import json
import math
import re
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
import tyro

from aslam.agents import FrontierConfig, drive, make_agent
from aslam.env import ActiveSlamEnv, EnvConfig
from aslam.env.config import CurriculumConfig
from aslam.eval.raster import FreeSpaceRaster, RasterConfig, scene_raster
from aslam.metrics import SeenCells, ate_rmse, lagged_correlation, summarize, visited_cells
from aslam.safety import atomic_path, atomic_write_text, check_writable, clean_stale_tmp, require, require_int
from aslam.scenes.registry import BUILTIN_SCENES, SceneError, resolve_scene
from aslam.sim.layouts import LayoutPoolConfig, is_procedural, parse_procedural
from aslam.sim.randomize import RandomizationConfig
from aslam.slam import MapBackend
from aslam.uncertainty import UncertaintyConfig, u_fixed

__all__ = ["EvalOptions", "SceneResult", "eval_env_config", "eval_env", "evaluate_scene", "select_runs", "eval", "METRICS"]

METRICS: dict[str, tuple[str, str, str]] = {
  "cells": ("unique visited cells (0.10 m, ground truth)", "max", "{:.0f}"),
  "explored_pct": ("map explored %", "max", "{:.1f}"),
  "length": ("episode length (steps)", "max", "{:.0f}"),
  "ate_rmse": ("SLAM ATE RMSE (m)", "min", "{:.3f}"),
  "u_mean": ("mean U", "min", "{:.3f}"),
}
"""Per-run metrics: key -> (label, which value is best, format)."""

PAPER = {
  "PPO_exploratory": {"env2": (412, 100, 0), "env3": (482, 87, 24), "warehouse": (736, 100, 3)},
  "PPO_uncertainty": {"env2": (464, 100, 0), "env3": (416, 92, 11), "warehouse": (717, 100, 1)},
}
"""The paper's Table: (unique visited cells, best-run explored %, collision %) per scene (Env 4 = warehouse)."""


@dataclass(frozen=True)
class EvalOptions:
  """Protocol settings shared by every agent and scene of one evaluation."""

  runs: int | None = None
  """Runs per scene (episodes from as many spawn poses): one parallel env each, so this is the
  evaluation's num_envs; None: 100 on CUDA, 2 on the CPU."""
  steps: int = 3000
  """Largest episode length (control steps of 0.1 s; the paper: 3000 = 5 minutes)."""
  seed: int = 0
  """Seeds the spawn poses, the sim's noise and the random agent."""
  device: str | None = None
  """Torch/Warp device; None picks CUDA when present."""
  slam: Literal["warp", "toy"] = "warp"
  """SLAM backend of the evaluation (the frontier agent needs 'warp', which has a map)."""
  collision_range: float = 0.0
  """Also end a run when the smallest lidar reading falls below this (m); 0: physical contact only
  (the paper's collision metric)."""
  spawn_clearance: float = 0.35
  """Spawn poses keep at least this distance (m) between the lidar and any obstacle (EnvConfig.spawn_clearance)."""
  spawn_margin: float = 0.05
  """Clearance between the robot's footprint and obstacles at spawn (SimConfig.spawn_margin)."""
  slam_margin: float = 0.5
  """The SLAM grid covers the raster's extent plus this margin (m)."""
  curve_every: int = 50
  """Steps between samples of the explored-% curve."""
  max_lag: int = 100
  """Largest lag (steps) searched for the correlation of the SLAM error with U."""
  stochastic: bool = False
  """Policy agents sample their actions instead of taking the mean."""
  frontier: FrontierConfig = field(default_factory=FrontierConfig)
  """Frontier explorer parameters."""
  raster: RasterConfig = field(default_factory=RasterConfig)
  """Ground-truth free-space raster parameters."""
  record: Path | None = None
  """Write one rosbag2 (MCAP) per run under this folder: scan, odom, tf, ground truth, SLAM pose with
  covariance, map (``aslam.ros2.record``; docs/ros2.md)."""
  live: bool = False
  """Serve the first run of each agent and scene live to Foxglove on ws://127.0.0.1:<live_port> (needs foxglove-sdk)."""
  live_port: int = 8765
  """TCP port of the live view on 127.0.0.1 (0: any free one)."""


@dataclass
class SceneResult:
  """Everything measured for one agent on one scene (arrays over runs unless noted)."""

  agent: str
  scene: str
  starts: np.ndarray
  """(N, 3) spawn poses."""
  length: np.ndarray
  """(N,) steps until the end of the run."""
  collided: np.ndarray
  """(N,) physical contact during the run."""
  terminated: np.ndarray
  """(N,) run ended before ``steps`` (contact, or the lidar range criterion when enabled)."""
  cells: np.ndarray
  explored_pct: np.ndarray
  ate_rmse: np.ndarray
  u_mean: np.ndarray
  curve_steps: np.ndarray
  """(K,) steps at which the explored-% curve was sampled."""
  curve: np.ndarray
  """(K, N) explored % at those steps (a finished run keeps its final value)."""
  gt: np.ndarray
  """(T + 1, N, 3) ground-truth poses, row 0 the start; rows after a run's end repeat its last pose."""
  est: np.ndarray
  """(T + 1, N, 3) SLAM estimates."""
  err: np.ndarray
  """(T + 1, N) SLAM position error (m)."""
  u: np.ndarray
  """(T + 1, N) U_t (fixed normalization of UncertaintyConfig())."""
  best_run: int
  """Run with the most explored area (ties: most cells)."""
  best_map: np.ndarray
  """(H, W) SLAM log-odds map of the best run at the end."""
  map_extent: tuple[float, float, float, float]
  lag: int
  """Lag (steps) maximizing Pearson corr(err_t, U_{t+lag}), pooled over the runs used."""
  pearson: float
  corr_runs: int
  """Runs pooled for the correlation (those that lasted all steps; else the longest one)."""
  max_lag: int
  """Largest lag searched."""
  steps: int
  wall_s: float
  device: str
  raster_free_m2: float
  maps: np.ndarray | None = None
  """(N, H, W) every run's final SLAM log-odds map (``evaluate_scene(keep_maps=True)``), else None."""

  @property
  def runs(self) -> int:
    return len(self.length)

  @property
  def collision_rate(self) -> float:
    return float(self.collided.mean()) if len(self.collided) else float("nan")

  def aggregate(self) -> dict[str, Any]:
    out: dict[str, Any] = {k: summarize(getattr(self, k), better) for k, (_, better, _) in METRICS.items()}
    out["collision_pct"] = 100.0 * self.collision_rate
    out["lag"], out["pearson"], out["corr_runs"] = self.lag, self.pearson, self.corr_runs
    return out


def _slam_grid(raster: FreeSpaceRaster, res: float, margin: float) -> tuple[tuple[int, int], tuple[float, float]]:
  x0, x1, y0, y1 = raster.extent
  ox, oy = math.floor((x0 - margin) / res) * res, math.floor((y0 - margin) / res) * res
  w, h = math.ceil((x1 + margin - ox) / res - 1e-9), math.ceil((y1 + margin - oy) / res - 1e-9)
  return (int(h), int(w)), (float(ox), float(oy))


def default_runs(device: str) -> int:
  """Runs per scene when none are given: 100 on CUDA (the paper's protocol), 2 on the CPU."""
  return 100 if str(device).startswith("cuda") else 2


def eval_env_config(base: EnvConfig, scene: str, raster: FreeSpaceRaster, opts: EvalOptions, device: str) -> EnvConfig:
  """``base`` (an agent's environment: the checkpoint's for a policy, defaults for the baselines)
  with the evaluation's scene, worlds, seed, device, contact capacity, SLAM grid covering the scene,
  episode end rules and no auto-reset (the agents' commands go in as they are: ``ActiveSlamEnv.step_command``)."""
  runs = opts.runs if opts.runs is not None else default_runs(device)
  sim = dataclasses.replace(base.sim, scene=scene, num_envs=runs, seed=opts.seed, device=device, spawn_margin=opts.spawn_margin)
  # the evaluation is nominal: no domain randomization; procedural scenes: the default generator, world i = layout i
  sim = dataclasses.replace(sim, randomize=RandomizationConfig(), layouts=LayoutPoolConfig(redraw="cycle", clearance=opts.spawn_clearance))
  # contact capacity is the evaluation's, sized from its scene (a checkpoint from before that sizing stores
  # the old fixed 8 contacts per world, which a robot against a wall overflows)
  sim = dataclasses.replace(sim, nconmax=None, njmax=None)
  size, origin = _slam_grid(raster, base.warp_slam.resolution, opts.slam_margin)
  slam = dataclasses.replace(base.warp_slam, grid_size=size, grid_origin=origin)
  return dataclasses.replace(
    base,
    sim=sim,
    slam=opts.slam,
    warp_slam=slam,
    episode_length=opts.steps,
    auto_reset=False,
    collision_range=opts.collision_range,
    terminate_on_contact=True,
    spawn_clearance=opts.spawn_clearance,
    curriculum=CurriculumConfig(),  # a policy trained with a layout curriculum is evaluated on every layout
  )


def spawn_starts(env: ActiveSlamEnv, runs: int, seed: int) -> np.ndarray:
  """``runs`` start poses from the environment's spawn pool (distinct while the pool allows)."""
  pool = env.spawn_poses.cpu().numpy()
  rng = np.random.default_rng(seed)
  idx = rng.choice(len(pool), size=runs, replace=runs > len(pool))
  return pool[idx].astype(np.float64)


def eval_env(
  base: EnvConfig, scene: str, opts: EvalOptions, starts: np.ndarray | None = None, blocks: int = 1
) -> tuple[ActiveSlamEnv, Any, np.ndarray, EvalOptions]:
  """The evaluation's environment for an agent whose environment is ``base``, reset to its spawn
  poses: (env, free-space raster, starts (all worlds, 3), options with the number of runs settled).
  ``starts`` fixes the spawn poses; procedural scenes have one run per layout; ``blocks`` as in
  ``evaluate_scene``."""
  from aslam.warp_util import default_device

  require_int("blocks", blocks)
  device = opts.device or default_device()
  procedural = is_procedural(scene)
  if procedural:  # one run per layout, world i = layout i, each measured against its own raster
    from aslam.eval.procedural import procedural_rasters, procedural_starts
    from aslam.sim.layouts import LayoutPoolConfig, bank_from_scene

    layouts = bank_from_scene(scene, LayoutPoolConfig()).layouts
    raster = procedural_rasters(layouts, opts.raster)
    opts = dataclasses.replace(opts, runs=len(layouts))
    if blocks > 1:
      raster = dataclasses.replace(raster, free=np.tile(raster.free, (blocks, 1, 1)), names=raster.names * blocks)
  else:
    raster = scene_raster(scene, opts.raster)
  runs = opts.runs if opts.runs is not None else default_runs(device)
  env = ActiveSlamEnv(eval_env_config(base, scene, raster, dataclasses.replace(opts, runs=runs * blocks), device))
  if procedural:
    pstarts = procedural_starts(env, opts.seed)  # world i: layout i % L (so every block shows the L layouts in order)
    starts = np.tile(pstarts[:runs], (blocks, 1)) if starts is None else starts
  elif starts is None:
    starts = np.tile(spawn_starts(env, runs, opts.seed), (blocks, 1))
  env.reset(poses=torch.as_tensor(starts, dtype=torch.float32, device=env.device))
  return env, raster, starts, dataclasses.replace(opts, runs=runs)


def evaluate_scene(
  agent,
  scene: str,
  opts: EvalOptions,
  starts: np.ndarray | None = None,
  log=print,
  label: str | None = None,
  scene_label: str | None = None,
  blocks: int = 1,
  on_step: Callable[[int, ActiveSlamEnv, torch.Tensor], None] | None = None,
  keep_maps: bool = False,
) -> SceneResult:
  """Runs ``opts.runs`` episodes of ``agent`` in ``scene`` in parallel; ``starts`` (all worlds, 3) fixes the spawn poses.

  ``label`` / ``scene_label``: the agent's and the scene's names in the results and bag names (default: the
  agent's name, the scene file's stem; ``eval`` makes them unique).
  ``blocks`` > 1: the env holds that many blocks of ``opts.runs`` worlds (procedural scenes: of one
  world per layout), world i of every block starting where world i of the first does (its starts
  are those of a one-block evaluation): several agents side by side in one env (``aslam.agents.MixedAgent``;
  ``select_runs`` takes a block's runs apart). ``on_step(t, env, active)`` is called after every
  step, once the step's records are taken. ``keep_maps``: keep every run's final SLAM map (``SceneResult.maps``).
  """
  label = label or agent.name
  scene_label = scene_label or Path(str(scene)).stem
  env, raster, starts, opts = eval_env(agent.base_env_config(), scene, opts, starts, blocks)
  sim, dev, n, steps = env.sim, env.device, env.num_envs, opts.steps
  free_t = torch.as_tensor(raster.free, device=dev)
  geo = sim.lidar_geometry
  seen = SeenCells(n, raster.shape, raster.origin, raster.resolution, geo.beam_angles, geo.mount, geo.max_range, dev)
  ucfg = UncertaintyConfig()

  gt = torch.zeros(steps + 1, n, 3, device=dev)
  est = torch.zeros(steps + 1, n, 3, device=dev)
  u = torch.zeros(steps + 1, n, device=dev)
  alive = torch.zeros(steps + 1, n, dtype=torch.bool, device=dev)
  contact = torch.zeros(steps + 1, n, dtype=torch.bool, device=dev)
  curve, curve_steps = [], []
  gt[0], est[0], alive[0] = sim.pose, env.est_pose, True
  seen.update(sim.pose, sim.ranges)
  curve.append(seen.explored(free_t))
  curve_steps.append(0)
  from aslam.ros2.record import open_recorder

  rec = open_recorder(opts.record, env, bag_name(label, scene_label), live=opts.live, live_port=opts.live_port)
  t0 = time.perf_counter()

  def record(t: int, active: torch.Tensor) -> None:
    rec.step(active)
    gt[t], est[t], alive[t] = env.true_pose, env.est_pose, active
    u[t] = u_fixed(env.est_cov, ucfg.d_min, ucfg.d_max)
    contact[t] = (sim.collided > 0) & active
    seen.update(sim.pose, sim.ranges, active)
    if t % opts.curve_every == 0 or t == steps:
      curve.append(seen.explored(free_t))
      curve_steps.append(t)
    if t % 500 == 0:
      ex = 100.0 * float(seen.explored(free_t).mean())
      running = int((active & ~env.terminated).sum())
      log(
        f"  {label} {scene_label}: step {t}/{steps}, {running}/{n} running, explored {ex:.1f}% (mean), {(time.perf_counter() - t0) / t * 1e3:.0f} ms/step"
      )
    if on_step is not None:
      on_step(t, env, active)

  try:
    last = drive(env, agent, steps, record)
  except BaseException:  # an error, Ctrl-C, SIGTERM: no bag is left without its metadata
    rec.abort()
    raise
  for p in rec.close():
    log(f"  bag: {p}")
  if last < steps:  # every run ended early: pad the records with the final state
    gt[last + 1 :], est[last + 1 :], u[last + 1 :] = gt[last], est[last], u[last]
    final = seen.explored(free_t)
    for k in range((last // opts.curve_every + 1) * opts.curve_every, steps + 1, opts.curve_every):
      curve.append(final)
      curve_steps.append(k)
    if curve_steps[-1] != steps:
      curve.append(final)
      curve_steps.append(steps)
  if dev.type == "cuda":
    torch.cuda.synchronize(dev)
  wall = time.perf_counter() - t0

  alive_np = alive.cpu().numpy()
  length = alive_np[1:].sum(0).astype(np.int64)
  gt_np, est_np, u_np = gt.cpu().numpy().astype(np.float64), est.cpu().numpy().astype(np.float64), u.cpu().numpy().astype(np.float64)
  # rows after a run's end hold the frozen robot: repeat the last pose of the episode
  for i in range(n):
    gt_np[length[i] + 1 :, i] = gt_np[length[i], i]
    est_np[length[i] + 1 :, i] = est_np[length[i], i]
  err = np.linalg.norm(gt_np[:, :, :2] - est_np[:, :, :2], axis=-1)
  collided = contact.cpu().numpy().any(0)
  explored = 100.0 * seen.explored(free_t).cpu().numpy()
  cells = np.array([visited_cells(gt_np[: length[i] + 1, i, :2], 0.1) for i in range(n)])
  ate = np.array([ate_rmse(gt_np[1 : length[i] + 1, i], est_np[1 : length[i] + 1, i]) if length[i] else np.nan for i in range(n)])
  u_mean = np.array([u_np[1 : length[i] + 1, i].mean() if length[i] else np.nan for i in range(n)])
  lag, r, corr_runs = _correlation(err, u_np, length, steps, opts.max_lag)
  best = _best_run(explored, cells)
  maps = None
  if isinstance(env.slam, MapBackend):
    best_map = env.slam.logodds[best].cpu().numpy().copy()
    extent = env.slam.grid_extent
    if keep_maps:
      maps = env.slam.logodds.cpu().numpy().copy()
  else:
    best_map, extent = np.zeros((0, 0), np.float32), raster.extent
  return SceneResult(
    agent=label,
    scene=scene_label,
    starts=np.asarray(starts),
    length=length,
    collided=collided,
    terminated=length < steps,
    cells=cells,
    explored_pct=explored,
    ate_rmse=ate,
    u_mean=u_mean,
    curve_steps=np.asarray(curve_steps),
    curve=100.0 * torch.stack(curve).cpu().numpy(),
    gt=gt_np,
    est=est_np,
    err=err,
    u=u_np,
    best_run=best,
    best_map=best_map,
    map_extent=tuple(float(v) for v in extent),
    lag=int(lag),
    pearson=float(r),
    corr_runs=corr_runs,
    max_lag=opts.max_lag,
    steps=steps,
    wall_s=wall,
    device=str(dev),
    raster_free_m2=raster.free_area,
    maps=maps,
  )


def _correlation(err: np.ndarray, u: np.ndarray, length: np.ndarray, steps: int, max_lag: int) -> tuple[int, float, int]:
  """(lag, Pearson r, runs pooled) of the SLAM error against U, pooled over the runs that lasted all
  ``steps`` (else the longest one); (-1, nan, .) when too short or constant."""
  full = np.nonzero(length == steps)[0]
  cols = full if len(full) else np.array([int(length.argmax())])
  t_end = steps if len(full) else int(length.max())
  e_c, u_c = err[1 : t_end + 1][:, cols], u[1 : t_end + 1][:, cols]
  lag, r = -1, float("nan")
  if t_end > max_lag + 2 and e_c.std() > 1e-12 and u_c.std() > 1e-12:
    lag, r = lagged_correlation(e_c, u_c, max_lag=max_lag)
  return int(lag), float(r), int(len(cols))


def _best_run(explored: np.ndarray, cells: np.ndarray) -> int:
  """The run with the most explored area (ties: most cells)."""
  return int(np.lexsort((cells, explored))[-1])


def select_runs(r: SceneResult, idx, agent: str | None = None) -> SceneResult:
  """The runs ``idx`` of ``r`` as a SceneResult of their own (e.g. one agent's block of a
  ``MixedAgent`` evaluation): per-run values and curves taken, the best run and the correlation
  recomputed over them. The best run's map comes from ``r.maps`` (``evaluate_scene(keep_maps=True)``);
  without it, an empty map unless that run is ``r``'s best. ``wall_s`` stays the whole evaluation's."""
  idx = np.asarray(idx, dtype=np.int64).reshape(-1)
  if len(idx) == 0 or idx.min() < 0 or idx.max() >= r.runs:
    raise ValueError(f"select_runs: run indices {idx.tolist()} outside the {r.runs} runs")
  length, explored, cells = r.length[idx], r.explored_pct[idx], r.cells[idx]
  err, u = r.err[:, idx], r.u[:, idx]
  lag, pearson, corr_runs = _correlation(err, u, length, r.steps, r.max_lag)
  best = _best_run(explored, cells)
  if r.maps is not None:
    best_map = r.maps[idx[best]]
  else:
    best_map = r.best_map if int(idx[best]) == r.best_run else np.zeros((0, 0), np.float32)
  return dataclasses.replace(
    r,
    agent=r.agent if agent is None else agent,
    starts=r.starts[idx],
    length=length,
    collided=r.collided[idx],
    terminated=r.terminated[idx],
    cells=cells,
    explored_pct=explored,
    ate_rmse=r.ate_rmse[idx],
    u_mean=r.u_mean[idx],
    curve=r.curve[:, idx],
    gt=r.gt[:, idx],
    est=r.est[:, idx],
    err=err,
    u=u,
    best_run=best,
    best_map=best_map,
    lag=lag,
    pearson=pearson,
    corr_runs=corr_runs,
    maps=None if r.maps is None else r.maps[idx],
  )


# --- output ----------------------------------------------------------------------------------


def _fmt(s: dict[str, float], f: str) -> str:
  if not s["n"]:
    return "-"
  return f"{f.format(s['mean'])} ± {f.format(s['sd'])} ({f.format(s['best'])})"


def write_table(path: Path, results: list[SceneResult], header: list[str]) -> str:
  """table.md: per scene, one row per agent (mean ± sd (best)), then a compact paper-style table."""
  lines = list(header)
  for scene in dict.fromkeys(r.scene for r in results):
    rows = [r for r in results if r.scene == scene]
    lines += ["", f"## {scene}", ""]
    cols = ["agent", "runs", *[METRICS[k][0] for k in METRICS], "collision %", "lag (steps) / Pearson r (err, U)", "s/step"]
    lines.append("| " + " | ".join(cols) + " |")
    lines.append("|" + "|".join(["---"] * len(cols)) + "|")
    for r in rows:
      agg = r.aggregate()
      vals = [r.agent, str(r.runs), *[_fmt(agg[k], METRICS[k][2]) for k in METRICS], f"{agg['collision_pct']:.0f}"]
      at_bound = " (search bound)" if r.lag == r.max_lag else ""
      vals.append(f"{r.lag}{at_bound} / {r.pearson:.2f} ({r.corr_runs} runs)" if r.lag >= 0 else "-")
      vals.append(f"{r.wall_s / max(int(r.length.max()), 1):.3f}")
      lines.append("| " + " | ".join(vals) + " |")
  scenes = list(dict.fromkeys(r.scene for r in results))
  lines += ["", "## Paper format", "", "Unique visited cells (mean) / best-run explored % (mean explored %) / collision %.", ""]
  lines.append("| agent | " + " | ".join(scenes) + " |")
  lines.append("|---|" + "|".join(["---"] * len(scenes)) + "|")
  for agent in dict.fromkeys(r.agent for r in results):
    cells = []
    for s in scenes:
      rr = [r for r in results if r.agent == agent and r.scene == s]
      if not rr:
        cells.append("-")
        continue
      a = rr[0].aggregate()
      cells.append(f"{a['cells']['mean']:.0f} / {a['explored_pct']['best']:.0f} ({a['explored_pct']['mean']:.0f}) / {a['collision_pct']:.0f}")
    lines.append(f"| {agent} | " + " | ".join(cells) + " |")
  paper_scenes = [s for s in scenes if s in ("env2", "env3", "warehouse")]
  if paper_scenes:
    for agent, vals in PAPER.items():
      lines.append(
        f"| paper {agent} | " + " | ".join(f"{vals[s][0]} / {vals[s][1]} (n/a) / {vals[s][2]}" if s in vals else "-" for s in scenes) + " |"
      )
  lines += ["", "Cells: distinct 0.10 m cells of the ground-truth position (start included). Explored %: share of the scene's reachable free "
            "raster (0.05 m, at lidar height) crossed by lidar beams from the true pose. Collision: physical contact. Best: max "
            "(min for ATE and U). ± is the population sd over runs. Paper numbers are its Table (Env 4 = warehouse); it reports no mean explored %."]  # fmt: skip
  text = "\n".join(lines) + "\n"
  atomic_write_text(path, text)
  return text


def write_csv(path: Path, results: list[SceneResult], seed: int) -> None:
  per_run = [k for k in METRICS if k != "length"]
  keys = ["agent", "scene", "run", "seed", "start_x", "start_y", "start_yaw", "length", "collided", "terminated", *per_run]
  with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
    wr = csv.writer(f)
    wr.writerow(keys)
    for r in results:
      for i in range(r.runs):
        row = [r.agent, r.scene, i, seed, *[f"{v:.4f}" for v in r.starts[i]], int(r.length[i]), int(r.collided[i]), int(r.terminated[i])]
        row += [f"{float(getattr(r, k)[i]):.6g}" for k in per_run]
        wr.writerow(row)


def _jsonable(x):
  if isinstance(x, dict):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, np.ndarray):
    return _jsonable(x.tolist())
  if isinstance(x, (np.floating, float)):
    return None if not math.isfinite(float(x)) else float(x)
  if isinstance(x, (np.integer, np.bool_)):
    return x.item()
  if isinstance(x, Path):
    return str(x)
  return x


def write_json(path: Path, results: list[SceneResult], meta: dict[str, Any]) -> None:
  out = {"meta": meta, "results": []}
  for r in results:
    out["results"].append(
      {
        "agent": r.agent,
        "scene": r.scene,
        "runs": r.runs,
        "steps": r.steps,
        "device": r.device,
        "wall_s": r.wall_s,
        "raster_free_m2": r.raster_free_m2,
        "aggregate": r.aggregate(),
        "best_run": r.best_run,
        "per_run": {
          "start": r.starts,
          "length": r.length,
          "collided": r.collided,
          "terminated": r.terminated,
          **{k: getattr(r, k) for k in METRICS},
        },
        "explored_curve": {"steps": r.curve_steps, "explored_pct": r.curve.T},
      }
    )
  atomic_write_text(path, json.dumps(_jsonable(out), indent=1))


def _git_commit() -> str:
  try:
    return subprocess.run(
      ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent, timeout=5
    ).stdout.strip()
  except Exception:
    return ""


def _slug(s: str) -> str:
  return re.sub(r"[^A-Za-z0-9_.-]+", "-", s).strip("-")


def bag_name(agent_label: str, scene_label: str) -> str:
  """The recording name (``--record``) of one agent on one scene: its bags are ``<name>_run<k>``."""
  return f"{_slug(agent_label)}_{_slug(scene_label)}"


def unique_labels(names: list[str]) -> list[str]:
  """``names`` made unique where they clash as file names (the same slug): later ones get '-2', '-3', ...
  (two checkpoints named alike, scenes with the same file stem from different folders)."""
  out: list[str] = []
  taken: set[str] = set()
  for n in names:
    cand, k = n, 1
    while _slug(cand).lower() in taken:
      k += 1
      cand = f"{n}-{k}"
    taken.add(_slug(cand).lower())
    out.append(cand)
  return out


def eval(
  agent: tuple[str, ...] = ("frontier",),
  scenes: str = "env2,env3,warehouse",
  name: str | None = None,
  out_root: Path = Path("results"),
  figures: bool = True,
  torch_threads: int | None = None,
  options: Annotated[EvalOptions, tyro.conf.arg(name="")] = EvalOptions(),
) -> list[SceneResult]:
  """Evaluate agents on scenes; write results/<name>/table.md, metrics.csv, metrics.json and figures.

  Args:
    agent: agents to evaluate: 'random', 'frontier' and/or checkpoints (a model_<k>.pt, a run folder or
      'latest'); several, space- or comma-separated.
    scenes: comma-separated scene names (env1, env2, env3, warehouse), MJCF paths, or 'procedural:test'
      (the 100 held-out procedural test layouts, one run per layout; 'procedural:test:N' the first N);
      a built-in scene that is not installed is skipped with a message.
    name: results folder name under out_root; default: the agents' names joined by '-'.
    out_root: parent folder of the results.
    figures: write the PNG figures.
    torch_threads: torch CPU threads; default 1 on the CPU (the tensors are small: a thread pool only
      adds overhead, badly so on shared cores), unchanged on CUDA.
    options: the protocol (``EvalOptions``, flags without prefix: --runs, --steps, --seed, --device, --slam, ...).
  """
  import warp as wp

  from aslam.warp_util import default_device

  o = options
  require_int("--runs", o.runs, allow_none=True)
  require_int("--steps", o.steps)
  require_int("--curve-every", o.curve_every)
  require_int("--max-lag", o.max_lag, minimum=0)
  require_int("--torch-threads", torch_threads, allow_none=True)
  require_int("--live-port", o.live_port, minimum=0)
  require(o.live_port <= 65535, f"--live-port must be a TCP port 0..65535, got {o.live_port}")
  for flag, v in (("--collision-range", o.collision_range), ("--spawn-clearance", o.spawn_clearance), ("--spawn-margin", o.spawn_margin)):
    require(v >= 0, f"{flag} must be >= 0, got {v}")
  require(bool([s for a in agent for s in a.split(",") if s]), "--agent: give at least one agent (random, frontier or a checkpoint)")
  check_writable(out_root, "--out-root")
  wp.config.quiet = True
  dev = options.device or default_device()
  if torch_threads is not None:
    torch.set_num_threads(torch_threads)
  elif not dev.startswith("cuda"):
    torch.set_num_threads(1)
  n_runs = options.runs if options.runs is not None else default_runs(dev)
  opts = dataclasses.replace(options, runs=n_runs, device=dev)
  steps, seed = opts.steps, opts.seed
  specs = [s for a in agent for s in a.split(",") if s]
  scene_list = [s.strip() for s in scenes.split(",") if s.strip()]
  ok_scenes = []
  for s in scene_list:
    if is_procedural(s):
      parse_procedural(s, LayoutPoolConfig())  # a bad name fails here
      ok_scenes.append(s)
      continue
    try:
      resolve_scene(s)
      ok_scenes.append(s)
    except SceneError as e:
      if s in BUILTIN_SCENES:
        print(f"skipping scene '{s}': {e}")
      else:
        raise
  if not ok_scenes:
    raise SystemExit("aslam eval: no scene to evaluate")
  agents = [make_agent(s, device=dev, seed=seed, frontier=opts.frontier, stochastic=opts.stochastic) for s in specs]
  agent_labels = unique_labels([a.name for a in agents])
  scene_labels = unique_labels([Path(str(s)).stem for s in ok_scenes])
  if opts.record is not None:  # before any run: a clash or a full open-file table would end the evaluation half-way
    from aslam.ros2.record import bag_paths, check_file_budget

    check_writable(opts.record, "--record")
    for sl in scene_labels:
      for al in agent_labels:
        for p in bag_paths(opts.record, bag_name(al, sl), range(n_runs)):
          require(not p.exists(), f"--record: {p} exists already (recordings are never overwritten); pick another --record folder")
    check_file_budget(n_runs)
  label = name or "-".join(_slug(a) for a in agent_labels)
  out = Path(out_root) / label
  check_writable(out, "results folder")
  date = datetime.datetime.now().isoformat(timespec="seconds")
  print(f"aslam eval -> {out}: agents {agent_labels}, scenes {ok_scenes}, {n_runs} runs x {steps} steps, seed {seed}, device {dev}")
  results: list[SceneResult] = []
  starts: dict[str, np.ndarray] = {}
  for s, sl in zip(ok_scenes, scene_labels):
    for a, al in zip(agents, agent_labels):
      r = evaluate_scene(a, s, opts, starts=starts.get(s), label=al, scene_label=sl)
      starts.setdefault(s, r.starts)
      results.append(r)
      agg = r.aggregate()
      print(
        f"{r.agent} on {r.scene}: cells {agg['cells']['mean']:.0f}, explored {agg['explored_pct']['mean']:.1f}% (best {agg['explored_pct']['best']:.1f}%), "
        f"collisions {agg['collision_pct']:.0f}%, ATE {agg['ate_rmse']['mean']:.3f} m, mean U {agg['u_mean']['mean']:.3f}, {r.wall_s:.0f} s"
      )
  device_name = wp.get_device(dev).name if not dev.startswith("cuda") else torch.cuda.get_device_name(torch.device(dev))
  meta = {
    "date": date,
    "commit": _git_commit(),
    "device": dev,
    "device_name": device_name,
    "agents": agent_labels,
    "agent_specs": specs,
    "scenes": ok_scenes,
    "options": dataclasses.asdict(opts),
  }
  header = [
    f"# aslam eval: {label}",
    "",
    f"{date}, commit {meta['commit'] or '?'}, device {dev} ({device_name}); {n_runs} runs x up to {steps} steps per scene "
    f"(procedural scenes: one run per layout), seed {seed}.",
    "Cells are 0.10 m cells of the ground-truth trajectory. Each cell: mean ± sd (best) over runs.",
  ]
  out.mkdir(parents=True, exist_ok=True)  # only now: an evaluation that fails leaves no empty folder
  clean_stale_tmp(out)  # temporaries of an evaluation killed with SIGKILL while writing
  write_table(out / "table.md", results, header)
  write_csv(out / "metrics.csv", results, seed)
  write_json(out / "metrics.json", results, meta)
  if figures:
    from aslam.eval.figures import write_figures

    for p in write_figures(out, results, opts):
      print(f"figure: {p}")
  print(f"wrote {out / 'table.md'}, {out / 'metrics.csv'}, {out / 'metrics.json'}")
  print((out / "table.md").read_text())
  return results
