"""``aslam results``: the results page (docs/results.md) from evaluation and training folders.

Reads what ``aslam eval`` wrote (``metrics.json`` and the PNG figures of each evaluation folder)
and what ``aslam train`` wrote (``config.json``, tensorboard events and the training log of each
run folder) and writes one markdown page with

- the table per scene beside the paper's numbers (cells, best and mean explored %, collision %,
  ATE, mean U, lag / r),
- the explored-% curves, one map-and-trajectory figure per scene (every agent's best run) and the
  training curves (copied or drawn into ``<out>/figures``),
- the card, date, wall time and command of every run.

Nothing here measures anything: every number on the page comes from those files, so the page is
made again by the same command whenever they change.

The folders may come from somebody else: every file is opened through its resolved path, which
must lie inside the folder it was found in (a symbolic link out of it is refused), JSON is
size-capped and its types checked (a number must be a JSON number; NaN reads as "—", a value
beyond ``MAX_VALUE`` is refused), and every name that goes into the markdown is escaped
(``md_text``: no ``|``, newline or HTML can break the page). A malformed input is a UserError
naming the file; the page is written atomically.
"""

from __future__ import annotations

import html
import json
import math
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aslam.safety import UserError, atomic_write_text, check_writable

__all__ = ["ResultsInputs", "collect_evaluations", "md_text", "training_summary", "write_results"]

MAX_JSON_BYTES = 256 << 20
"""Largest metrics.json / config.json read (bytes)."""
MAX_VALUE = 1e12
"""Largest magnitude of a number on the page (a metric beyond it is no measurement)."""

PAPER: dict[str, dict[str, tuple[int, int, int]]] = {
  "PPO_exploratory": {"env2": (412, 100, 0), "env3": (482, 87, 24), "warehouse": (736, 100, 3)},
  "PPO_uncertainty": {"env2": (464, 100, 0), "env3": (416, 92, 11), "warehouse": (717, 100, 1)},
}
"""The paper's Table: (unique visited cells, best-run explored %, collision %); Env 4 = warehouse."""


@dataclass(frozen=True)
class ResultsInputs:
  evals: tuple[Path, ...]
  """Evaluation folders (each with metrics.json), e.g. one per scene."""
  runs: tuple[Path, ...] = ()
  """Training run folders (config.json, events, train_*.log)."""
  out: Path = Path("docs/results.md")
  """The page; its figures go to ``<out's folder>/figures/results/``."""
  title: str = "Results"
  notes: Path | None = None
  """A markdown file put on the page after the title (context: what was run, what is missing)."""


def md_text(x: Any) -> str:
  """``x`` as text safe in a markdown table cell: one printable line, ``|`` escaped, HTML (``<script>``) as entities."""
  text = "".join(c if c.isprintable() else " " for c in str(x))
  return html.escape(text, quote=False).replace("|", "\\|").replace("`", "'")


def inside(folder: Path, path: Path) -> Path:
  """``path`` resolved (symbolic links followed); UserError unless it lies inside ``folder`` (resolved)."""
  root, real = Path(folder).resolve(), Path(path).resolve()
  if real != root and root not in real.parents:
    raise UserError(f"{path}: leads out of {folder} (to {real}); refused")
  return real


def _read_json(path: Path, folder: Path, what: str) -> dict[str, Any]:
  real = inside(folder, path)
  try:
    size = real.stat().st_size
    if size > MAX_JSON_BYTES:
      raise UserError(f"{path}: {size:,} bytes, more than the {MAX_JSON_BYTES:,} a {what} may have")
    data = json.loads(real.read_bytes().decode("utf-8"))
  except UserError:
    raise
  except RecursionError:
    raise UserError(f"{path}: not a readable {what} (nested too deeply)") from None
  except (OSError, ValueError, UnicodeDecodeError) as e:
    raise UserError(f"{path}: not a readable {what} ({e})") from None
  if not isinstance(data, dict):
    raise UserError(f"{path}: not a {what} (the top is a {type(data).__name__}, not an object)")
  return data


