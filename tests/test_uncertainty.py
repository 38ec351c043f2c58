"""U_t: the closed-form D-optimality against torch's slogdet, bad covariances, both normalizations."""

from __future__ import annotations

import math

import pytest
import torch

from aslam.uncertainty import EpisodeNormalizer, UncertaintyConfig, UncertaintySignal, d_optimality, log_d_optimality, u_fixed


def _random_spd(n: int, seed: int) -> torch.Tensor:
  g = torch.Generator().manual_seed(seed)
  a = torch.randn(n, 3, 3, generator=g, dtype=torch.float64)
  scale = torch.exp(torch.empty(n, 1, 1, dtype=torch.float64).uniform_(-9, 2, generator=g))
  return scale * (a @ a.transpose(-1, -2) + 1e-3 * torch.eye(3, dtype=torch.float64))


def test_closed_form_matches_slogdet():
  cov = _random_spd(500, 0)
  sign, logdet = torch.linalg.slogdet(cov)
  assert (sign > 0).all()
  torch.testing.assert_close(log_d_optimality(cov), logdet / 3.0, rtol=1e-9, atol=1e-9)
  # float32 input keeps its dtype; an asymmetric input is read through its symmetric part
  skew = torch.tensor([[0.0, 1e-3, 0.0], [-1e-3, 0.0, 2e-3], [0.0, -2e-3, 0.0]], dtype=torch.float64)
  c32 = (cov[:4] + skew).float()
  out = log_d_optimality(c32)
  assert out.dtype == torch.float32
  torch.testing.assert_close(out.double(), torch.linalg.slogdet(cov[:4])[1] / 3.0, rtol=1e-5, atol=1e-5)
  # diagonal: det^(1/3) is the geometric mean
  diag = torch.diag(torch.tensor([0.01, 0.04, 0.25]))
  assert d_optimality(diag).item() == pytest.approx((0.01 * 0.04 * 0.25) ** (1 / 3), rel=1e-6)


def test_non_pd_and_non_finite_are_very_uncertain():
  eye = torch.eye(3)
  bad = torch.stack(
    [
      -eye,  # negative definite: det < 0
      torch.diag(torch.tensor([-1.0, -1.0, 1.0])),  # det > 0 but indefinite (Sylvester catches it)
      torch.zeros(3, 3),  # singular
      torch.full((3, 3), float("nan")),
      torch.diag(torch.tensor([float("inf"), 1.0, 1.0])),
      eye,
    ]
  )
  out = log_d_optimality(bad)
  assert torch.isfinite(out).all()
  assert (out[:5] == 1e3).all()
  assert out[5].item() == pytest.approx(0.0, abs=1e-7)
  assert (u_fixed(bad)[:5] == 1.0).all()
  with pytest.raises(ValueError, match="3, 3"):
    log_d_optimality(torch.eye(2))


def test_fixed_and_episode_normalization():
  cfg = UncertaintyConfig()
  lo, hi = math.log(cfg.d_min), math.log(cfg.d_max)
  for d in (cfg.d_min, math.sqrt(cfg.d_min * cfg.d_max), cfg.d_max):
    cov = torch.eye(3) * d
    expect = (math.log(d) - lo) / (hi - lo)
    assert u_fixed(cov[None], cfg.d_min, cfg.d_max).item() == pytest.approx(expect, abs=1e-5)
  sig = UncertaintySignal(cfg, 2)
  assert sig(torch.stack([torch.eye(3) * 1e-6, torch.eye(3) * 10.0])).tolist() == [0.0, 1.0]

  # episode mode: the first step sits at 0 (lo = hi), a larger det then reads 1, a smaller 0
  norm = EpisodeNormalizer(1, decay=0.0)
  assert norm(torch.eye(3)[None] * 0.1).item() == 0.0
  assert norm(torch.eye(3)[None] * 0.2).item() == pytest.approx(1.0)
  assert norm(torch.eye(3)[None] * 0.05).item() == 0.0
  mid = norm(torch.eye(3)[None] * 0.1).item()
  assert mid == pytest.approx((3 * math.log(0.1) - 3 * math.log(0.05)) / (3 * math.log(0.2) - 3 * math.log(0.05)), rel=1e-5)
