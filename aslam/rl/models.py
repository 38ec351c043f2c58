"""rsl-rl models with a sync-free episode reset of the recurrent state."""

from __future__ import annotations

import torch
from rsl_rl.models import MLPModel
from rsl_rl.models import RNNModel as _RNNModel
from rsl_rl.modules import HiddenState
from tensordict import TensorDict
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

__all__ = ["RNNModel"]


class RNNModel(_RNNModel):
  """rsl-rl's RNNModel whose ``reset(dones)`` zeroes the finished envs' states by a multiply,
  h <- h * (dones == 0), instead of boolean-mask indexing (which makes a host sync every step on
  CUDA). Same parameters and state dict as the parent.

  Inside ``aslam.rl.fast.FastPPO``'s sync-free update, ``_fast_unpad`` holds the mini-batch's
  unpadding index (and whether to run the GRU packed): the padded GRU output is then unpadded by
  an index gather instead of rsl-rl's boolean mask (same values, no host sync)."""

  _fast_unpad: dict | None = None

  def reset(self, dones: torch.Tensor | None = None, hidden_state: HiddenState = None) -> None:
    """Resets the recurrent state of all envs (dones None) or of those with dones != 0."""
    hs = self.rnn.hidden_state
    if dones is None or hidden_state is not None or hs is None:
      super().reset(dones, hidden_state)
      return
    ref = hs[0] if isinstance(hs, tuple) else hs
    keep = (dones.reshape(-1) == 0).to(ref.dtype).view(1, -1, 1)
    self.rnn.hidden_state = tuple(h * keep for h in hs) if isinstance(hs, tuple) else hs * keep

  def get_latent(self, obs: TensorDict, masks: torch.Tensor | None = None, hidden_state: HiddenState = None) -> torch.Tensor:
    fu = self._fast_unpad
    if masks is None or fu is None:
      return super().get_latent(obs, masks, hidden_state)
    if hidden_state is None:
      raise ValueError("Hidden states not passed to RNN module during policy update")
    x = MLPModel.get_latent(self, obs)  # concatenated, normalized (T, K, D)
    T = fu["T"]
    if fu["packed"]:
      out, _ = self.rnn.rnn(pack_padded_sequence(x, fu["lengths"], enforce_sorted=False), hidden_state)
      out, _ = pad_packed_sequence(out, total_length=T)
    else:
      out, _ = self.rnn.rnn(x, hidden_state)
    k = out.shape[1]
    flat = out.transpose(0, 1).reshape(k * T, out.shape[-1])
    index = fu["index"]
    return flat[index].view(index.numel() // T, T, -1).transpose(0, 1).squeeze(0)
