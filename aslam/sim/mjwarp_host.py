"""Host-side shortcut for MuJoCo-Warp's per-step Python code (mujoco-warp 4.0.0).

Each collision pass of MuJoCo-Warp 4.0.0 looks up its geom-pair counts with
``upper_trid_index``, a ``wp.func``, called from Python: about 70 calls a pass in
``collision_convex.convex_narrowphase`` and a dozen in ``collision_primitive``. A ``wp.func``
called from Python resolves its overload on every call (signature binding, type matching),
about 0.4 ms each, and then runs its Python body. On the CPU, where nothing was graph-captured,
that was about 40 % of an env step (env2, N = 2: 65-72 -> 41 ms; docs/benchmarks.md,
"MuJoCo-Warp's host-side pair lookup"). Since the CPU graphs (``SimConfig.capture_graph``) it
runs once per capture, and on every step of a sim built with ``capture_graph=False``.

``install()`` points those two modules' names at the same Python body, without the overload
resolution: the arithmetic is the same, so every index, and every simulation, is unchanged
(tests/test_sim.py checks the indices, tests/test_lidar_parity.py the recorded readings). Nothing else changes:
no kernel of those modules uses the name (their kernels keep Warp's compiled function, which
lives in ``mujoco_warp._src.math``), and a module whose name is no longer that ``wp.func``,
such as a later MuJoCo-Warp, is left as it is.
"""

from __future__ import annotations

__all__ = ["install", "installed"]

_MODULES = ("mujoco_warp._src.collision_convex", "mujoco_warp._src.collision_primitive")


def _lookup():
  """The ``wp.func``, its Python body (None if it has none) and the modules that call it from the host."""
  import importlib

  from mujoco_warp._src import math as mjmath

  fn = mjmath.upper_trid_index
  body = getattr(fn, "func", None)
  return fn, (body if callable(body) else None), {n: importlib.import_module(n) for n in _MODULES}


def install() -> list[str]:
  """Swap the ``wp.func`` for its Python body where it is called from the host; the modules changed."""
  fn, body, modules = _lookup()
  changed = [n for n, mod in modules.items() if body is not None and getattr(mod, "upper_trid_index", None) is fn]
  for n in changed:
    modules[n].upper_trid_index = body
  return changed


def installed() -> list[str]:
  """The modules whose ``upper_trid_index`` is the plain Python body."""
  _, body, modules = _lookup()
  return [n for n, mod in modules.items() if body is not None and getattr(mod, "upper_trid_index", None) is body]
