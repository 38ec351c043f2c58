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
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["ResultsInputs", "collect_evaluations", "training_summary", "write_results"]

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


def _read_json(path: Path) -> dict[str, Any]:
  try:
    return json.loads(path.read_text())
  except (OSError, json.JSONDecodeError) as e:
    raise ValueError(f"{path}: not a readable metrics.json ({e})") from None


def collect_evaluations(folders: tuple[Path, ...] | list[Path]) -> list[dict[str, Any]]:
  """One row per (scene, agent) over all ``folders``: aggregates, meta (device, date, commit) and the folder."""
  rows = []
  for folder in folders:
    path = Path(folder) / "metrics.json"
    if not path.is_file():
      raise FileNotFoundError(f"no metrics.json in {folder} (an `aslam eval` output folder)")
    data = _read_json(path)
    meta = data.get("meta", {})
    for r in data.get("results", []):
      rows.append({"folder": Path(folder), "meta": meta, **r})
  return rows


def _paper_key(agent: str) -> str | None:
  if agent.startswith("ppo_uncertainty"):
    return "PPO_uncertainty"
  if agent.startswith("ppo_exploratory"):
    return "PPO_exploratory"
  return None


def _agg(r: dict[str, Any], key: str, stat: str) -> float:
  return float(r["aggregate"][key][stat])


def _table(rows: list[dict[str, Any]]) -> list[str]:
  lines = []
  for scene in dict.fromkeys(r["scene"] for r in rows):
    lines += [
      f"### {scene}",
      "",
      "| agent | runs | cells (mean) | explored % best | explored % mean ± sd | collisions % | ATE RMSE (m) | mean U | lag / r | paper: cells / best % / collisions % |",
      "|---|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in (x for x in rows if x["scene"] == scene):
      a = r["aggregate"]
      paper = PAPER.get(_paper_key(r["agent"]) or "", {}).get(scene)
      paper_s = f"{paper[0]} / {paper[1]} / {paper[2]}" if paper else "—"
      lag = f"{a['lag']} / {a['pearson']:.2f}" if isinstance(a.get("pearson"), int | float) else "—"
      lines.append(
        f"| {r['agent']} | {r['runs']} | {_agg(r, 'cells', 'mean'):.0f} | {_agg(r, 'explored_pct', 'best'):.1f} | "
        f"{_agg(r, 'explored_pct', 'mean'):.1f} ± {_agg(r, 'explored_pct', 'sd'):.1f} | {a['collision_pct']:.0f} | "
        f"{_agg(r, 'ate_rmse', 'mean'):.3f} | {_agg(r, 'u_mean', 'mean'):.3f} | {lag} | {paper_s} |"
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

  raw = _read_json(cfg_path)
  raw.pop("resumed_from", None), raw.pop("world_size", None)
  cfg = from_dict(TrainConfig, raw)
  ckpts = sorted(run.glob("model_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
  iters = int(ckpts[-1].stem.split("_")[1]) if ckpts else 0
  per_it = (cfg.num_envs or 0) * cfg.run.steps_per_env
  speeds, lines_seen = [], 0
  for log in sorted(run.glob("train*.log")):
    for line in log.read_text(errors="replace").splitlines():
      m = _LINE.match(line)
      if m:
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


def _copy(src: Path, dst_dir: Path, name: str) -> str:
  dst_dir.mkdir(parents=True, exist_ok=True)
  shutil.copyfile(src, dst_dir / name)
  return name


def write_results(inputs: ResultsInputs) -> Path:
  """Writes the page and its figures; returns the page's path."""
  rows = collect_evaluations(inputs.evals)
  if not rows:
    raise ValueError("the evaluation folders hold no results")
  out = Path(inputs.out)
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
        f"| {t['run']} | {t['variant']} | {t['scene']} | {t['num_envs']} x {t['steps_per_env']} | {t['iterations']} | {t['env_steps'] / 1e6:.1f} M | "
        f"{t['train_wall_s'] / 60:.1f} min | {t['mean_env_steps_per_s']:,.0f} |"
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
    lines.append(
      f"- `{folder.name}`: {meta.get('date', '?')}, commit {meta.get('commit', '?')}, {meta.get('device_name', meta.get('device', '?'))}; "
      f"{o.get('runs', '?')} runs x {o.get('steps', '?')} steps, seed {o.get('seed', '?')}; agents {', '.join(meta.get('agents', []))}"
    )
  lines += ["", "Each row: the agent's runs on the scene; best = the best run; lag / r = the lag (steps) maximizing corr(SLAM error, U) and r.", ""]
  lines += _table(rows)
  lines += ["## Figures", ""]
  for folder in dict.fromkeys(r["folder"] for r in rows):
    for png in sorted(folder.glob("coverage_*.png")) + sorted(folder.glob("map_*.png")):
      name = _copy(png, fig_dir, f"{folder.name}_{png.name}")
      lines += [f"![{png.stem}]({rel / name})", ""]
  out.parent.mkdir(parents=True, exist_ok=True)
  tmp = out.with_name(f".{out.name}.tmp")
  tmp.write_text("\n".join(lines) + "\n")
  tmp.replace(out)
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
