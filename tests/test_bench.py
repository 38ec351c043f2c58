"""The benchmark scripts run on the CPU and report every stage (the figures come from the GPU)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from aslam.bench import SLAM_VARIANTS, bench


@pytest.mark.slow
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


def _results(path: Path, ms: dict, device: str = "card") -> Path:
  rows = [{"stage": s, "n": 8, "variant": "v", "ms": m} for s, m in ms.items()]
  path.write_text(json.dumps({"device": device, "date": "d", "slam": rows, "accuracy": {"anchor": {"envs": 8, "ate_rmse_m": 0.02, "mean_u": 0.3}}}))
  return path


def test_compare_gives_the_ratio_and_flags_regressions(tmp_path: Path, capsys):
  old = _results(tmp_path / "old.json", {"match": 2.0, "map update": 1.0, "gone": 1.0})
  new = _results(tmp_path / "new.json", {"match": 1.0, "map update": 1.5, "advance": 0.1})
  bench(what="none", load=new, compare=old)
  out = capsys.readouterr().out
  line = {ln.split("|")[2].strip(): ln for ln in out.splitlines() if ln.startswith("| slam")}
  assert "2.00x" in line["match"] and "REGRESSION" not in line["match"]
  assert "0.67x" in line["map update"] and "REGRESSION" in line["map update"]
  assert "(new)" in line["advance"] and "(gone)" in line["gone"]
  assert "ate_rmse_m" in out


def test_compare_refuses_bad_files(tmp_path: Path):
  good = _results(tmp_path / "good.json", {"match": 1.0})
  bad = tmp_path / "bad.json"
  bad.write_text(json.dumps({"slam": [{"stage": "x"}]}))
  with pytest.raises(ValueError, match="lacks stage"):
    bench(what="none", load=bad, compare=bad)
  with pytest.raises(FileNotFoundError):
    bench(what="none", load=tmp_path / "missing.json", compare=good)
  (tmp_path / "text.json").write_text("not json")
  with pytest.raises(ValueError, match="not a JSON"):
    bench(what="none", load=tmp_path / "text.json", compare=tmp_path / "text.json")


@pytest.mark.slow
def test_bench_all_on_the_cpu_writes_what_compare_reads(tmp_path: Path, capsys):
  """`aslam bench --what all --sizes 2` (one variant each, one replay) on the CPU, then --compare against itself."""
  from aslam.cli import main

  out = tmp_path / "all.json"
  args = ["bench", "--what", "all", "--sizes", "2", "--device", "cpu", "--reps", "1", "--repeats", "1", "--out", str(out)]
  main(
    [
      *args,
      "--sim-variants",
      "2 substeps, mesh lidar",
      "--slam-variants",
      "anchor",
      "--learner-variants",
      "rsl-rl",
      "--learner-steps",
      "4",
      "--accuracy-steps",
      "10",
      "--accuracy-scenes",
      "env1",
      "--accuracy-drivers",
      "wander",
      "--no-accuracy-corridor",
    ]
  )
  data = json.loads(out.read_text())
  assert {"sim", "slam", "accuracy", "learner"} <= set(data)
  assert {r["stage"] for r in data["learner"]} == {"policy", "update", "iteration"}
  main(["bench", "--what", "none", "--load", str(out), "--compare", str(out)])
  table = capsys.readouterr().out.split("comparison:")[-1]
  ratios = [ln for ln in table.splitlines() if ln.startswith("| sim") or ln.startswith("| learner")]
  assert ratios and all("1.00x" in ln for ln in ratios)


def test_floor_costs_follow_the_config():
  from dataclasses import replace

  from aslam.env.config import EnvConfig
  from aslam.perf.floor import DEFAULT_CEILINGS, floor_table, stage_costs

  base = {c.stage: c for c in stage_costs(ngeom=200)}
  cfg = EnvConfig()
  more = {c.stage: c for c in stage_costs(replace(cfg, warp_slam=replace(cfg.warp_slam, steps_th=18)), ngeom=200)}
  assert more["slam/match"].parts["lookups"] > 1.9 * base["slam/match"].parts["lookups"] - 2 * 27 * 64
  sub5 = {c.stage: c for c in stage_costs(replace(cfg, sim=replace(cfg.sim, substeps=5)), ngeom=200)}
  assert sub5["sim"].bytes == base["sim"].bytes * 6 / 3
  rows = floor_table(8192, DEFAULT_CEILINGS, {"slam/match": 1.9}, ngeom=200)
  m = next(r for r in rows if r["stage"] == "slam/match")
  assert m["ratio"] == pytest.approx(1.9 / m["floor_ms"]) and m["bound"] == "memory"


@pytest.mark.slow
def test_scaling_stops_cleanly_after_a_failing_size():
  """A size whose process fails (here: no such scene) ends the sweep with a reason; larger sizes are not tried."""
  from aslam.perf.scaling import bench_scaling, format_scaling

  res = bench_scaling((2, 4), scene="no-such-scene", device="cpu", steps_per_env=2, reps=1, timeout_s=120)
  assert res["stopped"] and res["stopped"].startswith("N=2")
  assert [r["n"] for r in res["rows"]] == [2] and res["rows"][0]["error"]
  assert "stopped: N=2" in format_scaling(res)
