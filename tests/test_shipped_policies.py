"""Every policy that ships in assets/policies loads and drives env2 (never seen in training) for 200
steps on the CPU from a fixed spawn without a collision (issue 14).

The policies drive side by side in one env (``aslam.agents.MixedAgent``, as ``aslam demo`` runs them:
one world each, the same start), which costs on the CPU about what one of them alone costs."""

from __future__ import annotations

import numpy as np
import pytest

from aslam.agents import MixedAgent, make_agent
from aslam.demo import shared_env_config
from aslam.eval.run import EvalOptions, evaluate_scene, select_runs
from aslam.rl.runner import shipped_policies

# a spawn pose of env2 (from the collision-checked pool: the evaluation's seed-0 start)
START = np.array([[3.955, -1.003, -0.112]])
NAMES = sorted(shipped_policies())


@pytest.fixture(scope="module")
def side_by_side():
  agents = [make_agent(n, device="cpu") for n in NAMES]
  shared = shared_env_config(agents)
  assert shared is not None, "the shipped policies no longer share an env: test them one by one"
  mixed = MixedAgent(agents, block=1, env_config=shared)
  r = evaluate_scene(
    mixed,
    "env2",
    EvalOptions(runs=1, steps=200, seed=0, device="cpu"),
    starts=np.tile(START, (len(agents), 1)),
    log=lambda s: None,
    blocks=len(agents),
  )
  return {n: select_runs(r, [j], agent=a.name) for j, (n, a) in enumerate(zip(NAMES, agents, strict=True))}


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_shipped_policy_drives_env2_without_collision(name: str, side_by_side):
  r = side_by_side[name]
  np.testing.assert_allclose(r.gt[0, 0, :2], START[0, :2], atol=1e-3)
  assert not r.collided[0] and r.length[0] == 200
  moved = np.linalg.norm(r.gt[-1, 0, :2] - r.gt[0, 0, :2])
  assert moved > 0.5 and r.cells[0] > 20, (moved, r.cells[0])


def test_shipped_policies_are_listed():
  assert "env1_uncertainty" in shipped_policies()
