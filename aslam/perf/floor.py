"""Floor analysis (issue 19): bytes moved and FLOPs per env-step of each stage, from the configs.

``stage_costs`` counts, for one env and one control step, what each stage must read and write in
device memory and the arithmetic it must do, from the array sizes and loop counts of the code
(``SimConfig``, ``LidarConfig``, ``SlamConfig``, ``PolicyConfig``, ``PPOConfig``, the scene's geom
count), so the figures follow the configuration. Conventions:

- contiguous arrays count their bytes once per pass; scattered accesses (map cells, hash slots)
  count a 32-byte DRAM sector each, except where a stage re-reads a structure that fits in L2
  (the lidar's BVH, shared by all envs): that counts once per step, not per env;
- FLOPs count multiply-adds as 2; float64 work is counted separately (it runs at a lower rate);
- the learner's FLOPs are its dense products (GRU gates and MLP layers, forward and backward = 3x
  forward, each epoch); its bytes the activations written and read back once per epoch.

``floor_ms(costs, n, ceilings)`` is max(bytes / bandwidth, flops / rate) for N envs on a card of
measured ``ceilings`` (``measure_ceilings``: a device-to-device copy, matmuls by precision);
``floor_table`` pairs them with measured stage times. Sequential dependencies are a separate
bound for the GRU (T dependent steps per mini-batch: ``gru_chain``), reported beside the floor.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["StageCost", "stage_costs", "measure_ceilings", "floor_ms", "floor_table", "format_floor", "DEFAULT_CEILINGS"]

SECTOR = 32
"""Bytes of one DRAM sector: the unit of a scattered access."""

DEFAULT_CEILINGS = {
  "device": "H100 (nominal, not measured)",
  "copy_gbs": 3000.0,
  "fp32_tflops": 50.0,
  "tf32_tflops": 350.0,
  "bf16_tflops": 700.0,
  "fp64_tflops": 50.0,
}
"""Stand-ins until ``measure_ceilings`` ran on the card (H100 SXM: ~3.0 TB/s device copy; 67 / 495 /
990 / 67 TFLOP/s datasheet fp32 / tf32 / bf16 / fp64-tensor peaks, derated to what libraries reach)."""


@dataclass
class StageCost:
  stage: str
  bytes: float
  """Bytes per env-step that must cross device memory."""
  flops: float
  """Floating-point operations per env-step (float32 unless ``precision`` says otherwise)."""
  precision: str = "fp32"
  """Which compute ceiling applies: fp32, fp64, tf32 or bf16."""
  note: str = ""
  parts: dict[str, float] = field(default_factory=dict)


def _geoms(scene: str) -> int:
  from aslam.scenes.registry import compose_scene

  mjm, _ = compose_scene(scene)
  return int(mjm.ngeom)


def stage_costs(
  env_cfg=None, policy=None, ppo=None, steps_per_env: int = 64, num_mini_batches: int = 4, ngeom: int | None = None, traj_per_env: float = 1.2
) -> list[StageCost]:
  """Per env-step costs of every stage for these configs (defaults: the training defaults).

  ``traj_per_env``: trajectories per env and rollout (1 + episode ends per rollout; the recurrent
  mini-batches pad each to ``steps_per_env``)."""
  from aslam.env.config import EnvConfig, obs_dim
  from aslam.rl.config import PolicyConfig, PPOConfig

  env_cfg = env_cfg or EnvConfig()
  policy, ppo = policy or PolicyConfig(), ppo or PPOConfig()
  sim, lid, slam = env_cfg.sim, env_cfg.sim.lidar, env_cfg.warp_slam
  f4, f8 = 4, 8
  nb = lid.n_beams
  ng = ngeom if ngeom is not None else _geoms(sim.scene)
  out: list[StageCost] = []

  # sim: MJWarp keeps every geom's pose per world; each kinematics pass writes them and the NxN
  # broadphase reads them (substeps + the final-pose collision pass); the robot's own state is small
  passes = sim.substeps + 1
  geom_bytes = ng * 12 * f4  # geom_xpos (3) + geom_xmat (9)
  sim_bytes = passes * 2 * geom_bytes + passes * 4 * 1024  # + per-world dof/constraint arrays (~4 KB a pass)
  robot_geoms = 3
  sim_flops = passes * (ng * 40 + robot_geoms * ng * 12)  # poses (rotation products) + AABB tests of the robot's geoms
  out.append(StageCost("sim", sim_bytes, sim_flops, note=f"{ng} geoms per world, {passes} kinematics + broadphase passes", parts={"ngeom": ng}))

  # lidar: one ray per beam through a BVH of the static scene (shared, cached): writes ranges + true_dist
  ntri = 12 * ng
  lid_flops = nb * (2 * math.log2(max(ntri, 2)) * 20 + 4 * 30)
  out.append(StageCost("lidar", nb * 2 * f4 + 3 * f4, lid_flops, note=f"{nb} rays, ~{ntri} triangles, BVH in L2"))

  # SLAM
  H, W = slam.grid_size
  grid = H * W * f4
  L = slam.window
  ncand = slam.steps_xy**2 * slam.steps_th
  coarse_beams = math.ceil(nb / slam.coarse_beam_stride)
  fine_beams = math.ceil(nb / slam.beam_stride)
  lookups_coarse = ncand * coarse_beams
  lookups_fine = slam.refine_levels * 27 * fine_beams
  reads_per = 1 if slam.coarse_lookup == "nearest" else 4
  lookup_flops = 10 + 3 * reads_per  # transform + (bilinear) weights
  match_bytes = min(grid, (lookups_coarse * reads_per + lookups_fine * 4) * SECTOR) + nb * f4 + ncand * f4 * 2
  out.append(
    StageCost(
      "slam/match",
      match_bytes,
      (lookups_coarse + lookups_fine) * lookup_flops,
      note=f"{ncand} coarse candidates x {coarse_beams} beams + {slam.refine_levels} x 27 x {fine_beams}; bytes: the env's map once",
      parts={"lookups": lookups_coarse + lookups_fine, "map_bytes": grid},
    )
  )
  window_bytes = L * (3 * f4 + 2 * (3 + 9) * f8) + L * 2 * 9 * f8  # poses, odometry + scan factors (mean, info), H blocks
  lin_flops = L * 2 * 150  # two factors per pose: residual + 3x3 Jacobians + J^T W J
  solve_flops = L * (3 * 27 + 4 * 27)  # block-tridiagonal Cholesky + two sweeps
  out.append(StageCost("slam/advance", L * 3 * f4 + 6 * f8, 200, precision="fp64"))
  out.append(
    StageCost(
      "slam/gauss-newton",
      slam.gn_iterations * 2 * window_bytes,
      slam.gn_iterations * (lin_flops + solve_flops),
      precision="fp64",
      note="one thread per env, float64",
    )
  )
  out.append(StageCost("slam/covariance", 2 * window_bytes, lin_flops + solve_flops + 200, precision="fp64", note="newest 3x3 block of H^-1"))
  mean_range_cells = 2.0 / slam.resolution  # a beam crosses ~range / resolution cells (2 m mean in the mazes)
  cells = nb * mean_range_cells
  out.append(
    StageCost("slam/map update", cells * SECTOR, cells * 6, note=f"{nb} beams x ~{mean_range_cells:.0f} cells, read-modify-write, scattered")
  )

  # reward, U, visited cells, resets, observation: per-env element-wise work
  od = obs_dim(env_cfg)
  rew_bytes = 2 * SECTOR + 9 * f4 + 40 * f4 + nb * f4 + od * f4  # hash probe, covariance, ~40 per-env arrays, ranges in, obs out
  out.append(StageCost("reward + reset + obs", rew_bytes, 200, note="visited-cell probe, U(Sigma), reward terms, masked resets, observation"))

  # policy inference: actor + critic, one GRU step and the MLP, plus the transition's storage writes
  h = policy.rnn_hidden_dim
  gru_f = 3 * (od + h) * h * 2
  mlp_f = 0
  prev = h
  for d in policy.hidden_dims:
    mlp_f += prev * d * 2
    prev = d
  actor_f = gru_f + mlp_f + prev * 2 * 2
  critic_f = gru_f + mlp_f + prev * 1 * 2
  models = 2 if policy.critic_recurrent else 1
  store = od * f4 + models * h * f4 + (2 + 1 + 1 + 4 + 1 + 1) * f4  # obs, saved hidden states, action, value, log p, params, reward, done
  pol_bytes = od * f4 + models * 2 * h * f4 + store
  out.append(StageCost("policy", pol_bytes, actor_f + critic_f, note="weights shared (cached); per env: obs, recurrent state in/out, storage"))

  # update: epochs x (forward + backward) of both models over the padded trajectories
  pad = traj_per_env
  E = ppo.num_learning_epochs
  upd_flops = E * 3 * (pad * 2 * gru_f + actor_f - gru_f + critic_f - gru_f)
  act_bytes = E * 2 * models * (pad * (3 * h + h) + sum(policy.hidden_dims) * 2) * f4  # activations written, read back by backward
  upd_bytes = act_bytes + E * (od + 12) * f4
  out.append(
    StageCost(
      "update",
      upd_bytes,
      upd_flops,
      note=f"{E} epochs x fwd+bwd, padding x{pad:.2f}; fp32 (tf32 / bf16 floors in the ratio table)",
      parts={"gru_chain_steps_per_update": E * num_mini_batches * 3 * steps_per_env * models},
    )
  )
  return out


def floor_ms(c: StageCost, n: int, ceil: dict[str, float]) -> tuple[float, str]:
  """(floor ms for N envs, 'memory' or 'compute') on a card of ceilings ``ceil``."""
  t_mem = c.bytes * n / (ceil["copy_gbs"] * 1e9) * 1e3
  rate = ceil.get(f"{c.precision}_tflops") or ceil["fp32_tflops"]
  t_cmp = c.flops * n / (rate * 1e12) * 1e3
  return (t_mem, "memory") if t_mem >= t_cmp else (t_cmp, "compute")


def gru_chain_ms(c: StageCost, n: int, steps_per_env: int, step_latency_us: float = 8.0) -> float:
  """The update's dependency bound per step of N envs: T dependent GRU products per mini-batch,
  forward and backward, each at least ``step_latency_us`` (a small GEMM's launch-to-finish)."""
  per_update_ms = c.parts["gru_chain_steps_per_update"] * step_latency_us * 1e-3
  return per_update_ms / steps_per_env


def measure_ceilings(device: str = "cuda:0", gib: float = 1.0) -> dict[str, Any]:
  """The card's two ceilings, measured: device-to-device copy bandwidth (read + write bytes) and
  dense matmul rates (fp32, tf32, bf16, fp64) of an 8192^2 product through cuBLAS."""
  import torch

  dev = torch.device(device)

  def timed(fn, k):
    fn()
    torch.cuda.synchronize(dev)
    t0 = time.perf_counter()
    for _ in range(k):
      fn()
    torch.cuda.synchronize(dev)
    return (time.perf_counter() - t0) / k

  n = int(gib * 2**30 / 4)
  a = torch.rand(n, device=dev)
  b = torch.empty_like(a)
  t = timed(lambda a=a, b=b: b.copy_(a), 10)
  out: dict[str, Any] = {"device": torch.cuda.get_device_name(dev), "copy_gbs": 2 * a.numel() * 4 / t / 1e9}
  del a, b
  m = 8192
  prev = torch.backends.cuda.matmul.allow_tf32
  for name, dtype, tf32 in (
    ("fp32", torch.float32, False),
    ("tf32", torch.float32, True),
    ("bf16", torch.bfloat16, False),
    ("fp64", torch.float64, False),
  ):
    torch.backends.cuda.matmul.allow_tf32 = tf32
    x = torch.rand(m, m, device=dev, dtype=dtype)
    y = torch.rand(m, m, device=dev, dtype=dtype)
    k = 2 if dtype == torch.float64 else 5
    t = timed(lambda x=x, y=y: x @ y, k)
    out[f"{name}_tflops"] = 2 * m**3 / t / 1e12
    del x, y
  torch.backends.cuda.matmul.allow_tf32 = prev
  torch.cuda.empty_cache()
  return out


def floor_table(
  n: int = 8192, ceilings: dict | None = None, measured: dict[str, float] | None = None, steps_per_env: int = 64, **kw
) -> list[dict[str, Any]]:
  """Rows per stage: bytes and FLOPs per env-step, the floor for N envs, measured ms and ratio."""
  ceil = ceilings or DEFAULT_CEILINGS
  rows = []
  for c in stage_costs(steps_per_env=steps_per_env, **kw):
    fl, bound = floor_ms(c, n, ceil)
    r = {
      "stage": c.stage,
      "n": n,
      "bytes_per_env_step": c.bytes,
      "flops_per_env_step": c.flops,
      "precision": c.precision,
      "floor_ms": fl,
      "bound": bound,
      "note": c.note,
    }
    if c.stage == "update":
      for p in ("tf32", "bf16"):
        r[f"floor_ms_{p}"] = max(c.bytes * n / (ceil["copy_gbs"] * 1e9) * 1e3, c.flops * n / (ceil[f"{p}_tflops"] * 1e12) * 1e3)
      r["gru_chain_ms"] = gru_chain_ms(c, n, steps_per_env)
    m = (measured or {}).get(c.stage)
    if m is not None and m == m:
      r["measured_ms"] = m
      r["ratio"] = m / fl if fl > 0 else float("inf")
    rows.append(r)
  return rows


def format_floor(rows: list[dict[str, Any]], ceilings: dict | None = None) -> str:
  ceil = ceilings or DEFAULT_CEILINGS
  n = rows[0]["n"] if rows else 0
  lines = [
    f"floor per step of N={n} envs on {ceil.get('device')}: copy {ceil['copy_gbs']:,.0f} GB/s, fp32 {ceil['fp32_tflops']:.0f}, "
    f"tf32 {ceil['tf32_tflops']:.0f}, bf16 {ceil['bf16_tflops']:.0f}, fp64 {ceil['fp64_tflops']:.0f} TFLOP/s",
    f"| {'stage':<22} | {'bytes/env-step':>14} | {'FLOP/env-step':>13} | {'floor ms':>9} | {'bound':<11} | {'measured ms':>11} | {'ratio':>7} |",
    f"|{'-' * 24}|{'-' * 16}|{'-' * 15}|{'-' * 11}|{'-' * 13}|{'-' * 13}|{'-' * 9}|",
  ]
  for r in rows:
    m = f"{r['measured_ms']:.3f}" if "measured_ms" in r else "-"
    ratio = f"{r['ratio']:.1f}x" if "ratio" in r else "-"
    lines.append(
      f"| {r['stage']:<22} | {r['bytes_per_env_step']:>14,.0f} | {r['flops_per_env_step']:>13,.0f} | {r['floor_ms']:>9.4f} | {r['bound'] + ('/' + r['precision'] if r['precision'] != 'fp32' else ''):<11} | {m:>11} | {ratio:>7} |"
    )
    if r["stage"] == "update":
      lines.append(
        f"|   update, tf32 / bf16 floor ms: {r['floor_ms_tf32']:.3f} / {r['floor_ms_bf16']:.3f}; GRU dependency chain >= {r['gru_chain_ms']:.3f} ms (8 us per dependent product)"
      )
  return "\n".join(lines)


def measured_from_results(n: int, scaling: dict | None = None, train: dict | None = None, learner: list | None = None) -> dict[str, float]:
  """Stage -> measured ms per step of N envs from the GPU run's JSON files (scaling rows for the sim
  and SLAM stages, the baseline training profile for reward/policy, the learner's update)."""
  m: dict[str, float] = {}
  for r in (scaling or {}).get("scaling", []) if isinstance(scaling, dict) else []:
    if int(r.get("n", -1)) != n or r.get("error"):
      continue
    key = {
      "physics": "sim",
      "lidar": "lidar",
      "advance": "slam/advance",
      "match": "slam/match",
      "gauss-newton": "slam/gauss-newton",
      "covariance": "slam/covariance",
      "map update": "slam/map update",
    }.get(r["stage"])
    if key:
      m[key] = float(r["ms"])
  if train and int(train.get("num_envs", -1)) == n and "stages_us_per_step" in train:
    st = train["stages_us_per_step"]
    if "env/reward" in st:
      m["reward + reset + obs"] = 1e-3 * (st.get("env/reward", 0.0) + st.get("env/reset_obs", 0.0))
    if "policy" in st:
      m["policy"] = 1e-3 * st["policy"]
    if "update" in st:
      m["update"] = 1e-3 * st["update"]
  for r in learner or []:
    if int(r.get("n", -1)) == n and r.get("variant") == "rsl-rl" and r.get("stage") == "update" and r.get("ms") == r.get("ms"):
      m.setdefault("update", float(r["ms"]) / float(r.get("steps_per_env", 64)))
  return m


def _main(argv: list[str]) -> None:
  import argparse

  ap = argparse.ArgumentParser(
    prog="python -m aslam.perf.floor", description="Floor table (bytes, FLOPs per env-step), optionally with measured times."
  )
  ap.add_argument("--n", type=int, default=8192)
  ap.add_argument("--steps-per-env", type=int, default=64)
  ap.add_argument("--ceilings", type=Path, help="JSON from measure_ceilings (default: nominal H100 figures)")
  ap.add_argument("--measure-ceilings", type=Path, help="measure the card's ceilings and write them here")
  ap.add_argument("--scaling", type=Path, help="aslam bench --what scaling --out JSON")
  ap.add_argument("--train", type=Path, help="JSON of aslam.perf.e2e (the baseline's training profile)")
  ap.add_argument("--learner", type=Path, help="aslam bench --what learner --out JSON")
  ap.add_argument("--out", type=Path)
  ap.add_argument(
    "--memory", action="store_true", help="print the computed device memory per env (env arrays from CPU builds, learner by formula) and exit"
  )
  a = ap.parse_args(argv)
  if a.memory:
    e = env_bytes_per_env()
    print(f"env arrays (sim, mjData, lidar, SLAM, visited cells, env state): {e / 2**20:.3f} MB per env (marginal, CPU builds)")
    for t, m in ((512, 25), (128, 4), (64, 4)):
      for has in (False, True):
        lb = learner_bytes_per_env(t, m, hidden_at_start=has)
        parts = ", ".join(f"{k} {v / 2**20:.3f}" for k, v in lb.items())
        tag = " (fast.hidden_at_start)" if has else ""
        print(f"learner at T={t}, {m} mini-batches{tag}: {parts} MB per env; total with the env {(e + sum(lb.values())) / 2**20:.3f} MB per env")
    return
  ceil = None
  if a.measure_ceilings:
    ceil = measure_ceilings()
    a.measure_ceilings.write_text(json.dumps(ceil, indent=1))
  elif a.ceilings and a.ceilings.is_file():
    ceil = json.loads(a.ceilings.read_text())

  def load(p):
    return json.loads(p.read_text()) if p and p.is_file() else None

  train = load(a.train)
  if isinstance(train, dict) and "runs" in train:  # aslam.perf.e2e: the first (baseline) run
    train = next((r for r in train["runs"] if r.get("num_envs") == a.n), None)
  learner = load(a.learner)
  measured = measured_from_results(a.n, load(a.scaling), train, (learner or {}).get("learner") if isinstance(learner, dict) else None)
  rows = floor_table(a.n, ceil, measured, steps_per_env=a.steps_per_env)
  print(format_floor(rows, ceil))
  if a.out:
    a.out.write_text(json.dumps({"ceilings": ceil or DEFAULT_CEILINGS, "floor": rows}, indent=1))


def _array_bytes(objs) -> dict[int, int]:
  """Bytes of the Warp arrays and torch tensors reachable as attributes of ``objs`` (one level of
  nested plain objects too, e.g. mjData's contact and constraint structs), by data pointer."""
  import torch
  import warp as wp

  seen: dict[int, int] = {}

  def add(v) -> None:
    if isinstance(v, wp.array) and v.ptr:
      seen[int(v.ptr)] = max(seen.get(int(v.ptr), 0), int(v.capacity or v.size * wp.types.type_size_in_bytes(v.dtype)))
    elif isinstance(v, torch.Tensor) and v.numel():
      seen[v.untyped_storage().data_ptr()] = v.untyped_storage().nbytes()

  def walk(o, depth: int) -> None:
    for v in list(getattr(o, "__dict__", {}).values()):
      if isinstance(v, (wp.array, torch.Tensor)):
        add(v)
      elif isinstance(v, dict):
        for x in v.values():
          add(x)
      elif depth > 0 and hasattr(v, "__dict__") and not isinstance(v, type):
        walk(v, depth - 1)

  for o in objs:
    walk(o, 2)
  return seen


def env_bytes_per_env(scene: str = "env1", sizes=(4, 12)) -> float:
  """Marginal bytes per env of the training env's device arrays (sim + mjData + lidar + SLAM +
  visited cells + env state), from two CPU builds: (bytes(N2) - bytes(N1)) / (N2 - N1)."""
  from aslam.env import ActiveSlamEnv, EnvConfig
  from aslam.sim import SimConfig

  tot = []
  for n in sizes:
    env = ActiveSlamEnv(EnvConfig(sim=SimConfig(scene=scene, num_envs=n, device="cpu")))
    objs = [env, env.sim, env.sim.d, env.sim.lidar, env.slam, env.visited, env.uncertainty]
    tot.append(sum(_array_bytes(objs).values()))
    del env
  return (tot[1] - tot[0]) / (sizes[1] - sizes[0])


def learner_bytes_per_env(
  steps_per_env: int,
  num_mini_batches: int,
  obs: int = 130,
  hidden: int = 256,
  mlp=(256, 256),
  traj_per_env: float = 1.2,
  hidden_at_start: bool = False,
) -> dict[str, float]:
  """Bytes per env of rsl-rl's rollout storage and of one recurrent mini-batch's autograd state
  (the peak of the update) for T = ``steps_per_env``, both models recurrent; ``hidden_at_start``:
  the recurrent states kept at the rollout's start only (``FastConfig.hidden_at_start``)."""
  T, f4 = steps_per_env, 4
  per_step = obs + 2 + 1 + 1 + 1 + 1 + 1 + 1 + 4  # obs, action, reward, done, value, log p, return, advantage, params
  storage = (T * (per_step + (0 if hidden_at_start else 2 * hidden)) + (2 * hidden if hidden_at_start else 0)) * f4
  padded_obs = T * traj_per_env * obs * f4
  act = 2 * T * (traj_per_env * 5 * hidden + 2 * sum(mlp) + hidden) * f4  # GRU gates + output (padded), MLP in/out, unpadded latent
  return {"storage": storage, "padded_obs": padded_obs, "update_activations": act / num_mini_batches}


if __name__ == "__main__":
  _main(sys.argv[1:])
