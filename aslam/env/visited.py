"""Visited cells on an unbounded grid: one open-addressing hash table per env, on the device.

The grid has square cells of side ``cell_size`` anchored at the world origin; the cell of a
point (x, y) is (floor(x / cell_size), floor(y / cell_size)) as two int32, so the grid spans
+-2^31 cells (+-214,000 km at 0.1 m): no map size is needed a priori.

Storage per env (allocated once): ``capacity`` slots (a power of two) holding the packed
int64 cell key and the step ``stamp`` at which the robot last occupied that cell (-1 marks
an empty slot). Lookup is linear probing from a 32-bit hash of the key, at most
``max_probes`` slots. One thread per env runs the whole update, so no atomics are needed.

Each ``update(pos)`` per env: advance the env's clock t, find the current cell;
- never seen: insert it with stamp t, ``is_new`` = 1;
- seen: ``age`` = t - stamp, then stamp = t (the stamp is refreshed every step the robot
  stays, so age counts steps since the robot last *occupied* the cell);
- ``entered`` = the cell differs from the previous step's cell.

Overflow: when the probe limit is reached without finding the key or an empty slot, the
cell counts as neither new nor entered (no reward) and the env's ``overflow`` counter is
incremented; nothing is reallocated. A 2048-step episode at 0.04 m per step visits at most
about 1,200 cells of 0.1 m, so the default 4,096 slots keep the load factor under 0.3
(overflow needs a pathological trajectory); ``overflow`` is logged per iteration.
"""

from __future__ import annotations

import torch
import warp as wp

from aslam.warp_util import PER_ENV_BLOCK_DIM, launch_stream

__all__ = ["VisitedCells"]


_H1 = wp.constant(wp.uint32(0x9E3779B1))
_H2 = wp.constant(wp.uint32(0x85EBCA77))
_H3 = wp.constant(wp.uint32(0x7FEB352D))
_H4 = wp.constant(wp.uint32(0x846CA68B))


@wp.func
def _cell_hash(ix: wp.int32, iy: wp.int32) -> wp.uint32:
  """A 32-bit mix (lowbias32) of the two cell coordinates."""
  h = wp.uint32(ix) * _H1 ^ (wp.uint32(iy) * _H2)
  h = h ^ (h >> wp.uint32(16))
  h = h * _H3
  h = h ^ (h >> wp.uint32(15))
  h = h * _H4
  h = h ^ (h >> wp.uint32(16))
  return h


@wp.func
def _cell_key(ix: wp.int32, iy: wp.int32) -> wp.int64:
  """Packs (ix, iy) into one int64: ix in the high 32 bits, iy's bit pattern in the low 32."""
  return (wp.int64(ix) << wp.int64(32)) | (wp.int64(iy) & wp.int64(0xFFFFFFFF))


@wp.func
def _visit(
  e: int,
  ix: wp.int32,
  iy: wp.int32,
  t: int,
  capacity: int,
  max_probes: int,
  keys: wp.array2d(dtype=wp.int64),
  stamps: wp.array2d(dtype=int),
) -> wp.vec2i:
  """Looks up / inserts cell (ix, iy) for env e at time t; returns (status, age) with status
  0 found, 1 inserted, 2 overflow."""
  key = _cell_key(ix, iy)
  mask = wp.uint32(capacity - 1)
  h = _cell_hash(ix, iy)
  for p in range(max_probes):
    s = int((h + wp.uint32(p)) & mask)
    st = stamps[e, s]
    if st < 0:
      keys[e, s] = key
      stamps[e, s] = t
      return wp.vec2i(1, 0)
    if keys[e, s] == key:
      stamps[e, s] = t
      return wp.vec2i(0, t - st)
  return wp.vec2i(2, 0)


@wp.func
def _cell_of(x: float, y: float, inv_cell: float) -> wp.vec2i:
  # floor, clamped to the int32 range (a finite position never gets near it)
  fx = wp.clamp(wp.floor(x * inv_cell), -2147483000.0, 2147483000.0)
  fy = wp.clamp(wp.floor(y * inv_cell), -2147483000.0, 2147483000.0)
  return wp.vec2i(int(fx), int(fy))


