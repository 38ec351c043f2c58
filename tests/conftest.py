"""Shared test set-up: quiet Warp and CPU only.

The tests run on the CPU with small N. The first MJWarp step of a new model structure
compiles kernels (about a minute cold); Warp caches them in ``~/.cache/warp``, so later runs
are fast. Simulators are built once per test module (``scope="module"`` fixtures).

``make test`` runs the files in two pytest-xdist workers (``--dist loadfile``); Warp's kernel
cache is safe to share (each process builds in a folder of its own and renames it into place).
The longest files are handed out first (``LONG_FIRST``; xdist keeps that order: ``pytest_configure``),
so that both workers finish together. In a worker the cyclic GC leaves alone what lives when a test file
starts (``_freeze_survivors``), and a worker whose session has ended exits without the interpreter's teardown
(``_exit_without_teardown``).
"""

from __future__ import annotations

import gc
import os

import pytest
import warp as wp

# Warp prints one line per module load at the default log level; keep warnings and errors.
wp.config.log_level = wp.LOG_WARNING

LONG_FIRST = (
  "test_generalization_script.py",
  "test_map_script.py",
  "test_paper_run.py",
  "test_eval.py",
  "test_validate.py",
  "test_ros2_loop.py",
  "test_layouts.py",
  "test_bridge.py",
  "test_train.py",
  "test_usd2mjcf.py",
  "test_maze.py",
  "test_gtsam_slam.py",
  "test_demo.py",
  "test_ros2_record.py",
  "test_imitate.py",
  "test_slam.py",
  "test_procedural.py",
  "test_security.py",
  "test_distributed.py",
  "test_cpu_graphs.py",
  "test_bench.py",
  "test_sim.py",
)
"""Test files by decreasing run time (warm, --durations on 2 cores, 2026-12-21 with CPU graphs): run first, the short
ones fill in after."""

FAST_LONG_FIRST = (
  "test_fast.py",
  "test_usd2mjcf.py",
  "test_sim.py",
  "test_warm_python.py",
  "test_security.py",
  "test_export.py",
  "test_bridge.py",
  "test_eval.py",
  "test_env.py",
  "test_ros2_node.py",
  "test_randomize.py",
  "test_layouts.py",
  "test_maze.py",
  "test_procedural.py",
  "test_warehouse.py",
  "test_train.py",
  "test_cpu_graphs.py",
)
"""The same for the fast tier (``-m "not slow"``, make test-fast), whose files take other times."""

IN_WORKER = bool(os.environ.get("PYTEST_XDIST_WORKER"))
"""This process is a pytest-xdist worker (make test, make test-fast): the hooks below act there only."""

TORCH_THREADS = 0
"""torch's own thread count before the line below (what a command run by the warm Python gets)."""
if IN_WORKER:
  import torch

  TORCH_THREADS = torch.get_num_threads()
  torch.set_num_threads(1)  # two workers on two cores: one thread each, no oversubscription


_SESSION_DONE = False


def pytest_sessionfinish(session, exitstatus) -> None:
  global _SESSION_DONE
  _SESSION_DONE = True


def _exit_without_teardown() -> None:
  """A worker's exit handler, registered when this file is imported: it runs after the handlers of everything
  imported later (torch, Warp, multiprocessing, ...; atexit runs them in reverse), then, once the worker's session
  has finished, leaves with os._exit, past the handlers of pytest's own start-up (logging's is called here).
  Python's teardown of the interpreter (freeing torch's, Warp's and MuJoCo-Warp's modules one object at a time)
  takes about 3.5 s of each worker and the controller waits for it; the results are already with the
  controller, which decides the run's status. A worker whose session did not finish exits the normal way."""
  if not _SESSION_DONE:
    return
  import logging
  import sys

  logging.shutdown()
  for stream in (sys.stdout, sys.stderr):
    try:
      stream.flush()
    except (OSError, ValueError):
      pass
  os._exit(0)


if IN_WORKER:
  import atexit

  atexit.register(_exit_without_teardown)
  # Collection imports torch, Warp, MuJoCo-Warp, ...: about 800,000 objects that live until the end. The cyclic
  # GC would walk them all again on every full collection (0.3-0.5 s each, 3-5 s of a worker's run); it is off
  # while collecting, and what lives when a test file starts is moved out of its reach (_freeze_survivors).
  gc.disable()


def pytest_collection_finish(session) -> None:
  if IN_WORKER:
    _freeze_survivors()
    gc.enable()


def _freeze_survivors() -> None:
  """Collect, then freeze what survives (gc.freeze: kept, never walked again). Done when collection ends and
  before each test file, after the previous file's module fixtures are gone, so that their garbage is freed."""
  gc.collect()
  gc.freeze()


