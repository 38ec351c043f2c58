"""Issue 14's GPU script and results page, end to end on the CPU with tiny sizes.

`tools/gpu/paper.sh` is what a preemptible GPU call runs: train (or resume) each variant until a
deadline, evaluate, pack. Here it runs with TINY=1 (2 envs x 4 steps, toy SLAM, 1 evaluation run of
3 steps), is called a second time with a larger target from the packed checkpoint alone (a fresh
machine: the runs folder is gone, the tarball is carried in as .resume/), and `aslam results` turns
its outputs into the results page.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _paper(tmp: Path, cwd: Path, py: str, **env: str) -> str:
  e = {
    **os.environ, "TINY": "1", "PY": py, "PYTHONPATH": str(ROOT), "BUDGET": "500", "RESERVE": "10",
    "OUT": str(tmp / "out"), "RUNS": str(tmp / "runs"), "EVALS": str(tmp / "eval"), **env,
  }  # fmt: skip
  r = subprocess.run(["bash", str(ROOT / "tools/gpu/paper.sh")], cwd=cwd, env=e, capture_output=True, text=True, timeout=480)
  assert r.returncode == 0, r.stdout + r.stderr
  return (tmp / "out" / "paper.log").read_text()


@pytest.mark.slow
def test_paper_script_trains_resumes_on_a_fresh_machine_and_evaluates(tmp_path: Path, warm_python: str):
  work = tmp_path / "work"
  work.mkdir()
  log = _paper(tmp_path / "a", work, warm_python, VARIANTS="uncertainty", TARGET_STEPS="8", EVAL_STEPS="3")
  assert "uncertainty: now at iteration 1" in log and "packed evaluations" in log
  assert "Traceback" not in log, log
  packed = tmp_path / "a" / "out" / "run_uncertainty.tgz"
  with tarfile.open(packed) as t:
    names = t.getnames()
  assert "uncertainty/model_1.pt" in names and "uncertainty/config.json" in names and any("tfevents" in n for n in names)
  # a fresh machine: only the packed run is carried in (.resume/), the target is one iteration more
  (work / ".resume").mkdir()
  shutil.copy(packed, work / ".resume" / "uncertainty.tgz")
  log2 = _paper(tmp_path / "b", work, warm_python, VARIANTS="uncertainty", TARGET_STEPS="16", EVAL_STEPS="2")
  assert "resuming from the carried checkpoint (iteration 1)" in log2 and "now at iteration 2" in log2, log2
  assert "resumed from" in log2 and "[2/2]" in log2
  # the results page from the script's outputs
  from aslam.eval.results import ResultsInputs, write_results

  page = write_results(
    ResultsInputs(
      evals=(tmp_path / "b" / "eval" / "paper_env2",), runs=(tmp_path / "b" / "runs" / "uncertainty",), out=tmp_path / "docs" / "results.md"
    )
  )
  text = page.read_text()
  assert "| uncertainty | uncertainty | env1 | 2 x 4 | 2 |" in text
  assert "### env2" in text and "| frontier | 1 |" in text and "464 / 100 / 0" in text
  figs = tmp_path / "docs" / "figures" / "results"
  assert (figs / "training_curves.png").stat().st_size > 0 and list(figs.glob("paper_env2_map_env2.png"))
  for ref in [ln.split("](")[1].rstrip(")") for ln in text.splitlines() if ln.startswith("![")]:
    assert (page.parent / ref).is_file(), ref


def test_results_refuses_a_folder_without_metrics(tmp_path: Path):
  from aslam.eval.results import ResultsInputs, write_results

  with pytest.raises(FileNotFoundError, match="metrics.json"):
    write_results(ResultsInputs(evals=(tmp_path,), out=tmp_path / "r.md"))
  assert not (tmp_path / "r.md").exists()
