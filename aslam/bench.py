"""Benchmarks that print tables: ``aslam bench --what sim|slam|accuracy|learner|scaling|floor|frontier|all``;
``--compare OLD.json`` prints them beside an earlier run's (``aslam.perf.compare``).

Every stage is timed as its own captured graph (a CUDA graph; on the CPU Warp's recorded launch
stream, as BatchSim and WarpSlam replay it, or with ``--no-cpu-graphs`` the plain launch sequence
from Python, as the CPU figures before 2026-12-21): warm-up replays first, then ``repeats`` batches of ``reps`` replays, each batch timed
with a device synchronization; the table shows the median per replay. Variants are timed in
the same process, on the same card.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import torch
import warp as wp

from aslam.warp_util import time_stage

__all__ = ["bench", "time_stage"]


@dataclass
class _Row:
  stage: str
  n: int
  variant: str
  ms: float

  @property
  def steps_per_s(self) -> float:
    return self.n / (self.ms * 1e-3)


def _print_table(title: str, rows: list[_Row]) -> None:
  print(f"\n{title}")
  print(f"| {'stage':<14} | {'N':>6} | {'variant':<34} | {'ms/step':>8} | {'env-steps/s':>12} |")
  print(f"|{'-' * 16}|{'-' * 8}|{'-' * 36}|{'-' * 10}|{'-' * 14}|")
  for r in rows:
    print(f"| {r.stage:<14} | {r.n:>6} | {r.variant:<34} | {r.ms:>8.3f} | {r.steps_per_s:>12,.0f} |")


def _drive(sim, k: int) -> None:
  """A few steps of random forward commands so that contacts and scans are realistic (the sim alone, no env)."""
  g = torch.Generator(device=sim.torch_device)
  g.manual_seed(0)
  for _ in range(k):
    v = 0.2 + 0.2 * torch.rand(sim.num_envs, device=sim.torch_device, generator=g)
    w = 2 * torch.rand(sim.num_envs, device=sim.torch_device, generator=g) - 1
    sim.step(v, w)


def _sim_variants() -> dict[str, dict]:
  """Named SimConfig overrides compared by ``bench --what sim``."""
  from aslam.lidar import LidarConfig
  from aslam.sim.layouts import LayoutPoolConfig

  return {
    "5 substeps, mesh lidar": {"substeps": 5},
    # a different procedural layout per world (256-layout training bank, difficulty 0..1), pool lidar
    "2 substeps, per-world layouts": {"substeps": 2, "scene": "procedural", "layouts": LayoutPoolConfig(count=256)},
    "2 substeps, per-world layouts, grid lidar": {"substeps": 2, "scene": "procedural", "layouts": LayoutPoolConfig(count=256, lidar_grid=1.0)},
    "2 substeps, mesh lidar": {"substeps": 2},
    "5 substeps, mjwarp rays + bvh": {"substeps": 5, "lidar": LidarConfig(backend="mjwarp", mjwarp_bvh=True)},
    "5 substeps, mjwarp rays, no bvh": {"substeps": 5, "lidar": LidarConfig(backend="mjwarp", mjwarp_bvh=False)},
    "5 substeps, sap_tile broadphase": {"substeps": 5, "broadphase": "sap_tile"},
  }


def bench_sim(sizes, scene: str, device: str, variants: list[str], reps: int, repeats: int = 5, graph: bool = True) -> list[_Row]:
  from aslam.sim import SimConfig

  presets = _sim_variants()
  rows = []
  for n in sizes:
    for name in variants:
      rows += _bench_sim_variant(replace(SimConfig(scene=scene, num_envs=n, device=device), **presets[name]), name, reps, repeats, graph)
  return rows


def _bench_sim_variant(cfg, name: str, reps: int, repeats: int = 5, graph: bool = True) -> list[_Row]:
  """Physics, lidar and the whole sim step of one configuration (the sim is freed on return)."""
  from aslam.sim import BatchSim

  sim = BatchSim(cfg)
  n, device = cfg.num_envs, sim.device
  _drive(sim, 20)
  sim.check()
  rows = [_Row(stage, n, name, time_stage(fn, device, reps, repeats, graph=graph)) for stage, fn in sim.timing_stages().items()]
  sim.check()
  print(f"  done N={n} {name}: max contacts in a substep {sim.max_contacts_seen}", flush=True)
  return rows


SLAM_VARIANTS = {
  "anchor": {"mode": "anchor"},
  "marginalize": {"mode": "marginalize"},
  "anchor, nearest coarse": {"mode": "anchor", "coarse_lookup": "nearest"},
  "anchor, per-env block 256": {"mode": "anchor", "per_env_block_dim": 256},
  # issue 15: the gradient match covariance with odometry noise calibrated to the simulator's
  # (1.5x BatchSim's default), with and without the map-variance term (docs/slam.md)
  "gradient covariance": {"mode": "anchor", "match_covariance": "gradient", "odom_sd": (0.0015, 0.03, 0.0015, 0.03)},
  "gradient + map variance": {
    "mode": "anchor",
    "match_covariance": "gradient",
    "odom_sd": (0.0015, 0.03, 0.0015, 0.03),
    "map_var_scale": 5.0,
  },
}
"""Named SlamConfig overrides compared by ``bench --what slam``."""


def bench_slam(sizes, scene: str, device: str, reps: int, variants=("anchor",), repeats: int = 5, graph: bool = True) -> list[_Row]:
  from aslam.sim import BatchSim, SimConfig
  from aslam.slam import SlamConfig, WarpSlam

  rows = []
  for n in sizes:
    for variant in variants:
      sim = BatchSim(SimConfig(scene=scene, num_envs=n, device=device, spawn_margin=0.3))
      slam = WarpSlam.from_sim(SlamConfig(**SLAM_VARIANTS[variant]), sim)
      slam.reset(torch.arange(n, device=sim.torch_device), sim.pose.clone())
      for _ in range(30):
        _drive(sim, 1)
        slam.step(sim.ranges, sim.odom)
      for name, fn in slam.timing_stages(sim.ranges, sim.odom).items():
        rows.append(_Row(name, n, variant, time_stage(fn, device, reps, repeats, graph=graph)))
      print(f"  done N={n} {variant}", flush=True)
      del sim, slam
  return rows


FRONTIER_PLANNERS = ("legacy", "auto", "dijkstra", "sweep")
"""``FrontierConfig.planner`` values ``bench --what frontier`` compares."""


def _frontier_run(scene: str, n: int, device: str, steps: int, planner: str, warmup: int = 3) -> dict:
  """One timed drive of the frontier explorer with ``planner`` from the evaluation's starts (seed 0)."""
  from aslam.agents import FrontierAgent, FrontierConfig
  from aslam.eval.run import EvalOptions, eval_env

  agent = FrontierAgent(FrontierConfig(planner=planner))
  env, _, starts, _ = eval_env(agent.base_env_config(), scene, EvalOptions(runs=n, steps=steps, seed=0, device=device))
  dev = env.device
  sync = (lambda: torch.cuda.synchronize(dev)) if dev.type == "cuda" else (lambda: None)
  agent.reset(env)
  for _ in range(warmup):  # Warp module loads and first allocations, then the same episode from its start
    env.step_command(agent.act(env))
  env.reset(poses=torch.as_tensor(starts, dtype=torch.float32, device=dev))
  agent.reset(env)
  name = "_plan_legacy" if planner == "legacy" else "_plan"
  plan = getattr(agent, name)
  plan_s = [0.0]

  def timed(*args):
    sync()
    t0 = time.perf_counter()
    plan(*args)
    sync()
    plan_s[0] += time.perf_counter() - t0

  setattr(agent, name, timed)
  active = torch.ones(env.num_envs, dtype=torch.bool, device=dev)
  act_s = env_s = 0.0
  for _ in range(steps):
    sync()
    t0 = time.perf_counter()
    cmd = agent.act(env)
    sync()
    t1 = time.perf_counter()
    env.step_command(cmd * active[:, None])
    active = active & ~env.terminated
    sync()
    env_s += time.perf_counter() - t1
    act_s += t1 - t0
  world_plans = agent.world_plan_count
  return {
    "n": env.num_envs,
    "act_ms": 1e3 * act_s / steps,
    "plan_ms_per_step": 1e3 * plan_s[0] / steps,
    "world_plan_ms": 1e3 * plan_s[0] / max(world_plans, 1),
    "plan_calls": agent.plan_count,
    "world_plans": world_plans,
    "env_ms": 1e3 * env_s / steps,
    "running": int(active.sum()),
    "finished": int(agent.finished.sum()),
  }


