"""``GraphedEnvStep``: ``ActiveSlamEnv.step`` (sim + lidar + SLAM + U / reward + resets + observation)
captured as one CUDA graph and replayed (issue 19, ``TrainConfig.fast.graph_env``).

The env's step is capture-safe by construction: every persistent tensor is written in place, no
step reads the device from the host (resets are masked, spawn poses drawn on the device), and the
sim's and the SLAM's Warp launch sequences are recorded into the enclosing graph
(``aslam.warp_util.enclosing_capture``) instead of launching their own graphs. What a graph cannot
hold runs between replays: the sim's overflow check (a host readback every
``SimConfig.overflow_check_every`` steps).

The first ``step`` runs eagerly (it loads every kernel); the capture happens on the second. On
the CPU every step runs eagerly: the same function as the captured one (tests/test_fast.py).
Outputs are the captured step's tensors, overwritten by the next replay: copy what must outlive it.
"""

from __future__ import annotations

import torch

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
    self.actions = torch.zeros(env.num_envs, env.num_actions, device=env.device)
    self.capture = capture and env.device.type == "cuda"
    self.graph: torch.cuda.CUDAGraph | None = None
    self.out: tuple | None = None
    self.steps = 0
    self.capture_error: str | None = None
    """Why the capture failed (then every step runs eagerly), or None."""
    self._check_every = max(1, int(env.sim.cfg.overflow_check_every))

  def _step(self) -> None:
    self.out = self.env.step(self.actions, check_sim=False)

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
      self._step()
    self.graph = g

  def step(self, actions: torch.Tensor):
    """One control step (captured on the second call on CUDA); returns env.step's tuple."""
    self.actions.copy_(actions)
    prof = self.env.stage_times is not None  # profiling syncs inside the step: never capture then
    if self.capture and self.graph is None and self.steps > 0 and not prof:
      try:
        self._capture()
      except Exception as e:  # keep training eagerly, and say why (benchmarks report it)
        self.capture, self.graph = False, None
        self.capture_error = f"{type(e).__name__}: {e}"
        print(f"GraphedEnvStep: capture failed, stepping eagerly ({self.capture_error})", flush=True)
    if self.graph is not None:
      t0 = self.env._tick(None, 0.0) if prof else 0.0
      self.graph.replay()
      if prof:  # one stage: the whole captured step
        self.env._tick("step (graph)", t0)
    else:
      self._step()
    self.steps += 1
    if self.steps % self._check_every == 0:
      self.env.sim.check()
    return self.out
