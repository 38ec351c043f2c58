"""Shared test set-up: quiet Warp and CPU only.

The tests run on the CPU with small N. The first MJWarp step of a new model structure
compiles kernels (about a minute cold); Warp caches them in ``~/.cache/warp``, so later runs
are fast. Simulators are built once per test module (``scope="module"`` fixtures).

``make test`` runs the files in two pytest-xdist workers (``--dist loadfile``); Warp's kernel
cache is safe to share (each process builds in a folder of its own and renames it into place).
The longest files are handed out first (``LONG_FIRST``), so that both workers finish together.
"""

from __future__ import annotations

import os

import pytest
import warp as wp

# Warp prints one line per module load at the default log level; keep warnings and errors.
wp.config.log_level = wp.LOG_WARNING

LONG_FIRST = (
  "test_generalization_script.py",
  "test_bench.py",
  "test_paper_run.py",
  "test_consistency.py",
  "test_bridge.py",
  "test_layouts.py",
  "test_sim.py",
  "test_train.py",
  "test_eval.py",
  "test_distributed.py",
)
"""Test files by decreasing run time (measured with --durations on 2 cores): run first, the short ones fill in after."""

if os.environ.get("PYTEST_XDIST_WORKER"):
  import torch

  torch.set_num_threads(1)  # two workers on two cores: one thread each, no oversubscription


def pytest_collection_modifyitems(session, config, items) -> None:
  rank = {name: i for i, name in enumerate(LONG_FIRST)}
  items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the others keep their order


@pytest.fixture(scope="session")
def device() -> str:
  """The tests' device: always the CPU (the suite must pass on machines without a GPU)."""
  return "cpu"
