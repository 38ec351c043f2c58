"""Every policy that ships in assets/policies loads and drives env2 (never seen in training) for 200
steps on the CPU from a fixed spawn without a collision (issue 14)."""

from __future__ import annotations

import numpy as np
import pytest

from aslam.agents import make_agent
from aslam.eval.run import EvalOptions, evaluate_scene
from aslam.rl.runner import shipped_policies

# a spawn pose of env2 (from the collision-checked pool: the evaluation's seed-0 start)
START = np.array([[3.955, -1.003, -0.112]])


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(shipped_policies()))
def test_shipped_policy_drives_env2_without_collision(name: str):
  agent = make_agent(name, device="cpu")
  r = evaluate_scene(agent, "env2", EvalOptions(runs=1, steps=200, seed=0, device="cpu"), starts=START, log=lambda s: None)
  assert not r.collided[0] and r.length[0] == 200
  moved = np.linalg.norm(r.gt[-1, 0, :2] - r.gt[0, 0, :2])
  assert moved > 0.5 and r.cells[0] > 20, (moved, r.cells[0])


def test_shipped_policies_are_listed():
  assert "env1_uncertainty" in shipped_policies()
