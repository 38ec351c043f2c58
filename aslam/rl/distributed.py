"""Multi-GPU (or multi-process CPU) training with torchrun and rsl-rl's distributed PPO.

    torchrun --standalone --nproc_per_node=NGPU -m aslam train --distributed [train options]

Each process (rank) simulates its own ``num_envs`` worlds and runs its own SLAM on GPU
``LOCAL_RANK`` (``cuda:<LOCAL_RANK>``; CPU when CUDA is absent, for tests), with seeds
``seed + SEED_STRIDE * RANK`` so that ranks see different spawns and noise. rsl-rl then
broadcasts rank 0's parameters at the start, all-reduces gradients every mini-batch and the
observation normalizer's statistics; rank 0 alone writes tensorboard, checkpoints and the
config. The process group uses NCCL on CUDA and gloo on the CPU.

NVLink multicast (NVLS) stays off (NCCL_NVLS_ENABLE=0, TORCH_SYMM_MEM_DISABLE_MULTICAST=1,
NVSHMEM_DISABLE_NVLS=1 are set unless the caller set them): on shared multi-GPU hosts a
program using it can take the host's GPUs out of service.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

__all__ = ["SEED_STRIDE", "DistInfo", "dist_info", "init_process_group", "NO_MULTICAST"]

SEED_STRIDE = 1000
NO_MULTICAST = {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1", "NVSHMEM_DISABLE_NVLS": "1"}


@dataclass(frozen=True)
class DistInfo:
  rank: int
  local_rank: int
  world_size: int

  @property
  def is_main(self) -> bool:
    return self.rank == 0


def dist_info(required: bool = True) -> DistInfo:
  """Rank, local rank and world size from torchrun's environment variables.

  Raises RuntimeError when ``required`` and the process was not started by torchrun.
  """
  if "WORLD_SIZE" not in os.environ or "RANK" not in os.environ:
    if required:
      raise RuntimeError(
        "--distributed needs torchrun's environment (RANK, LOCAL_RANK, WORLD_SIZE): "
        "start with `torchrun --standalone --nproc_per_node=N -m aslam train --distributed ...`"
      )
    return DistInfo(0, 0, 1)
  return DistInfo(int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0")), int(os.environ["WORLD_SIZE"]))


def rank_device(info: DistInfo, requested: str | None) -> str:
  """``cuda:<local_rank>`` when CUDA is available (a requested 'cpu' wins), else 'cpu'."""
  if requested is not None and requested.startswith("cpu"):
    return "cpu"
  if torch.cuda.is_available():
    if info.local_rank >= torch.cuda.device_count():
      raise RuntimeError(f"local rank {info.local_rank} has no GPU: {torch.cuda.device_count()} visible")
    return f"cuda:{info.local_rank}"
  return "cpu"


def init_process_group(info: DistInfo, device: str) -> None:
  """Initializes torch.distributed (NCCL on CUDA, gloo on CPU) with NVLink multicast off."""
  for k, v in NO_MULTICAST.items():
    os.environ.setdefault(k, v)
  if torch.distributed.is_initialized():
    return
  backend = "nccl" if device.startswith("cuda") else "gloo"
  if backend == "nccl":
    torch.cuda.set_device(torch.device(device))
  torch.distributed.init_process_group(backend=backend, rank=info.rank, world_size=info.world_size)
