"""The captured env step (aslam.env.graph) against the eager one, on the CPU path.

On the CPU there are no CUDA graphs: ``GraphedEnvStep`` runs the function it would capture. The
tests check (1) that function against ``env.step`` step by step, through an auto-reset after a
collision and an explicit partial reset, and (2) what makes replaying a capture correct: every
persistent tensor of the env and its stages is written in place (a rebound attribute would leave
a replayed graph reading the old storage)."""

from __future__ import annotations

import math

import pytest
import torch

from aslam.env import ActiveSlamEnv, EnvConfig
from aslam.env.graph import GraphedEnvStep
from aslam.sim import SimConfig
from aslam.uncertainty import UncertaintyConfig

N = 3
FAST = torch.tensor([[6.0, 0.0]] * N)  # 0.4 m/s straight ahead


def _env() -> ActiveSlamEnv:
  cfg = EnvConfig(
    sim=SimConfig(num_envs=N, device="cpu", seed=5), slam="warp", uncertainty=UncertaintyConfig(mode="episode"), terminate_on_contact=False
  )
  env = ActiveSlamEnv(cfg)
  poses = env.spawn_poses[:N].clone()
  poses[0] = torch.tensor([0.0, 4.2, math.pi / 2])  # 0.47 m from the north wall: a collision within 12 steps
  env.reset(torch.arange(N), poses)
  return env


def _tensors(env: ActiveSlamEnv) -> dict[str, torch.Tensor]:
  out = {}
  objs = {"env": env, "sim": env.sim, "slam": env.slam, "visited": env.visited, "u": env.uncertainty, "u_ep": env.uncertainty._episode}
  for name, obj in objs.items():
    for k, v in vars(obj).items():
      if isinstance(v, torch.Tensor):
        out[f"{name}.{k}"] = v
  return out


@pytest.mark.slow
def test_graphed_step_equals_eager_through_resets():
  a, b = _env(), _env()
  g = GraphedEnvStep(b)
  assert not g.capture  # CPU: the capturable function, eagerly
  before = _tensors(b)
  ended = False
  for k in range(14):
    if k == 5:  # a partial reset from outside (env 1 only)
      for e in (a, b):
        e.reset(torch.tensor([1]))
    oa, ra, da, xa = a.step(FAST)
    ob, rb, db, xb = g.step(FAST)
    ended |= bool(da[0])
    assert torch.equal(oa["policy"], ob["policy"]), k
    assert torch.equal(ra, rb) and torch.equal(da, db) and torch.equal(xa["time_outs"], xb["time_outs"]), k
    assert torch.equal(a.sim.pose, b.sim.pose) and torch.equal(a.slam.pose, b.slam.pose) and torch.equal(a.slam.cov, b.slam.cov), k
    assert torch.equal(a.u, b.u) and torch.equal(a.visited.count, b.visited.count), k
  assert ended, "env 0 must collide and be auto-reset within the steps"
  # capture safety: no persistent tensor was rebound by the steps or the resets
  after = _tensors(b)
  assert set(after) >= set(before)
  rebound = [k for k, t in before.items() if after[k] is not t and k not in ("env._obs",)]
  assert not rebound, f"rebound by a step (a replayed CUDA graph would read stale storage): {rebound}"


@pytest.mark.slow
def test_graphcheck_runs_on_the_cpu():
  """The on-card check of perf.sh (aslam.perf.graphcheck) runs; on the CPU both sides are eager and equal."""
  from aslam.perf.graphcheck import check_env

  r = check_env(n=2, steps=3, device="cpu")
  assert r["ok"] and r["episode_ends"] == 0 and max(r["max_abs_diff"].values()) == 0.0
