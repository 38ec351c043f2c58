"""Issue 22's GPU recipe script (tools/gpu/map.sh) end to end on the CPU at tiny sizes."""

from __future__ import annotations

import os
import subprocess
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp: Path, cwd: Path, py: str, **env: str) -> str:
  e = {
    **os.environ, "TINY": "1", "PY": py, "PYTHONPATH": str(ROOT), "BUDGET": "900", "RESERVE": "10",
    "OUT": str(tmp / "out"), "RUNS": str(tmp / "runs"), "EVALS": str(tmp / "eval"), **env,
  }  # fmt: skip
  r = subprocess.run(["bash", str(ROOT / "tools/gpu/map.sh")], cwd=cwd, env=e, capture_output=True, text=True, timeout=880)
  assert r.returncode == 0, r.stdout + r.stderr
  return (tmp / "out" / "map.log").read_text()


@pytest.mark.slow
def test_map_script_imitates_fine_tunes_and_evaluates(tmp_path: Path, warm_python: str):
  """One call does it all at tiny sizes: 2 DAgger iterations, 1 PPO iteration (a critic warm-up: the actor
  stays bit-identical, the critic changes), the evaluation beside the frontier explorer on a held-out
  layout, and the packed run for the next call (the resume from a carried run is runs.sh's, tested with
  paper.sh)."""
  work = tmp_path / "work"
  work.mkdir()
  log = _run(tmp_path, work, warm_python, IMITATE_IT="2", PPO_IT="1", MIN_S="5")
  assert "imitation: now at iteration 2" in log and "Traceback" not in log, log
  assert "PPO: now at iteration 1" in log and "packed evaluations" in log, log
  with tarfile.open(tmp_path / "out" / "run_map.tgz") as t:
    assert "map/model_1.pt" in t.getnames()
  assert (tmp_path / "eval" / "map_procedural_test_1" / "metrics.json").is_file()
  # the PPO iteration was a critic warm-up (--critic-warmup-iterations): the actor of the imitation
  # checkpoint comes through bit-identical, the critic has learned
  import torch

  from aslam.rl.checkpoint import load_checkpoint

  before, after = load_checkpoint(tmp_path / "runs" / "map" / "model_0.pt"), load_checkpoint(tmp_path / "runs" / "map" / "model_1.pt")
  assert after["iter"] == 1
  for k, v in before["actor_state_dict"].items():
    assert torch.equal(v, after["actor_state_dict"][k]), k
  assert any(not torch.equal(v, after["critic_state_dict"][k]) for k, v in before["critic_state_dict"].items())
