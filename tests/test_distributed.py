"""Distributed training (issue 9) without GPUs: 2 processes on the CPU with gloo, under torchrun."""

from __future__ import annotations

import os
import shlex
import subprocess
import textwrap

import pytest
import torch

from aslam.rl.checkpoint import load_checkpoint
from aslam.rl.distributed import NO_MULTICAST, dist_info

SCRIPT = textwrap.dedent(
  """
  import os, sys, torch
  from aslam.env.config import EnvConfig
  from aslam.rl.config import resolve, train_config
  from aslam.rl.train import build

  out = sys.argv[1]
  cfg = resolve(train_config(distributed=True, device="cpu", num_envs=2, steps_per_env=4, seed=3, slam="toy"))
  env, runner = build(cfg, log_dir=None, progress=lambda s: None)
  init = {k: v.clone() for k, v in runner.alg.actor.state_dict().items()}
  spawn = env.sim.pose.clone()
  runner.learn(2)
  rank = int(os.environ["RANK"])
  torch.save({"actor": runner.alg.actor.state_dict(), "init": init, "spawn": spawn, "seed": cfg.env.sim.seed,
              "world_size": runner.gpu_world_size, "env": {k: os.environ.get(k) for k in __KEYS__}}, f"{out}/rank{rank}.pt")
  """
).replace("__KEYS__", repr(list(NO_MULTICAST)))


@pytest.mark.slow
def test_two_cpu_ranks_agree_on_parameters(tmp_path, warm_python):
  """torchrun and its two ranks run in the warm Python (tests/warm_python.py; `--no-python` starts each
  rank as the warm client, with torchrun's RANK, WORLD_SIZE and rendezvous variables in its environment)."""
  script = tmp_path / "ddp.py"
  script.write_text(SCRIPT)
  env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
  py = shlex.split(warm_python)
  cmd = [*py, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "--no-python", *py, str(script), str(tmp_path)]
  proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  r0, r1 = (load_checkpoint(tmp_path / f"rank{r}.pt", require=()) for r in (0, 1))
  assert r0["world_size"] == r1["world_size"] == 2
  assert r0["seed"] != r1["seed"], "ranks must be seeded differently"
  assert not torch.equal(r0["spawn"], r1["spawn"]), "ranks must simulate different worlds"
  for k in r0["actor"]:
    assert torch.equal(r0["actor"][k], r1["actor"][k]), f"parameter {k} differs between ranks"
  moved = any(not torch.equal(r0["actor"][k], r0["init"][k]) for k in r0["actor"] if r0["actor"][k].is_floating_point())
  assert moved, "two PPO iterations must change the parameters"
  assert r0["env"] == {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1", "NVSHMEM_DISABLE_NVLS": "1"}


def test_distributed_needs_torchrun(monkeypatch):
  for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
    monkeypatch.delenv(k, raising=False)
  with pytest.raises(RuntimeError, match="torchrun"):
    dist_info()
  assert dist_info(required=False).world_size == 1
