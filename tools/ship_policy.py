"""Ship a trained policy: ``assets/policies/<name>.pt`` (a slim, actor-only checkpoint, what
``aslam export --slim`` writes) and ``<name>.json`` beside it: the export's ``policy.json`` plus a
``model_card`` (recipe, env-steps, wall time, device, and the evaluation table from ``aslam eval``
folders, each row from their metrics.json).

    python tools/ship_policy.py runs/map_cpu procedural_map --recipe "aslam imitate ..." \
        --env-steps 330000 --wall-time-min 55 --device "CPU, 2 cores" --evals results/ev/proc20 results/ev/env2

Nothing is written unless every input reads back (the checkpoint loads, every metrics.json parses).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def eval_rows(folders: list[Path], skip: tuple[str, ...] = ()) -> list[dict]:
  """One row per (scene, agent) of the folders' metrics.json (read and checked by ``aslam results``'s
  ``collect_evaluations``): runs x steps, explored % (mean, sd, best), collision %, ATE, mean U; agents
  whose name starts with one of ``skip`` are left out."""
  from aslam.eval.results import collect_evaluations

  rows = []
  for r in collect_evaluations(folders):
    if r["agent"].startswith(tuple(skip)):
      continue
    a, meta = r["aggregate"], r["meta"]
    rows.append(
      {
        "scene": r["scene"],
        "agent": r["agent"],
        "runs": int(r["runs"]),
        "steps": (meta.get("options") or {}).get("steps"),
        "explored_pct_mean": round(a["explored_pct"]["mean"], 1),
        "explored_pct_sd": round(a["explored_pct"]["sd"], 1),
        "explored_pct_best": round(a["explored_pct"]["best"], 1),
        "collision_pct": round(a["collision_pct"], 1),
        "ate_rmse_m": round(a["ate_rmse"]["mean"], 3),
        "u_mean": round(a["u_mean"]["mean"], 3),
        "device": meta.get("device"),
        "date": meta.get("date"),
        "commit": meta.get("commit"),
      }
    )
  return rows


def main(argv: list[str] | None = None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("checkpoint", help="a model_<k>.pt or a run folder (its newest checkpoint)")
  ap.add_argument("name", help="the shipped policy's name (assets/policies/<name>.pt)")
  ap.add_argument("--recipe", required=True, help="the command(s) that trained it")
  ap.add_argument("--env-steps", type=int, required=True, help="env-steps of its training")
  ap.add_argument("--wall-time-min", type=float, required=True, help="wall time of its training (minutes)")
  ap.add_argument("--device", required=True, help="what it trained on")
  ap.add_argument("--evals", type=Path, nargs="*", default=[], help="aslam eval folders for the evaluation table")
  ap.add_argument("--skip-agent", nargs="*", default=[], help="leave out the evaluation rows of agents whose name starts with these")
  ap.add_argument("--note", default="", help="one paragraph: what it is, what it is not")
  ap.add_argument("--out-dir", type=Path, default=ROOT / "assets" / "policies")
  a = ap.parse_args(argv)
  if not a.name.replace("_", "").isalnum():
    ap.error(f"name must be letters, digits and underscores, got {a.name!r}")
  from aslam.rl.export import export
  from aslam.rl.runner import find_checkpoint

  ck = find_checkpoint(a.checkpoint)
  rows = eval_rows(list(a.evals), tuple(a.skip_agent))
  with tempfile.TemporaryDirectory() as tmp:
    written = export(ck, Path(tmp), onnx=False, torchscript=False, slim=True)
    meta = json.loads(Path(written["meta"]).read_text())
    meta["checkpoint"] = f"{ck.parent.name}/{ck.name}"
    meta["model_card"] = {
      "name": a.name,
      "recipe": a.recipe,
      "env_steps": a.env_steps,
      "wall_time_min": a.wall_time_min,
      "device": a.device,
      "note": a.note,
      "evaluation": rows,
    }
    a.out_dir.mkdir(parents=True, exist_ok=True)
    shutil.copy(written["slim"], a.out_dir / f".{a.name}.pt.tmp")
    (a.out_dir / f".{a.name}.json.tmp").write_text(json.dumps(meta, indent=2) + "\n")
  (a.out_dir / f".{a.name}.pt.tmp").replace(a.out_dir / f"{a.name}.pt")
  (a.out_dir / f".{a.name}.json.tmp").replace(a.out_dir / f"{a.name}.json")
  print(f"shipped {a.out_dir / a.name}.pt and .json ({len(rows)} evaluation rows)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
