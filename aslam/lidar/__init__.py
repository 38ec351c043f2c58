"""Lidar stage: a 128-beam planar scan of the static scene for N worlds."""

from aslam.lidar.lidar import Lidar, LidarConfig
from aslam.lidar.scene_mesh import static_scene_triangles

__all__ = ["Lidar", "LidarConfig", "static_scene_triangles"]
