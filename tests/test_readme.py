"""The README is true: its Python snippet runs, every command it lists takes --help, the cheap ones and
`make bench` run for real (shrunk by extra flags)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from aslam.cli import COMMANDS, main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _blocks(lang: str) -> list[str]:
  return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def _commands() -> list[list[str]]:
  """Every `aslam ...` line of the README's bash blocks as argv (comments and a trailing & dropped)."""
  out = []
  for block in _blocks("bash"):
    for line in block.splitlines():
      line = line.split(" #")[0].strip().rstrip("&").strip()
      if line.startswith("aslam "):
        out.append(shlex.split(line)[1:])
  return out


def _name(argv: list[str]) -> str:
  """The COMMANDS key an argv starts with (the longest: 'ros2 explore' before 'ros2')."""
  for k in (2, 1):
    if " ".join(argv[:k]) in COMMANDS:
      return " ".join(argv[:k])
  raise AssertionError(f"README lists an unknown command: aslam {' '.join(argv)}")


@pytest.mark.slow
def test_readme_snippet_is_short_and_runs():
  (code,) = [b for b in _blocks("python") if "from aslam import" in b]
  lines = [ln for ln in code.splitlines() if ln.strip()]
  assert len(lines) <= 10, f"the README snippet has {len(lines)} lines"
  ns: dict = {}
  exec(compile(code, "README.md", "exec"), ns)
  env = ns["env"]
  assert ns["steps"] >= 1 and env.num_envs == 2 and Path(env.cfg.sim.scene).stem == "env2"
  assert type(ns["agent"]).__name__ == "PolicyAgent"


@pytest.mark.slow
def test_every_readme_command_takes_help(capsys):
  names = sorted({_name(a) for a in _commands()})
  assert {"demo", "train", "eval", "bench", "validate"} <= set(names)
  for name in names:
    with pytest.raises(SystemExit) as e:
      main([*name.split(), "--help"])
    assert e.value.code == 0, name
    assert "usage" in capsys.readouterr().out.lower(), name


def _make_recipe(target: str) -> list[str]:
  text = (ROOT / "Makefile").read_text()
  m = re.search(rf"^{target}:.*\n\t(.+)$", text, flags=re.M)
  assert m, f"no make target {target}"
  words = shlex.split(m.group(1))
  assert words[0].endswith("/aslam"), words
  return words[1:]


@pytest.mark.slow
def test_cheap_readme_commands_and_make_bench_run(tmp_path: Path, monkeypatch, capsys):
  monkeypatch.chdir(tmp_path)
  shrink = {
    "demo": ["--steps", "5", "--device", "cpu", "--out", str(tmp_path / "demo")],
    "play": ["--steps", "10", "--out", str(tmp_path / "play.png")],
    "eval": ["--scenes", "env2", "--runs", "1", "--steps", "10", "--device", "cpu", "--out-root", str(tmp_path / "eval"), "--no-figures"],
  }
  ran = set()
  for argv in _commands():
    name = _name(argv)
    if name in shrink and "<" not in " ".join(argv) and name not in ran:
      main([*argv, *shrink[name]])
      ran.add(name)
  assert ran == set(shrink), f"README commands run for real: {sorted(ran)}"
  assert (tmp_path / "demo" / "demo.png").is_file() and (tmp_path / "play.png").is_file()
  bench = _make_recipe("bench")
  main([*bench, "--sizes", "2", "--reps", "1", "--repeats", "1", "--sim-variants", "2 substeps, mesh lidar", "--device", "cpu"])
  out = capsys.readouterr().out
  assert "simulator" in out and "physics" in out and "sim step" in out


def test_public_face_resolves_and_import_aslam_stays_light():
  import subprocess
  import sys

  import aslam

  for name in aslam.__all__:
    assert getattr(aslam, name) is not None, name
  assert aslam.ActiveSlamEnv.__module__ == "aslam.env.env" and callable(aslam.drive) and callable(aslam.load_policy)
  code = "import sys, aslam; assert 'torch' not in sys.modules and 'warp' not in sys.modules, sorted(sys.modules)"
  subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
  with pytest.raises(AttributeError, match="no attribute"):
    aslam.NoSuchThing  # noqa: B018