@wp.kernel
def _update_kernel(
  # Model:
  inv_cell: float,
  capacity: int,
  max_probes: int,
  # Data in:
  pos: wp.array2d(dtype=float),
  # Data in/out:
  keys: wp.array2d(dtype=wp.int64),
  stamps: wp.array2d(dtype=int),
  clock: wp.array(dtype=int),
  prev_cell: wp.array2d(dtype=int),
  count: wp.array(dtype=int),
  overflow: wp.array(dtype=int),
  # Data out:
  is_new_out: wp.array(dtype=int),
  entered_out: wp.array(dtype=int),
  age_out: wp.array(dtype=int),
):
  e = wp.tid()
  t = clock[e] + 1
  clock[e] = t
  x = pos[e, 0]
  y = pos[e, 1]
  if not (wp.isfinite(x) and wp.isfinite(y)):
    overflow[e] = overflow[e] + 1
    is_new_out[e] = 0
    entered_out[e] = 0
    age_out[e] = 0
    return
  c = _cell_of(x, y, inv_cell)
  r = _visit(e, c[0], c[1], t, capacity, max_probes, keys, stamps)
  moved = int(c[0] != prev_cell[e, 0] or c[1] != prev_cell[e, 1])
  prev_cell[e, 0] = c[0]
  prev_cell[e, 1] = c[1]
  if r[0] == 2:
    overflow[e] = overflow[e] + 1
    is_new_out[e] = 0
    entered_out[e] = 0
    age_out[e] = 0
    return
  if r[0] == 1:
    count[e] = count[e] + 1
  is_new_out[e] = int(r[0] == 1)
  entered_out[e] = moved
  age_out[e] = r[1]


@wp.kernel
def _clear_kernel(
  # Data in:
  mask: wp.array(dtype=wp.bool),
  # Data out:
  stamps_out: wp.array2d(dtype=int),
):
  """One thread per (env, lane of 64): a masked-off env costs 64 reads, not one per slot (this runs
  at every auto-reset with a mostly-false mask); lanes write interleaved slots (coalesced)."""
  e, lane = wp.tid()
  if not mask[e]:
    return
  for s in range(lane, stamps_out.shape[1], 64):
    stamps_out[e, s] = -1


@wp.kernel
def _seed_kernel(
  # Model:
  inv_cell: float,
  capacity: int,
  max_probes: int,
  # Data in:
  mask: wp.array(dtype=wp.bool),
  pos: wp.array2d(dtype=float),
  # Data out:
  keys_out: wp.array2d(dtype=wp.int64),
  stamps_out: wp.array2d(dtype=int),
  clock_out: wp.array(dtype=int),
  prev_cell_out: wp.array2d(dtype=int),
  count_out: wp.array(dtype=int),
  overflow_out: wp.array(dtype=int),
):
  e = wp.tid()
  if not mask[e]:
    return
  clock_out[e] = 0
  overflow_out[e] = 0
  count_out[e] = 0
  c = _cell_of(pos[e, 0], pos[e, 1], inv_cell)
  prev_cell_out[e, 0] = c[0]
  prev_cell_out[e, 1] = c[1]
  r = _visit(e, c[0], c[1], 0, capacity, max_probes, keys_out, stamps_out)
  if r[0] == 1:
    count_out[e] = 1


