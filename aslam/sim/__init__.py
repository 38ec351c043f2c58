"""Simulation stage: N worlds of one scene plus the TurtleBot3 on MuJoCo-Warp."""

from aslam.sim.sim import BatchSim, SimConfig, SimOverflowError
from aslam.sim.spawn import SpawnError, spawn_candidates
from aslam.warp_util import default_device, default_num_envs

__all__ = ["BatchSim", "SimConfig", "SimOverflowError", "SpawnError", "default_device", "default_num_envs", "spawn_candidates"]
