"""``aslam results`` on folders from somebody else (issue 25): links out of the folder, wrong types,
odd numbers and names that would break the markdown. Crafted files only: no simulation."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import pytest

PNG = b"\x89PNG\r\n\x1a\n" + b"\0" * 64


def _result(agent="random", scene="env2", **agg) -> dict:
  a = {
    "cells": {"mean": 400.0},
    "explored_pct": {"best": 90.0, "mean": 80.0, "sd": 5.0},
    "ate_rmse": {"mean": 0.05},
    "u_mean": {"mean": 0.2},
    "collision_pct": 0.0,
    "lag": 3,
    "pearson": 0.4,
  }
  a.update(agg)
  return {"agent": agent, "scene": scene, "runs": 2, "aggregate": a}


def _eval_folder(root: Path, results=None, name="ev", meta=None) -> Path:
  f = root / name
  f.mkdir(parents=True, exist_ok=True)
  data = {
    "meta": meta or {"date": "2026-01-01", "agents": ["random"], "options": {"runs": 2, "steps": 10, "seed": 0}},
    "results": results or [_result()],
  }
  (f / "metrics.json").write_text(json.dumps(data))
  (f / "coverage_env2.png").write_bytes(PNG)
  return f


def _cli(args: list[str]) -> tuple[int, str]:
  from aslam.cli import main

  err = io.StringIO()
  with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
    try:
      main(["results", *args])
    except SystemExit as e:
      return e.code, err.getvalue()
  return 0, err.getvalue()


def test_a_clean_folder_makes_a_page(tmp_path):
  ev = _eval_folder(tmp_path)
  code, err = _cli(["--evals", str(ev), "--out", str(tmp_path / "out" / "r.md")])
  text = (tmp_path / "out" / "r.md").read_text()
  assert code == 0 and "| random | 2 | 400 | 90.0 | 80.0 ± 5.0 | 0 | 0.050 | 0.200 | 3 / 0.40 |" in text, (err, text)
  assert (tmp_path / "out" / "figures" / "results" / "ev_coverage_env2.png").read_bytes() == PNG


def test_a_figure_linking_out_of_the_folder_is_refused(tmp_path):
  """Issue 25 item 5: coverage_env2.png linking to another file copied that file into the output."""
  secret = tmp_path / "secret.png"
  secret.write_bytes(PNG + b"secret")
  ev = _eval_folder(tmp_path)
  (ev / "coverage_env2.png").unlink()
  (ev / "coverage_env2.png").symlink_to(secret)
  out = tmp_path / "out" / "r.md"
  code, err = _cli(["--evals", str(ev), "--out", str(out)])
  assert code == 2 and "coverage_env2.png" in err and "leads out of" in err and len(err.strip().splitlines()) == 1, err
  assert not out.exists() and not any((tmp_path / "out").rglob("*coverage*"))
  # metrics.json itself linking out: refused too
  ev2 = _eval_folder(tmp_path, name="ev2")
  (tmp_path / "elsewhere.json").write_text((ev2 / "metrics.json").read_text())
  (ev2 / "metrics.json").unlink()
  (ev2 / "metrics.json").symlink_to(tmp_path / "elsewhere.json")
  code, err = _cli(["--evals", str(ev2), "--out", str(out)])
  assert code == 2 and "metrics.json" in err and "leads out of" in err, err


@pytest.mark.parametrize(
  ("results", "needle"),
  [
    ("a string", "results must be a list"),
    (["a string"], "results[0] must be an object"),
    ([{**_result(), "aggregate": "x"}], "aggregate must be an object"),
    ([_result(cells="400")], "aggregate.cells must be an object"),
    ([_result(cells={"mean": "400"})], "cells.mean must be a number"),
    ([_result(cells={"mean": True})], "cells.mean must be a number"),
    ([_result(cells={"mean": 1e308})], "no plausible value"),
    ([_result(collision_pct=float("inf"))], "no plausible value"),
    ([{**_result(), "agent": 5}], "agent must be a string"),
  ],
)
def test_wrong_types_and_absurd_numbers_are_one_line(tmp_path, results, needle):
  """Issue 25 (low): wrong types gave tracebacks; 1e308 and numeric strings printed as they were."""
  ev = tmp_path / "ev"
  ev.mkdir()
  (ev / "metrics.json").write_text(json.dumps({"results": results}))
  code, err = _cli(["--evals", str(ev), "--out", str(tmp_path / "r.md")])
  assert code == 2 and needle in err and str(ev / "metrics.json") in err and len(err.strip().splitlines()) == 1, err
  assert not (tmp_path / "r.md").exists()


@pytest.mark.parametrize("text", ["[1, 2]", "[" * 50_000 + "]" * 50_000, "{not json"])
def test_a_list_at_the_top_deep_nesting_or_no_json(tmp_path, text):
  ev = tmp_path / "ev"
  ev.mkdir()
  (ev / "metrics.json").write_text(text)
  code, err = _cli(["--evals", str(ev), "--out", str(tmp_path / "r.md")])
  assert code == 2 and "metrics.json" in err and len(err.strip().splitlines()) == 1, err


def test_nan_reads_as_not_measured_and_names_are_escaped(tmp_path):
  """NaN is '—', not 'nan'; an agent named with '|', a newline or <script> cannot break the table."""
  bad = "evil|agent\n<script>alert(1)</script>"
  ev = _eval_folder(tmp_path, results=[_result(agent=bad, ate_rmse={"mean": math.nan}, pearson=math.nan)], meta={"agents": [bad], "date": "x|y"})
  out = tmp_path / "r.md"
  code, err = _cli(["--evals", str(ev), "--out", str(out)])
  assert code == 0, err
  text = out.read_text()
  row = next(ln for ln in text.splitlines() if ln.startswith("| evil"))
  assert "<script>" not in text and "&lt;script&gt;" in row and "evil\\|agent" in row
  assert row.count("|") - row.count("\\|") == 11, row  # 10 cells: the table's own bars only
  assert "| — |" in row and "nan" not in row.lower().replace("&lt;", "")


def test_a_train_log_with_zero_steps_per_s(tmp_path):
  """Issue 25 (low): a training log line of 0 steps/s divided by zero."""
  import dataclasses

  from aslam.eval.results import training_summary
  from aslam.rl.config import TrainConfig

  run = tmp_path / "run"
  run.mkdir()
  (run / "config.json").write_text(json.dumps(dataclasses.asdict(TrainConfig())))
  (run / "train.log").write_text("[1/10] | 0 steps/s\n")
  t = training_summary(run)
  assert math.isnan(t["train_wall_s"]) and math.isnan(t["mean_env_steps_per_s"])
  (run / "config.json").write_text(json.dumps({"env": {"sim": {"num_envs": "many"}}}))
  from aslam.safety import UserError

  with pytest.raises(UserError, match="config.json"):
    training_summary(run)
