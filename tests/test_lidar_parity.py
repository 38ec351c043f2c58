"""The lidar's readings do not change: recorded readings of every kind of world and option.

``tests/data/lidar_parity.npz`` holds the true distances, readings and minimum readings of a few
scans per case, recorded before the three ray kernels (aslam.lidar, aslam.sim.layouts,
aslam.sim.randomize) were merged into one; the test replays each case and asks for the same bits.
Cases: the shared BVH of a scene of every geom type the mesh backend casts (box, cylinder, sphere,
capsule, ellipsoid, mesh, height field, wall plane), per-world layouts cast by brute force and
through the primitive grid, each with and without domain randomization (noise, dropout, outliers,
resampled beams and field of view), over scans with a masked world and varied scan counters.
No MJWarp model is built (the lidars are made directly; the layouts' physics arrays are
stand-ins), so the test is cheap. Record again (only for an intended change of the readings) with
``python tests/test_lidar_parity.py --record``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
import warp as wp

from aslam.lidar import Lidar, LidarConfig
from aslam.sim.randomize import RandomizationConfig, Randomizer
from aslam.sim.sim import SimConfig

FIXTURE = Path(__file__).parent / "data" / "lidar_parity.npz"
MOUNT = (-0.032, 0.0, 0.182)
NW = 6
SCANS = 3

SCENE = """<mujoco model="every_geom">
  <asset>
    <hfield name="hill" nrow="4" ncol="4" size="0.6 0.6 0.4 0.1" elevation="0 0 0 0 0 1 1 0 0 1 1 0 0 0 0 0"/>
    <mesh name="wedge" vertex="0 0 0  0.6 0 0  0 0.5 0  0 0 0.5  0.6 0 0.5  0 0.5 0.5"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1"/>
    <geom name="east" type="plane" size="0 0 1" pos="3 0 0" zaxis="-1 0 0"/>
    <geom name="box" type="box" pos="1 1 0.25" size="0.3 0.2 0.25" euler="0 0 0.4"/>
    <geom name="cyl" type="cylinder" pos="-1 1 0.25" size="0.2 0.25"/>
    <geom name="ball" type="sphere" pos="-1.5 -1 0.2" size="0.25"/>
    <geom name="caps" type="capsule" pos="0 -1.6 0.2" size="0.1 0.6" euler="1.5708 0 0.3"/>
    <geom name="egg" type="ellipsoid" pos="1.2 -1 0.2" size="0.3 0.15 0.2"/>
    <geom name="wedge" type="mesh" mesh="wedge" pos="-2.2 0.2 0"/>
    <geom name="hill" type="hfield" hfield="hill" pos="0.2 2.2 0"/>
  </worldbody>
