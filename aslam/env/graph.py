"""``GraphedEnvStep``: ``ActiveSlamEnv.step`` with everything after the sim (SLAM, U, visited
cells, reward, statistics, resets, observation) captured as one CUDA graph and replayed (issue 19,
``TrainConfig.fast.graph_env``).

The sim's step is launched as its own Warp graph first: MJWarp's solver loop and collision
dispatch are conditional graph nodes (``wp.capture_while`` / ``capture_if``), which Warp builds by
pausing and resuming the capture; inside a torch capture that would change the capture id torch's
allocator routes by, and a graph with conditional nodes cannot be a child graph either. The rest
holds plain kernels only: the SLAM's and the resets' Warp launches are recorded into the torch
graph (``aslam.warp_util.enclosing_capture``) instead of launching their own graphs.

The env's step is capture-safe by construction: every persistent tensor is written in place, no
step reads the device from the host (resets are masked, spawn poses drawn on the device). What a
graph cannot hold runs between replays: the sim's overflow check (a host readback every
``SimConfig.overflow_check_every`` steps).

The first ``step`` runs eagerly (it loads every kernel); the capture happens on the second. On
the CPU every step runs eagerly: the same functions as the captured ones (tests/test_env_graph.py).
Outputs are the captured step's tensors, overwritten by the next replay: copy what must outlive it.
"""

from __future__ import annotations

import torch

from aslam.env.config import action_to_command
from aslam.warp_util import enclosing_capture

__all__ = ["GraphedEnvStep"]


class GraphedEnvStep:
  """``step(actions)`` with ``env.step``'s signature and results (see the module docstring).

  Args:
    env: an ActiveSlamEnv.
    capture: capture on CUDA (False: always eager, e.g. to compare).
  """

  def __init__(self, env, capture: bool = True):
    self.env = env
    self.capture = capture and env.device.type == "cuda"
    self.graph: torch.cuda.CUDAGraph | None = None
    self.out: tuple | None = None
    self.steps = 0
    self.capture_error: str | None = None
    """Why the capture failed (then every step runs eagerly), or None."""
    self._check_every = max(1, int(env.sim.cfg.overflow_check_every))

  def _rest(self) -> None:
    self.out = self.env.step_rest()

  def _capture(self) -> None:
    env = self.env
    g = torch.cuda.CUDAGraph()
    owners = (env, env.sim, env.slam, getattr(env.sim, "layouts", None))
    gens = [gen for gen in (getattr(o, "_gen", None) for o in owners) if isinstance(gen, torch.Generator)]
    for gen in gens:
      if gen.device.type == "cuda":
        g.register_generator_state(gen)
    torch.cuda.synchronize(env.device)
    with torch.cuda.graph(g, capture_error_mode="thread_local"), enclosing_capture(env.device):
      self._rest()
    self.graph = g

  def step(self, actions: torch.Tensor):
    """One control step (captured on the second call on CUDA); returns env.step's tuple."""
    env = self.env
    prof = env.stage_times is not None  # profiling syncs inside the step: never capture then
    t0 = env.tick(None, 0.0) if prof else 0.0
    env.step_sim(action_to_command(actions.to(env.device, torch.float32), env.cfg.action), check_sim=False)
    if prof:
      t0 = env.tick("sim", t0)
    if self.capture and self.graph is None and self.steps > 0 and not prof:
      try:
        self._capture()
      except Exception as e:  # keep training eagerly, and say why (benchmarks report it)
        self.capture, self.graph = False, None
        self.capture_error = f"{type(e).__name__}: {e}"
        print(f"GraphedEnvStep: capture failed, stepping eagerly ({self.capture_error})", flush=True)
    if self.graph is not None:
      self.graph.replay()
      if prof:  # one stage: everything after the sim
        env.tick("after sim (graph)", t0)
    else:
      self.out = env.step_rest(t0)
    self.steps += 1
    if self.steps % self._check_every == 0:
      self.env.sim.check()
    return self.out
