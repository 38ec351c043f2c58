"""Shared test set-up: quiet Warp and CPU only.

The tests run on the CPU with small N. The first MJWarp step of a new model structure
compiles kernels (about a minute cold); Warp caches them in ``~/.cache/warp``, so later runs
are fast. Simulators are built once per test module (``scope="module"`` fixtures).
"""

from __future__ import annotations

import pytest
import warp as wp

# Warp prints one line per module load at the default log level; keep warnings and errors.
wp.config.log_level = wp.LOG_WARNING


@pytest.fixture(scope="session")
def device() -> str:
  """The tests' device: always the CPU (the suite must pass on machines without a GPU)."""
  return "cpu"
