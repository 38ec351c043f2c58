"""The stages import downwards only (README's data path), and no module imports another's private name.

Every ``import aslam.X`` / ``from aslam.X import ...`` in aslam/ (at any depth, function-level imports
included, ``if TYPE_CHECKING:`` blocks left out) is an edge between two units (a subpackage or a
top-level module); a unit may import units of its own level or below.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "aslam"

LEVELS = [
  {"warp_util", "se2", "safety", "scenes", "usd", "gridplan"},
  {"lidar"},
  {"sim"},
  {"slam", "uncertainty", "reward"},
  {"metrics", "gtsam_backend"},
  {"env"},
  {"rl"},
  {"agents"},
  {"validate", "bridge", "ros2", "soak", "perf"},
  {"eval"},
  {"demo", "bench", "cli", "__main__", "__init__"},
]
LEVEL = {u: i for i, units in enumerate(LEVELS) for u in units}

KNOWN_UPWARD: set[tuple[str, str]] = set()
"""Upward edges that exist today, each with its reason; a new one fails the test."""


def _unit(module: str) -> str:
  parts = module.split(".")
  return parts[1] if len(parts) > 1 else "__init__"


def _type_checking_lines(tree: ast.AST) -> set[int]:
  lines: set[int] = set()
  for node in ast.walk(tree):
    if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
      for sub in node.body:
        lines.update(range(sub.lineno, (sub.end_lineno or sub.lineno) + 1))
  return lines


def _imports():
  """(importing unit, imported module, names, file, line) for every aslam import in aslam/."""
  for path in sorted(ROOT.rglob("*.py")):
    rel = path.relative_to(ROOT.parent).with_suffix("")
    src = _unit(".".join(rel.parts)) if rel.parts[-1] != "__init__" or len(rel.parts) > 2 else "__init__"
    tree = ast.parse(path.read_text())
    skip = _type_checking_lines(tree)
    for node in ast.walk(tree):
      if getattr(node, "lineno", None) in skip:
        continue
      if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module.split(".")[0] == "aslam":
        if node.module == "aslam":
          for a in node.names:
            yield src, f"aslam.{a.name}", [], path, node.lineno
        else:
          yield src, node.module, [a.name for a in node.names], path, node.lineno
      elif isinstance(node, ast.Import):
        for a in node.names:
          if a.name.startswith("aslam."):
            yield src, a.name, [], path, node.lineno


def test_every_unit_has_a_level():
  units = {p.stem if p.is_file() else p.name for p in ROOT.iterdir() if (p.suffix == ".py" or (p.is_dir() and (p / "__init__.py").exists()))}
  assert units - set(LEVEL) == set(), f"give these a level in LEVELS: {sorted(units - set(LEVEL))}"


def test_no_import_from_a_lower_stage_to_a_higher_one():
  bad = []
  for src, module, _, path, line in _imports():
    dst = _unit(module)
    if dst != src and LEVEL[dst] > LEVEL[src] and (src, dst) not in KNOWN_UPWARD:
      bad.append(f"{path.relative_to(ROOT.parent)}:{line}: {src} (level {LEVEL[src]}) imports {module} (level {LEVEL[dst]})")
  assert not bad, "upward imports:\n" + "\n".join(bad)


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
