"""SLAM stage: the batched Warp fixed-lag SLAM (``WarpSlam``) and the backend protocol."""

from aslam.slam.protocol import SlamBackend
from aslam.slam.slam import SlamConfig, WarpSlam

__all__ = ["SlamBackend", "SlamConfig", "WarpSlam"]
