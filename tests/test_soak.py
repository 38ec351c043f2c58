"""``aslam soak`` on the CPU: a clean run passes and writes its report; injected NaN / overflow are reported."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from aslam.cli import main


@pytest.mark.slow
def test_soak_clean_run_writes_report(tmp_path: Path, capsys):
  out = tmp_path / "soak.json"
  main(["soak", "--num-envs", "2", "--steps", "60", "--check-every", "20", "--device", "cpu", "--slam", "toy", "--out", str(out)])
  rep = json.loads(out.read_text())
  assert rep["problems"] == [] and rep["total_env_steps"] == 2 * 2 * 60
  assert [r["mode"] for r in rep["runs"]] == ["random", "fullspeed"]
  for r in rep["runs"]:
    assert r["nonfinite"] == {"obs": 0, "reward": 0, "cov": 0, "u": 0} and r["overflows"] == []
    assert [s["step"] for s in r["memory_samples"]] == [20, 40, 60] and r["memory_samples"][0]["host_rss_mb"] > 0
  assert "soak passed" in capsys.readouterr().out


@pytest.mark.slow
def test_soak_reports_nan_and_overflow(tmp_path: Path, monkeypatch, capsys):
  from aslam.env import ActiveSlamEnv

  orig = ActiveSlamEnv.step_rest  # what GraphedEnvStep runs after the sim (the captured part on CUDA)
  calls = {"n": 0}

  def bad_step(self, *args, **kwargs):
    out = orig(self, *args, **kwargs)
    calls["n"] += 1
    if calls["n"] == 25:
      self.u[1] = float("nan")  # a NaN in U (the next observation carries it too)
      self.sim._overflow.assign(np.array([1, 999, 0, 0, 1], dtype=np.int32))  # a contact buffer overflow
    return out

  monkeypatch.setattr(ActiveSlamEnv, "step_rest", bad_step)
  out = tmp_path / "soak.json"
  with pytest.raises(SystemExit) as e:
    main(
      ["soak", "--num-envs", "2", "--steps", "40", "--check-every", "20", "--modes", "random", "--device", "cpu", "--slam", "toy", "--out", str(out)]
    )
  assert e.value.code == 1
  rep = json.loads(out.read_text())
  r = rep["runs"][0]
  assert r["nonfinite"]["u"] >= 1 and r["first_nonfinite_check_step"]["u"] == 40
  assert len(r["overflows"]) == 1 and "contact buffer overflow" in r["overflows"][0]["message"] and r["overflows"][0]["step"] == 40
  assert any("non-finite" in p for p in rep["problems"]) and any("overflow" in p for p in rep["problems"])
  assert "soak found problems" in capsys.readouterr().out