def _number(path: Path, where: str, v: Any, allow_nan: bool = True) -> float:
  """A metric of ``path``: a JSON number (not a string, not a bool), NaN allowed (not measured), finite and
  within ``MAX_VALUE``; UserError naming the file and the entry otherwise."""
  if isinstance(v, bool) or not isinstance(v, (int, float)):
    raise UserError(f"{path}: {where} must be a number, got {type(v).__name__} {str(v)[:40]!r}")
  v = float(v)
  if math.isnan(v) and allow_nan:
    return v
  if not math.isfinite(v) or abs(v) > MAX_VALUE:
    raise UserError(f"{path}: {where} = {v} is no plausible value")
  return v


def _fmt(v: float, spec: str) -> str:
  return "—" if math.isnan(v) else format(v, spec)


_STATS = {"cells": ("mean",), "explored_pct": ("best", "mean", "sd"), "ate_rmse": ("mean",), "u_mean": ("mean",)}


def _check_result(path: Path, i: int, r: Any) -> dict[str, Any]:
  """One entry of metrics.json's results, its types checked; the numbers the page shows as floats."""
  where = f"results[{i}]"
  if not isinstance(r, dict):
    raise UserError(f"{path}: {where} must be an object, got {type(r).__name__}")
  for k in ("agent", "scene"):
    if not isinstance(r.get(k), str):
      raise UserError(f"{path}: {where}.{k} must be a string, got {type(r.get(k)).__name__}")
  agg = r.get("aggregate")
  if not isinstance(agg, dict):
    raise UserError(f"{path}: {where}.aggregate must be an object, got {type(agg).__name__}")
  out = {"agent": r["agent"], "scene": r["scene"], "runs": _number(path, f"{where}.runs", r.get("runs"), allow_nan=False), "aggregate": {}}
  for key, stats in _STATS.items():
    if not isinstance(agg.get(key), dict):
      raise UserError(f"{path}: {where}.aggregate.{key} must be an object, got {type(agg.get(key)).__name__}")
    out["aggregate"][key] = {st: _number(path, f"{where}.aggregate.{key}.{st}", agg[key].get(st)) for st in stats}
  out["aggregate"]["collision_pct"] = _number(path, f"{where}.aggregate.collision_pct", agg.get("collision_pct"))
  for key in ("lag", "pearson"):
    v = agg.get(key)
    out["aggregate"][key] = _number(path, f"{where}.aggregate.{key}", v) if v is not None else math.nan
  return out


def collect_evaluations(folders: tuple[Path, ...] | list[Path]) -> list[dict[str, Any]]:
  """One row per (scene, agent) over all ``folders``: aggregates, meta (device, date, commit) and the folder."""
  rows = []
  for folder in folders:
    path = Path(folder) / "metrics.json"
    if not path.is_file():
      raise FileNotFoundError(f"no metrics.json in {folder} (an `aslam eval` output folder)")
    data = _read_json(path, Path(folder), "metrics.json")
    meta = data.get("meta", {})
    if not isinstance(meta, dict):
      raise UserError(f"{path}: meta must be an object, got {type(meta).__name__}")
    results = data.get("results", [])
    if not isinstance(results, list):
      raise UserError(f"{path}: results must be a list, got {type(results).__name__}")
    for i, r in enumerate(results):
      rows.append({"folder": Path(folder), "meta": meta, **_check_result(path, i, r)})
  return rows


def _paper_key(agent: str) -> str | None:
  if agent.startswith("ppo_uncertainty"):
    return "PPO_uncertainty"
  if agent.startswith("ppo_exploratory"):
    return "PPO_exploratory"
  return None


def _agg(r: dict[str, Any], key: str, stat: str) -> float:
  return r["aggregate"][key][stat]


