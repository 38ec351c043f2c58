"""``aslam bench --compare OLD.json``: the tables of a benchmark run beside an earlier run's.

A results file (``aslam bench --out``) holds a header (device, date) and one list of rows per
table (``sim``, ``slam``, ``learner``, ``scaling``, ``train``); a row is keyed by its
(stage, n, variant) and carries ``ms`` (time per step, per update or per plan). Rows of the two runs with
the same table and key are paired; the ratio is old ms / new ms, so > 1 is a speed-up and < 1 a
regression. Rows only in one run are listed as such. The ``accuracy`` dict is compared by ATE
and mean U.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

__all__ = ["TABLES", "load_results", "compare_results", "format_comparison"]

TABLES = ("sim", "slam", "learner", "scaling", "train", "frontier")
"""Tables of row dicts in a results file, compared row by row."""

REGRESSION = 0.9
"""A ratio (old / new time) below this is flagged as a regression."""


def load_results(path: str | Path) -> dict[str, Any]:
  """A results JSON written by ``aslam bench --out``; raises ValueError naming the problem."""
  path = Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"benchmark results not found: {path.resolve()}")
  try:
    data = json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise ValueError(f"{path}: not a JSON file ({e})") from e
  if not isinstance(data, dict) or not any(k in data for k in (*TABLES, "accuracy")):
    raise ValueError(f"{path}: no benchmark table ({', '.join(TABLES)}, accuracy) in it")
  for t in TABLES:
    for r in data.get(t, []) or []:
      if not isinstance(r, dict) or not {"stage", "n", "variant", "ms"} <= set(r):
        raise ValueError(f"{path}: a row of table {t!r} lacks stage/n/variant/ms: {r!r}")
  return data


def _key(r: dict) -> tuple:
  return (str(r["stage"]), int(r["n"]), str(r["variant"]))


def compare_results(new: dict[str, Any], old: dict[str, Any]) -> list[dict[str, Any]]:
  """Paired rows: dicts with table, stage, n, variant, old_ms, new_ms, ratio (old / new; None
  where a side is missing or a time is not positive)."""
  out = []
  for t in TABLES:
    a = {_key(r): r for r in old.get(t, []) or []}
    b = {_key(r): r for r in new.get(t, []) or []}
    for k in list(b) + [k for k in a if k not in b]:
      o, n = a.get(k), b.get(k)
      om = float(o["ms"]) if o else None
      nm = float(n["ms"]) if n else None
      ok = om is not None and nm is not None and om > 0 and nm > 0 and math.isfinite(om) and math.isfinite(nm)
      out.append({"table": t, "stage": k[0], "n": k[1], "variant": k[2], "old_ms": om, "new_ms": nm, "ratio": om / nm if ok else None})
  for name, acc in (new.get("accuracy") or {}).items():
    prev = (old.get("accuracy") or {}).get(name)
    if prev:
      for field in ("ate_rmse_m", "mean_u"):
        if field in acc and field in prev:
          out.append(
            {
              "table": "accuracy",
              "stage": field,
              "n": int(acc.get("envs", 0)),
              "variant": name,
              "old_ms": prev[field],
              "new_ms": acc[field],
              "ratio": None,
            }
          )
  return out


def format_comparison(rows: list[dict[str, Any]], new_hdr: dict, old_hdr: dict) -> str:
  """The comparison as a markdown table (ratio = old ms / new ms; regressions flagged)."""

  def f(x):
    return "-" if x is None else f"{x:.3f}"

  lines = [
    f"comparison: new {new_hdr.get('device', '?')} {new_hdr.get('date', '?')} against old {old_hdr.get('device', '?')} {old_hdr.get('date', '?')}"
    + ("" if new_hdr.get("device") == old_hdr.get("device") else "  (DIFFERENT CARDS: ratios are not like for like)"),
    f"| {'table':<8} | {'stage':<18} | {'N':>6} | {'variant':<34} | {'old':>9} | {'new':>9} | {'old/new':>8} |",
    f"|{'-' * 10}|{'-' * 20}|{'-' * 8}|{'-' * 36}|{'-' * 11}|{'-' * 11}|{'-' * 10}|",
  ]
  for r in rows:
    ratio = "-" if r["ratio"] is None else f"{r['ratio']:.2f}x"
    flag = " REGRESSION" if r["ratio"] is not None and r["ratio"] < REGRESSION else ""
    if r["old_ms"] is None:
      flag = " (new)"
    elif r["new_ms"] is None:
      flag = " (gone)"
    lines.append(
      f"| {r['table']:<8} | {r['stage']:<18} | {r['n']:>6} | {r['variant'][:34]:<34} | {f(r['old_ms']):>9} | {f(r['new_ms']):>9} | {ratio:>8} |{flag}"
    )
  lines.append("times in ms (accuracy rows: ATE m / mean U); old/new > 1 is faster now")
  return "\n".join(lines)
