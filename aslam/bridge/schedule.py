"""The bridge's schedule and blend, and the bridged uncertainty signal.

    alpha_t  = min(1, t / T_bridge)                     (alpha_t = 1 for every t with ``abrupt``)
    U_bridge = alpha_t * U_new + (1 - alpha_t) * U_old   where U_new is valid for the env,
    U_bridge = U_old                                     where it is not (no result yet, a stale
                                                         result of the previous episode, a fault)

t counts environment steps since fine-tuning began (``BridgeConfig.count``): 'total' adds
num_envs per env.step (env-steps summed over envs), 'per_env' adds 1. The k-th env.step
(k = 0, 1, ...) uses t = k * num_envs ('total') or t = k ('per_env').

U_old and U_new come from the same function: two ``aslam.uncertainty.UncertaintySignal``
instances built from one ``UncertaintyConfig`` (two instances only because the per-episode
normalization keeps per-env state per source; in the fixed mode they are stateless).
"""

from __future__ import annotations

import torch

from aslam.uncertainty import UncertaintySignal

__all__ = ["bridge_alpha", "blend", "BridgeSchedule", "BridgedSignal"]


def bridge_alpha(t: float, t_bridge: float, abrupt: bool = False) -> float:
  """alpha_t = min(1, t / T_bridge) (1 with ``abrupt``); t < 0 is refused."""
  if t < 0:
    raise ValueError(f"t must be >= 0, got {t}")
  if abrupt:
    return 1.0
  return min(1.0, float(t) / float(t_bridge))


def blend(u_new: torch.Tensor, u_old: torch.Tensor, alpha: float, valid: torch.Tensor | None = None) -> torch.Tensor:
  """alpha * u_new + (1 - alpha) * u_old, and u_old where ``valid`` (bool, same shape) is false."""
  u = alpha * u_new + (1.0 - alpha) * u_old
  return u if valid is None else torch.where(valid, u, u_old)


class BridgeSchedule:
  """alpha of the current env step; ``advance()`` after each env.step.

  Args:
    t_bridge: T_bridge.
    num_envs: N (the step size of t in 'total' counting).
    count: 'total' or 'per_env' (module docstring).
    abrupt: alpha = 1 throughout.
    t0: t at the start (a resumed fine-tune continues the schedule).
  """

  def __init__(self, t_bridge: int, num_envs: int, count: str = "total", abrupt: bool = False, t0: int = 0):
    if count not in ("total", "per_env"):
      raise ValueError(f"count must be 'total' or 'per_env', got {count!r}")
    self.t_bridge = int(t_bridge)
    self.increment = int(num_envs) if count == "total" else 1
    self.abrupt = bool(abrupt)
    self.t = int(t0)
    """Environment steps (in the chosen counting) taken so far."""

  @property
  def alpha(self) -> float:
    return bridge_alpha(self.t, self.t_bridge, self.abrupt)

  def advance(self) -> None:
    self.t += self.increment


class BridgedSignal:
  """Drop-in for the env's ``UncertaintySignal``: ``signal(cov_old)`` returns U_bridge.

  Args:
    old: the signal of the SLAM the policy was trained on (the env's own).
    new: a second signal with the same UncertaintyConfig, for the external SLAM.
    schedule: gives alpha.
    source: returns (cov_new (N, 3, 3), valid (N,) bool) of the external SLAM for this step,
      both on the env's device (``AsyncExternalSlam.latest``).
    num_envs, device: N and the env's device.

  After each call: ``u_old``, ``u_new``, ``valid`` (N,) and ``alpha`` of that step.

  Episode normalization: ``reset(mask)`` restarts U_old's normalizer at once, and U_new's when the
  env's first valid external result of the new episode arrives (with lag 1 the first result after a
  reset still belongs to the previous episode and must not enter the new episode's min/max).
  """

  def __init__(
    self, old: UncertaintySignal, new: UncertaintySignal, schedule: BridgeSchedule, source, num_envs: int, device: torch.device | str = "cpu"
  ):
    if old.cfg != new.cfg:
      raise ValueError(f"U_old and U_new must share one UncertaintyConfig, got {old.cfg} and {new.cfg}")
    self.cfg = old.cfg
    self.old, self.new, self.schedule, self.source = old, new, schedule, source
    self.u_old = torch.zeros(num_envs, device=device)
    self.u_new = torch.zeros(num_envs, device=device)
    self.valid = torch.zeros(num_envs, dtype=torch.bool, device=device)
    self.alpha = schedule.alpha
    self._pending_new_reset = torch.ones(num_envs, dtype=torch.bool, device=device)
    """Envs whose U_new normalizer restarts at their next valid external result."""

  def reset(self, env_ids: torch.Tensor) -> None:
    """Restarts the episode normalization of ``env_ids`` (indices or an (N,) boolean mask)."""
    self.old.reset(env_ids)
    m = torch.as_tensor(env_ids, device=self._pending_new_reset.device)
    if m.dtype == torch.bool:
      self._pending_new_reset |= m
    else:
      self._pending_new_reset[m.long().reshape(-1)] = True

  def __call__(self, cov_old: torch.Tensor) -> torch.Tensor:
    u_old = self.old(cov_old)
    cov_new, valid = self.source()
    valid = valid.to(self._pending_new_reset.device)
    if self.cfg.mode != "fixed":
      self.new.reset(self._pending_new_reset & valid)
      self._pending_new_reset &= ~valid
    u_new = self.new(cov_new.to(u_old.device)).to(u_old.dtype)
    self.alpha = alpha = self.schedule.alpha
    self.u_old, self.u_new, self.valid = u_old, u_new, valid
    return blend(u_new, u_old, alpha, valid)
