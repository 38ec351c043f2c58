"""On the card: the captured paths give what the eager ones give (``python -m aslam.perf.graphcheck``).

The CPU tests compare the functions a capture records with the eager step (tests/test_env_graph.py,
tests/test_fast.py); this checks the replays themselves on CUDA, where a stale pointer or an
unrecorded launch would show:
- env: two envs from the same seed, one stepped eagerly, one through ``GraphedEnvStep``, with
  near-still commands (no episode ends, so no spawn draws whose random stream differs under a
  graph); max |difference| of observations, rewards, poses and SLAM covariances per step;
- policy: two FakeEnv runners from the same seed, ``graph_policy`` replayed against the same
  functions run eagerly; the critic's values and the stored observations of one rollout (the
  sampled actions differ: a graph draws from another offset of the random stream).
Differences of float rounding (atomics in the map update, cuDNN algorithm choice) are expected;
the verdict uses ``tol``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

__all__ = ["check_env", "check_policy"]


def check_env(n: int = 256, steps: int = 30, device: str | None = None, tol: float = 1e-3) -> dict:
  from aslam.env import ActiveSlamEnv
  from aslam.env.graph import GraphedEnvStep
  from aslam.rl.config import resolve, train_config

  cfg = resolve(train_config(num_envs=n, device=device)).env
  a, b = ActiveSlamEnv(cfg), ActiveSlamEnv(cfg)
  g = GraphedEnvStep(b)
  act = torch.zeros(n, 2, device=a.device)
  act[:, 0] = -3.0  # v ~ 0.001 m/s: no crash, no episode end
  act[:, 1] = 0.3
  worst = {"obs": 0.0, "reward": 0.0, "pose": 0.0, "slam_pose": 0.0, "slam_cov": 0.0}
  dones = 0
  with torch.inference_mode():
    for _ in range(steps):
      oa, ra, da, _ = a.step(act)
      ob, rb, db, _ = g.step(act)
      dones += int(da.sum()) + int(db.sum())
      for k, x, y in (
        ("obs", oa["policy"], ob["policy"]),
        ("reward", ra, rb),
        ("pose", a.sim.pose, b.sim.pose),
        ("slam_pose", a.slam.pose, b.slam.pose),
        ("slam_cov", a.slam.cov, b.slam.cov),
      ):
        worst[k] = max(worst[k], float((x - y).abs().max()))
  ok = (g.graph is not None or not g.capture) and dones == 0 and all(v <= tol for v in worst.values())  # CPU: nothing to capture
  return {
    "check": "env",
    "n": n,
    "steps": steps,
    "captured": g.graph is not None,
    "capture_error": g.capture_error,
    "episode_ends": dones,
    "max_abs_diff": worst,
    "ok": ok,
  }


def check_policy(n: int = 1024, steps: int = 16, device: str | None = None, tol: float = 1e-3) -> dict:
  from aslam.perf.learner import make_runner

  dev = device or ("cuda:0" if torch.cuda.is_available() else "cpu")
  runs = []
  for capture in (True, False):
    _, runner, _ = make_runner(n, steps, {"graph_policy": True, "sync_free_update": True}, dev, seed=1, done_rate=0.02)
    ps = runner._rollout_policy(runner.env.get_observations())
    ps.capture = capture and ps.capture
    runner.learn(1)
    st = runner.alg.storage
    runs.append((ps, st.values.clone(), st.observations["policy"].clone(), st.dones.clone()))
  (pa, va, oa, da), (_, vb, ob, db) = runs
  diff = {"values": float((va - vb).abs().max()), "observations": float((oa - ob).abs().max()), "dones": float((da.float() - db.float()).abs().max())}
  captured = pa._act_graph is not None and pa._act_graph.graph is not None
  ok = (captured or not torch.device(dev).type == "cuda") and all(v <= tol for v in diff.values())
  return {"check": "policy", "n": n, "steps": steps, "captured": captured, "capture_error": pa.capture_error, "max_abs_diff": diff, "ok": ok}


def main(argv: list[str]) -> None:
  ap = argparse.ArgumentParser(prog="python -m aslam.perf.graphcheck", description=__doc__)
  ap.add_argument("--num-envs", type=int, default=256)
  ap.add_argument("--steps", type=int, default=30)
  ap.add_argument("--device", default=None)
  ap.add_argument("--out", type=Path)
  a = ap.parse_args(argv)
  if a.num_envs < 1 or a.steps < 2:
    raise SystemExit("--num-envs >= 1 and --steps >= 2")
  res = []
  for fn, kw in ((check_policy, {"n": max(a.num_envs, 4), "steps": min(a.steps, 16)}), (check_env, {"n": a.num_envs, "steps": a.steps})):
    try:
      r = fn(device=a.device, **kw)
    except Exception as e:
      r = {"check": fn.__name__, "ok": False, "error": f"{type(e).__name__}: {e}"}
    res.append(r)
    print(
      f"graph check {r['check']}: {'OK' if r['ok'] else 'FAILED'} {json.dumps({k: v for k, v in r.items() if k not in ('check', 'ok')})}", flush=True
    )
  if a.out:
    a.out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
  main(sys.argv[1:])
