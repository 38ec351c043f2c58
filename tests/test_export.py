"""`aslam export`: ONNX (onnxruntime) and TorchScript match the torch actor over a 50-step sequence
(the paper variants) and over recurrent steps with the map input (the map variant); policy.json's map
fields are checked when read back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from tensordict import TensorDict

from aslam.env.config import action_to_command
from aslam.rl.checkpoint import load_checkpoint
from aslam.rl.export import ExportedActor, export, load_policy, map_obs_from_meta, read_policy_meta


def _observations(steps: int, batch: int, dim: int) -> torch.Tensor:
  g = torch.Generator().manual_seed(1)
  ranges = torch.rand(steps, batch, dim - 2, generator=g) * 9.9 + 0.1
  rest = torch.rand(steps, batch, 2, generator=g) * torch.tensor([2 * np.pi, 1.0]) - torch.tensor([np.pi, 0.0])
  return torch.cat([ranges, rest], dim=-1)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["uncertainty", "exploratory"])
def test_onnx_and_torchscript_match_torch_over_50_steps(tmp_path: Path, variant: str, make_checkpoint):
  ck = make_checkpoint(tmp_path / "model_1.pt", variant)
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
  assert "map_obs" not in meta and "map" not in meta["inputs"] and read_policy_meta(files["meta"])["variant"] == variant
  # the mapping reached both ends of the command box and stayed inside it
  assert 0.0 < cmd[:, 0].min() and cmd[:, 0].max() < 0.4 and np.abs(cmd[:, 1]).max() < 1.0
  assert float(np.abs(act).max()) > 0.3


@pytest.mark.slow
def test_onnx_applies_the_v_deadband(tmp_path: Path, make_checkpoint):
  """A policy trained with ActionConfig.v_deadband: the exported cmd zeroes the speeds below it as the
  training mapping does, and policy.json records it."""
  ck = make_checkpoint(tmp_path / "model_1.pt", "uncertainty", v_deadband=0.2)
  files = export(ck, out_dir=tmp_path / "out", torchscript=False)
  assert json.loads(Path(files["meta"]).read_text())["action_mapping"]["v_deadband"] == 0.2
  actor, cfg, _ = load_policy(ck)
  assert cfg.env.action.v_deadband == 0.2
  obs = _observations(1, 64, 130)[0]
  with torch.inference_mode():
    ref = action_to_command(actor(TensorDict({"policy": obs}, batch_size=[64])), cfg.env.action).numpy()
  sess = ort.InferenceSession(files["onnx"], providers=["CPUExecutionProvider"])
  cmd, _, _ = sess.run(None, {"obs": obs.numpy(), "h_in": np.zeros((1, 64, 256), np.float32)})
  np.testing.assert_allclose(cmd, ref, atol=1e-5)
  v = cmd[:, 0]
  assert (v == 0.0).sum() >= 4 and (v >= 0.2).sum() >= 4 and not np.any((v > 0.0) & (v < 0.2)), v


def _maps(steps: int, batch: int, shape) -> torch.Tensor:
  """Random crops with structure: uniform bytes, plus runs of all-free / all-unknown cells."""
  g = torch.Generator().manual_seed(2)
  m = torch.randint(0, 256, (steps, batch, *shape), generator=g, dtype=torch.uint8)
  m[:, :, :, :8] = 255
  m[:, :, :, -4:] = 0
  return m


@pytest.fixture(scope="module")
def map_export(tmp_path_factory, make_checkpoint):
  root = tmp_path_factory.mktemp("map_export")
  ck = make_checkpoint(root / "model_1.pt", "map")
  return ck, export(ck, out_dir=root / "out")


@pytest.fixture(scope="module")
def map_slim_export(tmp_path_factory, make_checkpoint):
  """A map checkpoint and its export without ONNX and TorchScript (policy.json and the slim checkpoint are the
  same; the ONNX export is ~2.5 s)."""
  root = tmp_path_factory.mktemp("map_slim_export")
  ck = make_checkpoint(root / "model_1.pt", "map")
  return ck, export(ck, out_dir=root / "out", onnx=False, torchscript=False)


@pytest.mark.slow
def test_map_policy_onnx_and_torchscript_match_the_map_model(map_export):
  """The exported map actor (inputs obs, map uint8, h_in) computes what MapRNNModel computes through
  rsl-rl's own recurrent inference, step after step."""
  ck, files = map_export
  meta = json.loads(Path(files["meta"]).read_text())
  shape = tuple(meta["map_input"]["shape"])
  assert meta["variant"] == "map" and meta["obs_layout"][-1] == "U" and shape == (8, 32, 32)
  assert meta["inputs"] == {"obs": ["batch", 130], "map": ["batch", 8, 32, 32], "h_in": [1, "batch", 256]}
  assert map_obs_from_meta(meta) == load_policy(ck)[1].env.map_obs  # the whole MapObsConfig, read back
  actor, cfg, _ = load_policy(ck)
  batch, steps = 3, 8
  obs_seq, map_seq = _observations(steps, batch, 130), _maps(steps, batch, shape)
  sess = ort.InferenceSession(files["onnx"], providers=["CPUExecutionProvider"])
  assert [(i.name, i.type) for i in sess.get_inputs()] == [("obs", "tensor(float)"), ("map", "tensor(uint8)"), ("h_in", "tensor(float)")]
  assert [o.name for o in sess.get_outputs()] == ["cmd", "actions", "h_out"]
  ts = torch.jit.load(files["torchscript"])
  h_onnx, h_ts = np.zeros((1, batch, 256), np.float32), torch.zeros(1, batch, 256)
  actor.reset()
  worst = {"onnx_cmd": 0.0, "onnx_act": 0.0, "onnx_h": 0.0, "ts_cmd": 0.0, "ts_h": 0.0}
  acts = []
  with torch.inference_mode():
    for t in range(steps):
      a_ref = actor(TensorDict({"policy": obs_seq[t], "map": map_seq[t]}, batch_size=[batch]))
      cmd_ref, h_ref = action_to_command(a_ref, cfg.env.action), actor.get_hidden_state()
      cmd, act, h_onnx = sess.run(None, {"obs": obs_seq[t].numpy(), "map": map_seq[t].numpy(), "h_in": h_onnx})
      cmd_ts, _, h_ts = ts(obs_seq[t], map_seq[t], h_ts)
      worst["onnx_cmd"] = max(worst["onnx_cmd"], float(np.abs(cmd - cmd_ref.numpy()).max()))
      worst["onnx_act"] = max(worst["onnx_act"], float(np.abs(act - a_ref.numpy()).max()))
      worst["onnx_h"] = max(worst["onnx_h"], float(np.abs(h_onnx - h_ref.numpy()).max()))
      worst["ts_cmd"] = max(worst["ts_cmd"], float((cmd_ts - cmd_ref).abs().max()))
      worst["ts_h"] = max(worst["ts_h"], float((h_ts - h_ref).abs().max()))
      acts.append(act)
  assert max(worst.values()) < 1e-5, worst
  assert float(np.abs(acts[-1] - acts[0]).max()) > 1e-3, "the actions never changed over the sequence"
  # the map input matters in the exported model too
  other, _, _ = sess.run(None, {"obs": obs_seq[0].numpy(), "map": (255 - map_seq[0]).numpy(), "h_in": np.zeros((1, batch, 256), np.float32)})
  first, _, _ = sess.run(None, {"obs": obs_seq[0].numpy(), "map": map_seq[0].numpy(), "h_in": np.zeros((1, batch, 256), np.float32)})
  assert float(np.abs(other - first).max()) > 1e-4


