"""Untrusted inputs: checkpoints never run code; every loader refuses a foreign file with its name."""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from aslam.cli import main
from aslam.rl.checkpoint import CheckpointError, load_checkpoint
from aslam.rl.runner import AslamRunner, shipped_policies


class _Payload:
  """Unpickling this runs ``touch <target>`` (what a malicious checkpoint would do)."""

  def __init__(self, target: Path):
    self.target = str(target)

  def __reduce__(self):
    return (os.system, (f"touch {self.target}",))


def _evil(tmp_path: Path) -> tuple[Path, Path]:
  """A .pt that looks like an aslam checkpoint but runs code when unpickled, and the file it would create."""
  target = tmp_path / "PWNED"
  path = tmp_path / "evil" / "model_1.pt"
  path.parent.mkdir()
  torch.save({"actor_state_dict": _Payload(target), "critic_state_dict": {}, "optimizer_state_dict": {}, "iter": 1, "infos": {}}, path)
  return path, target


def test_payload_really_runs_under_plain_pickle(tmp_path: Path):
  # the test's payload is live: unpickling it without the weights-only guard creates the file
  target = tmp_path / "PWNED"
  pickle.loads(pickle.dumps(_Payload(target)))
  assert target.exists()


def test_load_checkpoint_refuses_foreign_files_by_name(tmp_path: Path):
  path, target = _evil(tmp_path)
  with pytest.raises(CheckpointError, match="refused to load .*model_1.pt"):
    load_checkpoint(path)
  raw = tmp_path / "raw.pt"
  raw.write_bytes(pickle.dumps({"actor_state_dict": _Payload(target)}))
  with pytest.raises(CheckpointError, match="raw.pt"):
    load_checkpoint(raw)
  assert not target.exists()
  for name, data in {"garbage.pt": b"hello world", "empty.pt": b""}.items():
    (tmp_path / name).write_bytes(data)
    with pytest.raises(CheckpointError, match=name):
      load_checkpoint(tmp_path / name)
  good = tmp_path / "good.pt"
  torch.save({"actor_state_dict": {"w": torch.ones(3)}, "infos": {"config": {"a": [1, 2]}}}, good)
  trunc = tmp_path / "trunc.pt"
  trunc.write_bytes(good.read_bytes()[:200])
  with pytest.raises(CheckpointError, match="trunc.pt"):
    load_checkpoint(trunc)
  with pytest.raises(CheckpointError, match="no critic_state_dict"):
    load_checkpoint(good, require=("actor_state_dict", "critic_state_dict"))
  torch.save([1, 2], tmp_path / "list.pt")
  with pytest.raises(CheckpointError, match="list.pt"):
    load_checkpoint(tmp_path / "list.pt")
  assert torch.equal(load_checkpoint(good)["actor_state_dict"]["w"], torch.ones(3))


def test_shipped_policy_loads_weights_only():
  shipped = shipped_policies()
  assert shipped, "no shipped policy"
  for path in shipped.values():
    data = load_checkpoint(path)
    assert "config" in data["infos"] and data["actor_state_dict"]


def test_runner_load_is_weights_only(tmp_path: Path):
  # AslamRunner.load must not go through rsl-rl's OnPolicyRunner.load (weights_only=False)
  path, target = _evil(tmp_path)
  fake = SimpleNamespace(device="cpu", alg=SimpleNamespace(load=lambda *a: pytest.fail("the algorithm got a foreign checkpoint")))
  with pytest.raises(CheckpointError, match="model_1.pt"):
    AslamRunner.load(fake, str(path))
  assert not target.exists()
  # a good dict reaches the algorithm and the iteration count is restored
  good = tmp_path / "good.pt"
  torch.save({"actor_state_dict": {}, "critic_state_dict": {}, "optimizer_state_dict": {}, "iter": 7, "infos": {"x": 1}}, good)
  got = {}
  fake = SimpleNamespace(device="cpu", current_learning_iteration=0, alg=SimpleNamespace(load=lambda d, cfg, strict: got.update(d=d) or True))
  assert AslamRunner.load(fake, str(good)) == {"x": 1}
  assert fake.current_learning_iteration == 7 and got["d"]["iter"] == 7


COMMANDS = {
  "play": lambda ck, out: ["play", "--checkpoint", str(ck), "--device", "cpu", "--steps", "2", "--out", str(out / "p.png")],
  "export": lambda ck, out: ["export", "--checkpoint", str(ck), "--out-dir", str(out / "exp")],
  "eval": lambda ck, out: ["eval", "--agent", str(ck), "--scenes", "env1", "--runs", "1", "--steps", "2", "--device", "cpu", "--out-root", str(out)],
  "finetune": lambda ck, out: [
    "finetune",
    "--checkpoint",
    str(ck),
    "--num-envs",
    "2",
    "--device",
    "cpu",
    "--log-root",
    str(out),
    "--iterations",
    "1",
  ],
  "demo": lambda ck, out: ["demo", "--checkpoint", str(ck), "--steps", "2", "--num-envs", "1", "--device", "cpu", "--out", str(out / "demo")],
  "train": lambda ck, out: [
    "train",
    "--resume",
    str(ck),
    "--num-envs",
    "2",
    "--device",
    "cpu",
    "--iterations",
    "1",
    "--env.slam",
    "toy",
    "--log-root",
    str(out),
  ],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_refuses_a_malicious_checkpoint(command: str, tmp_path: Path, capsys):
  path, target = _evil(tmp_path)
  out = tmp_path / "out"
  with pytest.raises((CheckpointError, SystemExit)) as e:
    main(COMMANDS[command](path, out))
  if isinstance(e.value, SystemExit):
    assert e.value.code == 2
    assert "model_1.pt" in capsys.readouterr().err
  else:
    assert "model_1.pt" in str(e.value)
  assert not target.exists(), f"{command} ran the checkpoint's payload"
  assert not out.exists() or not any(out.rglob("*")), f"{command} wrote {list(out.rglob('*'))}"
