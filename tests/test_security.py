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


# --- one error path: bad numbers, unknown names, unwritable outputs ---------------------------------

BLOCK = "blocker"  # a plain file: any output path under it cannot be created (even as root)

BAD_CASES = [
  (["train", "--steps-per-env", "0", "--device", "cpu"], "steps_per_env"),
  (["train", "--iterations", "0", "--device", "cpu"], "iterations"),
  (["train", "--bench", "-1", "--device", "cpu"], "--bench"),
  (["train", "--num-envs", "0", "--device", "cpu", "--env.slam", "toy"], "num_envs"),
  (["train", "--device", "cpu", "--env.slam", "toy", "--log-root", f"{BLOCK}/runs"], "not a folder"),
  (["bench", "--what", "nosuch"], "nosuch"),
  (["bench", "--reps", "0", "--device", "cpu"], "--reps"),
  (["bench", "--sizes", "0", "--device", "cpu"], "--sizes"),
  (["bench", "--slam-variants", "nosuch", "--device", "cpu"], "nosuch"),
  (["bench", "--out", f"{BLOCK}/b.json", "--device", "cpu"], "not a folder"),
  (["eval", "--runs", "0", "--device", "cpu"], "--runs"),
  (["eval", "--steps", "0", "--device", "cpu"], "--steps"),
  (["eval", "--curve-every", "0", "--device", "cpu"], "--curve-every"),
  (["eval", "--agent", "random", "--scenes", "nosuch", "--device", "cpu"], "nosuch"),
  (["eval", "--agent", "random", "--scenes", "env1", "--out-root", f"{BLOCK}/r", "--device", "cpu"], "not a folder"),
  (["validate", "--num-envs", "0", "--steps", "-5"], "--steps"),
  (["validate", "--envs", "0"], "--envs"),  # the old name is refused, naming it
  (["validate", "--out", f"{BLOCK}/v"], "not a folder"),
  (["play", "--checkpoint", "env1_uncertainty", "--steps", "0"], "--steps"),
  (["play", "--checkpoint", "env1_uncertainty", "--num-envs", "0"], "--num-envs"),
  (["play", "--checkpoint", "nosuch"], "nosuch"),
  (["play", "--checkpoint", "env1_uncertainty", "--out", f"{BLOCK}/p.png", "--device", "cpu"], "not a folder"),
  (["demo", "--steps", "0"], "--steps"),
  (["demo", "--num-envs", "0"], "--num-envs"),
  (["demo", "--out", f"{BLOCK}/d"], "not a folder"),
  (["export", "--checkpoint", "env1_uncertainty", "--opset", "3"], "--opset"),
  (["export", "--checkpoint", "env1_uncertainty", "--out-dir", f"{BLOCK}/e"], "not a folder"),
  (["export", "--checkpoint", "garbage.pt"], "garbage.pt"),
  (["finetune", "--checkpoint", "env1_uncertainty", "--num-envs", "0", "--device", "cpu"], "num_envs"),
  (["finetune", "--checkpoint", "env1_uncertainty", "--device", "cpu", "--log-root", f"{BLOCK}/ft"], "not a folder"),
  (["procgen", "--count", "0"], "--count"),
  # issue 25: numbers accepted silently, or failing after the run folder existed
  (["train", "--env.sim.lidar.fov", "nan", "--device", "cpu"], "fov"),
  (["train", "--env.sim.lidar.fov", "100", "--device", "cpu"], "fov"),
  (["train", "--env.sim.lidar.max-range", "inf", "--device", "cpu"], "max_range"),
  (["train", "--env.sim.control-dt", "nan", "--device", "cpu"], "control_dt"),
  (["train", "--env.sim.control-dt", "1e-300", "--device", "cpu"], "control_dt"),
  (["train", "--num-envs", "100000000", "--device", "cpu"], "num_envs"),
  (["train", "--env.warp-slam.grid-size", "100000", "100000", "--device", "cpu"], "grid_size"),
  (["eval", "--live-port", "-1"], "--live-port"),
  (["procgen", "--count", "1000000000"], "--count"),
  (["procgen", "--cfg.max-size", "2000", "2000"], "max_size"),
  (["procgen", "--cfg.max-size", "inf", "20"], "max_size"),
  (["procgen", "--cfg.corridor", "0.8", "nan"], "corridor"),
  (["plot-training", "nosuch_run"], "nosuch_run"),
  (["maze2mjcf", "nosuch.json", "--out-dir", "m"], "nosuch.json"),
  (["nosuchcommand"], "unknown command"),
]


