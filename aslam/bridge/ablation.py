"""Bridge against abrupt swap: a table and a figure from fine-tune runs' ``metrics.jsonl``.

    python -m aslam.bridge.ablation runs/ft_bridge runs/ft_abrupt [runs/ft_control] --png docs/img/bridge_ablation.png

Per run and window of iterations (thirds of the run, then all): mean step reward, collisions
per 1,000 env-steps (episodes ended by collision / env-steps: every step counts, unlike the share
of ended episodes, which is near 100 % for a policy that rarely times out), mean episode return
over the episodes that ended, new cells per episode, U (bridged, U_old, U_new, the mean gap
|U_new - U_old|), alpha, PPO value loss (all iterations, and only those in which no episode ended:
the -500 collision returns dominate the loss otherwise) and the policy's action sd. The figure plots the same per iteration.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tyro.conf import Positional

__all__ = ["load_metrics", "summarize", "parameter_change", "plot", "main"]


def load_metrics(run: str | Path) -> list[dict[str, float]]:
  """The per-iteration scalars a fine-tune wrote to ``<run>/metrics.jsonl``."""
  path = Path(run) / "metrics.jsonl"
  if not path.is_file():
    raise FileNotFoundError(f"no metrics.jsonl in {Path(run).resolve()} (written by aslam finetune)")
  return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _series(rows: list[dict[str, float]], key: str) -> np.ndarray:
  return np.array([r.get(key, np.nan) for r in rows], dtype=float)


def _collisions_per_1k(rows: list[dict[str, float]], steps_per_iteration: float) -> np.ndarray:
  n_ep = _series(rows, "Episode/count")
  col = np.nan_to_num(_series(rows, "Episode/collision"))
  return 1000.0 * n_ep * col / steps_per_iteration


def _value_loss_key(rows: list[dict[str, float]]) -> str | None:
  keys = [k for k in rows[0] if k.startswith("Loss/") and "value" in k]
  return keys[0] if keys else None


def summarize(runs: dict[str, list[dict[str, float]]], steps_per_iteration: dict[str, float]) -> str:
  """A markdown table (module docstring)."""
  head = "| run | iterations | step reward | collisions / 1k steps (count) | episode return | new cells / episode | U | U_old | U_new | abs(U_new - U_old) | alpha | value loss | value loss, no episode ended | action sd |"
  lines = [head, "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"]
  for name, rows in runs.items():
    n = len(rows)
    edges = sorted({0, n // 3, (2 * n) // 3, n})
    windows = [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a] + [(0, n)]
    vk = _value_loss_key(rows)
    cols = {
      "step": _series(rows, "Train/mean_step_reward"),
      "col": _collisions_per_1k(rows, steps_per_iteration[name]),
      "ncol": _series(rows, "Episode/count") * np.nan_to_num(_series(rows, "Episode/collision")),
      "ret": _series(rows, "Episode/return"),
      "cells": _series(rows, "Episode/new_cells"),
      "u": _series(rows, "U/mean"),
      "u_old": _series(rows, "Bridge/U_old"),
      "u_new": _series(rows, "Bridge/U_new"),
      "alpha": _series(rows, "Bridge/alpha"),
      "vloss": _series(rows, vk) if vk else np.full(n, np.nan),
      "gap": _series(rows, "Bridge/U_gap"),
      "sd": _series(rows, "Policy/mean_std"),
    }
    quiet = np.nan_to_num(_series(rows, "Episode/count")) == 0
    cols["vloss_quiet"] = np.where(quiet, cols["vloss"], np.nan)
    for a, b in windows:
      label = f"{a + 1}-{b}" if (a, b) != (0, n) else f"all ({n})"

      def m(k: str, fmt: str = "{:.3f}", cols=cols, a=a, b=b) -> str:
        v = cols[k][a:b]
        v = v[np.isfinite(v)]
        return fmt.format(v.mean()) if len(v) else "-"

      lines.append(
        f"| {name} | {label} | {m('step')} | {m('col', '{:.2f}')} ({int(round(np.nansum(cols['ncol'][a:b])))}) | {m('ret', '{:.1f}')} | {m('cells', '{:.1f}')} | {m('u')} | {m('u_old')} | "
        f"{m('u_new')} | {m('gap')} | {m('alpha', '{:.2f}')} | {m('vloss', '{:.0f}')} | {m('vloss_quiet', '{:.1f}')} | {m('sd', '{:.3f}')} |"
      )
  return "\n".join(lines)


def parameter_change(base: str | Path, runs: dict[str, Path]) -> str:
  """A markdown table per run (its newest checkpoint against ``base``): ||theta - theta_base|| /
  ||theta_base|| of the actor's and the critic's weights (observation normalizers excluded), and the
  actor normalizer's running mean and sd of the U input (the observation's last column), which the
  fine-tune keeps updating."""
  import torch

  from aslam.rl.checkpoint import load_checkpoint
  from aslam.rl.runner import find_checkpoint

  def weights(sd: dict) -> torch.Tensor:
    return torch.cat([v.double().flatten() for k, v in sd.items() if v.is_floating_point() and "normalizer" not in k])

  ref = load_checkpoint(find_checkpoint(str(base)), require=("actor_state_dict", "critic_state_dict"))
  lines = [
    "| run | actor weights, relative change | critic weights, relative change | normalizer U mean | normalizer U sd |",
    "|---|---|---|---|---|",
  ]
  ra = ref["actor_state_dict"]
  lines.append(f"| base | - | - | {float(ra['obs_normalizer._mean'][0, -1]):.3f} | {float(ra['obs_normalizer._std'][0, -1]):.3f} |")
  for name, run in runs.items():
    ck = load_checkpoint(find_checkpoint(str(run)), require=("actor_state_dict", "critic_state_dict"))
    out = []
    for key in ("actor_state_dict", "critic_state_dict"):
      a, b = weights(ref[key]), weights(ck[key])
      out.append(float((b - a).norm() / a.norm()))
    ca = ck["actor_state_dict"]
    mean, sd = float(ca["obs_normalizer._mean"][0, -1]), float(ca["obs_normalizer._std"][0, -1])
    lines.append(f"| {name} | {out[0]:.2e} | {out[1]:.2e} | {mean:.3f} | {sd:.3f} |")
  return "\n".join(lines)


def plot(runs: dict[str, list[dict[str, float]]], steps_per_iteration: dict[str, float], path: str | Path) -> None:
  """A 2 x 2 figure per iteration: step reward, collisions per 1k steps, U (bridged solid, U_old
  dashed, U_new dotted, alpha thin), value loss."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), dpi=80)
  colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
  for (name, rows), c in zip(runs.items(), colors):
    it = np.arange(1, len(rows) + 1)
    axes[0, 0].plot(it, _series(rows, "Train/mean_step_reward"), color=c, label=name)
    axes[0, 1].plot(it, _collisions_per_1k(rows, steps_per_iteration[name]), color=c, label=name)
    axes[1, 0].plot(it, _series(rows, "U/mean"), color=c, label=f"{name}: U (bridged)")
    axes[1, 0].plot(it, _series(rows, "Bridge/U_old"), color=c, ls="--", lw=1)
    axes[1, 0].plot(it, _series(rows, "Bridge/U_new"), color=c, ls=":", lw=1.5)
    axes[1, 0].plot(it, _series(rows, "Bridge/alpha"), color=c, lw=0.6, alpha=0.6)
    vk = _value_loss_key(rows)
    if vk:
      axes[1, 1].plot(it, _series(rows, vk), color=c, label=name)
  titles = ["mean step reward", "collisions per 1,000 env-steps", "U: bridged (solid), U_old (--), U_new (:), alpha (thin)", "PPO value loss"]
  for ax, t in zip(axes.ravel(), titles):
    ax.set_title(t, fontsize=10)
    ax.set_xlabel("fine-tune iteration")
    ax.grid(alpha=0.3)
  axes[1, 1].set_yscale("log")
  axes[0, 0].legend(fontsize=8)
  fig.tight_layout()
  from aslam.safety import atomic_savefig

  atomic_savefig(fig, path)
  plt.close(fig)


@dataclass(frozen=True)
class AblationArgs:
  runs: Positional[tuple[str, ...]]
  """Fine-tune run folders (each with metrics.jsonl and config.json)."""
  png: str | None = None
  """Write the figure here."""
  base: str | None = None
  """The checkpoint the runs were fine-tuned from: adds the relative parameter change of each run."""


def main() -> None:
  import tyro

  args = tyro.cli(AblationArgs)
  runs, spi = {}, {}
  for r in args.runs:
    p = Path(r)
    runs[p.name] = load_metrics(p)
    cfg = json.loads((p / "config.json").read_text())
    spi[p.name] = float(cfg["num_envs"] * cfg["steps_per_env"])
  print(summarize(runs, spi))
  if args.base:
    print()
    print(parameter_change(args.base, {Path(r).name: Path(r) for r in args.runs}))
  if args.png:
    plot(runs, spi, args.png)
    print(f"wrote {args.png}")


if __name__ == "__main__":
  main()
