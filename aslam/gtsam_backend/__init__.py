"""gtsam backend: the iSAM2 external SLAM ``GtsamSlam`` (with its own ICP and loop closure).

Modules: ``icp`` (2D point-to-line ICP), ``graph`` (one env's iSAM2 pose graph), ``worker``
(the worker-process side), ``slam`` (``GtsamSlam``, the SlamBackend), ``config``,
``synthetic`` (a CPU ray-cast world for tests and benchmarks),
``bench`` (cost per step against trajectory length). See docs/gtsam_slam.md.

The torch-facing names are imported lazily, so worker processes (which import
``aslam.gtsam_backend.worker``) never load torch.
"""

from __future__ import annotations

from aslam.gtsam_backend.config import GtsamSlamConfig
from aslam.gtsam_backend.icp import IcpConfig, IcpResult, icp

__all__ = ["GtsamSlam", "GtsamSlamConfig", "GtsamWorkerError", "GtsamTimeout", "IcpConfig", "IcpResult", "icp"]

_LAZY = {"GtsamSlam", "GtsamWorkerError", "GtsamTimeout"}


def __getattr__(name: str):
  if name in _LAZY:
    from aslam.gtsam_backend import slam

    return getattr(slam, name)
  raise AttributeError(f"module 'aslam.gtsam_backend' has no attribute {name!r}")
