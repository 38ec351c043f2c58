"""Host-side shortcut for MuJoCo-Warp's per-step Python code (mujoco-warp 4.0.0).

Each collision pass of MuJoCo-Warp 4.0.0 looks up its geom-pair counts with
``upper_trid_index``, a ``wp.func``, called from Python: about 70 calls a pass in
``collision_convex.convex_narrowphase`` and a dozen in ``collision_primitive``. A ``wp.func``
called from Python resolves its overload on every call (signature binding, type matching),
about 0.4 ms each, and then runs its Python body. On the CPU, where nothing is graph-captured,
that was a third of a simulator step (docs/benchmarks.md, "MuJoCo-Warp's host-side pair
lookup").

``install()`` points those two modules' names at the same Python body, without the overload
resolution: the arithmetic is the same, so every index, and every simulation, is unchanged
(tests/test_sim.py checks the indices and the recorded lidar readings). Nothing else changes:
no kernel of those modules uses the name (their kernels keep Warp's compiled function, which
lives in ``mujoco_warp._src.math``), and a module whose name is no longer that ``wp.func``,
such as a later MuJoCo-Warp, is left as it is.
"""

from __future__ import annotations

__all__ = ["install", "installed"]

_MODULES = ("mujoco_warp._src.collision_convex", "mujoco_warp._src.collision_primitive")


def install() -> list[str]:
  """Swap the ``wp.func`` for its Python body where it is called from the host; the modules changed."""
  import importlib

  from mujoco_warp._src import math as mjmath

  fn = mjmath.upper_trid_index
  body = getattr(fn, "func", None)
  if not callable(body):
    return []
  changed = []
  for name in _MODULES:
    mod = importlib.import_module(name)
    if getattr(mod, "upper_trid_index", None) is fn:
      mod.upper_trid_index = body
      changed.append(name)
  return changed


def installed() -> list[str]:
  """The modules whose ``upper_trid_index`` is the plain Python body."""
  import importlib

  from mujoco_warp._src import math as mjmath

  body = getattr(mjmath.upper_trid_index, "func", None)
  return [n for n in _MODULES if body is not None and getattr(importlib.import_module(n), "upper_trid_index", None) is body]
