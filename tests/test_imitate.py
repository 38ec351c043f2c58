"""aslam imitate: DAgger of the frontier explorer by the map policy, a tiny version of the CPU recipe."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from aslam.agents import FrontierAgent
from aslam.env import ActiveSlamEnv
from aslam.env.config import EnvConfig
from aslam.imitate import DaggerConfig, ImitateConfig, bc_loss, command_target, imitate, label_rollout
from aslam.rl.export import load_policy
from aslam.sim import SimConfig


def test_command_target_is_the_action_box_scaled():
  from aslam.env.config import ActionConfig

  a = ActionConfig()
  cmd = torch.tensor([[0.0, -1.0], [0.4, 1.0], [0.2, 0.25]])
  torch.testing.assert_close(command_target(cmd, a), torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.25]]))


def test_the_deadband_makes_stop_reachable():
  """The map policy's slowest learned speed (the expert's stop through the target clip, atanh(-0.9)) is
  0.02 m/s without a dead band: the imitation env's v_deadband maps it to 0, and speeds above it through."""
  from aslam.env.config import ActionConfig, action_to_command
  from aslam.imitate import action_target

  a = ImitateConfig().env.action
  assert a.v_deadband > 0.02
  stop = action_target(torch.tensor([[-1.0, 0.0]]), a, 0.9)
  assert float(action_to_command(stop, ActionConfig())[0, 0]) == pytest.approx(0.02, abs=1e-6)
  assert float(action_to_command(stop, a)[0, 0]) == 0.0
  fast = torch.tensor([[0.0, 0.5]])
  torch.testing.assert_close(action_to_command(fast, a), action_to_command(fast, ActionConfig()))
  with pytest.raises(ValueError, match="v_deadband"):
    ActionConfig(v_deadband=0.5)


def test_config_is_checked():
  with pytest.raises(ValueError, match="multiple"):
    DaggerConfig(episode_steps=100, steps_per_iter=32)
  with pytest.raises(ValueError, match="beta_end"):
    DaggerConfig(beta_end=1.5)
  with pytest.raises(ValueError, match="map variant"):
    ImitateConfig(env=EnvConfig(variant="uncertainty"))
  held_out = dataclasses.replace(ImitateConfig().env, sim=SimConfig(scene="procedural:test:20", num_envs=4))
  with pytest.raises(ValueError, match="never on the held-out"):
    ImitateConfig(env=held_out)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
  root = tmp_path_factory.mktemp("imitate")
  cfg = ImitateConfig(
    dagger=DaggerConfig(
      iterations=16, steps_per_iter=8, episode_steps=64, segment_steps=8, beta_iterations=8, beta_end=0.5, updates_per_iter=6, learning_rate=1e-3
    ),
    env=dataclasses.replace(ImitateConfig().env, sim=SimConfig(scene="procedural:train:16", num_envs=4, seed=3, device="cpu")),
    log_root=str(root),
    run_name="tiny",
    save_interval=100,
  )
  return imitate(cfg), cfg


@pytest.mark.slow
def test_tiny_recipe_loss_falls(tiny_run):
  run_dir, cfg = tiny_run
  log = json.loads((run_dir / "imitate_log.json").read_text())["iterations"]
  assert len(log) == cfg.dagger.iterations
  first = sum(r["loss"] for r in log[:3]) / 3
  last = sum(r["loss"] for r in log[-3:]) / 3
  assert last < 0.8 * first, (first, last)
  # held-out states (the held-out test layouts), driven and labelled by the expert: the learner's
  # scaled commands agree with the expert's better than the best constant policy on those very states
  # (the targets' mean: no constant does better in squared error)
  actor, tcfg, _ = load_policy(run_dir / "model_0.pt")
  assert tcfg.env.map_obs.frontier_hint  # the recipe's default: the frontier planner's hint in the observation
  env = ActiveSlamEnv(
    dataclasses.replace(tcfg.env, sim=dataclasses.replace(tcfg.env.sim, scene="procedural:test:4", seed=99, num_envs=4), auto_reset=False)
  )
  chunk = label_rollout(env, FrontierAgent(cfg.expert), actor, steps=32)
  with torch.no_grad():
    loss, u = bc_loss(actor, chunk, tcfg.env.action)
  assert torch.isfinite(loss) and u.abs().max() <= 1.0 and chunk.valid.any()
  v = chunk.valid
  target = chunk.target[v]
  learner = ((u[v] - target) ** 2).sum(-1).mean()
  constant = ((target - target.mean(0)) ** 2).sum(-1).mean()
  assert learner < constant, (float(learner), float(constant))


# The PPO fine-tuning of an imitation checkpoint with a critic warm-up (the actor stays bit-identical,
# the critic changes) is asserted by tests/test_map_script.py, whose recipe runs exactly that through the CLI.