_LAST_FILE = None


def pytest_runtest_setup(item) -> None:
  global _LAST_FILE
  if IN_WORKER and item.path != _LAST_FILE:
    if _LAST_FILE is not None:
      _freeze_survivors()
    _LAST_FILE = item.path


def pytest_configure(config) -> None:
  # pytest-xdist hands out the files with the most tests first unless told to keep the collection's
  # order (--no-loadscope-reorder); that left the longest files, which have one or two tests, to the end
  if hasattr(config.option, "loadscopereorder"):
    config.option.loadscopereorder = False


def pytest_collection_modifyitems(session, config, items) -> None:
  order = FAST_LONG_FIRST if "not slow" in (config.option.markexpr or "") else LONG_FIRST
  rank = {name: i for i, name in enumerate(order)}
  items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the others keep their order


@pytest.fixture(scope="session")
def warm_python(tmp_path_factory) -> str:
  """`PY` for the tests that run CLI commands (tools/gpu/*.sh, the SIGTERM/SIGKILL, ulimit, DDP and ROS 2
  loop tests): runs `python ARGS` in a fork of a server that has imported torch, Warp, MuJoCo-Warp and
  the package once (tests/warm_python.py), instead of ~8-12 s of imports for each command."""
  from pathlib import Path

  import warm_python as wpy

  sock = tmp_path_factory.mktemp("warm") / "py.sock"
  if IN_WORKER:  # a fork of this worker, which has imported most of it (warm_python.fork)
    pid = wpy.fork(sock, torch_threads=TORCH_THREADS)
    yield " ".join(wpy.client(sock))
    wpy.stop(pid)
    return
  server = wpy.start(sock, {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
  yield " ".join(wpy.client(sock))
  server.terminate()
  server.wait(timeout=30)


@pytest.fixture(scope="session")
def device() -> str:
  """The tests' device: always the CPU (the suite must pass on machines without a GPU)."""
  return "cpu"


def random_checkpoint(path, variant: str = "uncertainty", v_deadband: float = 0.0):
  """An aslam checkpoint of a random actor (no training) whose observation normalizer has
  non-trivial statistics and whose actions are of order 1 (tanh exercised away from 0); variant
  'map' makes a MapRNNModel with the default 8 x 32 x 32 map crops, 'map_hint' the same with the frontier
  planner's hint (``MapObsConfig.frontier_hint``: 5 more values in the policy observation); ``v_deadband``
  goes into the action mapping (``ActionConfig.v_deadband``)."""
  import torch
  from rsl_rl.utils import resolve_class
  from tensordict import TensorDict

  from aslam.env.config import map_obs_shape
  from aslam.rl.config import resolve, rsl_rl_cfg, to_dict, train_config

  torch.manual_seed(0)
  import dataclasses

  from aslam.env.config import obs_dim
  from aslam.env.map_obs import MapObsConfig

  hint = variant == "map_hint"
  variant = "map" if hint else variant
  cfg = resolve(train_config(device="cpu", num_envs=4, variant=variant, slam="warp" if variant == "map" else "toy"))
  if hint:
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, map_obs=MapObsConfig(frontier_hint=True)))
  if v_deadband:
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, action=dataclasses.replace(cfg.env.action, v_deadband=v_deadband)))
  dim = obs_dim(cfg.env)
  dims = {"policy": dim}
  groups = {"policy": torch.zeros(1, dim)}
  shape = map_obs_shape(cfg.env)
  if shape is not None:
    dims["map"] = list(shape)
    groups["map"] = torch.zeros(1, *shape, dtype=torch.uint8)
  tcfg = rsl_rl_cfg(cfg, privileged=False)
  cls, kw = resolve_class(tcfg["actor"])
  actor = cls(TensorDict(groups, batch_size=[1]), tcfg["obs_groups"], "actor", 2, **kw)
  actor.train()
  sample = torch.cat([torch.rand(512, dim - 2) * 9.9 + 0.1, torch.rand(512, 2)], dim=1)
  actor.update_normalization(TensorDict({"policy": sample}, batch_size=[512]))
  with torch.no_grad():
    actor.mlp[-1].weight.mul_(20.0)
  torch.save({"actor_state_dict": actor.state_dict(), "iter": 1, "infos": {"config": to_dict(cfg), "obs_dims": dims}}, path)
  return path


@pytest.fixture(scope="session")
def make_checkpoint():
  """``random_checkpoint(path, variant)``: a tiny aslam checkpoint of a random actor (see there)."""
  return random_checkpoint
