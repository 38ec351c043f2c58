"""`aslam train` on CPU: two PPO iterations with 4 envs write checkpoints; --resume continues the count."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from aslam.cli import main
from aslam.rl.checkpoint import load_checkpoint
from aslam.rl.config import PPOConfig, TrainConfig, from_dict, resolve, rsl_rl_cfg, to_dict, train_config
from aslam.rl.train import benchmark_throughput, format_benchmark, train

SMALL = [
  "--num-envs", "4", "--device", "cpu", "--steps-per-env", "8", "--save-interval", "1",
  "--env.slam", "toy", "--ppo.num-mini-batches", "2", "--ppo.num-learning-epochs", "1",
]  # fmt: skip


def test_paper_defaults_reach_rsl_rl():
  cfg = resolve(train_config(device="cpu", num_envs=64, slam="toy"))
  d = rsl_rl_cfg(cfg, privileged=False)
  a = d["algorithm"]
  assert (a["learning_rate"], a["schedule"], a["gamma"], a["lam"], a["clip_param"]) == (3e-4, "fixed", 0.999, 0.95, 0.2)
  assert (a["entropy_coef"], a["num_learning_epochs"], a["num_mini_batches"], a["max_grad_norm"]) == (0.005, 4, 25, 0.5)
  assert d["num_steps_per_env"] == 512 and cfg.run.iterations == 500
  act = d["actor"]
  assert act["class_name"] == "aslam.rl.models:RNNModel" and act["rnn_type"] == "gru" and act["rnn_hidden_dim"] == 256 and act["rnn_num_layers"] == 1
  assert act["hidden_dims"] == [256, 256] and act["activation"] == "elu" and act["obs_normalization"]
  assert act["distribution_cfg"]["init_std"] == 0.1
  assert d["obs_groups"] == {"actor": ["policy"], "critic": ["policy"]}
  assert rsl_rl_cfg(cfg, privileged=True)["obs_groups"]["critic"] == ["policy", "privileged"]
  # the top-level fields are copied into the env config; the config survives a JSON round trip
  assert cfg.env.sim.num_envs == 64 and cfg.env.sim.device == "cpu" and cfg.env.sim.scene == "env1"
  assert from_dict(TrainConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg
  # fewer envs than mini-batches: clamped (recurrent mini-batches split the envs)
  assert (
    rsl_rl_cfg(dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, sim=dataclasses.replace(cfg.env.sim, num_envs=4))), privileged=False)[
      "algorithm"
    ]["num_mini_batches"]
    == 4
  )


def test_sync_free_hidden_reset_matches_rsl_rl():
  from rsl_rl.models import RNNModel as Reference
  from tensordict import TensorDict

  from aslam.rl.models import RNNModel

  obs = TensorDict({"policy": torch.randn(5, 7)}, batch_size=[5])
  kw = dict(hidden_dims=[8], rnn_type="gru", rnn_hidden_dim=6)
  ours, ref = RNNModel(obs, {"actor": ["policy"]}, "actor", 2, **kw), Reference(obs, {"actor": ["policy"]}, "actor", 2, **kw)
  ref.load_state_dict(ours.state_dict())
  with torch.inference_mode():
    ours(obs), ref(obs)
    dones = torch.tensor([0, 1, 0, 0, 1])
    ours.reset(dones), ref.reset(dones)
    assert torch.equal(ours.get_hidden_state(), ref.get_hidden_state())
    assert (ours.get_hidden_state()[:, [1, 4]] == 0).all() and (ours.get_hidden_state()[:, 0] != 0).any()


@pytest.mark.slow
def test_two_iterations_checkpoint_then_resume(tmp_path: Path):
  root = tmp_path / "runs"
  main(["train", *SMALL, "--iterations", "2", "--log-root", str(root), "--run-name", "t"])
  run = root / "t"
  assert (run / "model_1.pt").is_file() and (run / "model_2.pt").is_file()
  assert list(run.glob("events.out.tfevents.*")), "tensorboard events missing"
  cfg = json.loads((run / "config.json").read_text())
  assert "num_envs" not in cfg and cfg["env"]["sim"]["num_envs"] == 4 and cfg["ppo"]["learning_rate"] == 3e-4
  ck = load_checkpoint(run / "model_2.pt", require=())
  assert ck["iter"] == 2 and ck["infos"]["obs_dims"] == {"policy": 130}
  assert not list(run.glob(".*tmp*")), "a temporary checkpoint was left behind"
  # resume from the newest checkpoint under the root: the count continues at 3, in the same folder
  base = train_config(num_envs=4, device="cpu", slam="toy", steps_per_env=8, save_interval=1, log_root=str(root))
  base = dataclasses.replace(base, ppo=PPOConfig(num_mini_batches=2, num_learning_epochs=1))
  out = train(dataclasses.replace(base, resume="latest", run=dataclasses.replace(base.run, iterations=1)))
  assert out == run
  ck3 = load_checkpoint(run / "model_3.pt", require=())
  assert ck3["iter"] == 3
  # the weights moved on from model_2 (one more PPO update)
  w2, w3 = ck["actor_state_dict"]["mlp.0.weight"], ck3["actor_state_dict"]["mlp.0.weight"]
  assert not torch.equal(w2, w3)
  # a wall-clock limit stops the run early, checkpointing where it stopped (5 asked, 1 run)
  train(dataclasses.replace(base, resume="latest", run=dataclasses.replace(base.run, iterations=5, time_limit_min=1e-6)))
  assert load_checkpoint(run / "model_4.pt", require=())["iter"] == 4
  assert not (run / "model_5.pt").exists()
  with pytest.raises(ValueError, match="time_limit_min"):
    train(dataclasses.replace(base, run=dataclasses.replace(base.run, iterations=1, time_limit_min=-1.0)))
  # an incompatible resume is refused with the reason
  with pytest.raises(ValueError, match="variant"):
    train(dataclasses.replace(base, resume=str(run / "model_3.pt"), env=dataclasses.replace(base.env, variant="exploratory")))


def test_missing_checkpoint_is_a_clear_error_and_writes_nothing(tmp_path: Path):
  root = tmp_path / "runs"
  missing = tmp_path / "nope" / "model_7.pt"
  with pytest.raises(FileNotFoundError, match="model_7.pt"):
    train(train_config(resume=str(missing), log_root=str(root), device="cpu", num_envs=4, slam="toy"))
  with pytest.raises(FileNotFoundError, match="latest"):
    train(train_config(resume="latest", log_root=str(root), device="cpu", num_envs=4, slam="toy"))
  assert not root.exists()


@pytest.mark.slow
def test_benchmark_hook_reports_stages():
  cfg = train_config(num_envs=4, device="cpu", slam="toy", steps_per_env=4, ppo=PPOConfig(num_mini_batches=2, num_learning_epochs=1))
  r = benchmark_throughput(cfg, iterations=1, warmup=1)
  assert r["env_steps_per_s"] > 0 and r["num_envs"] == 4
  assert set(r["stages_us_per_step"]) == {"env/sim", "env/slam", "env/reward", "env/reset_obs", "policy", "update"}
  assert sum(r["stages_share"].values()) == pytest.approx(1.0)
  assert "env-steps/s" in format_benchmark(r)


def test_shipped_policy_with_the_old_config_layout_loads():
  """The shipped policy was written before one-name-per-setting (sim.num_worlds, top-level scene/num_envs/...,
  run fields at the top): from_dict maps them onto today's fields."""

  from aslam.rl.export import load_policy
  from aslam.rl.runner import find_checkpoint

  path = find_checkpoint("env1_uncertainty")
  saved = load_checkpoint(path, require=())["infos"]["config"]
  assert "num_worlds" in saved["env"]["sim"] and "scene" in saved and "iterations" in saved  # the legacy layout
  _, cfg, _ = load_policy(path)
  assert cfg.env.sim.num_envs == saved["env"]["sim"]["num_worlds"] == 4096 and cfg.num_envs == 4096
  assert (cfg.scene, cfg.variant, cfg.seed, cfg.device) == ("env1", "uncertainty", 0, "cuda:0")
  assert (cfg.run.iterations, cfg.run.steps_per_env, cfg.run.run_name) == (200, 128, "env1") and cfg.env.toy_slam.seed == 0
  with pytest.raises(ValueError, match="unknown fields"):
    from_dict(TrainConfig, {**to_dict(cfg), "bogus": 1})