@pytest.mark.parametrize(("args", "needle"), BAD_CASES, ids=[" ".join(a) for a, _ in BAD_CASES])
def test_bad_input_is_one_line_status_2_and_writes_nothing(args, needle, tmp_path: Path, monkeypatch, capsys):
  monkeypatch.chdir(tmp_path)
  (tmp_path / BLOCK).write_text("x")
  (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
  before = sorted(tmp_path.rglob("*"))
  with pytest.raises(SystemExit) as e:
    main(args)
  err = capsys.readouterr().err
  assert e.value.code == 2, err
  lines = [ln for ln in err.splitlines() if ln.startswith("aslam")]
  assert len(lines) == 1 and needle in lines[0], err
  assert "Traceback" not in err
  assert sorted(tmp_path.rglob("*")) == before, "a bad command left files or folders behind"


def test_debug_shows_the_traceback(tmp_path: Path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  with pytest.raises(ValueError, match="--reps"):
    main(["--debug", "bench", "--reps", "0", "--device", "cpu"])
  monkeypatch.setenv("ASLAM_DEBUG", "1")
  with pytest.raises(ValueError, match="--steps"):
    main(["demo", "--steps", "0"])


# --- outputs: never into the package, atomic, signal-safe --------------------------------------------


def test_export_of_a_shipped_policy_writes_under_results_not_the_package(tmp_path: Path, monkeypatch):
  from aslam.rl.export import export
  from aslam.scenes.registry import assets_dir

  monkeypatch.chdir(tmp_path)
  policies = assets_dir() / "policies"
  before = sorted(p.name for p in policies.rglob("*"))
  written = export("env1_uncertainty", onnx=False, torchscript=False)
  assert Path(written["slim"]).resolve() == (tmp_path / "results" / "export" / "env1_uncertainty" / "policy.pt").resolve()
  assert sorted(p.name for p in policies.rglob("*")) == before
  # a user's run folder keeps the export beside the checkpoint
  run = tmp_path / "runs" / "mine"
  run.mkdir(parents=True)
  (run / "model_3.pt").write_bytes((tmp_path / "results" / "export" / "env1_uncertainty" / "policy.pt").read_bytes())
  written = export(run, onnx=False, torchscript=False)
  assert Path(written["meta"]).parent == run / "exported"
  assert not [p for p in tmp_path.rglob(".*tmp*")]


_SLOW_EXPORT = """
import sys, time, torch
from pathlib import Path
flag = Path(sys.argv[1])
orig = torch.save
def slow_save(obj, f, *a, **k):  # the slim policy.pt is being written (after ONNX and TorchScript): signal the test, then hang
  orig(obj, f, *a, **k)
  flag.write_text(str(f))
  time.sleep(60)
torch.save = slow_save
from aslam.cli import main
main(["export", "--checkpoint", "env1_uncertainty", "--out-dir", sys.argv[2]])
"""


def _export_until_staged(tmp_path: Path, out: Path, py: list[str]):
  import subprocess
  import time

  flag = tmp_path / "staged.flag"
  flag.unlink(missing_ok=True)
  proc = subprocess.Popen([*py, "-c", _SLOW_EXPORT, str(flag), str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
  t0 = time.time()
  while not flag.exists():
    assert proc.poll() is None, proc.communicate()
    assert time.time() - t0 < 120, "export never reached policy.pt"
    time.sleep(0.05)
  assert Path(flag.read_text()).name.startswith(".policy.pt.tmp")
  return proc


@pytest.mark.slow
def test_sigterm_and_sigkill_during_export_leave_the_previous_export(tmp_path: Path, warm_python: str):
  """The interrupted exports run in the warm Python (tests/warm_python.py): SIGTERM reaches the export
  as it would reach `python -c`, and the client's SIGKILL is followed by a SIGKILL of the export."""
  import hashlib
  import re
  import shlex
  import signal

  import warm_python as wpy

  from aslam.rl.export import export

  out = tmp_path / "exp"
  export("env1_uncertainty", out_dir=out)
  digest = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir()}
  assert set(digest) == {"policy.onnx", "policy.ts.pt", "policy.pt", "policy.json"}

  def same() -> bool:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir()} == digest

  py = shlex.split(warm_python)

  proc = _export_until_staged(tmp_path, out, py)
  assert [p.name for p in out.iterdir() if p.name.startswith(".")], "nothing staged"
  proc.send_signal(signal.SIGTERM)
  _, err = proc.communicate(timeout=60)
  assert proc.returncode == 143, err.decode()
  assert same(), "SIGTERM changed the previous export or left staging files"
  # SIGKILL cannot clean up: the staging file stays, the next export removes it
  proc = _export_until_staged(tmp_path, out, py)
  writer = int(re.search(r"tmp(\d+)", Path((tmp_path / "staged.flag").read_text()).name).group(1))
  proc.kill()
  proc.wait(timeout=30)
  assert wpy.ended(writer), "the SIGKILLed export is still running"
  assert [p for p in out.iterdir() if p.name.startswith(".policy")], "expected a stale temporary after SIGKILL"
  export("env1_uncertainty", out_dir=out, onnx=False)
  assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_implausible_architecture_in_a_checkpoint_is_refused(tmp_path: Path):
  from aslam.rl.export import load_policy

  data = load_checkpoint(shipped_policies()["env1_uncertainty"])
  data["infos"]["config"]["policy"]["rnn_hidden_dim"] = 1 << 30  # would allocate ~10^19 bytes
  torch.save(data, tmp_path / "huge.pt")
  with pytest.raises(CheckpointError, match="huge.pt: its stored architecture is implausible"):
    load_policy(tmp_path / "huge.pt")


def test_clean_stale_tmp_removes_only_dead_writers(tmp_path: Path):
  import subprocess
  import sys

  from aslam.safety import clean_stale_tmp

  dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout.strip()
  (tmp_path / f".model_3.pt.tmp{dead}").write_text("half")
  (tmp_path / f".policy.onnx.tmp{os.getpid()}").write_text("being written by this process")
  (tmp_path / ".hidden_but_mine").write_text("keep")
  (tmp_path / "model_2.pt").write_text("keep")
  removed = clean_stale_tmp(tmp_path)
  assert [p.name for p in removed] == [f".model_3.pt.tmp{dead}"]
  assert sorted(p.name for p in tmp_path.iterdir()) == sorted([f".policy.onnx.tmp{os.getpid()}", ".hidden_but_mine", "model_2.pt"])