def bench_frontier(scene: str, n: int, device: str, steps: int, planners, repeats: int = 1, log=print) -> list[dict]:
  """The frontier explorer's cost per step and per plan, for each ``FrontierConfig.planner`` in
  ``planners``, over ``steps`` steps of the evaluation protocol (``aslam.eval.run.eval_env``, seed
  0; procedural scenes: one world per layout, ``n`` ignored), ``repeats`` times interleaved (the
  medians are reported). Every act() and every plan is timed with a device synchronization."""
  import statistics

  if not str(device).startswith("cuda"):
    torch.set_num_threads(1)  # as aslam eval: small tensors, shared cores
  runs: dict[str, list[dict]] = {p: [] for p in planners}
  for r in range(repeats):
    for p in planners:
      runs[p].append(_frontier_run(scene, n, device, steps, p))
      x = runs[p][-1]
      log(f"  frontier {p} (repeat {r + 1}/{repeats}): {x['act_ms']:.1f} ms/step, {x['world_plans']} world plans, {x['world_plan_ms']:.2f} ms each")
  rows = []
  for p in planners:
    med = {k: statistics.median(x[k] for x in runs[p]) for k in runs[p][0]}
    rows.append({"planner": p, **med, "repeats": repeats})
  return rows


def _print_frontier(scene: str, steps: int, rows: list[dict]) -> None:
  print(f"\nfrontier explorer ({scene}, {steps} steps; medians of {rows[0]['repeats']} runs)")
  print("| planner | N | act ms/step | plan ms/step | plan calls | world plans | ms / world plan | env ms/step | act speed-up |")
  print("|---|---|---|---|---|---|---|---|---|")
  base = rows[0]["act_ms"]
  for r in rows:
    print(
      f"| {r['planner']} | {r['n']:.0f} | {r['act_ms']:.1f} | {r['plan_ms_per_step']:.1f} | {r['plan_calls']:.0f} | {r['world_plans']:.0f} "
      f"| {r['world_plan_ms']:.2f} | {r['env_ms']:.1f} | {base / r['act_ms']:.1f}x |"
    )


