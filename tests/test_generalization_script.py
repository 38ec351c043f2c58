"""tools/gpu/generalization.sh end to end on the CPU with tiny sizes (both trainings, resume, evaluation)."""

from __future__ import annotations

import os
import subprocess
import tarfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_generalization_script_tiny(tmp_path, warm_python):
  # BUDGET 900: a cold Warp cache puts the compile (100-150 s) into the first iteration, and the run stops
  # before an iteration that would end past its share's time limit (2 x the first > 200 s at the default 560)
  env = dict(os.environ, TINY="1", BUDGET="900", OUT=str(tmp_path / "out"), RUNS=str(tmp_path / "runs"), EVALS=str(tmp_path / "eval"))
  env["PY"] = f"env PYTHONPATH={REPO} {warm_python}"
  env["SCENES_TINY"] = "procedural:test:2"
  r = subprocess.run(["bash", str(REPO / "tools/gpu/generalization.sh")], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
  assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
  out = tmp_path / "out"
  for name in ("run_env1.tgz", "run_procgen.tgz", "eval.tgz", "generalization.log", "generalization_report.md"):
    assert (out / name).is_file(), name
  with tarfile.open(out / "eval.tgz") as t:
    names = t.getnames()
    for a in ("procgen", "env1", "frontier"):
      assert any(n.endswith(f"gen_procedural_test_2_{a}/metrics.json") for n in names), (a, names)
  text = (out / "generalization_report.md").read_text()
  assert "procedural policy" in text and "env1-only policy" in text and "frontier" in text and "procedural:test:2" in text
  # a second call finds both trained and the evaluation done: nothing is redone
  r2 = subprocess.run(["bash", str(REPO / "tools/gpu/generalization.sh")], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
  assert r2.returncode == 0 and "env1: trained" in r2.stdout and "procgen: trained" in r2.stdout and "done earlier" in r2.stdout
