"""The stages import downwards only (README's data path), with no cycle, and no module imports another's private name.

Every ``import aslam.X`` / ``from aslam.X import ...`` in aslam/ (at any depth, function-level imports
included, ``if TYPE_CHECKING:`` blocks left out; ``test_the_checker_sees_imports_inside_functions``
proves it on a synthetic module) is an edge between two units (a subpackage or a top-level module); a
unit may import units of its own level or below, and the edges make no circle.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "aslam"

LEVELS = [
  {"warp_util", "se2", "safety", "gridplan"},
  {"scenes", "usd"},
  {"lidar"},
  {"sim"},
  {"slam", "uncertainty", "reward"},
  {"metrics", "gtsam_backend"},
  {"env"},
  {"rl"},
  {"agents"},
  {"validate", "bridge", "ros2", "soak", "perf", "imitate"},
  {"eval"},
  {"demo", "bench", "cli", "__main__", "__init__"},
]
LEVEL = {u: i for i, units in enumerate(LEVELS) for u in units}

KNOWN_UPWARD: set[tuple[str, str]] = set()
"""Upward edges that exist today, each with its reason; a new one fails the test."""


def _unit(module: str) -> str:
  parts = module.split(".")
  return parts[1] if len(parts) > 1 else "__init__"


def _statements(body: list[ast.AST]):
  """Every statement in ``body`` and, at any depth, in the blocks under it (functions, classes, if/try/with/for/while,
  except handlers, match cases), but not the body of an ``if TYPE_CHECKING:`` (its ``else:`` is kept). An import is a
  statement, so the expressions (most of a module's nodes) need not be walked."""
  for node in body:
    if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
      yield from _statements(node.orelse)
      continue
    yield node
    for field in ("body", "orelse", "finalbody", "handlers", "cases"):
      block = getattr(node, field, None)
      if isinstance(block, list):
        yield from _statements(block)


def imports_in(source: str, src: str):
  """(src, imported module, names, line) for every aslam import in ``source``, the code of unit ``src``:
  module-level, in functions and methods at any depth, in try/if blocks; not ``if TYPE_CHECKING:``."""
  for node in _statements(ast.parse(source).body):
    if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module.split(".")[0] == "aslam":
      if node.module == "aslam":
        for a in node.names:
          yield src, f"aslam.{a.name}", [], node.lineno
      else:
        yield src, node.module, [a.name for a in node.names], node.lineno
    elif isinstance(node, ast.Import):
      for a in node.names:
        if a.name.startswith("aslam."):
          yield src, a.name, [], node.lineno


@functools.cache
def _imports() -> tuple[tuple[str, str, list[str], Path, int], ...]:
  """(importing unit, imported module, names, file, line) for every aslam import in aslam/ (parsed once)."""
  out = []
  for path in sorted(ROOT.rglob("*.py")):
    rel = path.relative_to(ROOT.parent).with_suffix("")
    src = _unit(".".join(rel.parts)) if rel.parts[-1] != "__init__" or len(rel.parts) > 2 else "__init__"
    out += [(unit, module, names, path, line) for unit, module, names, line in imports_in(path.read_text(), src)]
  return tuple(out)


def upward(imports) -> list[str]:
  """'where: src (level) imports module (level)' for each import of ``imports`` (as from ``_imports``) that
  runs to a higher level and is not in KNOWN_UPWARD."""
  bad = []
  for src, module, _, path, line in imports:
    dst = _unit(module)
    if dst != src and LEVEL[dst] > LEVEL[src] and (src, dst) not in KNOWN_UPWARD:
      bad.append(f"{path}:{line}: {src} (level {LEVEL[src]}) imports {module} (level {LEVEL[dst]})")
  return bad


def test_every_unit_has_a_level():
  units = {p.stem if p.is_file() else p.name for p in ROOT.iterdir() if (p.suffix == ".py" or (p.is_dir() and (p / "__init__.py").exists()))}
  assert units - set(LEVEL) == set(), f"give these a level in LEVELS: {sorted(units - set(LEVEL))}"


def test_no_import_from_a_lower_stage_to_a_higher_one():
  bad = upward((src, m, n, path.relative_to(ROOT.parent), line) for src, m, n, path, line in _imports())
  assert not bad, "upward imports:\n" + "\n".join(bad)


def test_the_checker_sees_imports_inside_functions():
  """A synthetic lidar module: the upward imports inside a function, a method and a try block are caught,
  the one under ``if TYPE_CHECKING:`` is not, and downward ones pass."""
  source = """
from typing import TYPE_CHECKING

import aslam.warp_util
from aslam.scenes.registry import assets_dir

if TYPE_CHECKING:
  from aslam.env import ActiveSlamEnv


def scan():
  from aslam.sim import BatchSim


class Lidar:
  def reset(self):
    try:
      import aslam.env.config
    except ImportError:
      pass
    def inner():
      from aslam import rl
"""
  found = list(imports_in(source, "lidar"))
  bad = upward((src, m, n, "lidar/synthetic.py", line) for src, m, n, line in found)
  assert [b.split(": ", 1)[0] for b in bad] == ["lidar/synthetic.py:12", "lidar/synthetic.py:18", "lidar/synthetic.py:22"], bad
  assert "imports aslam.sim (level 3)" in bad[0] and "aslam.env.config" in bad[1] and "aslam.rl" in bad[2]
  assert {m for _, m, _, _ in found} == {"aslam.warp_util", "aslam.scenes.registry", "aslam.sim", "aslam.env.config", "aslam.rl"}


def test_no_import_cycle_between_units():
  """The units' import graph has no circle, however long (same-level units included)."""
  graph: dict[str, set[str]] = {}
  for src, module, _, _, _ in _imports():
    if _unit(module) != src:
      graph.setdefault(src, set()).add(_unit(module))
  state: dict[str, int] = {}

  def visit(u: str, trail: list[str]) -> None:
    state[u] = 1
    for v in sorted(graph.get(u, ())):
      assert state.get(v) != 1, "import cycle: " + " -> ".join([*trail, u, v])
      if v not in state:
        visit(v, [*trail, u])
    state[u] = 2

  for u in sorted(graph):
    if u not in state:
      visit(u, [])


def test_known_upward_edges_still_exist():
  """An exception that no longer exists is removed from KNOWN_UPWARD (the list stays true)."""
  seen = {(src, _unit(m)) for src, m, _, _, _ in _imports()}
  assert KNOWN_UPWARD <= seen, f"no longer upward, drop from KNOWN_UPWARD: {sorted(KNOWN_UPWARD - seen)}"


def test_no_module_imports_a_private_name_of_another():
  bad = []
  for _src, module, names, path, line in _imports():
    own = ".".join(path.relative_to(ROOT.parent).with_suffix("").parts)
    for n in names:
      if n.startswith("_") and not n.startswith("__") and module != own:
        bad.append(f"{path.relative_to(ROOT.parent)}:{line}: from {module} import {n}")
  assert not bad, "private names imported across modules:\n" + "\n".join(bad)
