"""The map variant's frontier hint: the env runs the frontier explorer as a planner on the robot's own
SLAM map and appends its view (``FrontierAgent.hint``) to the policy observation."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from aslam.env import ActiveSlamEnv
from aslam.env.config import EnvConfig, obs_dim
from aslam.env.frontier import HINT_DIM, FrontierAgent
from aslam.env.map_obs import MapObsConfig
from aslam.sim import SimConfig


def _cfg(hint: bool, n: int = 2) -> EnvConfig:
  sim = SimConfig(scene="procedural:train:8", num_envs=n, seed=5, device="cpu")  # 8 layouts: the default 256 take ~30 s to generate
  return EnvConfig(sim=sim, variant="map", map_obs=MapObsConfig(frontier_hint=hint), auto_reset=False)


def test_hint_size():
  assert obs_dim(_cfg(True)) == obs_dim(_cfg(False)) + HINT_DIM
  # only the map variant has it
  assert obs_dim(dataclasses.replace(_cfg(True), variant="uncertainty")) == obs_dim(_cfg(False))


@pytest.mark.slow
def test_env_planner_is_the_frontier_agent():
  """The env's planner, stepped inside the env, commands exactly what a separate FrontierAgent on the
  same env commands, and its hint is the observation's tail: a bearing on the unit circle while it
  follows a plan, one of the two flags otherwise."""
  env = ActiveSlamEnv(_cfg(True))
  other = FrontierAgent(env.planner.cfg)
  other.reset(env)
  followed = 0
  for _ in range(20):
    cmd = other.act(env)
    torch.testing.assert_close(env.planner.cmd, cmd, rtol=0, atol=0)
    obs = env.get_observations()["policy"]
    hint = obs[:, -HINT_DIM:]
    torch.testing.assert_close(hint, env.planner.hint, rtol=0, atol=0)
    follow = hint[:, 2] > 0
    torch.testing.assert_close(hint[follow, :2].norm(dim=-1), torch.ones(int(follow.sum())), atol=1e-5, rtol=0)
    assert torch.all(hint[:, 2] <= 1.0)
    assert torch.all(follow.float() + hint[:, 3] + hint[:, 4] == 1.0)
    followed += int(follow.sum())
    env.step_command(cmd)
  assert followed > 5  # it did plan and follow
  # a one-world reset restarts that world's planner (its first plan: no map yet, turn in place)
  env.reset(torch.tensor([0]))
  assert env.planner.hint[0, 3] == 1.0
