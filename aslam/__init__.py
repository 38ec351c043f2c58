"""aslam: massively parallel deep-RL Active SLAM on MuJoCo-Warp."""

__version__ = "0.1.0"
