"""rsl-rl models with a sync-free episode reset of the recurrent state."""

from __future__ import annotations

import torch
from rsl_rl.models import RNNModel as _RNNModel
from rsl_rl.modules import HiddenState

__all__ = ["RNNModel"]


class RNNModel(_RNNModel):
  """rsl-rl's RNNModel whose ``reset(dones)`` zeroes the finished envs' states by a multiply,
  h <- h * (dones == 0), instead of boolean-mask indexing (which makes a host sync every step on
  CUDA). Same parameters and state dict as the parent."""

  def reset(self, dones: torch.Tensor | None = None, hidden_state: HiddenState = None) -> None:
    """Resets the recurrent state of all envs (dones None) or of those with dones != 0."""
    hs = self.rnn.hidden_state
    if dones is None or hidden_state is not None or hs is None:
      super().reset(dones, hidden_state)
      return
    ref = hs[0] if isinstance(hs, tuple) else hs
    keep = (dones.reshape(-1) == 0).to(ref.dtype).view(1, -1, 1)
    self.rnn.hidden_state = tuple(h * keep for h in hs) if isinstance(hs, tuple) else hs * keep
