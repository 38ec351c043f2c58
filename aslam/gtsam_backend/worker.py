"""The worker side of ``GtsamSlam``: a ``WorkerCore`` owns the graphs of some envs and answers
requests; ``worker_main`` serves one over a pipe in a child process (numpy only, no torch).

Wire format (pickled tuples over a ``multiprocessing`` Pipe):
  request  (op, seq, payload)
  reply    ("ok", seq, result) | ("error", seq, traceback text)
with ops:
  "reset"       payload (local indices (k,), poses (k, 3), covariances (k, 3, 3) or None) -> None
  "step"        payload (scans (n, B), odometry (n, 3)) -> (poses (n, 3), covs (n, 3, 3), info (n, 6))
  "trajectory"  payload local index -> (keyframe estimates (K, 3), keyframe steps (K,))
  "close"       -> None, then the worker exits.
``seq`` lets the caller drop a late reply to a request it already gave up on (timeout).
The first message a worker sends is ("ready", -1, pid).
"""

from __future__ import annotations

import os
import signal
import time
import traceback

import numpy as np

from aslam.gtsam_backend.config import GtsamSlamConfig
from aslam.gtsam_backend.graph import EnvGraph

__all__ = ["WorkerCore", "worker_main", "INFO_FIELDS"]

INFO_FIELDS = ("keyframe", "loop_closures_now", "keyframes", "loop_closures", "loop_checks", "step_ms")
"""Columns of the per-env info array a step returns."""


class WorkerCore:
  """The graphs of ``n_envs`` envs, addressed by local index 0..n_envs-1."""

  def __init__(self, n_envs: int, cfg: GtsamSlamConfig, beam_angles: np.ndarray, mount: np.ndarray):
    self.graphs = [EnvGraph(cfg, beam_angles, mount) for _ in range(n_envs)]

  def reset(self, idx: np.ndarray, poses: np.ndarray, covs: np.ndarray | None) -> None:
    for n, i in enumerate(np.asarray(idx).reshape(-1)):
      self.graphs[int(i)].reset(poses[n], None if covs is None else covs[n])

  def step(self, scans: np.ndarray, odom: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(self.graphs)
    poses, covs, info = np.zeros((n, 3)), np.zeros((n, 3, 3)), np.zeros((n, len(INFO_FIELDS)))
    for i, g in enumerate(self.graphs):
      t0 = time.perf_counter()
      poses[i], covs[i], kf, loops = g.step(scans[i], odom[i])
      st = g.stats
      info[i] = (kf, loops, st.keyframes, st.loop_closures, st.loop_checks, 1e3 * (time.perf_counter() - t0))
    return poses, covs, info

  def trajectory(self, i: int) -> tuple[np.ndarray, np.ndarray]:
    return self.graphs[int(i)].keyframe_estimates()

  def handle(self, op: str, payload):
    """Runs one request; raises on an unknown op."""
    if op == "step":
      return self.step(*payload)
    if op == "reset":
      return self.reset(*payload)
    if op == "trajectory":
      return self.trajectory(payload)
    raise ValueError(f"unknown op {op!r}")


def worker_main(conn, n_envs: int, cfg: GtsamSlamConfig, beam_angles: np.ndarray, mount: np.ndarray) -> None:
  """Process entry point: serves requests until "close" or until the caller's end of the pipe
  closes. Ctrl-C is left to the caller (the caller shuts workers down)."""
  signal.signal(signal.SIGINT, signal.SIG_IGN)
  core = WorkerCore(n_envs, cfg, beam_angles, mount)
  conn.send(("ready", -1, os.getpid()))
  while True:
    try:
      op, seq, payload = conn.recv()
    except (EOFError, OSError):
      return
    if op == "close":
      conn.send(("ok", seq, None))
      return
    try:
      reply = ("ok", seq, core.handle(op, payload))
    except Exception:
      reply = ("error", seq, traceback.format_exc())
    try:
      conn.send(reply)
    except (BrokenPipeError, OSError):
      return
