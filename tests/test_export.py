"""`aslam export`: ONNX (onnxruntime) and TorchScript match the torch actor over a 50-step sequence."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from rsl_rl.utils import resolve_class
from tensordict import TensorDict

from aslam.env.config import action_to_command
from aslam.rl.checkpoint import load_checkpoint
from aslam.rl.config import resolve, rsl_rl_cfg, to_dict, train_config
from aslam.rl.export import export, load_policy


def _checkpoint(path: Path, variant: str = "uncertainty") -> Path:
  """An aslam checkpoint of a random actor whose observation normalizer has non-trivial statistics."""
  torch.manual_seed(0)
  cfg = resolve(train_config(device="cpu", num_envs=4, variant=variant, slam="toy"))
  dim = 130 if variant == "uncertainty" else 129
  obs = TensorDict({"policy": torch.zeros(1, dim)}, batch_size=[1])
  tcfg = rsl_rl_cfg(cfg, privileged=False)
  cls, kw = resolve_class(tcfg["actor"])
  actor = cls(obs, tcfg["obs_groups"], "actor", 2, **kw)
  actor.train()
  sample = torch.cat([torch.rand(512, dim - 2) * 9.9 + 0.1, torch.rand(512, 2)], dim=1)
  actor.update_normalization(TensorDict({"policy": sample}, batch_size=[512]))
  with torch.no_grad():
    actor.mlp[-1].weight.mul_(20.0)  # actions of order 1, so tanh is exercised away from 0
  torch.save({"actor_state_dict": actor.state_dict(), "iter": 1, "infos": {"config": to_dict(cfg), "obs_dims": {"policy": dim}}}, path)
  return path


def _observations(steps: int, batch: int, dim: int) -> torch.Tensor:
  g = torch.Generator().manual_seed(1)
  ranges = torch.rand(steps, batch, dim - 2, generator=g) * 9.9 + 0.1
  rest = torch.rand(steps, batch, 2, generator=g) * torch.tensor([2 * np.pi, 1.0]) - torch.tensor([np.pi, 0.0])
  return torch.cat([ranges, rest], dim=-1)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["uncertainty", "exploratory"])
def test_onnx_and_torchscript_match_torch_over_50_steps(tmp_path: Path, variant: str):
  ck = _checkpoint(tmp_path / "model_1.pt", variant)
  files = export(ck, out_dir=tmp_path / "out")
  meta = json.loads(Path(files["meta"]).read_text())
  dim = meta["obs_dim"]
  assert dim == (130 if variant == "uncertainty" else 129) and meta["obs_layout"][-1] == ("U" if variant == "uncertainty" else "yaw")
  actor, cfg, _ = load_policy(ck)
  batch, steps = 3, 50
  obs_seq = _observations(steps, batch, dim)
  sess = ort.InferenceSession(files["onnx"], providers=["CPUExecutionProvider"])
  assert [i.name for i in sess.get_inputs()] == ["obs", "h_in"] and [o.name for o in sess.get_outputs()] == ["cmd", "actions", "h_out"]
  ts = torch.jit.load(files["torchscript"])
  h_onnx = np.zeros((1, batch, 256), np.float32)
  h_ts = torch.zeros(1, batch, 256)
  actor.reset()
  worst = {"onnx_cmd": 0.0, "onnx_act": 0.0, "onnx_h": 0.0, "ts_cmd": 0.0}
  with torch.inference_mode():
    for t in range(steps):
      a_ref = actor(TensorDict({"policy": obs_seq[t]}, batch_size=[batch]))  # rsl-rl's own recurrent inference
      cmd_ref = action_to_command(a_ref, cfg.env.action)
      h_ref = actor.get_hidden_state()
      cmd, act, h_onnx = sess.run(None, {"obs": obs_seq[t].numpy(), "h_in": h_onnx})
      cmd_ts, _, h_ts = ts(obs_seq[t], h_ts)
      worst["onnx_cmd"] = max(worst["onnx_cmd"], float(np.abs(cmd - cmd_ref.numpy()).max()))
      worst["onnx_act"] = max(worst["onnx_act"], float(np.abs(act - a_ref.numpy()).max()))
      worst["onnx_h"] = max(worst["onnx_h"], float(np.abs(h_onnx - h_ref.numpy()).max()))
      worst["ts_cmd"] = max(worst["ts_cmd"], float((cmd_ts - cmd_ref).abs().max()))
  assert max(worst.values()) < 1e-5, worst
  # the mapping reached both ends of the command box and stayed inside it
  assert 0.0 < cmd[:, 0].min() and cmd[:, 0].max() < 0.4 and np.abs(cmd[:, 1]).max() < 1.0
  assert float(np.abs(act).max()) > 0.3


def test_slim_policy_loads_like_the_checkpoint(tmp_path: Path):
  ck = _checkpoint(tmp_path / "model_1.pt", "uncertainty")
  files = export(ck, out_dir=tmp_path / "out", onnx=False, torchscript=False)
  slim = Path(files["slim"])
  data = load_checkpoint(slim, require=())
  assert "critic_state_dict" not in data and "optimizer_state_dict" not in data and data["slim"]
  assert set(data) == {"actor_state_dict", "iter", "infos", "slim"}
  a_full, _, _ = load_policy(ck)
  a_slim, cfg, _ = load_policy(slim)
  obs = _observations(5, 2, 130)
  a_full.reset(), a_slim.reset()
  with torch.inference_mode():
    for t in range(5):
      td = TensorDict({"policy": obs[t]}, batch_size=[2])
      assert torch.equal(a_full(td), a_slim(td))
  assert cfg.env.variant == "uncertainty"


def test_shipped_policy_loads_by_name():
  from aslam.rl.runner import find_checkpoint, shipped_policies

  assert "env1_uncertainty" in shipped_policies()
  path = find_checkpoint("env1_uncertainty")
  actor, cfg, infos = load_policy("env1_uncertainty")
  assert path.suffix == ".pt" and infos["obs_dims"] == {"policy": 130} and cfg.env.variant == "uncertainty"
  obs = _observations(3, 2, 130)
  actor.reset()
  with torch.inference_mode():
    acts = [actor(TensorDict({"policy": obs[t]}, batch_size=[2])) for t in range(3)]
  assert all(torch.isfinite(a).all() for a in acts)
  with pytest.raises(FileNotFoundError, match="shipped: env1_uncertainty"):
    find_checkpoint("no_such_policy")
