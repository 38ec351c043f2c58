"""The map variant's observation: egocentric SLAM-map crops (aslam.env.map_obs) and its recurrent CNN model."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from aslam.env.map_obs import MapObsConfig, VisitedGrid, map_crops, map_crops_reference, map_shape


def _random_map(seed: int, n: int = 3, h: int = 60, w: int = 80):
  g = torch.Generator().manual_seed(seed)
  lo = torch.randn(n, h, w, generator=g) * 1.5
  vis = (torch.rand(n, h, w, generator=g) > 0.7).float()
  return lo, vis


@pytest.mark.parametrize("fine_ss,coarse_ss", [(1, 1), (2, 2), (1, 3)])
def test_crops_match_the_float64_reference(fine_ss, coarse_ss):
  cfg = MapObsConfig(size=12, fine_cell=0.17, coarse_cell=0.9, fine_supersample=fine_ss, coarse_supersample=coarse_ss)
  lo, vis = _random_map(fine_ss * 10 + coarse_ss)
  # one pose inside, one near the grid's corner (crops reach outside), one outside the grid
  pose = torch.tensor([[0.31, -0.22, 0.7], [-3.85, 2.9, 3.1], [6.0, -5.0, -2.2]])
  got = map_crops(lo, (-4.0, -3.0), 0.1, pose, cfg, vis)
  ref = map_crops_reference(lo, (-4.0, -3.0), 0.1, pose, cfg, vis)
  assert got.shape == (3, *map_shape(cfg)) and got.dtype == torch.uint8
  assert torch.equal(got, ref)


def test_crop_axes_ahead_is_up_left_is_left():
  """A wall block 1 m ahead of the robot (heading 60 degrees) lands in the top rows, middle columns; a
  free patch 1 m to its left lands in the left columns, middle rows; the rest is unknown."""
  res, h, w = 0.1, 80, 80
  lo = torch.zeros(1, h, w)
  th = math.radians(60)
  px, py = 4.0, 4.0

  def paint(dx, dy, value):
    x, y = px + math.cos(th) * dx - math.sin(th) * dy, py + math.sin(th) * dx + math.cos(th) * dy
    r, c = int(y / res), int(x / res)
    lo[0, r - 1 : r + 2, c - 1 : c + 2] = value

  paint(1.0, 0.0, 5.0)  # occupied, ahead
  paint(0.0, 1.0, -5.0)  # free, left
  cfg = MapObsConfig(size=16, fine_cell=0.2, fine_supersample=1, visited=False)
  crop = map_crops(lo, (0.0, 0.0), res, torch.tensor([[px, py, th]]), cfg)[0].float() / 255
  occ, free, unk = crop[1], crop[0], crop[2]
  # ahead 1.0 m = 5 cells of 0.2 m above the centre (row 8 - 5 - 1 = 2 .. 3), columns 7..8 (straight ahead)
  r_occ, c_occ = divmod(int(occ.argmax()), 16)
  assert r_occ in (2, 3) and c_occ in (7, 8)
  r_free, c_free = divmod(int(free.argmax()), 16)
  assert c_free in (2, 3) and r_free in (7, 8)
  assert unk.sum() > 0.9 * 16 * 16 - 10


def test_off_grid_is_unknown_and_unvisited():
  cfg = MapObsConfig(size=8)
  lo = torch.full((1, 10, 10), -5.0)  # all free
  vis = torch.ones(1, 10, 10)
  far = torch.tensor([[100.0, 100.0, 0.0]])
  crop = map_crops(lo, (0.0, 0.0), 0.1, far, cfg, vis)[0]
  nch = 4
  for s in range(2):
    assert int(crop[s * nch + 2].min()) == 255  # unknown everywhere
    assert int(crop[s * nch + 0].max()) == 0 and int(crop[s * nch + 3].max()) == 0


def test_visited_grid_marks_estimated_cells_and_resets():
  g = VisitedGrid(2, (20, 30), (-1.5, -1.0), 0.1, torch.device("cpu"))
  g.mark(torch.tensor([[0.05, 0.05, 0.0], [9.0, 9.0, 0.0]]))  # env 1 is off the grid: nothing marked
  assert g.cells[0, 10, 15] == 1.0 and float(g.cells[0].sum()) == 1.0 and float(g.cells[1].sum()) == 0.0
  g.mark(torch.tensor([[0.15, 0.05, 0.0], [0.0, 0.0, 0.0]]))
  assert float(g.cells[0].sum()) == 2.0 and float(g.cells[1].sum()) == 1.0
  g.reset(torch.tensor([True, False]))
  assert float(g.cells[0].sum()) == 0.0 and float(g.cells[1].sum()) == 1.0


def test_bad_arguments_are_refused():
  lo, vis = _random_map(0, n=2)
  with pytest.raises(ValueError, match="pose"):
    map_crops(lo, (0.0, 0.0), 0.1, torch.zeros(3, 3), MapObsConfig(), vis)
  with pytest.raises(ValueError, match="visited"):
    map_crops(lo, (0.0, 0.0), 0.1, torch.zeros(2, 3), MapObsConfig(), None)
  with pytest.raises(ValueError, match="size"):
    MapObsConfig(size=1000)
  with pytest.raises(ValueError, match="coarse_cell"):
    MapObsConfig(coarse_cell=float("nan"))


def _model(obs: TensorDict):
  from aslam.rl.models import MapRNNModel

  cnn = {"output_channels": [8, 8], "kernel_size": [3, 3], "stride": [2, 2], "activation": "elu"}
  groups = {"actor": ["policy", "map"]}
  return MapRNNModel(
    obs,
    groups,
    "actor",
    2,
    cnn_cfg=cnn,
    hidden_dims=[16],
    obs_normalization=True,
    rnn_type="gru",
    rnn_hidden_dim=12,
    distribution_cfg={"class_name": "GaussianDistribution", "init_std": 0.3, "std_type": "scalar"},
  )


def test_map_model_replays_a_sequence_like_its_rollout():
  """The recurrent mini-batch path (padded (T, B, ...) with masks, from a stored hidden state) gives the
  same actions as stepping the model one observation at a time."""
  torch.manual_seed(0)
  t_len, b = 5, 3
  seq = TensorDict(
    {"policy": torch.randn(t_len, b, 7), "map": torch.randint(0, 256, (t_len, b, 8, 16, 16), dtype=torch.uint8)}, batch_size=[t_len, b]
  )
  model = _model(seq[0])
  assert model.obs_dim == 7 and model.obs_groups_2d == ["map"] and model.cnn_latent_dim > 0
  model.update_normalization(TensorDict({"policy": seq["policy"].flatten(0, 1)}, batch_size=[t_len * b]))
  model.reset()
  with torch.no_grad():
    stepped = torch.stack([model(seq[t]) for t in range(t_len)])
    h0 = torch.zeros(1, b, 12)
    replayed = model(seq, masks=torch.ones(t_len, b, dtype=torch.bool), hidden_state=h0)
  assert replayed.shape == (t_len, b, 2)
  torch.testing.assert_close(replayed, stepped, rtol=1e-5, atol=1e-6)
  # the map matters: another map, same 1D observation, other actions
  other = seq.clone()
  other["map"] = 255 - other["map"]
  with torch.no_grad():
    changed = model(other, masks=torch.ones(t_len, b, dtype=torch.bool), hidden_state=h0)
  assert not torch.allclose(changed, replayed)
