"""Packaging and CLI wiring: every subpackage ships, every command resolves."""

from __future__ import annotations

import importlib
import tomllib
from pathlib import Path

from aslam.cli import COMMANDS, main

ROOT = Path(__file__).resolve().parent.parent


def test_every_subpackage_is_listed_in_pyproject():
  listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
  found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "aslam").rglob("__init__.py")}
  assert found - listed == set(), f"subpackages missing from pyproject.toml: {sorted(found - listed)}"
  assert "aslam._assets" in listed


def test_every_command_resolves():
  for name, (module, func, help_text) in COMMANDS.items():
    fn = getattr(importlib.import_module(module), func, None)
    assert callable(fn), f"aslam {name}: {module}.{func} is not callable"
    assert help_text


def test_unknown_command_exits_2(capsys):
  try:
    main(["no-such-command"])
  except SystemExit as e:
    assert e.code == 2
  else:
    raise AssertionError("an unknown command must exit with status 2")
  assert "unknown command" in capsys.readouterr().err