def _adam_step(ck: dict) -> float:
  return float(next(iter(ck["optimizer_state_dict"]["state"].values()))["step"])


@pytest.mark.slow
def test_resume_continues_iteration_optimizer_and_schedule(tmp_path: Path):
  """2 iterations + resume for 2 against 4 uninterrupted (issue 14).

  What continues exactly: the iteration count, the optimizer (Adam's moments and step count) and the
  learning-rate schedule (rsl-rl's KL-adaptive schedule restarts from the checkpoint's rate). What does
  not: a resumed run starts new episodes (sim, SLAM, hidden states) and a new random stream, so from
  the first resumed iteration on its rollouts, and hence its weights, differ from the uninterrupted run's.
  """
  root = tmp_path / "runs"
  # desired_kl tiny: the adaptive schedule divides the rate by 1.5 at every update, so a restarted
  # schedule (back at 3e-4) is told apart from a continued one
  ppo = PPOConfig(num_mini_batches=2, num_learning_epochs=1, schedule="adaptive", desired_kl=1e-9)
  base = train_config(num_envs=4, device="cpu", slam="toy", steps_per_env=8, save_interval=1, log_root=str(root), ppo=ppo)
  run = lambda **kw: dataclasses.replace(base.run, **kw)
  train(dataclasses.replace(base, run=run(run_name="straight", iterations=4)))
  train(dataclasses.replace(base, run=run(run_name="resumed", iterations=2)))
  train(dataclasses.replace(base, resume=str(root / "resumed" / "model_2.pt"), run=run(iterations=2)))
  a = {k: load_checkpoint(root / "straight" / f"model_{k}.pt") for k in (1, 2, 3, 4)}
  b = {k: load_checkpoint(root / "resumed" / f"model_{k}.pt") for k in (2, 3, 4)}
  # same seed, same first two iterations: bit-identical weights and optimizer before the interruption
  for key, w in a[2]["actor_state_dict"].items():
    assert torch.equal(w, b[2]["actor_state_dict"][key]), key
  assert [b[k]["iter"] for k in (2, 3, 4)] == [2, 3, 4]
  # Adam continues: 2 mini-batches x 1 epoch per iteration -> step 8 after 4 iterations, as uninterrupted
  assert _adam_step(b[4]) == _adam_step(a[4]) == 8.0
  # the schedule continues from the checkpoint's rate: a restart would give the rate after one
  # iteration (a[1]) at iteration 3
  lr = lambda ck: ck["optimizer_state_dict"]["param_groups"][0]["lr"]
  assert lr(a[1]) < 3e-4 and lr(a[3]) < lr(a[2]) < lr(a[1])
  assert lr(b[2]) == lr(a[2]) and lr(b[3]) == pytest.approx(lr(a[3])) and lr(b[4]) == pytest.approx(lr(a[4]))
  # the resumed iterations log after the checkpoint's step in the same run folder
  cfg = json.loads((root / "resumed" / "config.json").read_text())
  assert cfg["resumed_from"].endswith("model_2.pt")


