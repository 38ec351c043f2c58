"""Issue 22's GPU recipe script (tools/gpu/map.sh) end to end on the CPU at tiny sizes, with a resume on a fresh machine."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp: Path, cwd: Path, **env: str) -> str:
  e = {
    **os.environ, "TINY": "1", "PY": sys.executable, "PYTHONPATH": str(ROOT), "BUDGET": "900", "RESERVE": "10",
    "OUT": str(tmp / "out"), "RUNS": str(tmp / "runs"), "EVALS": str(tmp / "eval"), **env,
  }  # fmt: skip
  r = subprocess.run(["bash", str(ROOT / "tools/gpu/map.sh")], cwd=cwd, env=e, capture_output=True, text=True, timeout=880)
  assert r.returncode == 0, r.stdout + r.stderr
  return (tmp / "out" / "map.log").read_text()


@pytest.mark.slow
def test_map_script_imitates_fine_tunes_resumes_and_evaluates(tmp_path: Path):
  work = tmp_path / "work"
  work.mkdir()
  # call 1: imitation only (no time left for PPO: the budget is spent)
  log = _run(tmp_path / "a", work, IMITATE_IT="2", PPO_IT="1", MIN_S="5")
  assert "imitation: now at iteration 2" in log and "Traceback" not in log, log
  assert "PPO: now at iteration 1" in log, log
  packed = tmp_path / "a" / "out" / "run_map.tgz"
  with tarfile.open(packed) as t:
    assert "map/model_1.pt" in t.getnames()
  # call 2 on a fresh machine: one more PPO iteration from the carried run, then the evaluation
  (work / ".resume").mkdir()
  shutil.copy(packed, work / ".resume" / "map.tgz")
  log2 = _run(tmp_path / "b", work, IMITATE_IT="2", PPO_IT="2", MIN_S="5")
  assert "resuming from the carried checkpoint (iteration 1)" in log2 and "PPO: now at iteration 2" in log2, log2
  assert "imitation:" not in log2 and "packed evaluations" in log2, log2
  assert (tmp_path / "b" / "eval" / "map_procedural_test_1" / "metrics.json").is_file()
