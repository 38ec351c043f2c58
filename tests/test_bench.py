"""The benchmark scripts run on the CPU and report every stage (the figures come from the GPU)."""

from __future__ import annotations

import json
from pathlib import Path

from aslam.bench import SLAM_VARIANTS, bench


def test_slam_bench_reports_each_stage_and_variant(tmp_path: Path, capsys):
  out = tmp_path / "b.json"
  bench(what="slam", sizes=(2,), device="cpu", reps=1, slam_variants=("anchor", "anchor, nearest coarse"), out=out)
  rows = json.loads(out.read_text())["slam"]
  stages = {"advance", "match", "gauss-newton", "covariance", "map update", "slam step"}
  for variant in ("anchor", "anchor, nearest coarse"):
    got = {r["stage"]: r["ms"] for r in rows if r["variant"] == variant}
    assert set(got) == stages and all(ms > 0 for ms in got.values())
  assert "nearest coarse" in capsys.readouterr().out
  assert set(SLAM_VARIANTS) >= {"anchor", "marginalize", "anchor, nearest coarse"}