def bench(
  what: Literal["sim", "slam", "accuracy", "learner", "scaling", "floor", "frontier", "all", "none"] = "all",
  sizes: tuple[int, ...] | None = None,
  scene: str = "env1",
  device: str | None = None,
  reps: int = 20,
  repeats: int = 5,
  sim_variants: tuple[str, ...] = (
    "5 substeps, mesh lidar",
    "2 substeps, mesh lidar",
    "5 substeps, mjwarp rays + bvh",
    "5 substeps, sap_tile broadphase",
  ),
  slam_variants: tuple[str, ...] = ("anchor", "marginalize", "anchor, nearest coarse"),
  accuracy_envs: int | None = None,
  accuracy_steps: int | None = None,
  learner_variants: tuple[str, ...] | None = None,
  learner_steps: int = 64,
  learner_mini_batches: int = 4,
  scaling_steps: int = 32,
  scaling_budget_s: float = 0.0,
  frontier_scene: str = "procedural:test:20",
  frontier_steps: int = 300,
  frontier_planners: tuple[str, ...] = ("legacy", "auto"),
  frontier_repeats: int = 1,
  accuracy_scenes: tuple[str, ...] = ("env1", "env2", "env3", "warehouse"),
  accuracy_drivers: tuple[str, ...] = ("wander", "frontier", "policy", "random"),
  accuracy_policy: str = "env1_uncertainty",
  accuracy_corridor: bool = True,
  out: Path | None = None,
  compare: Path | None = None,
  load: Path | None = None,
  cpu_graphs: bool = True,
) -> None:
  """Prints benchmark tables.

  Args:
    what: 'sim', 'slam', 'accuracy', 'learner' (PPO update and policy step variants,
      aslam.perf.learner), 'scaling' (env-steps/s and memory per env for each size, one process
      per size, aslam.perf.scaling), 'floor' (bytes and FLOPs per env-step of each stage,
      aslam.perf.floor; no timing), 'frontier' (the frontier explorer's cost per step and per plan,
      ``bench_frontier``), 'all' (sim, slam, accuracy, learner) or 'none' (with --load).
    sizes: numbers of envs; default 1024, 4096, 8192, 16384 on CUDA (scaling: up to 32768), 4 and 16 on the CPU.
    scene: scene name or MJCF path.
    device: warp device (default: CUDA if present).
    reps: replays per timed batch.
    repeats: timed batches per stage (the median is reported).
    sim_variants: simulator variants to compare.
    slam_variants: SLAM variants to compare (keys of ``SLAM_VARIANTS``); the accuracy run covers each.
    accuracy_envs: envs for the SLAM accuracy run (default 64 on CUDA, the largest size on the CPU).
    accuracy_steps: steps of the accuracy run (default 600 on CUDA, 60 on the CPU).
    accuracy_scenes: scenes of the accuracy run.
    accuracy_drivers: driving styles of the accuracy run (wander, frontier, policy, random).
    accuracy_policy: the checkpoint of the 'policy' driver (a shipped name or a path).
    accuracy_corridor: also run the straight-corridor case.
    learner_variants: keys of ``aslam.perf.learner.LEARNER_VARIANTS`` (default: all but compile on
      CUDA, the default and the exact variants on the CPU).
    learner_steps: rollout steps per env of the learner benchmark.
    learner_mini_batches: mini-batches per epoch of the learner benchmark.
    scaling_steps: rollout steps per env of the scaling benchmark's PPO iterations.
    scaling_budget_s: start no further size after this many seconds (0: no limit).
    frontier_scene: scene of the frontier benchmark (procedural scenes: one world per layout;
      other scenes: the first of ``sizes`` worlds, default 20).
    frontier_steps: steps of each timed frontier drive.
    frontier_planners: ``FrontierConfig.planner`` values to compare (legacy: the original planner;
      the first is the speed-up's baseline).
    frontier_repeats: interleaved timed drives per planner (the median is reported).
    out: optional JSON file for the raw numbers (what --compare and --load read).
    compare: an earlier run's JSON: print this run's tables beside it (ratio old / new time).
    load: compare this JSON instead of running anything (with --compare).
    cpu_graphs: on the CPU, time the sim and SLAM stages as captured graphs (what BatchSim and
      WarpSlam replay); False: launched from Python (the CPU figures before 2026-12-21).
  """
  from aslam.perf.compare import compare_results, format_comparison, load_results
  from aslam.perf.learner import LEARNER_VARIANTS
  from aslam.safety import check_writable, require, require_int
  from aslam.warp_util import default_device

  whats = ("sim", "slam", "accuracy", "learner", "scaling", "floor", "frontier", "all", "none")
  require(what in whats, f"--what must be one of {', '.join(whats)}, got {what!r}")
  require_int("--reps", reps)
  require_int("--repeats", repeats)
  require_int("--accuracy-envs", accuracy_envs, allow_none=True)
  require_int("--accuracy-steps", accuracy_steps, allow_none=True)
  require_int("--learner-steps", learner_steps)
  require_int("--learner-mini-batches", learner_mini_batches)
  require_int("--scaling-steps", scaling_steps)
  require_int("--frontier-steps", frontier_steps)
  require_int("--frontier-repeats", frontier_repeats)
  for v in frontier_planners:
    require(v in FRONTIER_PLANNERS, f"--frontier-planners: unknown planner {v!r}; known: {', '.join(FRONTIER_PLANNERS)}")
  for v in learner_variants or ():
    require(v in LEARNER_VARIANTS, f"--learner-variants: unknown variant {v!r}; known: {', '.join(LEARNER_VARIANTS)}")
  for n in sizes or ():
    require_int("--sizes", n)
  for v in sim_variants:
    require(v in _sim_variants(), f"--sim-variants: unknown variant {v!r}; known: {', '.join(_sim_variants())}")
  for v in slam_variants:
    require(v in SLAM_VARIANTS, f"--slam-variants: unknown variant {v!r}; known: {', '.join(SLAM_VARIANTS)}")
  if out is not None:
    check_writable(out, "--out", is_file=True)
  old = load_results(compare) if compare is not None else None  # a bad file fails before any work
  if load is not None:
    require(old is not None, "--load compares a results file: give --compare OLD.json too")
    new = load_results(load)
    print(format_comparison(compare_results(new, old), new, old))
    return
  require(what != "none", "--what none only makes sense with --load NEW.json --compare OLD.json")
  wp.config.quiet = True
  device = device or default_device()
  cuda = device.startswith("cuda")
  given_sizes = sizes
  if sizes is None:
    sizes = ((1024, 4096, 8192, 16384, 32768) if what == "scaling" else (1024, 4096, 8192, 16384)) if cuda else (4, 16)
  name = wp.get_device(device).name
  print(f"device: {device} ({name}), warp {wp.__version__}, torch {torch.__version__}, date {time.strftime('%Y-%m-%d')}")
  results: dict = {"device": name, "date": time.strftime("%Y-%m-%d"), "cpu_graphs": bool(cpu_graphs)}
  graph = bool(cpu_graphs) or cuda  # CUDA stages are always timed as graphs

  def save() -> None:  # also after each learner variant and scaling size: a time-out keeps what was measured
    if out is not None:
      from aslam.safety import atomic_write_text

      out.parent.mkdir(parents=True, exist_ok=True)
      atomic_write_text(out, json.dumps(results, indent=1, default=float))

  if what in ("sim", "all"):
    rows = bench_sim(sizes, scene, device, list(sim_variants), reps, repeats, graph=graph)
    _print_table(f"simulator ({scene}; per-world layout variants: procedural)", rows)
    base = "2 substeps, mesh lidar"
    for per in ("2 substeps, per-world layouts", "2 substeps, per-world layouts, grid lidar"):
      for n in sizes:
        a = [r for r in rows if r.n == n and r.variant == base and r.stage == "sim step"]
        b = [r for r in rows if r.n == n and r.variant == per and r.stage == "sim step"]
        if a and b:
          print(f"{per} / single scene ({scene}) sim-step throughput at N={n}: {b[0].steps_per_s / a[0].steps_per_s:.1%} (target >= 70 %)")
    results["sim"] = [r.__dict__ for r in rows]
  if what in ("slam", "all"):
    rows = bench_slam(sizes, scene, device, reps, variants=slam_variants, repeats=repeats, graph=graph)
    _print_table(f"Warp SLAM ({scene})", rows)
    results["slam"] = [r.__dict__ for r in rows]
  if what in ("accuracy", "all"):
    # ATE, NEES and corr(error, U) per scene x driver x SLAM variant (the protocol of
    # aslam.eval.consistency, docs/validation.md "Covariance consistency")
    from aslam.eval.consistency import consistency_table
    from aslam.slam import SlamConfig

    acc_n = accuracy_envs or (64 if cuda else max(sizes))
    acc_steps = accuracy_steps or (600 if cuda else 60)
    variants = {name: SlamConfig(**SLAM_VARIANTS[name]) for name in slam_variants}
    table = consistency_table(
      scenes=accuracy_scenes,
      drivers=accuracy_drivers,
      variants=variants,
      n=acc_n,
      steps=acc_steps,
      device=device,
      policy=accuracy_policy,
      with_corridor=accuracy_corridor,
      log=lambda m: print(m, flush=True),
    )
    # one entry per scene/driver/variant, with the keys --compare reads (envs, ate_rmse_m, mean_u)
    results["accuracy"] = {
      f"{Path(r['scene']).stem}/{r['driver']}/{r['variant']}": {"envs": r["runs"], "ate_rmse_m": r["ate_m"], "mean_u": r["mean_u_fixed"], **r}
      for r in table["rows"]
    }
    if "corridor" in table:
      results["accuracy_corridor"] = table["corridor"]
  if what in ("learner", "all"):
    from aslam.perf.learner import DEFAULT_VARIANTS, bench_learner, format_learner

    variants = learner_variants or (DEFAULT_VARIANTS if cuda else ("rsl-rl", "exact (graph + sync-free)"))
    rows = bench_learner(
      sizes,
      learner_steps,
      variants,
      device,
      repeats=min(repeats, 3),
      num_mini_batches=learner_mini_batches,
      on_variant=lambda r: (results.update(learner=r), save()),
    )
    print(f"\nlearner (PPO + GRU, {learner_steps} steps per env, {learner_mini_batches} mini-batches, FakeEnv)\n" + format_learner(rows))
    results["learner"] = rows
  if what == "scaling":
    from aslam.perf.scaling import bench_scaling, format_scaling

    deadline = time.time() + scaling_budget_s if scaling_budget_s > 0 else None
    res = bench_scaling(
      sizes,
      scene,
      device,
      steps_per_env=scaling_steps,
      reps=reps,
      deadline=deadline,
      on_size=lambda p: (results.update(scaling=p["rows"], scaling_mem=p["mem"]), save()),
    )
    print(f"\nscaling ({scene})\n" + format_scaling(res))
    results["scaling"] = res["rows"]
    results["scaling_mem"] = res["mem"]
    results["scaling_stopped"] = res["stopped"]
  if what == "frontier":
    rows = bench_frontier(frontier_scene, given_sizes[0] if given_sizes else 20, device, frontier_steps, frontier_planners, frontier_repeats)
    _print_frontier(frontier_scene, frontier_steps, rows)
    results["frontier"] = [
      {"stage": stage, "n": int(r["n"]), "variant": r["planner"], "ms": r[key], **r}
      for r in rows
      for stage, key in (("act", "act_ms"), ("world plan", "world_plan_ms"), ("env step", "env_ms"))
    ]
  if what == "floor":
    from aslam.perf.floor import floor_table, format_floor

    rows = floor_table()
    print("\n" + format_floor(rows))
    results["floor"] = rows
  save()
  if old is not None:
    print("\n" + format_comparison(compare_results(results, old), results, old))
