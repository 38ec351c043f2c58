"""CPU graphs: BatchSim's and WarpSlam's step and reset, captured on the CPU at first use and replayed
(``SimConfig.capture_graph`` / ``SlamConfig.capture_graph``), give the same bits as every launch from
Python (capture_graph False) over steps with random commands, masked resets and collisions, for every
kind of world and option: one shared scene (mesh lidar), per-world layouts (brute force and the
primitive grid), domain randomization (sensor, odometry, actuation), MuJoCo-Warp's rays with and
without its BVH; and the SLAM fed the same scans."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from aslam.lidar import LidarConfig
from aslam.sim.layouts import LayoutPoolConfig
from aslam.sim.randomize import RandomizationConfig
from aslam.sim.sim import BatchSim, SimConfig
from aslam.slam import SlamConfig, WarpSlam

N = 3
STEPS = 30
RANDOM = RandomizationConfig(
  lidar_noise_sd=(0.0, 0.05),
  lidar_dropout=(0.0, 0.2),
  lidar_outlier=(0.0, 0.2),
  odom_noise_scale=(0.5, 2.0),
  wheel_slip=(-0.1, 0.1),
  latency=(0, 2),
  max_wheel_speed=(2.0, 6.0),
)
BANK = LayoutPoolConfig(count=4, spawn_per_layout=8)
CASES = {
  "env1": SimConfig(scene="env1"),
  "layouts": SimConfig(scene="procedural:train:4", layouts=BANK),
  "layouts_grid_randomized": SimConfig(
    scene="procedural:train:4", layouts=dataclasses.replace(BANK, lidar_grid=0.5), randomize=dataclasses.replace(RANDOM, sensor_beams=(40, 200))
  ),
  "env1_randomized": SimConfig(scene="env1", randomize=RANDOM),
  "mjwarp_rays_bvh": SimConfig(scene="env1", lidar=LidarConfig(backend="mjwarp")),
  "mjwarp_rays": SimConfig(scene="env1", lidar=LidarConfig(backend="mjwarp", mjwarp_bvh=False)),
}


def _commands(steps: int) -> np.ndarray:
  """(steps, N, 2) commands, fast enough to reach walls (collisions) within the run."""
  rng = np.random.default_rng(7)
  return np.stack([rng.uniform(-0.1, 0.26, (steps, N)), rng.uniform(-1.5, 1.5, (steps, N))], -1).astype(np.float32)


def _roll(cfg: SimConfig, capture: bool) -> tuple[BatchSim, dict[str, list[np.ndarray]]]:
  sim = BatchSim(dataclasses.replace(cfg, num_envs=N, device="cpu", seed=5, capture_graph=capture))
  out: dict[str, list[np.ndarray]] = {k: [] for k in ("ranges", "pose", "odom", "imu", "collided", "applied")}
  for k, cmd in enumerate(_commands(STEPS)):
    sim.step(torch.from_numpy(cmd))
    if k % 10 == 9:  # a masked reset of one world: the reset graph, and a new layout where there are layouts
      sim.reset(torch.tensor([k % N]))
    for name in out:
      out[name].append(getattr(sim, name).clone().numpy())
  return sim, out


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_captured_sim_matches_eager_bit_for_bit(case):
  eager_sim, eager = _roll(CASES[case], capture=False)
  graph_sim, graph = _roll(CASES[case], capture=True)
  assert eager_sim._step_graph is None and graph_sim._step_graph is not None and graph_sim._reset_graph is not None
  for name in eager:
    a, b = np.stack(eager[name]), np.stack(graph[name])
    assert np.array_equal(a, b, equal_nan=True), (case, name, np.argwhere(a != b)[:5])
  pose = np.stack(eager["pose"])
  assert np.abs(pose[-1] - pose[0]).max() > 0.05, "the robots did not move: the comparison tests nothing"


def test_captured_slam_matches_eager_bit_for_bit():
  sim, rec = _roll(CASES["env1"], capture=True)
  outs = []
  for capture in (False, True):
    slam = WarpSlam(SlamConfig(capture_graph=capture), N, sim.lidar.angles_np, sim.robot.lidar_pos, device="cpu")
    slam.reset(torch.arange(N), torch.from_numpy(rec["pose"][0]))
    o = []
    for ranges, odom in zip(rec["ranges"], rec["odom"]):
      pose, cov = slam.step(torch.from_numpy(ranges), torch.from_numpy(odom))
      o.append((pose.clone().numpy(), cov.clone().numpy(), slam.logodds.clone().numpy()))
    slam.reset(torch.tensor([1]), torch.zeros(1, 3))  # the reset graph
    o.append((slam.pose.clone().numpy(), slam.cov.clone().numpy(), slam.logodds.clone().numpy()))
    outs.append(o)
    assert (slam._step_graph is not None) == capture
  for k, (a, b) in enumerate(zip(*outs)):
    for x, y in zip(a, b):
      assert np.array_equal(x, y), k
  assert np.abs(outs[0][-2][0] - rec["pose"][0]).max() > 0.05
