"""Options, errors and the warning channel of the USD -> MJCF converter."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Literal

__all__ = ["ConvertConfig", "UsdConversionError", "UsdConversionWarning", "Diagnostics"]


class UsdConversionError(ValueError):
  """The input cannot be converted faithfully; the message names the file or prim path."""


class UsdConversionWarning(UserWarning):
  """Something was skipped or approximated; the message names the prim path."""


@dataclass(frozen=True)
class ConvertConfig:
  """Options of ``convert_usd`` (and of ``aslam usd2mjcf``)."""

  collision: Literal["coacd", "boxes", "hull"] = "coacd"
  """Collision of non-convex meshes: 'coacd' convex decomposition, 'boxes' a fitted box per decomposition part, 'hull' the convex hull."""
  coacd_threshold: float = 0.05
  """CoACD concavity threshold (smaller: more, tighter parts)."""
  coacd_max_parts: int = -1
  """Upper bound on decomposition parts per mesh (-1: no bound)."""
  coacd_seed: int = 0
  """CoACD's random seed (the same input gives the same parts)."""
  max_hull_vertices: int = 64
  """Vertex cap of each convex part (keeps MJWarp's convex collision cheap)."""
  segments: int = 32
  """Vertices per circle when a round prim must become a mesh (a cone, a sheared cylinder)."""
  purposes: tuple[str, ...] = ("default", "render")
  """Prim purposes converted as seen geometry (add 'proxy' or 'guide' to include those)."""
  include_invisible: bool = False
  """Convert prims whose computed visibility is 'invisible' as seen geometry too."""
  hidden_colliders: bool = True
  """Skipped (invisible, proxy, guide) prims with an enabled PhysicsCollisionAPI become collision-only geoms; False drops them."""
  use_collision_api: bool = True
  """When any prim has PhysicsCollisionAPI, only those prims collide; False: all seen geometry collides."""
  ground_height: float = 0.001
  """Prims whose top is at or below this height (m) are ground: no contacts, unseen by the lidar (negative: off)."""
  collide_below: float | None = None
  """If set, geoms whose lowest point is above this height (m) do not collide (the robot cannot reach them); they stay seen."""
  floor: bool = True
  """Add a ground plane (group 2, no contacts) under the scene when no ground prim was found."""
  up_axis: Literal["auto", "Y", "Z"] = "auto"
  """Override the stage's upAxis metadata."""
  meters_per_unit: float | None = None
  """Override the stage's metersPerUnit metadata."""
  time: float | None = None
  """Time code to read; None: each attribute's earliest value (its default, else its first time sample)."""
  spawn: tuple[tuple[float, float, float, float], ...] = ()
  """Extra spawn regions [x_min, y_min, x_max, y_max] (m, output frame), besides prims marked ``aslam:spawn``."""
  allow_missing_layers: bool = False
  """Warn instead of failing when a referenced layer (reference, payload, sublayer) cannot be opened."""
  strict: bool = False
  """Turn every warning into an error."""
  verify_mjwarp: bool = False
  """Also load the result with MJWarp (put_model) before writing it."""
  model_name: str | None = None
  """MJCF model name (default: the output file's stem)."""
  exclude: tuple[str, ...] = field(default_factory=tuple)
  """Prim path patterns (fnmatch, e.g. '/World/Lights*') to leave out with their descendants."""
  max_prims: int = 1_000_000
  """Most prims traversed (instance proxies and point-instanced prototypes counted each time); a larger stage is refused."""
  max_instances: int = 100_000
  """Most point instances over all PointInstancers; checked before any instance is expanded."""
  max_geoms: int = 100_000
  """Most converted shapes (each becomes one or more geoms)."""
  max_mesh_vertices: int = 2_000_000
  """Most points of one mesh."""
  max_mesh_faces: int = 4_000_000
  """Most faces (before triangulation) of one mesh."""
  max_total_vertices: int = 20_000_000
  """Most mesh points over the whole stage (instances counted each time)."""

  def validate(self) -> None:
    """Raises UsdConversionError on option values that make no sense."""
    if self.coacd_threshold <= 0 or self.coacd_threshold > 1:
      raise UsdConversionError(f"coacd_threshold must be in (0, 1], got {self.coacd_threshold}")
    if self.max_hull_vertices < 4:
      raise UsdConversionError(f"max_hull_vertices must be >= 4, got {self.max_hull_vertices}")
    if self.segments < 8:
      raise UsdConversionError(f"segments must be >= 8, got {self.segments}")
    if self.meters_per_unit is not None and not self.meters_per_unit > 0:
      raise UsdConversionError(f"meters_per_unit must be positive, got {self.meters_per_unit}")
    bad = [p for p in self.purposes if p not in ("default", "render", "proxy", "guide")]
    if bad:
      raise UsdConversionError(f"unknown purposes {bad}: use default, render, proxy, guide")
    for name in ("max_prims", "max_instances", "max_geoms", "max_mesh_vertices", "max_mesh_faces", "max_total_vertices"):
      if getattr(self, name) < 1:
        raise UsdConversionError(f"{name} must be >= 1, got {getattr(self, name)}")
    for r in self.spawn:
      if len(r) != 4 or r[2] <= r[0] or r[3] <= r[1]:
        raise UsdConversionError(f"spawn region must be [x_min, y_min, x_max, y_max] with positive area, got {r}")


class Diagnostics:
  """Collects warnings (and raises them in strict mode) so a report can list them."""

  def __init__(self, strict: bool):
    self.strict = strict
    self.messages: list[str] = []

  def warn(self, message: str) -> None:
    if self.strict:
      raise UsdConversionError(f"{message} (strict mode)")
    self.messages.append(message)
    warnings.warn(message, UsdConversionWarning, stacklevel=3)