@pytest.mark.slow
def test_sigterm_stops_after_the_iteration_with_a_checkpoint(tmp_path: Path, warm_python: str):
  """A preempted machine's SIGTERM: the run ends with status 0 and a checkpoint of the last iteration.
  `aslam train` runs in the warm Python (tests/warm_python.py), which hands it the SIGTERM."""
  import os
  import shlex
  import signal
  import subprocess
  import time

  root = tmp_path / "runs"
  cmd = [
    *shlex.split(warm_python),
    "-m",
    "aslam",
    "train",
    *SMALL,
    "--iterations",
    "10000",
    "--save-interval",
    "10000",
    "--log-root",
    str(root),
    "--run-name",
    "s",
  ]
  env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
  proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
  lines: list[str] = []
  try:
    deadline = time.monotonic() + 240
    for line in proc.stdout:  # type: ignore[union-attr]
      lines.append(line)
      if line.startswith("[1/10000]"):
        proc.send_signal(signal.SIGTERM)
        break
      assert time.monotonic() < deadline, "no first iteration within 240 s:\n" + "".join(lines)
    out, _ = proc.communicate(timeout=120)
    lines.append(out)
  finally:
    if proc.poll() is None:
      proc.kill()
      proc.wait()
  text = "".join(lines)
  assert proc.returncode == 0, text
  assert "signal SIGTERM: stopping after iteration" in text
  ckpts = sorted((root / "s").glob("model_*.pt"))
  assert len(ckpts) == 1 and 1 <= int(ckpts[0].stem.split("_")[1]) < 10000
  assert list((root / "s").glob("events.out.tfevents.*"))