def _table(rows: list[dict[str, Any]]) -> list[str]:
  lines = []
  for scene in dict.fromkeys(r["scene"] for r in rows):
    lines += [
      f"### {md_text(scene)}",
      "",
      "| agent | runs | cells (mean) | explored % best | explored % mean ± sd | collisions % | ATE RMSE (m) | mean U | lag / r | paper: cells / best % / collisions % |",
      "|---|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in (x for x in rows if x["scene"] == scene):
      a = r["aggregate"]
      paper = PAPER.get(_paper_key(r["agent"]) or "", {}).get(scene)
      paper_s = f"{paper[0]} / {paper[1]} / {paper[2]}" if paper else "—"
      lag = "—" if math.isnan(a["pearson"]) or math.isnan(a["lag"]) else f"{a['lag']:.0f} / {a['pearson']:.2f}"
      lines.append(
        f"| {md_text(r['agent'])} | {r['runs']:.0f} | {_fmt(_agg(r, 'cells', 'mean'), '.0f')} | {_fmt(_agg(r, 'explored_pct', 'best'), '.1f')} | "
        f"{_fmt(_agg(r, 'explored_pct', 'mean'), '.1f')} ± {_fmt(_agg(r, 'explored_pct', 'sd'), '.1f')} | {_fmt(a['collision_pct'], '.0f')} | "
        f"{_fmt(_agg(r, 'ate_rmse', 'mean'), '.3f')} | {_fmt(_agg(r, 'u_mean', 'mean'), '.3f')} | {lag} | {paper_s} |"
      )
    lines.append("")
  return lines


_LINE = re.compile(r"^\[(\d+)/(\d+)\] \| ([\d,]+) steps/s")


def training_summary(run: Path) -> dict[str, Any]:
  """Variant, iterations, env-steps, wall time and throughput of one ``aslam train`` run folder."""
  run = Path(run)
  cfg_path = run / "config.json"
  if not cfg_path.is_file():
    raise FileNotFoundError(f"no config.json in {run} (an `aslam train` run folder)")
  from aslam.rl.config import TrainConfig, from_dict

  raw = _read_json(cfg_path, run, "config.json")
  raw.pop("resumed_from", None), raw.pop("world_size", None)
  try:
    cfg = from_dict(TrainConfig, raw)
  except (TypeError, ValueError, KeyError, AttributeError) as e:
    raise UserError(f"{cfg_path}: not a configuration of this aslam ({type(e).__name__}: {e})") from None
  for what, v in (("num_envs", cfg.num_envs), ("run.steps_per_env", cfg.run.steps_per_env)):
    if v is not None and (isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 1e9):
      raise UserError(f"{cfg_path}: {what} must be an integer in 1..1e9, got {v!r}")
  ckpts = sorted((p for p in run.glob("model_*.pt") if re.fullmatch(r"model_\d+", p.stem)), key=lambda p: int(p.stem.split("_")[1]))
  iters = int(ckpts[-1].stem.split("_")[1]) if ckpts else 0
  per_it = (cfg.num_envs or 0) * cfg.run.steps_per_env
  speeds, lines_seen = [], 0
  for log in sorted(run.glob("train*.log")):
    for line in inside(run, log).read_text(errors="replace").splitlines()[:1_000_000]:
      m = _LINE.match(line)
      if m and float(m.group(3).replace(",", "")) > 0:  # a line of 0 steps/s says nothing about the time
        lines_seen += 1
        speeds.append(float(m.group(3).replace(",", "")))
  wall = sum(per_it / s for s in speeds) if speeds else float("nan")
  return {
    "run": run.name,
    "variant": cfg.variant,
    "scene": cfg.scene,
    "num_envs": cfg.num_envs,
    "steps_per_env": cfg.run.steps_per_env,
    "iterations": iters,
    "env_steps": iters * per_it,
    "train_wall_s": wall,
    "mean_env_steps_per_s": (lines_seen * per_it / wall) if speeds else float("nan"),
  }


def _copy(src: Path, folder: Path, dst_dir: Path, name: str) -> str:
  """Copies the figure ``src`` of ``folder`` (it must resolve inside it) into ``dst_dir`` as ``name``."""
  real = inside(folder, src)
  dst_dir.mkdir(parents=True, exist_ok=True)
  with open(real, "rb") as f:
    if f.read(8) != b"\x89PNG\r\n\x1a\n":
      raise UserError(f"{src}: not a PNG figure; refused")
  shutil.copyfile(real, dst_dir / name)
  return name


def write_results(inputs: ResultsInputs) -> Path:
  """Writes the page and its figures; returns the page's path."""
  rows = collect_evaluations(inputs.evals)
  if not rows:
    raise ValueError("the evaluation folders hold no results")
  out = Path(inputs.out)
  check_writable(out, "--out", is_file=True)
  fig_dir = out.parent / "figures" / "results"
  rel = fig_dir.relative_to(out.parent)
  lines = [f"# {inputs.title}", "", "Made by `aslam results` from the folders below; every number comes from their files.", ""]
  if inputs.notes is not None:
    lines += [Path(inputs.notes).read_text().rstrip(), ""]
  # --- runs -----------------------------------------------------------------------------------
  if inputs.runs:
    lines += [
      "## Training runs",
      "",
      "| run | variant | scene | envs x steps | iterations | env-steps | training wall time | env-steps/s |",
      "|---|---|---|---|---:|---:|---:|---:|",
    ]
    for run in inputs.runs:
      t = training_summary(run)
      lines.append(
        f"| {md_text(t['run'])} | {md_text(t['variant'])} | {md_text(t['scene'])} | {t['num_envs']} x {t['steps_per_env']} | {t['iterations']} | "
        f"{t['env_steps'] / 1e6:.1f} M | {_fmt(t['train_wall_s'] / 60, '.1f')} min | {_fmt(t['mean_env_steps_per_s'], ',.0f')} |"
      )
    lines.append("")
    from aslam.eval.figures import plot_training

    fig_dir.mkdir(parents=True, exist_ok=True)
    png = plot_training(tuple(inputs.runs), out=fig_dir / "training_curves.png", smooth=5)
    lines += [f"![training curves]({rel / png.name})", ""]
  # --- evaluations ----------------------------------------------------------------------------
  lines += ["## Evaluation", ""]
  for folder in dict.fromkeys(r["folder"] for r in rows):
    meta = next(r["meta"] for r in rows if r["folder"] == folder)
    o = meta.get("options", {})
    o = o if isinstance(o, dict) else {}
    agents = meta.get("agents", [])
    agents = agents if isinstance(agents, list) else [agents]
    lines.append(
      f"- `{md_text(folder.name)}`: {md_text(meta.get('date', '?'))}, commit {md_text(meta.get('commit', '?'))}, "
      f"{md_text(meta.get('device_name', meta.get('device', '?')))}; {md_text(o.get('runs', '?'))} runs x {md_text(o.get('steps', '?'))} steps, "
      f"seed {md_text(o.get('seed', '?'))}; agents {', '.join(md_text(a) for a in agents)}"
    )
  lines += ["", "Each row: the agent's runs on the scene; best = the best run; lag / r = the lag (steps) maximizing corr(SLAM error, U) and r.", ""]
  lines += _table(rows)
  lines += ["## Figures", ""]
  for folder in dict.fromkeys(r["folder"] for r in rows):
    for png in sorted(folder.glob("coverage_*.png")) + sorted(folder.glob("map_*.png")):
      name = _copy(png, folder, fig_dir, f"{folder.name}_{png.name}")
      lines += [f"![{md_text(png.stem)}]({(rel / name).as_posix().replace(' ', '%20').replace(')', '%29')})", ""]
  out.parent.mkdir(parents=True, exist_ok=True)
  atomic_write_text(out, "\n".join(lines) + "\n")
  return out


def results(
  evals: tuple[Path, ...], runs: tuple[Path, ...] = (), out: Path = Path("docs/results.md"), title: str = "Results", notes: Path | None = None
) -> None:
  """Write the results page (tables beside the paper, curves, maps, training curves) from eval and train folders.

  Args:
    evals: `aslam eval` output folders (metrics.json and figures).
    runs: `aslam train` run folders (config.json, events, train_*.log).
    out: the page; figures go to <its folder>/figures/results/.
    title: the page's title.
    notes: a markdown file put after the title.
  """
  page = write_results(ResultsInputs(evals=tuple(evals), runs=tuple(runs), out=out, title=title, notes=notes))
  print(f"wrote {page}")
