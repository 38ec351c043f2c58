"""Closed loop over DDS on loopback: ``aslam sim ros2`` (env2, a fixed spawn) in one process,
``aslam ros2 explore`` (the shipped policy env1_uncertainty) in another, this test as a third
participant listening to /map. Within 200 control steps the robot moves, the map grows and no
contact happens. Every process is bounded in time and ended by its pid."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from aslam.ros2 import msgs as M
from aslam.ros2.convert import grid_values
from aslam.ros2.transport import LATCHED_QOS, CycloneTransport, loopback_config

ROOT = Path(__file__).resolve().parent.parent
SPAWN = ("-1.98", "-2.28", "2.69")
"""A fixed env2 spawn (drawn from the sim's spawn pool with seed 0) from which the shipped policy explores without contact."""
STEPS = 200


def _env(domain: int) -> dict[str, str]:
  env = {k: v for k, v in os.environ.items() if k not in ("CYCLONEDDS_URI", "ROS_DOMAIN_ID")}  # the loopback default applies
  env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
  return env


def _end(proc: subprocess.Popen) -> None:
  if proc.poll() is None:
    os.kill(proc.pid, signal.SIGTERM)
    try:
      proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
      os.kill(proc.pid, signal.SIGKILL)
      proc.wait(timeout=10)


@pytest.mark.slow
def test_sim_and_explorer_close_the_loop_on_loopback(tmp_path, warm_python):
  # both commands run in the warm Python (tests/warm_python.py): the SIGTERM below reaches the explorer
  # as it would reach `python -m aslam`
  domain = 100 + (os.getpid() + 37) % 100
  env = _env(domain)
  sim_out, exp_out = tmp_path / "sim.json", tmp_path / "explore.json"
  py = [*shlex.split(warm_python), "-m", "aslam"]
  sim_cmd = [*py, "sim", "ros2", "--scene", "env2", "--spawn", *SPAWN, "--steps", str(STEPS), "--wait-for-cmd", "--domain-id", str(domain)]
  sim_cmd += ["--summary-out", str(sim_out)]
  exp_cmd = [*py, "ros2", "explore", "--policy", "env1_uncertainty", "--duration", "80", "--domain-id", str(domain), "--stats-out", str(exp_out)]
  maps: list[int] = []
  tr = CycloneTransport(domain, loopback_config())
  tr.subscribe("/map", M.OccupancyGrid, LATCHED_QOS, lambda m: maps.append(int(np.count_nonzero(grid_values(m) >= 0))))
  procs = []
  try:
    procs.append(subprocess.Popen(sim_cmd, env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    procs.append(subprocess.Popen(exp_cmd, env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    sim, exp = procs
    try:
      sim_log, _ = sim.communicate(timeout=100)
    except subprocess.TimeoutExpired:
      raise AssertionError("aslam sim ros2 did not finish its steps in 100 s") from None
    assert sim.returncode == 0, sim_log[-3000:]
    os.kill(exp.pid, signal.SIGTERM)
    exp_log, _ = exp.communicate(timeout=20)
    assert exp.returncode == 0, exp_log[-3000:]
  finally:
    for p in procs:
      _end(p)
    time.sleep(0.2)
    tr.close()
  s = json.loads(sim_out.read_text())
  e = json.loads(exp_out.read_text())
  assert s["steps"] == STEPS and s["cmd_received"] > 0.8 * STEPS, s
  assert s["contacts"] == 0, f"contact in {s['contacts']} steps"
  traj = np.array(s["trajectory"])
  assert s["path_length"] > 1.5, f"the robot moved only {s['path_length']:.2f} m"
  assert np.hypot(*(traj[-1, :2] - traj[0, :2])) > 0.5
  assert e["slam_steps"] > 0.7 * STEPS and sum(e["dropped"].values()) == 0, e
  assert e["last_cmd"] == [0.0, 0.0], "SIGTERM ends with a zero Twist"
  assert len(maps) >= 5, f"{len(maps)} maps arrived over DDS"
  # maps[1]: after the first scans (a 10 m lidar already sees much of the maze); then at least 5 m^2 more
  assert maps[-1] - maps[1] >= 500, f"the map grew too little on the wire: {maps[:3]} ... {maps[-1]} known cells"