</mujoco>"""

RANDOM = RandomizationConfig(
  lidar_noise_sd=(0.0, 0.05), lidar_dropout=(0.0, 0.2), lidar_outlier=(0.0, 0.2), sensor_beams=(40, 200), sensor_fov=(2.0, 4.0)
)
RANDOM_NOISE = RandomizationConfig(lidar_noise_sd=(0.0, 0.05), lidar_dropout=(0.0, 0.2), lidar_outlier=(0.0, 0.2))
"""What the mjwarp backend can randomize (not the beams: it casts the nominal angles)."""
LIDAR = LidarConfig(n_beams=64, noise_sd=0.02, max_range=4.0)


def _plan(rng: np.random.Generator, poses_for) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
  """(poses (N, 3), mask (N,), counter (N,)) of each scan: the second scan leaves world 1 out."""
  out = []
  for s in range(SCANS):
    mask = np.ones(NW, dtype=np.int32)
    if s == 1:
      mask[1] = 0
    out.append((poses_for(rng).astype(np.float32), mask, (s * 7 + np.arange(NW) * 3).astype(np.int32)))
  return out


def _run(lidar, randomizer, plan) -> dict[str, np.ndarray]:
  """Scans as BatchSim does: at a reset the randomizer draws, then the lidar scans."""
  rec = {"true": [], "ranges": [], "min": []}
  for poses, mask, counter in plan:
    qpos = wp.array(poses, dtype=float, device="cpu")
    m, c = wp.array(mask, dtype=int, device="cpu"), wp.array(counter, dtype=int, device="cpu")
    if randomizer is not None:
      randomizer.draw(m, c)
    lidar.scan(qpos, m, c)
    rec["true"].append(lidar.true_dist.numpy().copy())
    rec["ranges"].append(lidar.ranges.numpy().copy())
    rec["min"].append(lidar.min_range.numpy().copy())
  return {k: np.stack(v) for k, v in rec.items()}


def _mesh_case(randomize: RandomizationConfig | None) -> dict[str, np.ndarray]:
  mjm = mujoco.MjModel.from_xml_string(SCENE)
  lidar = Lidar(LIDAR, mjm, NW, (0, 1, 2), MOUNT, -1, "cpu", seed=11)
  rz = Randomizer(randomize, SimConfig(lidar=LIDAR), lidar, NW, "cpu", 11) if randomize else None
  rng = np.random.default_rng(1)
  return _run(lidar, rz, _plan(rng, lambda r: np.stack([r.uniform(-2.5, 2.5, NW), r.uniform(-2.5, 2.5, NW), r.uniform(-np.pi, np.pi, NW)], 1)))


def _mjwarp_case(bvh: bool, randomize: RandomizationConfig | None) -> dict[str, np.ndarray]:
  import mujoco_warp as mjw

  mjm = mujoco.MjModel.from_xml_string(SCENE)
  with wp.ScopedDevice("cpu"):
    m = mjw.put_model(mjm)
    d = mjw.make_data(mjm, nworld=NW)
    mjw.forward(m, d)
    cfg = LidarConfig(n_beams=LIDAR.n_beams, noise_sd=LIDAR.noise_sd, max_range=LIDAR.max_range, backend="mjwarp", mjwarp_bvh=bvh)
    lidar = Lidar(cfg, mjm, NW, (0, 1, 2), MOUNT, -1, "cpu", seed=11, m=m, d=d)
    rz = Randomizer(randomize, SimConfig(lidar=cfg), lidar, NW, "cpu", 11) if randomize else None
    rng = np.random.default_rng(1)
    return _run(lidar, rz, _plan(rng, lambda r: np.stack([r.uniform(-2.5, 2.5, NW), r.uniform(-2.5, 2.5, NW), r.uniform(-np.pi, np.pi, NW)], 1)))


def _pool_case(grid: float, randomize: RandomizationConfig | None) -> dict[str, np.ndarray]:
  import torch

  from aslam.sim import layouts as L

  cfg = L.LayoutPoolConfig(lidar_grid=grid, workers=1)
  bank = L.bank_from_scene("procedural:train:3", cfg)
  bank.spawn = L.spawn_pools(bank.layouts, 16, 0.3, MOUNT, seed=4, workers=1)
  K, n = bank.num_slots, NW
  stand_in = SimpleNamespace(
    geom_xpos=wp.zeros((n, K), dtype=wp.vec3, device="cpu"),
    geom_xmat=wp.zeros((n, K), dtype=wp.mat33, device="cpu"),
    geom_size=wp.zeros((n, K), dtype=wp.vec3, device="cpu"),
    geom_aabb=wp.zeros((n, K, 2), dtype=wp.vec3, device="cpu"),
    geom_rbound=wp.zeros((n, K), dtype=float, device="cpu"),
  )
  P = len(L.PROTOS)
  layouts = L.WorldLayouts(bank, cfg, np.arange(K), np.zeros((P, 3)), np.tile(np.eye(3), (P, 1, 1)), stand_in, stand_in, n, "cpu", seed=4)
  ids = np.arange(n) % len(bank.names)
  layouts.assign(torch.as_tensor(ids))
  layouts.apply(wp.ones(n, dtype=int, device="cpu"))
  lidar = Lidar(LIDAR, None, n, (0, 1, 2), MOUNT, -1, "cpu", seed=11, scene=layouts.lidar_scene(MOUNT[2]))
  rz = Randomizer(randomize, SimConfig(lidar=LIDAR), lidar, n, "cpu", 11) if randomize else None
  rng = np.random.default_rng(2)
  return _run(lidar, rz, _plan(rng, lambda r: bank.spawn[ids, r.integers(0, 16, n)]))


CASES = {
  "mesh": lambda: _mesh_case(None),
  "mesh_randomized": lambda: _mesh_case(RANDOM),
  "pool": lambda: _pool_case(0.0, None),
  "pool_randomized": lambda: _pool_case(0.0, RANDOM),
  "grid": lambda: _pool_case(1.0, None),
  "grid_randomized": lambda: _pool_case(1.0, RANDOM),
  "mjwarp": lambda: _mjwarp_case(True, None),
  "mjwarp_randomized": lambda: _mjwarp_case(False, RANDOM_NOISE),
}


@pytest.fixture(scope="module")
def recorded() -> dict[str, np.ndarray]:
  with np.load(FIXTURE) as z:
    return dict(z)


@pytest.mark.parametrize("case", sorted(CASES))
def test_readings_bit_identical_to_the_recorded_ones(case, recorded):
  got = CASES[case]()
  for key, value in got.items():
    want = recorded[f"{case}/{key}"]
    assert value.shape == want.shape
    np.testing.assert_array_equal(value, want, err_msg=f"{case}: {key}")
  # the cases see what they are meant to: returns, no-returns, and (randomized) beams outside the field of view
  t = got["true"]
  assert (t > 0).any() and (t == -1).any()


def test_the_cases_cover_what_they_claim(recorded):
  """The fixture exercises noise, dropout, outliers and masked worlds (so a parity pass means something)."""
  for case in CASES:
    t, r = recorded[f"{case}/true"], recorded[f"{case}/ranges"]
    np.testing.assert_array_equal(r[1, 1], r[0, 1])  # world 1, masked out of scan 1, keeps its scan 0
    np.testing.assert_array_equal(t[1, 1], t[0, 1])
    assert not np.array_equal(t[2, 1], t[0, 1])  # and moves on in scan 2
    hit = (t > 0.2) & (t < LIDAR.max_range - 0.2)
    assert (r[hit] != np.round(t[hit] / LIDAR.resolution) * LIDAR.resolution).any()  # noisy
  r, t = recorded["mesh_randomized/ranges"], recorded["mesh_randomized/true"]
  inside = (t > 0.3) & (t < LIDAR.max_range - 0.3)
  assert (r[inside] >= LIDAR.max_range).any() and (r[inside] < t[inside] - 0.3).any()  # dropouts and outliers


if __name__ == "__main__" and "--record" in sys.argv:
  wp.config.log_level = wp.LOG_WARNING
  FIXTURE.parent.mkdir(exist_ok=True)
  only = [a for a in sys.argv[1:] if a in CASES]
  out = {}
  if only and FIXTURE.exists():
    with np.load(FIXTURE) as z:
      out = dict(z)
  out.update({f"{case}/{k}": v for case, fn in CASES.items() if not only or case in only for k, v in fn().items()})
  np.savez_compressed(FIXTURE, **out)
  print(f"wrote {FIXTURE} ({FIXTURE.stat().st_size} bytes): {sorted(out)}")
