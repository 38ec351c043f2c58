"""SLAM stage: the batched Warp fixed-lag SLAM (``WarpSlam``) and the backend protocol."""

from aslam.slam.protocol import MapBackend, SlamBackend, reset_by_ids
from aslam.slam.slam import SlamConfig, WarpSlam

__all__ = ["MapBackend", "SlamBackend", "SlamConfig", "WarpSlam", "reset_by_ids"]
