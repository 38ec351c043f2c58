"""aslam: massively parallel deep-RL Active SLAM on MuJoCo-Warp.

The handful of things a user composes, importable from here (loaded on first use, so that
``import aslam`` stays cheap, e.g. in the gtsam worker processes)::

    from aslam import ActiveSlamEnv, PolicyAgent, drive

- the environment and its config: ``ActiveSlamEnv``, ``EnvConfig``;
- the simulator: ``BatchSim``, ``SimConfig``;
- the SLAM backends (``SlamBackend`` protocol, each built with ``Backend.from_sim(cfg, sim)``):
  ``WarpSlam`` / ``SlamConfig``, ``GtsamSlam`` / ``GtsamSlamConfig``, ``GroundTruthNoiseSlam`` / ``ToySlamConfig``;
- the agents and the loop that drives an env with one: ``RandomAgent``, ``WanderAgent``,
  ``FrontierAgent``, ``PolicyAgent``, ``make_agent``, ``drive``;
- trained policies: ``load_policy`` (actor, TrainConfig, infos of a checkpoint or shipped policy),
  ``shipped_policies``;
- training: ``TrainConfig``, ``train_config``, ``train``.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_PUBLIC: dict[str, str] = {
  "ActiveSlamEnv": "aslam.env",
  "EnvConfig": "aslam.env",
  "BatchSim": "aslam.sim",
  "SimConfig": "aslam.sim",
  "SlamBackend": "aslam.slam",
  "WarpSlam": "aslam.slam",
  "SlamConfig": "aslam.slam",
  "GtsamSlam": "aslam.gtsam_backend",
  "GtsamSlamConfig": "aslam.gtsam_backend",
  "GroundTruthNoiseSlam": "aslam.slam.toy",
  "ToySlamConfig": "aslam.slam.toy",
  "RandomAgent": "aslam.agents",
  "WanderAgent": "aslam.agents",
  "FrontierAgent": "aslam.agents",
  "PolicyAgent": "aslam.agents",
  "make_agent": "aslam.agents",
  "drive": "aslam.agents",
  "load_policy": "aslam.rl.export",
  "shipped_policies": "aslam.rl.runner",
  "TrainConfig": "aslam.rl.config",
  "train_config": "aslam.rl.config",
  "train": "aslam.rl.train",
}

__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str) -> Any:
  module = _PUBLIC.get(name)
  if module is None:
    raise AttributeError(f"module 'aslam' has no attribute {name!r}")
  value = getattr(importlib.import_module(module), name)
  globals()[name] = value
  return value


def __dir__() -> list[str]:
  return sorted(__all__)
