"""Simulation stage: N worlds of one scene plus the TurtleBot3 on MuJoCo-Warp.

The package's names are imported on first use (PEP 562), so that a light submodule
(``aslam.sim.layout_jobs``, ``aslam.sim.clearance``) does not pull in the simulator stack.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__all__ = ["BatchSim", "SimConfig", "SimOverflowError", "SpawnError", "default_device", "default_num_envs", "spawn_candidates"]

_WHERE = {
  "BatchSim": "aslam.sim.sim",
  "SimConfig": "aslam.sim.sim",
  "SimOverflowError": "aslam.sim.sim",
  "SpawnError": "aslam.sim.spawn",
  "spawn_candidates": "aslam.sim.spawn",
  "default_device": "aslam.warp_util",
  "default_num_envs": "aslam.warp_util",
}

if TYPE_CHECKING:
  from aslam.sim.sim import BatchSim, SimConfig, SimOverflowError
  from aslam.sim.spawn import SpawnError, spawn_candidates
  from aslam.warp_util import default_device, default_num_envs


def __getattr__(name: str):
  if name in _WHERE:
    value = getattr(importlib.import_module(_WHERE[name]), name)
    globals()[name] = value
    return value
  raise AttributeError(f"module 'aslam.sim' has no attribute {name!r}")
