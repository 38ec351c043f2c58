"""rsl-rl models with a sync-free episode reset of the recurrent state."""

from __future__ import annotations

import torch
from rsl_rl.models import MLPModel
from rsl_rl.models import RNNModel as _RNNModel
from rsl_rl.modules import CNN, RNN, HiddenState
from tensordict import TensorDict
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

__all__ = ["MapRNNModel", "RNNModel"]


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


class MapRNNModel(RNNModel):
  """The ``map`` variant's recurrent model: a CNN encoder of the 2D observation groups (the
  egocentric map crops, ``aslam.env.map_obs``: (B, C, H, W) uint8, 255 = 1) whose flattened output is
  concatenated with the normalized 1D groups (ranges, yaw, U) and fed to the GRU, then the MLP head:

      z = [normalize(obs_1d), CNN(map / 255)]      y, h' = GRU(z, h)      out = MLP(y)

  rsl-rl's own ``CNN`` module is the encoder (one per 2D group); everything else (distribution,
  hidden state handling, the sync-free reset) is ``RNNModel``'s. Rollout observations come as (B, ...)
  and the recurrent mini-batches of the PPO update as padded (T, B, ...): the encoder runs on the
  flattened leading dimensions. ``obs_dim`` is the 1D size (the observation normalizer's)."""

  def __init__(self, obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str, output_dim: int, cnn_cfg: dict | None = None, **kwargs):
    super().__init__(obs, obs_groups, obs_set, output_dim, **kwargs)
    if not self.obs_groups_2d:
      raise ValueError(f"MapRNNModel needs a 2D observation group (C, H, W) in {obs_groups[obs_set]}; use RNNModel")
    cfg = dict(cnn_cfg or {"output_channels": [16, 32, 32], "kernel_size": [5, 3, 3], "stride": [2, 2, 2], "activation": "elu"})
    self.cnns = torch.nn.ModuleDict(
      {g: CNN(input_dim=tuple(dims), input_channels=ch, **cfg) for g, dims, ch in zip(self.obs_groups_2d, self.obs_dims_2d, self.obs_channels_2d)}
    )
    self.cnn_latent_dim = sum(int(c.output_dim) for c in self.cnns.values())
    self.rnn = RNN(
      self.obs_dim + self.cnn_latent_dim, kwargs.get("rnn_hidden_dim", 256), kwargs.get("rnn_num_layers", 1), kwargs.get("rnn_type", "lstm")
    )

  def _get_obs_dim(self, obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str) -> tuple[list[str], int]:
    """1D groups (B, D) for the normalizer and the GRU input; 2D groups (B, C, H, W) for the encoder."""
    groups_1d, dim_1d = [], 0
    self.obs_groups_2d, self.obs_dims_2d, self.obs_channels_2d = [], [], []
    for g in obs_groups[obs_set]:
      shape = obs[g].shape
      if len(shape) == 4:
        self.obs_groups_2d.append(g)
        self.obs_dims_2d.append((int(shape[2]), int(shape[3])))
        self.obs_channels_2d.append(int(shape[1]))
      elif len(shape) == 2:
        groups_1d.append(g)
        dim_1d += int(shape[-1])
      else:
        raise ValueError(f"observation group {g!r} has shape {tuple(shape)}: expected (B, D) or (B, C, H, W)")
    return groups_1d, dim_1d

  def encode_maps(self, obs: TensorDict) -> torch.Tensor:
    """(..., cnn_latent_dim) encoder output of the 2D groups for any leading dimensions."""
    outs = []
    for g in self.obs_groups_2d:
      x = obs[g]
      lead = x.shape[:-3]
      z = self.cnns[g](x.reshape(-1, *x.shape[-3:]).float() * (1.0 / 255.0))
      outs.append(z.reshape(*lead, -1))
    return torch.cat(outs, dim=-1)

  def get_latent(self, obs: TensorDict, masks: torch.Tensor | None = None, hidden_state: HiddenState = None) -> torch.Tensor:
    x = torch.cat([MLPModel.get_latent(self, obs), self.encode_maps(obs)], dim=-1)
    return self.rnn(x, masks, hidden_state).squeeze(0)
