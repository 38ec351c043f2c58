"""``FanOut``: one SlamBackend that feeds the same resets, scans and odometry to several backends."""

from __future__ import annotations

import time

import torch

from aslam.slam.protocol import SlamBackend

__all__ = ["FanOut"]


class FanOut:
  """Steps every backend of ``backends`` (name -> SlamBackend, all with the same num_envs) on the same
  inputs and returns the first one's outputs, so that an ``ActiveSlamEnv`` can drive several SLAMs at
  once (validation rollouts). After each ``step``: ``last[name]`` = that backend's (poses, covariances)
  and ``step_ms[name]`` = the wall milliseconds of its ``step`` call."""

  def __init__(self, backends: dict[str, SlamBackend]):
    if not backends:
      raise ValueError("FanOut needs at least one backend")
    self.backends = dict(backends)
    sizes = {name: b.num_envs for name, b in self.backends.items()}
    if len(set(sizes.values())) != 1:
      raise ValueError(f"FanOut: the backends disagree on num_envs: {sizes}")
    self.num_envs = next(iter(sizes.values()))
    self.last: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    self.step_ms: dict[str, float] = {}

  def reset(self, env_ids: torch.Tensor, poses: torch.Tensor) -> None:
    for b in self.backends.values():
      b.reset(env_ids, poses)

  def reset_masked(self, mask: torch.Tensor, poses: torch.Tensor) -> None:
    for b in self.backends.values():
      b.reset_masked(mask, poses)

  def step(self, scans: torch.Tensor, odometry: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    for name, b in self.backends.items():
      t0 = time.perf_counter()
      self.last[name] = b.step(scans, odometry)
      self.step_ms[name] = (time.perf_counter() - t0) * 1e3
    return next(iter(self.last.values()))

  def close(self) -> None:
    """Closes the backends that hold resources (GtsamSlam's worker processes)."""
    for b in self.backends.values():
      close = getattr(b, "close", None)
      if close is not None:
        close()
