"""The generalization report table (docs/generalization.md) from `aslam eval` results.

Usage: python tools/generalization_report.py EVAL_DIR [--out report.md]

EVAL_DIR holds one folder per evaluation (each with metrics.json), e.g. the unpacked eval.tgz of
tools/gpu/generalization.sh. Per scene and agent: mean explored % at 500 / 1000 / 2000 / 3000 steps
(and the last step), collision %, unique visited cells and SLAM ATE; then the issue's target checks:
the procedurally trained policy ('procgen' run) beats the env1-only one ('env1' run) on every scene,
and on the procedural test layouts reaches within 5 points of the frontier explorer's explored % at
3000 steps with a collision rate <= 2 %.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

MARKS = (500, 1000, 2000, 3000)


def _role(agent: str) -> str:
  if agent == "frontier":
    return "frontier"
  if ":env1/" in agent:
    return "env1-only policy"
  if ":procgen/" in agent:
    return "procedural policy"
  return agent


def load(eval_dir: Path) -> list[dict]:
  rows = []
  for f in sorted(eval_dir.glob("*/metrics.json")):
    for r in json.loads(f.read_text())["results"]:
      steps = np.asarray(r["explored_curve"]["steps"])
      curve = np.asarray(r["explored_curve"]["explored_pct"], dtype=float).reshape(-1, len(steps))  # (runs, K)
      mean = curve.mean(0)
      at = {m: float(mean[steps <= m][-1]) if (steps <= m).any() and steps.max() >= m else None for m in MARKS}
      agg = r["aggregate"]
      rows.append(
        {
          "scene": r["scene"],
          "agent": r["agent"],
          "role": _role(r["agent"]),
          "runs": r["runs"],
          "steps": r["steps"],
          "at": at,
          "final": float(mean[-1]),
          "collision": float(agg["collision_pct"]),
          "cells": agg["cells"]["mean"],
          "ate": agg["ate_rmse"]["mean"],
        }
      )
  return rows


def report(rows: list[dict]) -> str:
  lines = ["| scene | agent | runs | " + " | ".join(f"explored % @{m}" for m in MARKS) + " | explored % (end) | collision % | cells | ATE (m) |"]
  lines.append("|" + "---|" * (7 + len(MARKS)))
  fmt = lambda v, f="{:.1f}": "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f.format(v)
  for r in rows:
    vals = [r["scene"], f"{r['role']} ({r['agent']})", str(r["runs"]), *[fmt(r["at"][m]) for m in MARKS], fmt(r["final"])]
    vals += [fmt(r["collision"], "{:.0f}"), fmt(r["cells"], "{:.0f}"), fmt(r["ate"], "{:.3f}")]
    lines.append("| " + " | ".join(vals) + " |")
  lines += ["", "Targets (issue 16):"]
  by = {(r["scene"], r["role"]): r for r in rows}
  scenes = list(dict.fromkeys(r["scene"] for r in rows))
  for s in scenes:
    a, b = by.get((s, "procedural policy")), by.get((s, "env1-only policy"))
    if a and b:
      ok = a["final"] > b["final"]
      lines.append(
        f"- {s}: procedural policy {a['final']:.1f} % vs env1-only {b['final']:.1f} % explored: {'beats it' if ok else 'does NOT beat it'}"
      )
  for s in (s for s in scenes if s.startswith("procedural:test")):
    a, f = by.get((s, "procedural policy")), by.get((s, "frontier"))
    if a and f:
      pa, pf = a["at"][3000], f["at"][3000]
      if pa is None or pf is None:
        lines.append(f"- {s}: runs shorter than 3000 steps; the 3000-step target is not evaluated")
      else:
        ok = pf - pa <= 5.0 and a["collision"] <= 2.0
        lines.append(
          f"- {s}: procedural policy {pa:.1f} % at 3000 steps vs frontier {pf:.1f} % (gap {pf - pa:.1f} points), collisions {a['collision']:.0f} %: "
          f"{'met' if ok else 'NOT met'} (within 5 points and <= 2 % collisions)"
        )
  return "\n".join(lines) + "\n"


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("eval_dir", type=Path)
  ap.add_argument("--out", type=Path, default=None)
  a = ap.parse_args()
  rows = load(a.eval_dir)
  if not rows:
    raise SystemExit(f"no */metrics.json under {a.eval_dir}")
  text = report(rows)
  if a.out:
    a.out.write_text(text)
  print(text)


if __name__ == "__main__":
  main()
