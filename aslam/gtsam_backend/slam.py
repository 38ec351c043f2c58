"""``GtsamSlam``: the external SLAM of the training bridge, one full-history iSAM2 pose graph
per env (graph.py), envs spread over worker processes (worker.py).

Implements ``aslam.slam.protocol.SlamBackend``: ``reset(env_ids, poses)`` and
``step(scans, odometry) -> (poses (N, 3), covariances (N, 3, 3))``, tensors in and out (on the
device of ``scans``, in its floating dtype); the workers see numpy only.

Faults. Every call has a deadline (``step_timeout_s`` or the ``timeout`` argument) and waits
on each worker's pipe *and* its process sentinel, so:
- a worker that dies (killed, segfault, out of memory) raises ``GtsamWorkerError`` naming the
  worker, its pid, exit code and env ids, as soon as the death is seen, never a hang;
- a worker that raises sends its traceback, re-raised as ``GtsamWorkerError``;
- a worker that is alive but late raises ``GtsamTimeout`` (a TimeoutError) so the caller can
  fall back; the late reply is recognised by its sequence number and dropped later. The step
  still runs to completion in the worker, so its envs' state includes it.
A worker that died or raised stays marked broken (calls touching it raise at once) until
``restart_worker(i)`` replaces it: the new process restarts its envs from the last poses this
object returned, with the last covariances as priors (their map history is lost).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import os
import signal
import time
import weakref
from dataclasses import dataclass
from multiprocessing import connection as mp_connection
from typing import TYPE_CHECKING

import numpy as np
import torch

from aslam.gtsam_backend.config import GtsamSlamConfig
from aslam.gtsam_backend.worker import INFO_FIELDS, WorkerCore, worker_main
from aslam.slam.protocol import reset_by_ids

if TYPE_CHECKING:
  from aslam.sim import BatchSim

__all__ = ["GtsamSlam", "GtsamSlamConfig", "GtsamWorkerError", "GtsamTimeout", "default_beam_angles", "LIDAR_MOUNT"]

LIDAR_MOUNT = (-0.032, 0.0)
"""The TurtleBot3 lidar's position in the robot frame (m)."""


def default_beam_angles(n_beams: int = 128, fov: float = math.pi) -> np.ndarray:
  """Beam i at -fov/2 + i fov / (n_beams - 1) from the heading (aslam/lidar/lidar.py)."""
  return -0.5 * fov + np.arange(n_beams) * fov / (n_beams - 1)


class GtsamWorkerError(RuntimeError):
  """A worker process died or raised. ``workers`` and ``env_ids`` say which."""

  def __init__(self, message: str, workers: list[int], env_ids: list[int]):
    super().__init__(message)
    self.workers = workers
    self.env_ids = env_ids


class GtsamTimeout(TimeoutError):
  """Workers alive but did not answer within the call's timeout. ``workers``, ``env_ids``."""

  def __init__(self, message: str, workers: list[int], env_ids: list[int]):
    super().__init__(message)
    self.workers = workers
    self.env_ids = env_ids


@dataclass
class _Worker:
  index: int
  env_ids: np.ndarray
  proc: mp.process.BaseProcess | None = None
  conn: mp_connection.Connection | None = None
  core: WorkerCore | None = None
  """In-process mode (num_workers=0): the graphs live here instead of in a process."""
  broken: str | None = None

  def describe(self) -> str:
    pid = f"pid {self.proc.pid}, " if self.proc is not None else ""
    return f"gtsam worker {self.index} ({pid}env ids {self.env_ids.tolist()})"


def _exit_text(code: int | None) -> str:
  if code is None:
    return "exit code unknown"
  if code < 0:
    try:
      return f"killed by {signal.Signals(-code).name}"
    except ValueError:
      return f"killed by signal {-code}"
  return f"exit code {code}"


def _stop_process(w: _Worker, grace_s: float = 2.0) -> None:
  """Asks a worker to close, then terminates and kills it if it lingers."""
  if w.proc is None:
    return
  if w.proc.is_alive() and w.conn is not None:
    try:
      w.conn.send(("close", -1, None))
    except (BrokenPipeError, OSError):
      pass
    w.proc.join(grace_s)
  if w.proc.is_alive():
    w.proc.terminate()
    w.proc.join(1.0)
  if w.proc.is_alive():
    w.proc.kill()
    w.proc.join(1.0)
  if w.conn is not None:
    w.conn.close()
  w.proc, w.conn = None, None


