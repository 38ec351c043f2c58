"""``aslam sim ros2``'s node in-process (MemoryTransport): a robot driven into a wall over /cmd_vel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aslam.ros2 import msgs as M
from aslam.ros2.sim_node import SimRobot, SimRos2Config
from aslam.ros2.transport import RELIABLE_QOS, MemoryTransport


@pytest.fixture(scope="module")
def env2_sim():
  """The sim ``aslam sim ros2 --scene env2`` builds (one world)."""
  import dataclasses

  from aslam.ros2.sim_node import sim_config
  from aslam.sim import BatchSim

  # the spawn is given; the overflow check every 10 steps instead of 50 (the old code raised at the first)
  return BatchSim(dataclasses.replace(sim_config("env2", seed=0, device="cpu"), spawn_candidates=64, overflow_check_every=10))


def _drive_into_the_north_wall(sim, steps: int) -> dict:
  tr = MemoryTransport()
  robot = SimRobot(SimRos2Config(transport="memory"), sim, tr, spawn=np.array([-0.34, 4.6, math.pi / 2]))
  cmd = tr.publisher("/cmd_vel", M.Twist, RELIABLE_QOS)
  for _ in range(steps):
    cmd.publish(M.Twist(linear=M.Vector3(x=0.4)))  # a ROS 2 user's first test: full speed ahead
    robot.step()
  return robot.summary()


@pytest.mark.slow
def test_cmd_vel_into_a_wall_keeps_the_simulator_running(env2_sim):
  """Issue 25: /cmd_vel at 0.4 m/s into env2's north wall made 12 contacts in a substep, more than the old
  8 slots, and the periodic overflow check killed the node. The robot now stays pressed against the
  wall and every step is published."""
  steps = 25
  s = _drive_into_the_north_wall(env2_sim, steps)
  assert s["steps"] == steps and s["contacts"] > 15
  assert s["end"][1] + 0.038 < 4.74 + 0.03, "the front face stays at the wall (inner face y = 4.74)"
  assert env2_sim.check() is None and env2_sim.max_contacts_seen >= 12


@pytest.mark.slow
def test_cmd_vel_into_a_wall_for_300_steps(env2_sim):
  """The issue's case at its length: 300 steps of 0.4 m/s into the wall (six periodic checks)."""
  s = _drive_into_the_north_wall(env2_sim, 300)
  assert s["steps"] == 300 and s["contacts"] > 150  # it bounces on the wall: in contact most steps, not all
  assert env2_sim.check() is None


def _sim_cli(args: list[str]) -> tuple[int, str]:
  import contextlib
  import io

  from aslam.cli import main

  err = io.StringIO()
  with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as e:
    main(["sim", "ros2", "--transport", "memory", *args])
  return e.value.code, err.getvalue()


@pytest.mark.parametrize(
  ("args", "needle"),
  [
    (["--spawn", "nan", "nan", "nan"], "--spawn"),
    (["--spawn", "0", "inf", "0"], "--spawn"),
    (["--steps", "-1"], "--steps"),
    (["--steps", "0"], "--steps"),
    (["--realtime-factor", "1e-300"], "realtime_factor"),
    (["--cmd-timeout", "inf"], "cmd_timeout"),
  ],
)
def test_bad_numbers_give_one_line_before_anything_runs(args, needle):
  """Issue 25 (low): ``sim ros2 --spawn nan nan nan`` was accepted, ``--steps -1`` gave rc 0, a rate of 1e-300 a traceback."""
  code, err = _sim_cli(args)
  assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err


def test_summary_out_is_checked_before_the_run(tmp_path):
  """Issue 25 (low): ``--summary-out`` was checked only after the run (and written in place)."""
  blocker = tmp_path / "file"
  blocker.write_text("x")
  code, err = _sim_cli(["--steps", "1", "--summary-out", str(blocker / "summary.json")])
  assert code == 2 and "--summary-out" in err and len(err.strip().splitlines()) == 1, err
