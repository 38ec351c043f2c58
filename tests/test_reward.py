"""Reward terms against hand-computed values, and the visited-cell table (CPU)."""

from __future__ import annotations

import math

import pytest
import torch

from aslam.env.visited import VisitedCells
from aslam.reward import (
  RewardConfig,
  abs_penalty,
  cell_increment,
  compute_reward,
  delta_reward,
  hug_factor,
  intrinsic_factor,
)

CFG = RewardConfig()  # lambda_col 500, lambda_explore 3, T 2048, U_hi 0.7, kappa 0.05, lambda_abs 0.2, lambda_delta 1.5, k 2
T = lambda *v: torch.tensor(v, dtype=torch.float32)
B = lambda *v: torch.tensor(v, dtype=torch.bool)


def _reward(dcells, u_prev, u, d_min, collided=False, use_u=True, cfg=CFG):
  r, terms = compute_reward(cfg, T(dcells), T(u_prev), T(u), T(d_min), B(collided), use_u)
  return float(r[0]), {k: float(v[0]) for k, v in terms.items()}


def test_new_cell_far_from_walls_with_falling_u():
  # U_prev 0.35, U 0.34, d_min 1.0 (alpha 1), new cell (dcells 1)
  # c = ((0.7 - 0.35) / 0.7)^2 = 0.25; iota = 0.01 / 0.05 = 0.2; I = 0.25 + 0.75 * 0.2 = 0.4
  # R_explore* = 3 * 1 * 0.4 * 1 = 1.2
  # R_abs = 0.2 * e^0.7 * 0.35 = 0.2 * 2.0137527 * 0.35 = 0.1409627
  # R_delta* = 1.5 * e^0.7 * 0.01 * 1 = 0.0302063 (U fell: times alpha = 1)
  # R = 1.2 - 0.1409627 + 0.0302063 = 1.0892436
  r, t = _reward(1.0, 0.35, 0.34, 1.0)
  assert t["explore"] == pytest.approx(1.2, abs=1e-5)
  assert t["abs"] == pytest.approx(-0.1409627, abs=1e-5)
  assert t["delta"] == pytest.approx(0.0302063, abs=1e-5)
  assert t["collision"] == 0.0 and t["clip"] == 0.0
  assert r == pytest.approx(1.0892436, abs=1e-5)


def test_near_wall_scales_explore_and_falling_delta_only():
  # d_min 0.45: alpha = (0.45 - 0.3) / (0.5 - 0.3) = 0.75
  # same U as above: R_explore* = 1.2 * 0.75 = 0.9; R_delta* = 0.0302063 * 0.75 = 0.0226547
  # R = 0.9 - 0.1409627 + 0.0226547 = 0.781692
  r, t = _reward(1.0, 0.35, 0.34, 0.45)
  assert t["explore"] == pytest.approx(0.9, abs=1e-5)
  assert t["delta"] == pytest.approx(0.0226547, abs=1e-5)
  assert r == pytest.approx(0.781692, abs=1e-5)
  # U rising near the wall: R_delta = 1.5 * e^0.7 * (0.35 - 0.40) = -0.1510315, NOT scaled by alpha
  _, t = _reward(0.0, 0.35, 0.40, 0.45)
  assert t["delta"] == pytest.approx(-0.1510315, abs=1e-5)
  # at or below d_crash nothing is earned from exploration
  _, t = _reward(1.0, 0.35, 0.34, 0.3)
  assert t["explore"] == 0.0 and t["delta"] == 0.0
  # alpha at 0.29, 0.3, 0.4, 0.5, 0.7 m: 0, 0, 0.5, 1, 1
  assert hug_factor(T(0.29, 0.3, 0.4, 0.5, 0.7), 0.3, 0.5).tolist() == pytest.approx([0.0, 0.0, 0.5, 1.0, 1.0], abs=1e-6)


def test_u_rising_above_u_hi_blocks_exploration():
  # U_prev 0.8 > U_hi: c = clip(-0.1 / 0.7, 0, 1)^2 = 0; U rises so iota = 0: I = 0, R_explore = 0
  # R_abs = 0.2 * e^1.6 * 0.8 = 0.2 * 4.9530324 * 0.8 = 0.7924852
  # R_delta = 1.5 * e^1.6 * (0.8 - 0.85) = -0.3714774 (rising: unscaled)
  r, t = _reward(1.0, 0.8, 0.85, 1.0)
  assert t["explore"] == 0.0
  assert t["abs"] == pytest.approx(-0.7924852, abs=1e-5)
  assert t["delta"] == pytest.approx(-0.3714774, abs=1e-5)
  assert r == pytest.approx(-1.1639626, abs=1e-5)


