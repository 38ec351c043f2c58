"""The CUDA-graph set-up of BatchSim and WarpSlam, run on the CPU with a recording stand-in for
the capture itself (CI has no GPU; this guards the capture sequence, which only runs on CUDA)."""

from __future__ import annotations

import torch

from aslam.sim import BatchSim, SimConfig
from aslam.slam import SlamConfig, WarpSlam
from aslam.warp_util import GraphRunner


def test_capture_sequences_use_the_shared_capture(monkeypatch):
  captured = []

  def fake_capture(self, impl):
    captured.append((type(self).__name__, impl.__name__))
    return None  # no graph: later runs stay eager, as on the CPU

  monkeypatch.setattr(GraphRunner, "_capture", fake_capture)
  # a subclass must not shadow the one-argument GraphRunner._capture (that broke every CUDA run once)
  assert BatchSim._capture is fake_capture and WarpSlam._capture is fake_capture

  sim = BatchSim(SimConfig(scene="env1", num_envs=2, device="cpu", capture_graph=False))
  slam = WarpSlam(SlamConfig(capture_graph=False), 2, sim.lidar.angles_np, sim.robot.lidar_pos, device="cpu")
  sim._capture_graphs()
  slam._capture_graphs()
  assert captured == [("BatchSim", "_step_impl"), ("BatchSim", "_reset_impl"), ("WarpSlam", "_reset_impl"), ("WarpSlam", "_step_impl")]
  # both still step after the set-up
  sim.step(torch.full((2,), 0.1), torch.zeros(2))
  pose, cov = slam.step(sim.ranges, sim.odom)
  assert torch.isfinite(pose).all() and torch.isfinite(cov).all()
