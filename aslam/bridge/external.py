"""``AsyncExternalSlam``: an external SLAM (any ``SlamBackend``) stepped beside the env, without
letting it stall or crash the env.

Shards. The N envs are split into contiguous blocks; each block is one backend instance (for
gtsam a ``GtsamSlam`` with one worker process) driven by its own daemon thread, which runs that
shard's jobs in order. Faults are therefore per shard: a dead or late worker costs only its
own envs' U_new.

Per env step (called by ``BridgeSlam.step``):

    submit(t):  copy scans, odometry and true poses of step t off the device (non-blocking on
                CUDA, the job waits on a CUDA event), queue one job per healthy shard:
                "apply the pending resets, then step(scans_t, odometry_t)";
    ... the U_old backend's step runs meanwhile ...
    collect():  wait (at most ``timeout_s`` + a grace of 0.5 s) for every shard's job of step
                t - lag, i.e. of this step (lag 0) or of the previous one (lag 1: the job had the
                whole previous env step, policy inference and sim step to finish).

``latest()`` then gives (cov_new (N, 3, 3), valid (N,)) on the env's device; ``valid`` is false
for an env whose shard has no result yet, whose result belongs to an earlier episode (the env
was reset after that job was queued: an epoch counter per env), or whose shard faulted.

Faults. A job that raises (``GtsamWorkerError``: the worker died or raised) or is late
(``GtsamTimeout``, or no answer by the deadline) is a fault of its shard: one warning is
logged, the shard's envs are *held* on U_old until their next episode reset, queued jobs are
cancelled and a recovery is queued on the shard's thread: ``restart_worker(i, poses)`` for
backends that have it (GtsamSlam: a fresh process, envs placed at their last submitted
ground-truth pose with the default prior), else a fresh backend from the factory on a fresh
thread (the stuck thread is abandoned; it is a daemon). Until the recovery finishes the shard
is skipped (no waiting on it). A recovery that fails is retried up to ``max_restarts`` times in
a row, then the shard is given up (its envs stay on U_old). A recovery that has not finished
after ``max(30 s, 10 timeout_s)`` is abandoned the same way. Nothing here raises during
stepping; only start-up failures (a backend that cannot be built at all) raise.

Holding the envs until their episode reset (rather than re-placing the restarted SLAM
mid-episode) keeps U_new's history consistent: a SLAM restarted mid-episode would report the
tiny reset prior, a jump in U that the reward's delta term would pay for.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent import futures
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from aslam.bridge.config import BridgeConfig
from aslam.slam.protocol import SlamBackend

__all__ = ["AsyncExternalSlam", "PoseFeed", "ShardFactory", "FAULT_KINDS"]

log = logging.getLogger("aslam.bridge")

FAULT_KINDS = ("died", "timeout", "error")
"""Fault classes counted by ``AsyncExternalSlam.fault_counts``: the worker died or raised
(GtsamWorkerError), it was late (a TimeoutError or no answer by the deadline), anything else."""

_GRACE_S = 0.5
"""Added to ``timeout_s`` when waiting on a job: a backend with its own timeout (GtsamSlam's
``step(..., timeout=)``, started when the job starts) then reports the timeout itself."""


class PoseFeed:
  """The ground-truth poses (k, 3) of a shard's envs at the step being processed, for backends that
  need them (the toy ``GroundTruthNoiseSlam``'s ``pose_source``); call it to read them."""

  def __init__(self, k: int):
    self.value = torch.zeros(k, 3)

  def __call__(self) -> torch.Tensor:
    return self.value


ShardFactory = Callable[[np.ndarray, PoseFeed], SlamBackend]
"""Builds the backend of one shard: (global env ids of the shard (k,), its PoseFeed) -> a SlamBackend for k envs."""


class _SerialThread:
  """One daemon thread running submitted callables in order; ``submit`` returns a Future."""

  def __init__(self, name: str):
    self._q: queue.SimpleQueue = queue.SimpleQueue()
    self.thread = threading.Thread(target=self._loop, name=name, daemon=True)
    self.thread.start()

  def _loop(self) -> None:
    while True:
      item = self._q.get()
      if item is None:
        return
      fut, fn, args = item
      if not fut.set_running_or_notify_cancel():
        continue
      try:
        fut.set_result(fn(*args))
      except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
        fut.set_exception(e)

  def submit(self, fn: Callable, *args) -> futures.Future:
    fut: futures.Future = futures.Future()
    self._q.put((fut, fn, args))
    return fut

  def shutdown(self) -> None:
    """The thread exits after the jobs already queued."""
    self._q.put(None)


@dataclass
class _Job:
  future: futures.Future
  epochs: np.ndarray
  """The shard's env epochs when the job was queued."""


@dataclass
class _Shard:
  index: int
  ids: np.ndarray
  thread: _SerialThread
  feed: PoseFeed
  backend: Any = None
  state: str = "starting"
  """'ok', 'recovering' or 'dead' (given up)."""
  inflight: deque = field(default_factory=deque)
  pending_resets: dict = field(default_factory=dict)
  """local index -> (3,) pose, applied before the next step job."""
  recovery: futures.Future | None = None
  recovery_started: float = 0.0
  failures: int = 0
  """Consecutive failed recoveries."""
  takes_timeout: bool = False

  @property
  def lo(self) -> int:
    return int(self.ids[0])

  @property
  def hi(self) -> int:
    return int(self.ids[-1]) + 1

  def describe(self) -> str:
    pids = getattr(self.backend, "worker_pids", None)
    pid = f", pid {pids[0]}" if pids else ""
    return f"external SLAM shard {self.index} ({type(self.backend).__name__}{pid}, env ids {self.ids.tolist()})"


def _upload(dst: torch.Tensor, src: torch.Tensor) -> None:
  """dst.copy_(src) from host memory; to CUDA through pinned staging without blocking the host."""
  if dst.is_cuda:
    staged = torch.empty(src.shape, dtype=src.dtype, pin_memory=True)
    staged.copy_(src)
    dst.copy_(staged, non_blocking=True)
  else:
    dst.copy_(src)


def _fault_kind(exc: BaseException | None) -> str:
  if exc is None or isinstance(exc, TimeoutError):
    return "timeout"
  if type(exc).__name__ == "GtsamWorkerError":
    return "died"
  return "error"


class AsyncExternalSlam:
  """The external SLAM of the bridge (module docstring).

  Args:
    num_envs: N.
    factory: builds one shard's backend (``ShardFactory``).
    cfg: BridgeConfig (lag, timeout_s, shards, max_restarts).
    device: the env's device (of ``latest()``).
    start_timeout_s: time for all shards to be built at start-up.
  """

  def __init__(self, num_envs: int, factory: ShardFactory, cfg: BridgeConfig, device: torch.device | str = "cpu", start_timeout_s: float = 300.0):
    self.num_envs = n = int(num_envs)
    self.cfg = cfg
    self.factory = factory
    self.device = torch.device(device)
    n_shards = min(n, cfg.shards if cfg.shards is not None else (os.cpu_count() or 1))
    self.shards = [
      _Shard(i, ids, _SerialThread(f"aslam-bridge-shard-{i}"), PoseFeed(len(ids))) for i, ids in enumerate(np.array_split(np.arange(n), n_shards))
    ]
    self._owner = np.concatenate([np.full(len(s.ids), s.index) for s in self.shards])
    self.epoch = np.zeros(n, dtype=np.int64)
    """Episode counter per env (incremented by every reset)."""
    self.held = np.zeros(n, dtype=bool)
    """Envs on U_old until their next episode reset after a fault of their shard."""
    self._cov = torch.eye(3).repeat(n, 1, 1)
    self._pose = torch.zeros(n, 3)
    self._result_epoch = np.full(n, -1, dtype=np.int64)
    self._has = np.zeros(n, dtype=bool)
    self._last_packed: torch.Tensor | None = None
    self._last_event = None
    self._deferred: list = []
    self._n_beams: int | None = None
    self.cov_new = torch.eye(3, device=self.device).repeat(n, 1, 1)
    """(N, 3, 3) covariances of the last collected results (identity where there is none)."""
    self.poses_new = torch.zeros(n, 3, device=self.device)
    """(N, 3) poses of the last collected results."""
    self.valid = torch.zeros(n, dtype=torch.bool, device=self.device)
    """(N,) the result in ``cov_new`` is usable for this step (module docstring)."""
    self.fault_counts = dict.fromkeys(FAULT_KINDS, 0)
    self.restarts = 0
    """Successful recoveries."""
    self.given_up = 0
    """Shards given up after ``max_restarts`` failed recoveries."""
    self.steps = 0
    self.wait_s_total = 0.0
    """Seconds the caller spent blocked in ``collect`` waiting for results, summed."""
    self.last_wait_s = 0.0
    self.last_job_s = 0.0
    """Mean wall time of the jobs collected in the last step (copy-in, resets, backend step)."""
    self.job_s_total = 0.0
    self.jobs_collected = 0
    self._closed = False
    # build the backends in parallel, each in its own thread
    builds = [s.thread.submit(self._build, s) for s in self.shards]
    done, _ = futures.wait(builds, timeout=start_timeout_s)
    for s, f in zip(self.shards, builds):
      if f not in done:
        self.close()
        raise TimeoutError(f"external SLAM shard {s.index} was not built within {start_timeout_s} s")
      if f.exception() is not None:
        self.close()
        raise RuntimeError(f"external SLAM shard {s.index} (env ids {s.ids.tolist()}) could not be built: {f.exception()}") from f.exception()
      s.state = "ok"

  # --- shard jobs (run in the shard threads) --------------------------------------------------

  def _build(self, s: _Shard) -> None:
    backend = self.factory(s.ids, s.feed)
    if int(backend.num_envs) != len(s.ids):
      raise ValueError(f"the factory built a backend for {backend.num_envs} envs, the shard has {len(s.ids)}")
    import inspect

    try:
      s.takes_timeout = "timeout" in inspect.signature(backend.step).parameters
    except (TypeError, ValueError):
      s.takes_timeout = False
    s.backend = backend

  def _run_step(self, s: _Shard, packed: torch.Tensor, event, resets: dict) -> tuple[torch.Tensor, torch.Tensor, float]:
    t0 = time.perf_counter()
    if event is not None:
      event.synchronize()
    b = self._n_beams
    x = packed[s.lo : s.hi]
    kw = {"timeout": self.cfg.timeout_s} if s.takes_timeout else {}
    if resets:
      local = sorted(resets)
      s.backend.reset(torch.as_tensor(local, dtype=torch.long), torch.as_tensor(np.stack([resets[i] for i in local]), dtype=torch.float32), **kw)
    s.feed.value = x[:, b + 3 : b + 6]
    poses, covs = s.backend.step(x[:, :b], x[:, b : b + 3], **kw)
    covs = torch.as_tensor(covs).detach().to("cpu", torch.float32)
    poses = torch.as_tensor(poses).detach().to("cpu", torch.float32)
    return covs, poses, time.perf_counter() - t0

  def _restart(self, s: _Shard, poses: np.ndarray) -> None:
    """Recovery through the backend's own ``restart_worker(i, poses)`` (GtsamSlam)."""
    b = s.backend
    n_workers = max(int(getattr(b, "num_workers", 1) or 1), 1)
    for i in range(n_workers):
      local = b.worker_env_ids(i) if hasattr(b, "worker_env_ids") else list(range(len(s.ids)))
      b.restart_worker(i, poses=torch.as_tensor(poses[local], dtype=torch.float32))

  def _rebuild(self, s: _Shard, poses: np.ndarray) -> None:
    """Recovery by a fresh backend from the factory, placed at ``poses``."""
    self._build(s)
    s.backend.reset(torch.arange(len(s.ids)), torch.as_tensor(poses, dtype=torch.float32))

  @staticmethod
  def _close_backend(backend) -> None:
    if hasattr(backend, "close"):
      try:
        backend.close()
      except Exception:  # noqa: BLE001 - best effort on an abandoned backend
        pass

  # --- the caller's side ---------------------------------------------------------------------

  def reset(self, env_ids: np.ndarray | torch.Tensor, poses: np.ndarray | torch.Tensor) -> None:
    """New episodes for ``env_ids`` at ``poses`` (k, 3): queued to each healthy shard's next job;
    a held env is released. Envs of a shard that is recovering or given up stay held."""
    ids = np.asarray(torch.as_tensor(env_ids).detach().cpu(), dtype=np.int64).reshape(-1)
    p = np.asarray(torch.as_tensor(poses).detach().cpu(), dtype=np.float64).reshape(-1, 3)
    if len(ids) != len(p):
      raise ValueError(f"reset: {len(ids)} env ids but {len(p)} poses")
    self.epoch[ids] += 1
    for e, pose in zip(ids, p):
      s = self.shards[self._owner[e]]
      if s.state == "ok":
        s.pending_resets[int(e) - s.lo] = pose
        self.held[e] = False

  def reset_masked(self, mask: torch.Tensor, poses: torch.Tensor) -> None:
    """``reset`` of the envs where ``mask`` (N,) is true, ``poses`` (N, 3). On CUDA the mask and poses
    are copied off the device without waiting and applied at the next ``submit`` (no host sync)."""
    if mask.is_cuda:
      staged = torch.empty((self.num_envs, 4), pin_memory=True)
      staged.copy_(torch.cat([mask.float()[:, None], poses.float()], dim=-1), non_blocking=True)
      event = torch.cuda.Event()
      event.record()
      self._deferred.append((staged, event))
      return
    self._reset_from_mask(mask.detach().bool().numpy(), poses.detach())

  def _reset_from_mask(self, m: np.ndarray, poses: torch.Tensor) -> None:
    if m.any():
      ids = np.nonzero(m)[0]
      self.reset(ids, poses[torch.from_numpy(ids)])

  def _apply_deferred(self) -> None:
    for staged, event in self._deferred:
      event.synchronize()
      self._reset_from_mask(staged[:, 0].numpy() > 0.5, staged[:, 1:])
    self._deferred.clear()

  def submit(self, scans: torch.Tensor, odometry: torch.Tensor, true_poses: torch.Tensor) -> None:
    """Queues step t (scans (N, B), odometry (N, 3), true poses (N, 3)) to every healthy shard."""
    self._apply_deferred()
    self._poll_recoveries()
    self._n_beams = int(scans.shape[1])
    packed = torch.cat([scans.float(), odometry.float(), true_poses.float()], dim=-1).detach()
    if packed.is_cuda:
      cpu = torch.empty(packed.shape, pin_memory=True)  # the caching host allocator: no reuse before the copy is done
      cpu.copy_(packed, non_blocking=True)
      event = torch.cuda.Event()
      event.record()
    else:
      cpu, event = packed.clone(), None
    self._last_packed, self._last_event = cpu, event
    for s in self.shards:
      if s.state != "ok":
        continue
      resets, s.pending_resets = s.pending_resets, {}
      fut = s.thread.submit(self._run_step, s, cpu, event, resets)
      s.inflight.append(_Job(fut, self.epoch[s.lo : s.hi].copy()))

  def collect(self) -> None:
    """Waits for the results of step t - lag (module docstring) and updates ``latest()``."""
    waiting = [s for s in self.shards if s.state == "ok" and len(s.inflight) > self.cfg.lag]
    jobs = [s.inflight.popleft() for s in waiting]
    t0 = time.perf_counter()
    if jobs:
      futures.wait([j.future for j in jobs], timeout=self.cfg.timeout_s + _GRACE_S)
    wait = time.perf_counter() - t0
    job_s = []
    for s, job in zip(waiting, jobs):
      f = job.future
      if not f.done():
        self._fault(s, "timeout", f"no result within {self.cfg.timeout_s:.3g} s", stuck=True)
      elif f.exception() is not None:
        e = f.exception()
        self._fault(s, _fault_kind(e), f"{type(e).__name__}: {e}", stuck=False)
      else:
        cov, pose, dt = f.result()
        self._cov[s.lo : s.hi] = cov
        self._pose[s.lo : s.hi] = pose
        self._result_epoch[s.lo : s.hi] = job.epochs
        self._has[s.lo : s.hi] = True
        job_s.append(dt)
    valid = self._has & (self._result_epoch == self.epoch) & ~self.held
    _upload(self.valid, torch.from_numpy(valid))
    _upload(self.cov_new, self._cov)
    _upload(self.poses_new, self._pose)
    self.steps += 1
    self.last_wait_s = wait
    self.wait_s_total += wait
    self.last_job_s = float(np.mean(job_s)) if job_s else 0.0
    self.job_s_total += float(np.sum(job_s)) if job_s else 0.0
    self.jobs_collected += len(job_s)

  def latest(self) -> tuple[torch.Tensor, torch.Tensor]:
    """(cov_new (N, 3, 3), valid (N,) bool) on the env's device, as of the last ``collect``."""
    return self.cov_new, self.valid

  # --- faults -------------------------------------------------------------------------------------

  def _restart_poses(self, s: _Shard) -> np.ndarray:
    """Where a restarted shard's envs are placed: their last submitted ground-truth poses (a
    placeholder: the envs are held on U_old until their next episode reset re-places them)."""
    packed = self._last_packed
    if packed is None:
      return np.zeros((len(s.ids), 3))
    if self._last_event is not None:
      self._last_event.synchronize()
    return packed[s.lo : s.hi, -3:].double().numpy().copy()

  def _fault(self, s: _Shard, kind: str, message: str, stuck: bool) -> None:
    self.fault_counts[kind] += 1
    log.warning(
      "bridge: %s: %s (%s); its envs use U_old until their next episode; restarting it",
      s.describe(),
      message.splitlines()[0] if message else kind,
      kind,
    )
    s.state = "recovering"
    self.held[s.lo : s.hi] = True
    self._has[s.lo : s.hi] = False
    for j in s.inflight:
      j.future.cancel()
    s.inflight.clear()
    s.pending_resets.clear()
    self._start_recovery(s, fresh_thread=stuck and not hasattr(s.backend, "restart_worker"))

  def _start_recovery(self, s: _Shard, fresh_thread: bool) -> None:
    poses = self._restart_poses(s)
    s.recovery_started = time.monotonic()
    if not fresh_thread and hasattr(s.backend, "restart_worker"):
      s.recovery = s.thread.submit(self._restart, s, poses)
      return
    if fresh_thread:
      old_thread, old_backend = s.thread, s.backend
      old_thread.submit(self._close_backend, old_backend)  # runs if the stuck call ever returns
      old_thread.shutdown()
      s.thread = _SerialThread(f"aslam-bridge-shard-{s.index}")
    else:
      s.thread.submit(self._close_backend, s.backend)
    s.recovery = s.thread.submit(self._rebuild, s, poses)

  def _poll_recoveries(self) -> None:
    limit = max(30.0, 10.0 * self.cfg.timeout_s)
    for s in self.shards:
      if s.state != "recovering" or s.recovery is None:
        continue
      f = s.recovery
      if f.done() and f.exception() is None:
        s.state, s.recovery, s.failures = "ok", None, 0
        self.restarts += 1
        log.warning("bridge: %s restarted; its envs return to U_new at their next episode", s.describe())
        continue
      if not f.done() and time.monotonic() - s.recovery_started < limit:
        continue
      why = f"{type(f.exception()).__name__}: {f.exception()}" if f.done() else f"not finished after {limit:.0f} s"
      s.failures += 1
      if s.failures > self.cfg.max_restarts:
        s.state, s.recovery = "dead", None
        self.given_up += 1
        log.warning("bridge: %s: restart failed %d times (%s); giving up, its envs use U_old for the rest of the run", s.describe(), s.failures, why)
        continue
      log.warning("bridge: %s: restart failed (%s); retrying with a fresh backend", s.describe(), why)
      self._start_recovery(s, fresh_thread=not f.done())

  # --- statistics and shutdown ----------------------------------------------------------------------

  @property
  def faults(self) -> int:
    return sum(self.fault_counts.values())

  @property
  def shards_down(self) -> int:
    """Shards not currently usable (recovering or given up)."""
    return sum(s.state != "ok" for s in self.shards)

  def stats(self) -> dict[str, float]:
    """Cumulative counters and the last step's timings (for the per-step log)."""
    return {
      "faults": float(self.faults),
      **{f"faults_{k}": float(v) for k, v in self.fault_counts.items()},
      "restarts": float(self.restarts),
      "shards_down": float(self.shards_down),
      "wait_ms": 1e3 * self.last_wait_s,
      "job_ms": 1e3 * self.last_job_s,
    }

  def close(self) -> None:
    """Closes every backend (through its thread, after queued work) and stops the threads."""
    if self._closed:
      return
    self._closed = True
    closing = []
    for s in self.shards:
      for j in s.inflight:
        j.future.cancel()
      s.inflight.clear()
      if s.backend is not None:
        closing.append(s.thread.submit(self._close_backend, s.backend))
      s.thread.shutdown()
    if closing:
      futures.wait(closing, timeout=10.0)

  def __enter__(self) -> AsyncExternalSlam:
    return self

  def __exit__(self, *exc) -> None:
    self.close()
