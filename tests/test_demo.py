"""``aslam demo``: the shipped policies beside the frontier explorer in env2, through the env's own data
path; the three-agent layout with a map policy; ``--gif``, the animation of a held-out procedural layout."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

import aslam.eval.figures as figures
from aslam.agents import PolicyAgent
from aslam.demo import demo
from aslam.env.env import policy_observation


def _busy_png(path, min_width: int = 1200) -> None:
  img = np.asarray(Image.open(path).convert("L"), dtype=np.float32)
  assert img.shape[0] > 400 and img.shape[1] > min_width, "the maps and the explored-% curve expected"
  assert img.std() > 20, "the figure looks empty"


@pytest.fixture
def plotted(monkeypatch):
  """The SceneResults the demo plots (one per agent)."""
  got: list = []
  real = figures.plot_side_by_side

  def spy(path, results, segments=None, title=""):
    got[:] = results
    return real(path, results, segments, title)

  monkeypatch.setattr(figures, "plot_side_by_side", spy)
  return got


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
  png = demo(out=tmp_path, steps=12, device="cpu", map_policy="none")
  assert len(seen) == 12
  for got, want in seen:
    assert got.shape == want.shape == (2, 130) and torch.equal(got, want)  # world 0: the policy, world 1: the frontier explorer
  assert len({float(g[0, -1]) for g, _ in seen}) > 1, "U never changed: the observation is not the live one"
  _busy_png(png)
  out = capsys.readouterr().out
  assert "env1_uncertainty" in out and "frontier" in out and "explored" in out and "ATE" in out


@pytest.mark.slow
@pytest.mark.parametrize("separate", [False, True], ids=["one_env", "env_each"])
def test_demo_starts_both_agents_from_the_same_pose(tmp_path, plotted, separate, capsys):
  demo(out=tmp_path, steps=5, num_envs=2, device="cpu", baseline="wander", map_policy="none", separate=separate)
  assert [r.agent for r in plotted][1] == "wander" and all(r.scene == "env2" and r.runs == 2 for r in plotted)
  np.testing.assert_array_equal(plotted[0].starts, plotted[1].starts)
  assert len({tuple(s) for s in plotted[0].starts}) == 2, "the two runs of an agent start apart"
  assert ("one env each" in capsys.readouterr().out) == separate


@pytest.mark.slow
def test_demo_shows_a_map_policy_first_beside_the_frontier_and_the_paper_policy(tmp_path, plotted, make_checkpoint, monkeypatch, capsys):
  """With a map policy (here a random one with the frontier hint, as the shipped one), three agents from
  one start, side by side in one env; the map policy's actor is fed the env's 'map' crops and the
  135-value observation, the paper policy its own first 130 values of it (else its actor would refuse)."""
  ck = make_checkpoint(tmp_path / "model_1.pt", "map_hint")
  groups: list[tuple] = []
  act = PolicyAgent.act

  def spy(self, env):
    obs = env.get_observations()
    groups.append((self.train_cfg.env.variant, tuple(obs.keys()), tuple(obs["map"].shape), obs["policy"].shape[-1]))
    return act(self, env)

  monkeypatch.setattr(PolicyAgent, "act", spy)
  png = demo(out=tmp_path / "out", steps=6, device="cpu", map_policy=str(ck))
  names = [r.agent for r in plotted]
  assert names[0].startswith("ppo_map:") and names[1] == "frontier" and names[2].startswith("ppo_uncertainty:"), names
  assert all(r.runs == 1 and r.best_map.size > 0 for r in plotted)
  np.testing.assert_array_equal(plotted[0].starts, plotted[1].starts)
  np.testing.assert_array_equal(plotted[0].starts, plotted[2].starts)
  assert {g[0] for g in groups} == {"map", "uncertainty"} and all("map" in g[1] and g[2] == (3, 8, 32, 32) for g in groups)
  assert {g[3] for g in groups} == {135}, "the shared env is the hint policy's"
  _busy_png(png, min_width=2000)
  out = capsys.readouterr().out
  assert "3 agents side by side in one env" in out and out.count("explored") == 3


@pytest.mark.slow
def test_demo_without_the_shipped_map_policy_falls_back_to_two_agents(tmp_path, plotted, capsys, monkeypatch):
  import aslam.demo as D
  import aslam.rl.runner as R

  real = R.shipped_policies
  monkeypatch.setattr(R, "shipped_policies", lambda: {k: v for k, v in real().items() if k != D.MAP_POLICY})  # an install without it
  demo(out=tmp_path, steps=3, device="cpu", baseline="wander")
  assert [r.agent for r in plotted][1:] == ["wander"] and plotted[0].agent.startswith("ppo_uncertainty")
  assert f"no map policy shipped ({D.MAP_POLICY})" in capsys.readouterr().out


@pytest.mark.slow
def test_demo_gif_of_a_held_out_layout(tmp_path, make_checkpoint):
  """--gif: the map policy beside the frontier explorer on procedural:test:1, one frame every
  --gif-every steps recorded during the rollout; nothing else is written."""
  ck = make_checkpoint(tmp_path / "model_1.pt", "map")
  gif = tmp_path / "anim" / "demo.gif"
  path = demo(out=tmp_path / "unused", gif=gif, steps=12, gif_every=4, device="cpu", map_policy=str(ck))
  assert path == gif and gif.is_file()
  with Image.open(gif) as im:
    assert im.format == "GIF" and im.n_frames == 3 and im.size[0] > 800
    im.seek(2)
    assert np.asarray(im.convert("L")).std() > 20
  assert sorted(p.name for p in gif.parent.iterdir()) == ["demo.gif"] and not (tmp_path / "unused").exists()


@pytest.mark.slow
def test_gif_is_never_left_half_written(tmp_path, monkeypatch):
  """An error while the GIF is being written leaves the previous GIF as it was and no temporary."""
  from aslam.eval.animation import write_gif

  rng = np.random.default_rng(0)
  gt = np.cumsum(rng.normal(0, 0.05, (31, 3)), axis=0)
  panel = {
    "name": "a",
    "maps": rng.integers(0, 256, (3, 20, 30), dtype=np.uint8),
    "gt": gt,
    "est": gt + 0.02,
    "curve": ([0, 10, 20, 30], [5, 10, 20, 30]),
  }
  path = tmp_path / "a.gif"
  write_gif(path, [10, 20, 30], [panel, dict(panel, name="b")], (0.0, 3.0, 0.0, 2.0), title="t")
  with Image.open(path) as im:
    assert im.n_frames == 3
  before = path.read_bytes()
  real = Image.Image.save

  def failing(self, fp, *a, **kw):
    real(self, fp, *a, **kw)  # the bytes are there ...
    raise OSError("disk full")  # ... and then the writer fails

  monkeypatch.setattr(Image.Image, "save", failing)
  with pytest.raises(OSError, match="disk full"):
    write_gif(path, [10, 20, 30], [panel], (0.0, 3.0, 0.0, 2.0))
  assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["a.gif"]
  with pytest.raises(ValueError, match="2 maps for 3 frames"):
    write_gif(tmp_path / "b.gif", [10, 20, 30], [dict(panel, maps=panel["maps"][:2])], (0.0, 3.0, 0.0, 2.0))
  assert not (tmp_path / "b.gif").exists()


def test_frame_recorder_keeps_every_nth_step_and_completes_an_early_end():
  from types import SimpleNamespace

  from aslam.eval.animation import FrameRecorder

  lo = torch.zeros(3, 4, 5)
  lo[2] = 50.0
  env = SimpleNamespace(slam=SimpleNamespace(logodds=lo))
  rec = FrameRecorder([0, 2], every=5)
  for t in range(1, 12):
    rec(t, env, None)
  assert rec.steps == [5, 10] and rec.maps[0].shape == (2, 4, 5) and rec.maps[0].dtype == np.uint8
  assert int(rec.maps[0][0].max()) == 128 and int(rec.maps[0][1].min()) == 255  # unknown, occupied
  rec.complete(22, -50.0 * np.ones((2, 4, 5)))  # the rollout stopped at step 11: its final maps hold on
  assert rec.steps == [5, 10, 15, 20] and int(rec.frames(1)[-1].max()) == 0 and rec.frames(0).shape == (4, 4, 5)


@pytest.mark.parametrize(
  "args, match",
  [
    (["--gif", "x.png"], "must name a .gif"),
    (["--gif", "x.gif", "--steps", "5000", "--gif-every", "1"], "raise --gif-every"),
    (["--gif", "x.gif", "--gif-every", "0"], "--gif-every"),
  ],
)
def test_bad_gif_arguments_are_one_line(tmp_path, monkeypatch, capsys, args, match):
  from aslam.cli import main

  monkeypatch.chdir(tmp_path)
  with pytest.raises(SystemExit) as e:
    main(["demo", *args])
  err = capsys.readouterr().err
  assert e.value.code == 2 and match in err and len(err.strip().splitlines()) == 1, err
  assert list(tmp_path.iterdir()) == []


def test_agents_with_other_action_mappings_share_an_env_other_sensors_do_not():
  """Each agent maps its own actions to commands (the env is given commands), so a policy with a dead
  band shares the env of one without; a different lidar is something the agent sees: no shared env."""
  import dataclasses as dc

  from aslam.demo import shared_env_config
  from aslam.env.config import ActionConfig, EnvConfig

  class _A:
    def __init__(self, cfg):
      self.cfg = cfg

    def base_env_config(self):
      return self.cfg

  base = EnvConfig()
  deadband = dc.replace(base, action=ActionConfig(v_deadband=0.04))
  assert shared_env_config([_A(deadband), _A(base)]) is not None
  lidar = dc.replace(base, sim=dc.replace(base.sim, lidar=dc.replace(base.sim.lidar, n_beams=64)))
  assert shared_env_config([_A(lidar), _A(base)]) is None
