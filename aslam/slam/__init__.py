"""SLAM stage: the batched Warp fixed-lag SLAM and the backend protocol."""

from aslam.slam.protocol import SlamBackend

__all__ = ["SlamBackend"]
