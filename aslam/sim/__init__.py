"""Simulation stage: N worlds of one scene plus the TurtleBot3 on MuJoCo-Warp."""

from aslam.sim.sim import BatchSim, SimConfig, SimOverflowError, default_device
from aslam.sim.spawn import SpawnError, spawn_candidates

__all__ = ["BatchSim", "SimConfig", "SimOverflowError", "SpawnError", "default_device", "spawn_candidates"]
