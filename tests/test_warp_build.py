"""aslam.warp_build: ASLAM_MJWARP_OPT_LEVEL sets MuJoCo-Warp's optimization level and pins aslam's modules at -O2."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import warp as wp

from aslam import warp_build

ROOT = Path(__file__).resolve().parents[1] / "aslam"
CALL = "wp.set_module_options(own_module_options())"


def _kernel_files() -> list[Path]:
  out = []
  for path in sorted(ROOT.rglob("*.py")):
    tree = ast.parse(path.read_text())
    if any(
      isinstance(d, ast.Attribute) and d.attr == "kernel" or isinstance(d, ast.Call) and getattr(d.func, "attr", "") == "kernel"
      for node in ast.walk(tree)
      if isinstance(node, ast.FunctionDef)
      for d in node.decorator_list
    ):
      out.append(path)
  return out


def test_every_module_with_kernels_takes_the_options():
  files = _kernel_files()
  assert len(files) >= 12, files  # the scan finds the kernels (sim, lidar, slam, env, gridplan, metrics)
  missing = [str(p.relative_to(ROOT.parent)) for p in files if CALL not in p.read_text()]
  assert not missing, f"these modules define Warp kernels without {CALL}: {missing}"


def test_the_level_is_read_and_checked(monkeypatch):
  monkeypatch.delenv(warp_build.ENV, raising=False)
  assert warp_build.mjwarp_opt_level() is None
  for raw, level in (("0", 0), (" 3 ", 3), ("", None)):
    monkeypatch.setenv(warp_build.ENV, raw)
    assert warp_build.mjwarp_opt_level() == level
  for bad in ("4", "-1", "O2", "fast"):
    monkeypatch.setenv(warp_build.ENV, bad)
    with pytest.raises(ValueError, match=warp_build.ENV):
      warp_build.mjwarp_opt_level()


def test_without_the_knob_nothing_is_set(monkeypatch):
  monkeypatch.delenv(warp_build.ENV, raising=False)
  monkeypatch.setattr(wp.config, "optimization_level", None)
  assert warp_build.own_module_options() == {}
  assert wp.config.optimization_level is None


def test_with_the_knob_mjwarp_follows_it_and_aslam_keeps_o2(monkeypatch):
  monkeypatch.setattr(wp.config, "optimization_level", None)
  monkeypatch.setenv(warp_build.ENV, "1")
  assert warp_build.own_module_options() == {"optimization_level": warp_build.OWN_LEVEL}
  assert wp.config.optimization_level == 1


def test_the_suite_runs_under_the_knob():
  """conftest sets ASLAM_MJWARP_OPT_LEVEL=0 before the package is imported: the global level is 0 (what
  MuJoCo-Warp's modules, named and built at run time, compile at) and aslam's modules carry -O2."""
  import mujoco_warp._src.forward  # noqa: F401

  import aslam.sim.kernels  # noqa: F401
  import aslam.slam.matching  # noqa: F401

  assert warp_build.mjwarp_opt_level() == 0 and wp.config.optimization_level == 0
  for name in ("aslam.slam.matching", "aslam.sim.kernels"):
    assert wp.get_module(name).options["optimization_level"] == warp_build.OWN_LEVEL, name
  assert wp.get_module("mujoco_warp._src.forward").options["optimization_level"] is None  # follows the global 0
