"""Running Warp launch sequences from torch code (captured graphs on the caller's stream, or on the CPU
Warp's recorded launch streams) and timing them."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
import warp as wp

__all__ = [
  "GraphRunner",
  "time_stage",
  "default_device",
  "default_num_envs",
  "torch_device",
  "PER_ENV_BLOCK_DIM",
  "enclosing_capture",
  "launch_stream",
]

_ENCLOSING: dict[int, wp.Stream] = {}
"""CUDA device ordinal -> the Warp stream of an enclosing torch graph capture (``enclosing_capture``)."""

PER_ENV_BLOCK_DIM = 64
"""CUDA threads per block for one-thread-per-env kernels. They are latency bound; Warp's default
of 256 spreads 8192 envs over 32 blocks, a quarter of an H100's 132 SMs, 64 over 128 blocks
(figures for the SLAM's kernels in docs/benchmarks.md)."""


def default_device() -> str:
  """``cuda:0`` when Warp sees a CUDA device, else ``cpu``."""
  wp.init()
  return "cuda:0" if wp.is_cuda_available() else "cpu"


def default_num_envs(device: str) -> int:
  """Parallel envs when none are given: 4096 on CUDA, 4 on the CPU."""
  return 4096 if str(device).startswith("cuda") else 4


def torch_device(device: str) -> torch.device:
  """The torch device of a Warp device name ('cpu', 'cuda:0', ...)."""
  d = wp.get_device(device)
  return torch.device("cuda", d.ordinal) if d.is_cuda else torch.device("cpu")


@contextmanager
def enclosing_capture(device: torch.device) -> Iterator[None]:
  """Inside a torch CUDA graph capture (``torch.cuda.graph``): tells Warp about the capture on the
  current torch stream (``wp.capture_begin(external=True)``), so that Warp work launched in the block
  is recorded into the torch graph: ``GraphRunner._run`` records its stages' launches instead of
  launching their own graphs, and capture-aware code (MJWarp's ``capture_while`` solver loop) adds
  conditional nodes instead of reading a flag on the host. The Warp graph object is kept on
  ``enclosing_capture.graphs`` (it owns the capture's Warp allocations)."""
  stream = wp.stream_from_torch(torch.cuda.current_stream(device))
  wp.capture_begin(stream=stream, external=True)
  _ENCLOSING[stream.device.ordinal] = stream
  try:
    yield
  finally:
    del _ENCLOSING[stream.device.ordinal]
    enclosing_capture.graphs.append(wp.capture_end(stream=stream))


enclosing_capture.graphs = []  # type: ignore[attr-defined]


def launch_stream(wp_device) -> wp.Stream:
  """The Warp stream for launches on ``wp_device`` (CUDA): the enclosing capture's, else the current torch stream."""
  s = _ENCLOSING.get(wp_device.ordinal)
  return s if s is not None else wp.stream_from_torch(torch.cuda.current_stream(torch.device("cuda", wp_device.ordinal)))


class GraphRunner:
  """Base of the batched stages (BatchSim, WarpSlam): runs a launch sequence as its captured CUDA
  graph on the caller's current torch stream (so torch ops before and after are ordered with
  it, no extra synchronization), eagerly on that stream before capture; on the CPU as its recorded
  graph (``cpu_graphs``: captured at first use), or plainly.

  Subclasses set ``device``, ``wp_device``, ``torch_device`` and, for ``reset_masked``,
  ``_reset_mask_t`` (N,), ``_reset_pose_t`` (N, 3), ``_reset_graph`` and ``_reset_impl``.
  """

  device: str
  wp_device: wp.context.Device
  torch_device: torch.device
  cpu_graphs: bool = False
  """On the CPU: capture each launch sequence when it first runs (``_graph``), as Warp records it, and
  replay that: Warp replays a CPU graph in C++, without Python's cost per launch (a sim step is
  about 250 launches; docs/benchmarks.md, "CPU graphs"). Only for launch sequences of Warp work alone:
  a torch op in one would run once, at the capture, and never again."""

  def _graph(self, name: str, impl: Callable[[], None]):
    """The graph in attribute ``name`` (``_step_graph``, ``_reset_graph``): on the CPU with
    ``cpu_graphs`` captured now if it is not yet. A CPU capture records the launches without running
    them, so the state is what the eager run would leave (tests/test_cpu_graphs.py)."""
    g = getattr(self, name)
    if g is None and self.cpu_graphs and not self.wp_device.is_cuda:
      g = self._capture(impl)
      setattr(self, name, g)
    return g

  def _run(self, graph, impl: Callable[[], None]) -> None:
    enclosing = _ENCLOSING.get(self.wp_device.ordinal) if self.wp_device.is_cuda else None
    if enclosing is not None:  # recorded into an enclosing capture (aslam.env.graph)
      with wp.ScopedDevice(self.device), wp.ScopedStream(enclosing, sync_enter=False):
        impl()
    elif graph is not None and not self.wp_device.is_cuda:
      with wp.ScopedDevice(self.device):
        wp.capture_launch(graph)
    elif graph is not None:
      wp.capture_launch(graph, stream=wp.stream_from_torch(torch.cuda.current_stream(self.torch_device)))
    elif self.wp_device.is_cuda:
      with wp.ScopedDevice(self.device), wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(self.torch_device))):
        impl()
    else:
      with wp.ScopedDevice(self.device):
        impl()

  def _capture(self, impl: Callable[[], None]):
    """A graph of ``impl``: on CUDA every module it launches must already be loaded; on the CPU
    the capture loads them."""
    with wp.ScopedDevice(self.device), wp.ScopedCapture(self.device) as cap:
      impl()
    return cap.graph

  def _reset_ids(self, env_ids: torch.Tensor, poses: torch.Tensor) -> None:
    """Resets envs ``env_ids`` to ``poses`` (k, 3) through the reset mask."""
    env_ids = torch.as_tensor(env_ids, device=self.torch_device).long().reshape(-1)
    poses = torch.as_tensor(poses, dtype=torch.float32, device=self.torch_device).reshape(-1, 3)
    if len(poses) != len(env_ids):
      raise ValueError(f"reset: {len(env_ids)} env ids but {len(poses)} poses")
    self._reset_mask_t.zero_()
    self._reset_mask_t[env_ids] = 1
    self._reset_pose_t[env_ids] = poses
    self._run(self._graph("_reset_graph", self._reset_impl), self._reset_impl)

  def reset_masked(self, mask: torch.Tensor, poses: torch.Tensor) -> None:
    """Resets the envs where ``mask`` (N,) is nonzero to ``poses`` (N, 3) (rows of the other envs
    are ignored). No host synchronization: for auto-reset inside a training loop."""
    self._reset_mask_t.copy_(torch.as_tensor(mask, device=self.torch_device).to(self._reset_mask_t.dtype))
    self._reset_pose_t.copy_(torch.as_tensor(poses, dtype=torch.float32, device=self.torch_device))
    self._run(self._graph("_reset_graph", self._reset_impl), self._reset_impl)


def time_stage(fn, device: str, reps: int = 20, repeats: int = 5, warmup: int = 3, graph: bool = True) -> float:
  """Median milliseconds per call of ``fn`` (a launch sequence of Warp work alone), as a captured graph
  (on CUDA a CUDA graph, on the CPU Warp's recorded launch stream) unless ``graph`` is False."""
  with wp.ScopedDevice(device):
    fn()
    wp.synchronize_device(device)
    g = None
    if graph:
      with wp.ScopedCapture(device) as cap:
        fn()
      g = cap.graph
    run = (lambda: wp.capture_launch(g)) if g is not None else fn
    for _ in range(warmup):
      run()
    wp.synchronize_device(device)
    times = []
    for _ in range(repeats):
      t0 = time.perf_counter()
      for _ in range(reps):
        run()
      wp.synchronize_device(device)
      times.append((time.perf_counter() - t0) * 1e3 / reps)
  return statistics.median(times)
