"""Domain randomization: off by default, per world, drawn at reset, range checks."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from aslam.sim import BatchSim, SimConfig
from aslam.sim.randomize import RandomizationConfig


def test_out_of_range_settings_are_refused_with_a_clear_message():
  cases = [
    ({"lidar_noise_sd": (0.0, 2.0)}, "lidar_noise_sd"),
    ({"lidar_dropout": (0.2, 0.1)}, "lidar_dropout"),
    ({"latency": (0, 3)}, "latency"),
    ({"latency": (0.5, 1)}, "latency must be integers"),
    ({"sensor_beams": (8, 100)}, "sensor_beams"),
    ({"sensor_fov": (1.0, 7.0)}, "sensor_fov"),
    ({"wheel_slip": (-0.9, 0.0)}, "wheel_slip"),
    ({"max_wheel_speed": (0.0, 10.0)}, "max_wheel_speed"),
    ({"odom_noise_scale": (1.0, float("nan"))}, "odom_noise_scale"),
    ({"lidar_outlier": 0.1}, r"lidar_outlier must be a \(lo, hi\) pair"),
  ]
  for kw, needle in cases:
    with pytest.raises(ValueError, match=needle) as e:
      RandomizationConfig(**kw)
    assert "valid" in str(e.value) or "must be" in str(e.value)
  assert not RandomizationConfig().enabled


def _sim(n=4, scene="env1", **rand):
  return BatchSim(SimConfig(scene=scene, num_envs=n, device="cpu", seed=2, spawn_candidates=256, randomize=RandomizationConfig(**rand)))


@pytest.fixture(scope="module")
def plain():
  return _sim()


def test_off_by_default_is_bit_identical(plain):
  assert plain.randomizer is None
  poses = plain.pose.clone()
  other = _sim(lidar_noise_sd=(0.01, 0.01))  # noise re-made from the true distance with the nominal sd
  assert other.randomizer is not None
  assert torch.equal(other.pose, poses) and torch.equal(other.true_dist, plain.true_dist)
  # same statistics of the readings, a different draw
  err = (other.ranges - other.true_dist)[(other.true_dist > 0.2) & (other.true_dist < 9)]
  assert 0.005 < float(err.std()) < 0.02


def test_lidar_dropout_outlier_and_noise_per_world(plain):
  sim = _sim(n=8, lidar_noise_sd=(0.0, 0.1), lidar_dropout=(0.1, 0.3), lidar_outlier=(0.05, 0.1))
  p = sim.randomizer.param.numpy()
  assert np.unique(p[:, 0]).size == 8 and (p[:, 0] >= 0).all() and (p[:, 0] <= 0.1).all()
  for _ in range(3):
    sim.step(0.0, 0.0)
  r, t = sim.ranges.numpy(), sim.true_dist.numpy()
  inside = (t > 0.3) & (t < 9.0)
  drop = (r >= 10.0) & inside
  assert 0.05 < drop.mean() / inside.mean() < 0.4
  short = (r < t - 0.5) & inside
  assert short.any()
  assert np.allclose(sim.min_range.numpy(), r.min(1))


def test_sensor_beams_and_fov_resampled_to_policy_beams():
  sim = _sim(n=2, sensor_beams=(360, 360), sensor_fov=(math.radians(120), math.radians(120)))
  table = sim.lidar.angle_table.numpy()
  assert table.shape == (2, 128)
  nominal = sim.lidar.angles_np
  outside = np.abs(nominal) > math.radians(60) + math.radians(120) / 359 / 2
  assert np.isnan(table[:, outside]).all() and np.isfinite(table[:, ~outside]).all()
  step = math.radians(120) / 359
  k = (table[0, ~outside] + math.radians(60)) / step
  np.testing.assert_allclose(k, np.round(k), atol=1e-3)  # cast at the physical beams' angles
  assert np.abs(table[0, ~outside] - nominal[~outside]).max() <= step / 2 + 1e-6
  assert (sim.ranges.numpy()[:, outside] == 10.0).all() and (sim.true_dist.numpy()[:, outside] == -1).all()


def test_latency_and_wheel_limit_per_world():
  sim = _sim(n=4, latency=(2, 2), max_wheel_speed=(5.0, 5.0))
  start = sim.pose.clone()
  sim.step(0.3, 0.0)
  sim.step(0.3, 0.0)
  assert torch.allclose(sim.pose[:, :2], start[:, :2], atol=1e-3)  # the first two commands are still in the delay line
  sim.step(0.3, 0.0)
  v = sim.applied[:, 0]
  assert torch.allclose(v, torch.full_like(v, 5.0 * 0.033), atol=1e-4)  # 0.3 m/s cut to the 5 rad/s wheel limit
  # a reset empties the delay line of the reset world only
  sim.reset(torch.tensor([0]))
  sim.step(0.2, 0.0)
  assert float(sim.applied[0, 0]) == 0.0 and float(sim.applied[1, 0]) > 0.1


def test_wheel_slip_and_odometry_noise_scale():
  sim = _sim(n=4, wheel_slip=(0.2, 0.2), odom_noise_scale=(0.0, 0.0))
  for _ in range(3):
    sim.step(0.2, 0.3)
  torch.testing.assert_close(sim.odom, sim.odom_gt * 1.2, atol=1e-6, rtol=1e-5)


def test_randomization_redrawn_at_reset_for_reset_worlds_only():
  sim = _sim(n=4, lidar_noise_sd=(0.0, 0.2), latency=(0, 2))
  before = sim.randomizer.param.numpy().copy()
  sim.reset(torch.tensor([1, 2]))
  after = sim.randomizer.param.numpy()
  np.testing.assert_array_equal(after[[0, 3]], before[[0, 3]])
  assert not np.array_equal(after[[1, 2], 0], before[[1, 2], 0])
  assert set(np.unique(after[:, 7])) <= {0.0, 1.0, 2.0}
  same = dataclasses.replace(sim.cfg)
  twin = BatchSim(same)
  twin.reset(torch.tensor([1, 2]))
  np.testing.assert_array_equal(twin.randomizer.param.numpy(), after)
