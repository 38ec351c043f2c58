"""Compile the suite's Warp kernels once, on both cores, before the tests start (cold cache only).

With an empty Warp cache the first tests of both workers compile the same kernels at the same time
(MuJoCo-Warp's step, the lidar, the SLAM): a third of the compile work of a cold run was done twice.
``tests/conftest.py`` runs this file before the workers start, as two processes that build the
kernels in opposite orders (``A``: a simulator step on env1 and env2 and the frontier explorer,
in the order the code needs them; ``B``: the package's and MuJoCo-Warp's modules in the reverse
order, then the per-world layouts, the warehouse and MuJoCo-Warp's rays) and take a file lock per
module, so that where they meet one waits for the other's binary instead of compiling it again.
Everything goes through the package's real entry points, into the same Warp cache the tests use.

  python tests/precompile.py A|B
"""

from __future__ import annotations

import fcntl
import os
import sys
import time

import warp as wp


def _serialize_compiles() -> None:
  """One process at a time compiles a given module; the others then load its binary from the cache."""
  from warp._src import context

  compile_one = context.Module._compile

  def _compile(self, device, module_dir, *args, **kwargs):
    os.makedirs(os.path.dirname(module_dir), exist_ok=True)
    with open(module_dir + ".lock", "w") as lock:
      fcntl.flock(lock, fcntl.LOCK_EX)
      return compile_one(self, device, module_dir, *args, **kwargs)

  context.Module._compile = _compile


def _step(scene: str, steps: int = 2, **sim) -> None:
  import torch

  from aslam.env import ActiveSlamEnv
  from aslam.env.config import EnvConfig
  from aslam.sim import SimConfig

  env = ActiveSlamEnv(EnvConfig(sim=SimConfig(scene=scene, num_envs=2, device="cpu", **sim), variant="uncertainty"))
  env.reset()
  for _ in range(steps):
    env.step(torch.zeros(2, 2))


def job_a() -> None:
  import torch

  from aslam.agents import FrontierAgent
  from aslam.eval.run import EvalOptions, eval_env

  _step("env1")
  agent = FrontierAgent()
  env, _, _, _ = eval_env(agent.base_env_config(), "env2", EvalOptions(runs=2, steps=2, device="cpu"))
  agent.reset(env)
  for _ in range(2):
    env.step_command(agent.act(env))
  del torch


def job_b() -> None:
  import importlib

  names = [
    "aslam.gridplan", "aslam.env.frontier", "aslam.metrics", "aslam.slam.slam", "aslam.slam.matching", "aslam.slam.grid",
    "aslam.slam.window", "aslam.env.visited", "mujoco_warp._src.derivative", "mujoco_warp._src.solver", "mujoco_warp._src.support",
    "mujoco_warp._src.passive", "mujoco_warp._src.forward", "mujoco_warp._src.constraint",
  ]  # fmt: skip
  for name in names:
    importlib.import_module(name)
    wp.load_module(name, device="cpu")
  from aslam.lidar import LidarConfig

  _step("procedural:train:4")
  _step("warehouse")
  _step("env1", lidar=LidarConfig(backend="mjwarp"))


if __name__ == "__main__":
  wp.config.quiet = True
  _serialize_compiles()
  t = time.monotonic()
  {"A": job_a, "B": job_b}[sys.argv[1]]()
  print(f"precompile {sys.argv[1]}: {time.monotonic() - t:.0f} s", flush=True)
