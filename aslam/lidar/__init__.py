"""Lidar stage: a 128-beam planar scan of the static scene for N worlds."""

from aslam.lidar.lidar import Lidar, LidarConfig, LidarGeometry
from aslam.lidar.scene_mesh import static_scene_triangles

__all__ = ["Lidar", "LidarConfig", "LidarGeometry", "static_scene_triangles"]
