"""``aslam demo``: the shipped policy beside the frontier explorer in env2, through the env's own data path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from aslam.agents import PolicyAgent
from aslam.demo import demo
from aslam.env.env import policy_observation


def _busy_png(path) -> None:
  img = np.asarray(Image.open(path).convert("L"), dtype=np.float32)
  assert img.shape[0] > 400 and img.shape[1] > 1200, "two maps and the explored-% curve expected"
  assert img.std() > 20, "the figure looks empty"


@pytest.mark.slow
def test_demo_policy_sees_the_envs_observation_and_writes_the_comparison(tmp_path, monkeypatch, capsys):
  """Every observation the demo's policy consumes equals the env's observation of the same state
  (ranges, yaw, U as ActiveSlamEnv makes them): fails if the demo builds its own."""
  seen: list[tuple[torch.Tensor, torch.Tensor]] = []
  act = PolicyAgent.act

  def spy(self, env):
    expected = policy_observation(env.sim.ranges, env.sim.imu[:, 0], env.u if env.cfg.use_uncertainty else None).clone()
    actor = self.actor

    def recording(obs, **kw):
      seen.append((obs["policy"].detach().clone(), expected))
      return actor(obs, **kw)

    self.actor = recording
    try:
      return act(self, env)
    finally:
      self.actor = actor

  monkeypatch.setattr(PolicyAgent, "act", spy)
  png = demo(out=tmp_path, steps=12, device="cpu")
  assert len(seen) == 12
  for got, want in seen:
    assert got.shape == want.shape == (1, 130) and torch.equal(got, want)
  assert len({float(g[0, -1]) for g, _ in seen}) > 1, "U never changed: the observation is not the live one"
  _busy_png(png)
  out = capsys.readouterr().out
  assert "env1_uncertainty" in out and "frontier" in out and "explored" in out and "ATE" in out


@pytest.mark.slow
def test_demo_starts_both_agents_from_the_same_pose(tmp_path, monkeypatch):
  import aslam.eval.run as R

  calls = []
  real = R.evaluate_scene
  monkeypatch.setattr(R, "evaluate_scene", lambda a, s, o, starts=None, log=print: calls.append(real(a, s, o, starts=starts, log=log)) or calls[-1])
  demo(out=tmp_path, steps=5, num_envs=2, device="cpu", baseline="wander")
  assert [r.agent for r in calls][1] == "wander" and all(r.scene == "env2" and r.runs == 2 for r in calls)
  np.testing.assert_array_equal(calls[0].starts, calls[1].starts)
