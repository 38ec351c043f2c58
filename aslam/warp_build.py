"""How Warp compiles the kernels: MuJoCo-Warp's at a chosen optimization level, aslam's own at -O2.

``ASLAM_MJWARP_OPT_LEVEL=L`` (0-3; unset: Warp's defaults, -O2 on the CPU and -O3 on CUDA) is a CPU
knob for short runs: the tests, a first look at a scene. It sets ``wp.config.optimization_level``,
which every Warp module without a level of its own follows (MuJoCo-Warp's modules, and the
per-model kernels it builds at run time), and pins aslam's own modules at -O2.

Why: a cold start on the CPU compiles MuJoCo-Warp's kernels with clang, about 140 CPU-s for one
scene at -O2 and about half that at -O0, and each further scene adds its own collision kernels
(about 24 s each at -O2, 10 s at -O0). At the tests' sizes (N <= 8) MuJoCo-Warp's CPU step is bound
by the Python side of its ~150 launches, so -O0 costs its step nothing (env2, N = 2: the same time
per module at -O0 and -O2). aslam's kernels do the work of the step (scan matching is 8x slower at
-O0), so they keep -O2. At large N on the CPU, -O0 slows the physics: leave the knob unset there.
The figures are in docs/benchmarks.md ("Compile levels on the CPU").

Every aslam module that defines kernels starts with ``wp.set_module_options(own_module_options())``
(tests/test_warp_build.py checks that none is missing). Without the variable that call sets
nothing, so the kernels, their hashes and Warp's cache are exactly as they would be without it.
"""

from __future__ import annotations

import os

__all__ = ["ENV", "OWN_LEVEL", "mjwarp_opt_level", "own_module_options"]

ENV = "ASLAM_MJWARP_OPT_LEVEL"
OWN_LEVEL = 2
"""aslam's modules under the knob: clang's -O2, Warp's CPU default."""


def mjwarp_opt_level() -> int | None:
  """The level ``ASLAM_MJWARP_OPT_LEVEL`` asks for, or None when it is unset or empty."""
  raw = os.environ.get(ENV, "").strip()
  if not raw:
    return None
  if raw not in ("0", "1", "2", "3"):
    raise ValueError(f"{ENV}={raw!r}: expected an optimization level 0, 1, 2 or 3 (or unset for Warp's defaults)")
  return int(raw)


def own_module_options() -> dict:
  """The options of an aslam Warp module: ``{}`` without the knob; with it, ``OWN_LEVEL``, after setting
  Warp's global level (the one MuJoCo-Warp's modules follow) to the knob's."""
  level = mjwarp_opt_level()
  if level is None:
    return {}
  import warp as wp

  wp.config.optimization_level = level
  return {"optimization_level": OWN_LEVEL}