def test_a_map_actor_is_refused_by_the_paper_exporter(map_slim_export):
  actor, cfg, _ = load_policy(map_slim_export[0])
  with pytest.raises(ValueError, match="ExportedMapActor"):
    ExportedActor(actor, cfg.env.action)


@pytest.mark.parametrize(
  "edit, match",
  [
    (lambda m: m["map_obs"].update(fine_cell=float("nan")), "fine_cell"),
    (lambda m: m["map_obs"].update(coarse_cell=1e9), "coarse_cell"),
    (lambda m: m["map_obs"].update(size=True), "size"),
    (lambda m: m["map_obs"].update(size=10**12), "size"),
    (lambda m: m["map_obs"].update(fine_supersample=2.5), "fine_supersample"),
    (lambda m: m["map_obs"].update(free_threshold="0.3"), "free_threshold"),
    (lambda m: m["map_obs"].update(visited=1), "visited"),
    (lambda m: m["map_obs"].update(extra=1), "unknown"),
    (lambda m: m["map_obs"].pop("occupied_threshold"), "lacks"),
    (lambda m: m.update(map_obs=[1, 2]), "map_obs must be an object"),
    (lambda m: m["map_obs"].update(size=16), "do not fit"),
    (lambda m: m["inputs"].update(map=["batch", 8, 64, 64]), "inputs.map"),
    (lambda m: m["map_input"].update(dtype="float32"), "uint8"),
    (lambda m: m["map_input"]["slam"].update(resolution=float("inf")), "resolution"),
    (lambda m: m["map_input"]["slam"].update(hit=-1e300), "hit"),
    (lambda m: m.update(obs_dim=-1), "obs_dim"),
    (lambda m: m["hidden"].update(size=1 << 40), "hidden.size"),
  ],
  ids=lambda x: x if isinstance(x, str) else "",
)
def test_untrusted_policy_json_map_fields_are_checked(map_slim_export, tmp_path: Path, edit, match):
  meta = json.loads(Path(map_slim_export[1]["meta"]).read_text())
  edit(meta)
  bad = tmp_path / "policy.json"
  bad.write_text(json.dumps(meta))  # NaN / Infinity as JSON writes them
  with pytest.raises(ValueError, match=match):
    read_policy_meta(bad)


def test_slim_policy_loads_like_the_checkpoint(tmp_path: Path, make_checkpoint):
  ck = make_checkpoint(tmp_path / "model_1.pt", "uncertainty")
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


@pytest.mark.slow
def test_an_old_shipped_checkpoint_exports_as_before(tmp_path: Path):
  """env1_uncertainty (trained before the map variant existed): inputs obs and h_in only, no map
  fields in policy.json, ONNX equal to the torch actor over a few steps."""
  files = export("env1_uncertainty", out_dir=tmp_path, torchscript=False, slim=False)
  meta = read_policy_meta(files["meta"])
  assert "map_obs" not in meta and "map_input" not in meta and list(meta["inputs"]) == ["obs", "h_in"]
  sess = ort.InferenceSession(files["onnx"], providers=["CPUExecutionProvider"])
  assert [i.name for i in sess.get_inputs()] == ["obs", "h_in"]
  actor, cfg, _ = load_policy("env1_uncertainty")
  obs, h = _observations(4, 2, 130), np.zeros((1, 2, 256), np.float32)
  actor.reset()
  with torch.inference_mode():
    for t in range(4):
      ref = action_to_command(actor(TensorDict({"policy": obs[t]}, batch_size=[2])), cfg.env.action)
      cmd, _, h = sess.run(None, {"obs": obs[t].numpy(), "h_in": h})
      assert float(np.abs(cmd - ref.numpy()).max()) < 1e-5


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
