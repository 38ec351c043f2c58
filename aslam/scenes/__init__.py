"""Scenes: built-in names, MJCF files, and the maze-layout generator."""

from aslam.scenes.maze import LayoutError, MazeLayout, layout_to_mjcf, load_layouts, write_scenes
from aslam.scenes.registry import BUILTIN_SCENES, SceneError, compose_scene, resolve_scene

__all__ = [
  "BUILTIN_SCENES",
  "LayoutError",
  "MazeLayout",
  "SceneError",
  "compose_scene",
  "layout_to_mjcf",
  "load_layouts",
  "resolve_scene",
  "write_scenes",
]