class VisitedCells:
  """Per-env visited-cell tables for N envs (see the module docstring).

  Torch views (written in place, pointers fixed):
    is_new (N,) bool, entered (N,) bool, age (N,) int32: outputs of the last ``update``;
    count (N,) int32: distinct cells visited this episode (the spawn cell included);
    overflow (N,) int32: updates this episode that hit the probe limit.
  """

  def __init__(self, num_envs: int, cell_size: float, device: torch.device | str, capacity: int = 4096, max_probes: int = 64):
    if capacity < 2 or capacity & (capacity - 1):
      raise ValueError(f"capacity must be a power of two >= 2, got {capacity}")
    if not 1 <= max_probes <= capacity:
      raise ValueError(f"max_probes must be in [1, capacity], got {max_probes}")
    if cell_size <= 0:
      raise ValueError(f"cell_size must be > 0, got {cell_size}")
    wp.init()
    self.num_envs, self.capacity, self.max_probes = num_envs, capacity, max_probes
    self.cell_size = float(cell_size)
    self.device = torch.device(device)
    n, dev = num_envs, self.device
    self.keys = torch.zeros(n, capacity, dtype=torch.int64, device=dev)
    self.stamps = torch.full((n, capacity), -1, dtype=torch.int32, device=dev)
    self.clock = torch.zeros(n, dtype=torch.int32, device=dev)
    self.prev_cell = torch.zeros(n, 2, dtype=torch.int32, device=dev)
    self.count = torch.zeros(n, dtype=torch.int32, device=dev)
    self.overflow = torch.zeros(n, dtype=torch.int32, device=dev)
    self._is_new = torch.zeros(n, dtype=torch.int32, device=dev)
    self._entered = torch.zeros(n, dtype=torch.int32, device=dev)
    self.age = torch.zeros(n, dtype=torch.int32, device=dev)
    self._pos = torch.zeros(n, 2, dtype=torch.float32, device=dev)
    self._mask = torch.zeros(n, dtype=torch.bool, device=dev)
    w = wp.from_torch
    self._w = dict(
      keys=w(self.keys, dtype=wp.int64),
      stamps=w(self.stamps, dtype=wp.int32),
      clock=w(self.clock, dtype=wp.int32),
      prev_cell=w(self.prev_cell, dtype=wp.int32),
      count=w(self.count, dtype=wp.int32),
      overflow=w(self.overflow, dtype=wp.int32),
      is_new=w(self._is_new, dtype=wp.int32),
      entered=w(self._entered, dtype=wp.int32),
      age=w(self.age, dtype=wp.int32),
      pos=w(self._pos, dtype=wp.float32),
      mask=w(self._mask, dtype=wp.bool),
    )
    self._wp_device = self._w["keys"].device

  @property
  def is_new(self) -> torch.Tensor:
    return self._is_new.bool()

  @property
  def entered(self) -> torch.Tensor:
    return self._entered.bool()

  def _launch(self, kernel, dim, inputs, outputs) -> None:
    # one thread per env walks a hash chain (latency bound): the small per-env block size
    if self._wp_device.is_cuda:
      stream = launch_stream(self._wp_device)
      wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=self._wp_device, stream=stream, block_dim=PER_ENV_BLOCK_DIM)
    else:
      wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=self._wp_device)

  def update(self, pos: torch.Tensor) -> None:
    """One step for every env at ground-truth positions ``pos`` (N, >=2); fills is_new, entered, age."""
    self._pos.copy_(pos[:, :2])
    w = self._w
    self._launch(
      _update_kernel,
      self.num_envs,
      [1.0 / self.cell_size, self.capacity, self.max_probes, w["pos"]],
      [w["keys"], w["stamps"], w["clock"], w["prev_cell"], w["count"], w["overflow"], w["is_new"], w["entered"], w["age"]],
    )

  def reset(self, mask: torch.Tensor, pos: torch.Tensor) -> None:
    """Empties the tables of the envs where ``mask`` (N,) is true and marks their cell at ``pos`` (N, >=2)
    as visited at time 0 (no reward)."""
    self._mask.copy_(mask)
    self._pos.copy_(pos[:, :2])
    w = self._w
    self._launch(_clear_kernel, (self.num_envs, 64), [w["mask"]], [w["stamps"]])
    self._launch(
      _seed_kernel,
      self.num_envs,
      [1.0 / self.cell_size, self.capacity, self.max_probes, w["mask"], w["pos"]],
      [w["keys"], w["stamps"], w["clock"], w["prev_cell"], w["count"], w["overflow"]],
    )