def test_train_help_lists_each_setting_once(capsys):
  """--scene, --num-envs, --seed, --device and --variant are the flags of env.sim.* / env.variant: the
  nested names are not listed beside them (nothing is copied or overwritten after parsing)."""
  with pytest.raises(SystemExit):
    main(["train", "--help"])
  out = capsys.readouterr().out
  for flag in ("--scene", "--num-envs", "--seed", "--device", "--variant", "--iterations", "--ppo.learning-rate"):
    assert flag in out, flag
  for nested in ("--env.sim.scene", "--env.sim.num-envs", "--env.sim.num-worlds", "--env.sim.seed", "--env.sim.device", "--env.variant", "--run."):
    assert nested not in out, nested
  cfg = resolve(train_config(scene="env2", num_envs=3, seed=7, device="cpu", variant="exploratory"))
  assert (cfg.env.sim.scene, cfg.env.sim.num_envs, cfg.env.sim.seed, cfg.env.variant) == ("env2", 3, 7, "exploratory")


def test_resume_with_a_run_name_writes_into_the_named_folder(tmp_path: Path, monkeypatch):
  """Issue 25 (low): ``--resume X --run-name B`` wrote into X's folder, not into B. The run folder is decided
  before anything is built (``build`` is stopped here); without --run-name the run continues in X's folder."""
  import aslam.rl.train as T
  from aslam.rl.runner import find_checkpoint

  data = load_checkpoint(find_checkpoint("env1_uncertainty"), require=())
  root = tmp_path / "runs"
  (root / "orig").mkdir(parents=True)
  torch.save({**data, "critic_state_dict": {}, "optimizer_state_dict": {}, "iter": 5}, root / "orig" / "model_5.pt")
  seen = []

  class Stop(Exception):
    pass

  def fake_build(cfg, log_dir=None, progress=print):
    seen.append(Path(log_dir))
    raise Stop

  monkeypatch.setattr(T, "build", fake_build)
  cfg = train_config(resume=str(root / "orig" / "model_5.pt"), log_root=str(root), device="cpu", num_envs=4, slam="toy", run_name="branch")
  for name, want in (("branch", root / "branch"), ("", root / "orig")):
    with pytest.raises(Stop):
      train(dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, run_name=name)))
    assert seen[-1] == want
  (root / "taken").mkdir()
  (root / "taken" / "model_9.pt").write_bytes(b"x")
  with pytest.raises(FileExistsError, match="taken"):
    train(dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, run_name="taken")))