def test_u_falling_around_u_hi_restores_exploration():
  # U_prev 0.72 > U_hi (c = 0), U 0.69: iota = 0.03 / 0.05 = 0.6 -> I = 0.6; R_explore = 3 * 0.6 = 1.8
  # R_abs = 0.2 * e^1.44 * 0.72 = 0.2 * 4.2206958 * 0.72 = 0.6077802
  # R_delta = 1.5 * e^1.44 * 0.03 = 0.1899313
  r, t = _reward(1.0, 0.72, 0.69, 1.0)
  assert t["explore"] == pytest.approx(1.8, abs=1e-5)
  assert t["abs"] == pytest.approx(-0.6077802, abs=1e-5)
  assert t["delta"] == pytest.approx(0.1899313, abs=1e-5)
  # just below U_hi: U_prev 0.65, U 0.66: c = (0.05 / 0.7)^2 = 0.0051020, iota = 0 -> I = 0.0051020
  assert float(intrinsic_factor(T(0.65), T(0.66), 0.7, 0.05)[0]) == pytest.approx(0.0051020, abs=1e-6)
  # a big drop saturates iota at 1: I = 1 whatever c
  assert float(intrinsic_factor(T(0.9), T(0.5), 0.7, 0.05)[0]) == pytest.approx(1.0)


def test_revisit_increment_and_exploratory_variant():
  # revisit after 1024 steps: dcells = 0.5 * 1024 / 2048 = 0.25; far beyond T: capped at 0.5
  d = cell_increment(B(False, False, False, True), B(True, True, False, True), torch.tensor([1024, 10_000, 5, 0]), 2048, 0.5)
  assert d.tolist() == pytest.approx([0.25, 0.5, 0.0, 1.0])
  # exploratory: I = 1, no U terms: R = 3 * 0.25 * 1 = 0.75 even with U rising far above U_hi
  r, t = _reward(0.25, 0.9, 0.95, 1.0, use_u=False)
  assert r == pytest.approx(0.75, abs=1e-6)
  assert t["abs"] == 0.0 and t["delta"] == 0.0


def test_collision_and_clip():
  # collision: only the penalty, however good the rest
  r, t = _reward(1.0, 0.0, 0.0, 1.0, collided=True)
  assert r == -500.0 and t["collision"] == -500.0 and t["explore"] == 0.0 and t["abs"] == 0.0
  # clip_collision: the penalty is clipped to -100 too
  r, t = _reward(1.0, 0.0, 0.0, 1.0, collided=True, cfg=RewardConfig(clip_collision=True))
  assert r == -100.0 and t["clip"] == 400.0
  # shaped reward is clipped: lambda_explore 1000 * dcells 1 * I 1 = 1000 -> 100, clip term -900
  r, t = _reward(1.0, 0.0, 0.0, 1.0, cfg=RewardConfig(explore_scale=1000.0))
  assert r == 100.0 and t["clip"] == pytest.approx(-900.0)
  assert sum(t.values()) == pytest.approx(r)
  # the exponent factor is configurable: k = 1 (paper text): R_abs = 0.2 * e^0.5 * 0.5 = 0.1648721
  assert float(abs_penalty(T(0.5), 0.2, 1.0)[0]) == pytest.approx(0.1648721, abs=1e-6)
  assert float(delta_reward(T(0.5), T(0.4), T(0.5), 1.5, 1.0)[0]) == pytest.approx(0.5 * 1.5 * math.exp(0.5) * 0.1, abs=1e-6)


def test_visited_cells_new_stay_revisit_unbounded_and_overflow():
  v = VisitedCells(2, 0.1, "cpu", capacity=8, max_probes=8)
  P = lambda a, b: torch.tensor([a, b], dtype=torch.float32)
  # env 0 spawns in cell (0, 0); env 1 far out at x = -1000.05 m (cell -10001, 30)
  v.reset(torch.tensor([True, True]), P((0.05, 0.05), (-1000.05, 3.05)))
  assert v.count.tolist() == [1, 1]
  steps = [
    # (env0 xy, env1 xy): expected (is_new, entered, age) per env
    (((0.15, 0.05), (-1000.05, 3.06)), [(True, True, 0), (False, False, 1)]),  # t1: new cell / stay
    (((0.15, 0.06), (-1000.15, 3.05)), [(False, False, 1), (True, True, 0)]),  # t2: stay / new
    (((0.05, 0.05), (-1000.05, 3.05)), [(False, True, 3), (False, True, 2)]),  # t3: back to spawn cell (last at t0 / t1)
  ]
  for pos, expected in steps:
    v.update(P(*pos))
    got = list(zip(v.is_new.tolist(), v.entered.tolist(), v.age.tolist()))
    assert got == expected
  assert v.count.tolist() == [2, 2]
  # dcells of the revisit at t3: env0 0.5 * 3 / 2048
  d = cell_increment(v.is_new, v.entered, v.age, 2048, 0.5)
  assert float(d[0]) == pytest.approx(0.5 * 3 / 2048)
  # fill env 0's 8 slots, then the 9th distinct cell overflows: no reward, counted
  for k in range(6):
    v.update(P((0.05 + 0.1 * (k + 2), 0.05), (-1000.05, 3.05)))
  assert int(v.count[0]) == 8 and int(v.overflow[0]) == 0
  v.update(P((5.05, 0.05), (-1000.05, 3.05)))
  assert not bool(v.is_new[0]) and not bool(v.entered[0]) and int(v.overflow[0]) == 1
  # a reset clears only the masked env
  v.reset(torch.tensor([True, False]), P((0.05, 0.05), (0.0, 0.0)))
  assert v.count.tolist() == [1, 2] and v.overflow.tolist() == [0, 0]