def _shutdown(workers: list[_Worker]) -> None:
  for w in workers:
    _stop_process(w, grace_s=0.5)


class GtsamSlam:
  """gtsam iSAM2 SLAM for ``num_envs`` envs (module docstring).

  Args:
    num_envs: N.
    beam_angles: (n_beams,) beam angles from the heading (rad); default the 128-beam 180 degree lidar.
    mount: lidar position (x, y) in the robot frame (m).
    cfg: GtsamSlamConfig.
  """

  def __init__(
    self, num_envs: int, beam_angles: np.ndarray | None = None, mount: tuple[float, float] = LIDAR_MOUNT, cfg: GtsamSlamConfig | None = None
  ):
    if num_envs < 1:
      raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    self.cfg = cfg = cfg or GtsamSlamConfig()
    self.num_envs = num_envs
    self.beam_angles = np.asarray(default_beam_angles() if beam_angles is None else beam_angles, dtype=np.float64).reshape(-1)
    self.mount = np.asarray(mount, dtype=np.float64).reshape(2)
    self.n_beams = len(self.beam_angles)
    n_workers = min(num_envs, os.cpu_count() or 1) if cfg.num_workers is None else min(cfg.num_workers, num_envs)
    self._in_process = n_workers == 0
    self._ctx = mp.get_context(cfg.start_method)
    self._seq = 0
    splits = np.array_split(np.arange(num_envs), max(n_workers, 1))
    self._workers = [_Worker(i, ids) for i, ids in enumerate(splits)]
    self._owner = np.concatenate([np.full(len(w.env_ids), w.index) for w in self._workers])
    self._local = np.concatenate([np.arange(len(w.env_ids)) for w in self._workers])
    ps = cfg.prior_sigma
    self._prior_cov = np.diag([ps[0] ** 2, ps[0] ** 2, ps[1] ** 2])
    self._last_poses = np.zeros((num_envs, 3))
    self._last_covs = np.repeat(self._prior_cov[None], num_envs, axis=0)
    self.last_info: dict[str, np.ndarray] = {f: np.zeros(num_envs) for f in INFO_FIELDS}
    self._finalizer = weakref.finalize(self, _shutdown, self._workers)
    self._start([w.index for w in self._workers])

  @classmethod
  def from_sim(cls, cfg: GtsamSlamConfig, sim: BatchSim) -> GtsamSlam:
    """A GtsamSlam for every env of ``sim``: its beam angles, lidar mount and range limits (those of ``cfg`` are replaced)."""
    g = sim.lidar_geometry
    cfg = dataclasses.replace(cfg, min_range=g.min_range, max_range=g.max_range)
    return cls(sim.num_envs, beam_angles=np.asarray(g.beam_angles, dtype=np.float64), mount=g.mount[:2], cfg=cfg)

  # --- workers ---------------------------------------------------------------------------------

  @property
  def num_workers(self) -> int:
    """Worker processes (0 in in-process mode)."""
    return 0 if self._in_process else len(self._workers)

  @property
  def worker_pids(self) -> list[int | None]:
    return [w.proc.pid if w.proc is not None else None for w in self._workers]

  def worker_env_ids(self, i: int) -> list[int]:
    return self._workers[i].env_ids.tolist()

  def _start(self, indices: list[int]) -> None:
    """Starts the given workers (all at once, then waits for each to report ready)."""
    if self._in_process:
      for i in indices:
        self._workers[i].core = WorkerCore(len(self._workers[i].env_ids), self.cfg, self.beam_angles, self.mount)
      return
    for i in indices:
      w = self._workers[i]
      parent, child = self._ctx.Pipe(duplex=True)
      w.proc = self._ctx.Process(
        target=worker_main, args=(child, len(w.env_ids), self.cfg, self.beam_angles, self.mount), name=f"gtsam-worker-{i}", daemon=True
      )
      w.proc.start()
      child.close()
      w.conn, w.broken = parent, None
    deadline = time.monotonic() + self.cfg.start_timeout_s
    for i in indices:
      w = self._workers[i]
      if not w.conn.poll(max(deadline - time.monotonic(), 0.0)) and w.proc.is_alive():
        raise GtsamTimeout(f"{w.describe()} did not start within {self.cfg.start_timeout_s} s", [i], w.env_ids.tolist())
      try:
        kind, _, _ = w.conn.recv()
      except (EOFError, OSError):
        w.proc.join(1.0)
        w.broken = f"died while starting ({_exit_text(w.proc.exitcode)})"
        raise GtsamWorkerError(f"{w.describe()} {w.broken}", [i], w.env_ids.tolist()) from None
      if kind != "ready":
        raise GtsamWorkerError(f"{w.describe()} sent {kind!r} instead of 'ready'", [i], w.env_ids.tolist())

  def restart_worker(self, i: int, poses: torch.Tensor | np.ndarray | None = None) -> None:
    """Replaces worker ``i`` with a fresh process; its envs restart at ``poses`` (k, 3), in
    the order of ``worker_env_ids(i)``, with the default prior, or by default at the last
    returned poses with the last returned covariances as priors."""
    w = self._workers[i]
    _stop_process(w, grace_s=0.2)
    w.core, w.broken = None, None
    self._start([i])
    ids = w.env_ids
    if poses is None:
      p, c = self._last_poses[ids], self._last_covs[ids]
    else:
      p, c = np.asarray(torch.as_tensor(poses).detach().cpu(), dtype=np.float64).reshape(len(ids), 3), None
    self._call({i: ("reset", (np.arange(len(ids)), p, c))}, self.cfg.step_timeout_s, "restart_worker")
    self._last_poses[ids] = p
    self._last_covs[ids] = self._prior_cov if c is None else c

  def close(self) -> None:
    """Shuts the workers down (idempotent; also runs when the object is collected)."""
    self._finalizer()

  def __enter__(self) -> GtsamSlam:
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  # --- requests --------------------------------------------------------------------------------

  def _call(self, requests: dict[int, tuple[str, object]], timeout: float | None, what: str) -> dict[int, object]:
    """Sends each worker its (op, payload), gathers the replies. Raises GtsamWorkerError for
    dead, raising or broken workers, else GtsamTimeout for late ones."""
    if self._in_process:
      return {i: self._workers[i].core.handle(op, payload) for i, (op, payload) in requests.items()}
    broken = [self._workers[i] for i in requests if self._workers[i].broken]
    if broken:
      self._raise_broken(broken, what)
    self._seq += 1
    seq, deadline = self._seq, time.monotonic() + (self.cfg.step_timeout_s if timeout is None else timeout)
    pending: dict[int, _Worker] = {}
    for i, (op, payload) in requests.items():
      w = self._workers[i]
      try:
        w.conn.send((op, seq, payload))
        pending[i] = w
      except (BrokenPipeError, OSError):
        self._mark_dead(w)
    results = self._gather(pending, seq, deadline)
    failed = [self._workers[i] for i in requests if self._workers[i].broken]
    if failed:
      self._raise_broken(failed, what)
    late = [w for i, w in pending.items() if i not in results]
    if late:
      t = self.cfg.step_timeout_s if timeout is None else timeout
      ids = sorted(int(e) for w in late for e in w.env_ids)
      raise GtsamTimeout(f"GtsamSlam.{what}: {', '.join(w.describe() for w in late)} did not answer within {t:.3g} s", [w.index for w in late], ids)
    return results

  def _gather(self, pending: dict[int, _Worker], seq: int, deadline: float) -> dict[int, object]:
    """Replies to request ``seq``; marks workers that die or raise as broken. Returns when
    all answered, failed, or the deadline passed."""
    pending, results = dict(pending), {}
    while pending:
      remaining = deadline - time.monotonic()
      if remaining <= 0:
        break
      waitables = [w.conn for w in pending.values()] + [w.proc.sentinel for w in pending.values()]
      for obj in mp_connection.wait(waitables, timeout=remaining):
        w = next((w for w in pending.values() if obj is w.conn or obj == w.proc.sentinel), None)
        if w is None:
          continue
        if not w.conn.poll():  # the sentinel fired and nothing is left to read: it died
          self._mark_dead(w)
          pending.pop(w.index)
          continue
        try:
          kind, rseq, data = w.conn.recv()
        except (EOFError, OSError):
          self._mark_dead(w)
          pending.pop(w.index)
          continue
        if rseq != seq:
          continue  # a late reply to a request that timed out earlier
        pending.pop(w.index)
        if kind == "ok":
          results[w.index] = data
        else:
          w.broken = f"raised in the worker:\n{data}"
    return results

  def _mark_dead(self, w: _Worker) -> None:
    w.proc.join(0.5)
    w.broken = f"died ({_exit_text(w.proc.exitcode)})"

  def _raise_broken(self, broken: list[_Worker], what: str) -> None:
    lines = [f"{w.describe()} {w.broken}; call restart_worker({w.index}) to replace it" for w in broken]
    ids = sorted(int(e) for w in broken for e in w.env_ids)
    raise GtsamWorkerError(f"GtsamSlam.{what}: " + "\n".join(lines), [w.index for w in broken], ids)

  # --- protocol --------------------------------------------------------------------------------

  def reset(self, env_ids: torch.Tensor, poses: torch.Tensor, timeout: float | None = None) -> None:
    """Starts new trajectories for ``env_ids`` at ``poses`` (k, 3) with the default prior."""
    ids = np.asarray(torch.as_tensor(env_ids).detach().cpu(), dtype=np.int64).reshape(-1)
    p = np.asarray(torch.as_tensor(poses).detach().cpu(), dtype=np.float64).reshape(-1, 3)
    if len(p) != len(ids):
      raise ValueError(f"reset: {len(ids)} env ids but {len(p)} poses")
    if len(ids) and (ids.min() < 0 or ids.max() >= self.num_envs):
      raise ValueError(f"reset: env ids must lie in [0, {self.num_envs}), got {ids.tolist()}")
    if not np.all(np.isfinite(p)):
      raise ValueError("reset: non-finite poses")
    requests = {}
    for i in np.unique(self._owner[ids]):
      m = self._owner[ids] == i
      requests[int(i)] = ("reset", (self._local[ids[m]], p[m], None))
    self._call(requests, timeout, "reset")
    self._last_poses[ids] = p
    self._last_covs[ids] = self._prior_cov

  def reset_masked(self, mask: torch.Tensor, poses: torch.Tensor) -> None:
    """``reset`` for the envs where ``mask`` (N,) is true (the protocol's masked reset; one host sync)."""
    reset_by_ids(self, mask, poses)

  def step(self, scans: torch.Tensor, odometry: torch.Tensor, timeout: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One control step for every env: ``scans`` (N, n_beams), ``odometry`` (N, 3) body-frame
    increments. Returns poses (N, 3) and covariances (N, 3, 3) on the device of ``scans``."""
    scans = torch.as_tensor(scans)
    odometry = torch.as_tensor(odometry)
    if tuple(scans.shape) != (self.num_envs, self.n_beams):
      raise ValueError(f"step: scans must have shape ({self.num_envs}, {self.n_beams}), got {tuple(scans.shape)}")
    if tuple(odometry.shape) != (self.num_envs, 3):
      raise ValueError(f"step: odometry must have shape ({self.num_envs}, 3), got {tuple(odometry.shape)}")
    s = scans.detach().to("cpu", torch.float64).numpy()
    u = odometry.detach().to("cpu", torch.float64).numpy()
    bad = ~np.isfinite(u).all(axis=1)
    if bad.any():
      raise ValueError(f"step: non-finite odometry for env ids {np.nonzero(bad)[0].tolist()}")
    requests = {w.index: ("step", (s[w.env_ids], u[w.env_ids])) for w in self._workers}
    results = self._call(requests, timeout, "step")
    for i, (p, c, info) in results.items():
      ids = self._workers[i].env_ids
      self._last_poses[ids], self._last_covs[ids] = p, c
      for f, col in zip(INFO_FIELDS, info.T):
        self.last_info[f][ids] = col
    dtype = scans.dtype if scans.is_floating_point() else torch.float32
    out_p = torch.from_numpy(self._last_poses.copy()).to(device=scans.device, dtype=dtype)
    out_c = torch.from_numpy(self._last_covs.copy()).to(device=scans.device, dtype=dtype)
    return out_p, out_c

  def trajectory(self, env_id: int, timeout: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) current keyframe estimates of ``env_id`` and (K,) the step of each keyframe."""
    i = int(self._owner[env_id])
    return self._call({i: ("trajectory", int(self._local[env_id]))}, timeout, "trajectory")[i]
