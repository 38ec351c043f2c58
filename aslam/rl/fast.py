"""Throughput variants of the PPO learner and the rollout's policy step (issue 19, ``TrainConfig.fast``).

Every variant computes the same PPO as rsl-rl 5.5's ``PPO`` (same loss, epochs, mini-batches and
samples per update); ``tests/test_fast.py`` checks the exact ones against rsl-rl on the CPU.

- ``FastPPO.update`` with ``sync_free_update``: rsl-rl's recurrent mini-batch generator pads the
  trajectories once per update (``split_and_pad_trajectories``: a Python split into one tensor per
  trajectory) and then, per mini-batch, counts trajectories into a slice bound, gathers hidden
  states and unpads the GRU outputs with boolean masks, and reads three losses with ``.item()``:
  five host syncs per mini-batch. Here the padding is one scatter, the per-mini-batch trajectory
  ranges come from one ``tolist()`` per update, hidden states and unpadding are index gathers and
  the losses are summed on the device (one readback per update). The values are the same copies,
  so the update is the same to rounding (bit-identical on the CPU in the tests).
- ``packed_gru``: the GRU of a recurrent mini-batch runs on a packed sequence (cuDNN skips the
  padded steps, which are discarded anyway); the same function, rounding may differ.
- ``PolicyStep``: rsl-rl's ``act`` + ``process_env_step`` (actor and critic forward, sampling,
  log-probability, time-out bootstrap, storage writes, recurrent-state reset) as two functions
  over static buffers that write the rollout storage at a device-side step index, so that on
  CUDA each is one replayed CUDA graph.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from contextlib import contextmanager

import torch
import torch.nn as nn
from rsl_rl.algorithms import PPO
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict

__all__ = ["FastPPO", "PolicyStep", "padded_trajectories", "recurrent_batches", "set_tf32", "CudaGraph"]


def set_tf32(enabled: bool) -> tuple[bool, bool]:
  """Turns TF32 matmuls and cuDNN on or off; returns the previous (matmul, cudnn) settings."""
  prev = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
  torch.backends.cuda.matmul.allow_tf32 = enabled
  torch.backends.cudnn.allow_tf32 = enabled
  return prev


# --- recurrent mini-batches by index ------------------------------------------------------------


def padded_trajectories(dones: torch.Tensor, num_mini_batches: int) -> dict:
  """The trajectory layout of a rollout (one host sync): what rsl-rl's ``split_and_pad_trajectories``
  and its recurrent generator compute with masks, as indices.

  ``dones`` (T, N, 1). A trajectory starts at t = 0 and after every done; trajectories are ordered
  env-major, then by time (rsl-rl's order). Returns ``starts`` (T, N) bool, ``traj`` (T, N) long
  (trajectory of each sample), ``pos`` (T, N) long (its step within the trajectory), ``lengths``
  (K,) long, ``bounds``: per mini-batch of envs (rsl-rl's split ``i * N // M``) the python
  (first, last) trajectory range, and ``count`` K.
  """
  T, N = dones.shape[0], dones.shape[1]
  d = dones.reshape(T, N).bool()
  starts = torch.zeros_like(d)
  starts[0] = True
  starts[1:] = d[:-1]
  per_env = starts.sum(0)  # trajectories per env
  env_first = torch.cumsum(per_env, 0) - per_env  # first trajectory id of each env
  traj = env_first[None, :] + torch.cumsum(starts.long(), 0) - 1
  t = torch.arange(T, device=d.device)[:, None].expand(T, N)
  start_t = torch.cummax(torch.where(starts, t, torch.zeros_like(t)), 0).values
  pos = t - start_t
  cuts = [i * N // num_mini_batches for i in range(num_mini_batches + 1)]
  sizes = torch.stack([per_env[a:b].sum() for a, b in zip(cuts[:-1], cuts[1:])])
  host = torch.cat([sizes, per_env.sum()[None]]).tolist()  # the one host sync
  count = int(host[-1])
  bounds, first = [], 0
  for s in host[:-1]:
    bounds.append((first, first + int(s)))
    first += int(s)
  lengths = torch.zeros(count, dtype=torch.long, device=d.device)
  lengths.index_put_((traj.reshape(-1),), torch.ones(T * N, dtype=torch.long, device=d.device), accumulate=True)
  return {"starts": starts, "traj": traj, "pos": pos, "lengths": lengths, "bounds": bounds, "cuts": cuts, "count": count}


def _pad(x: torch.Tensor, lay: dict) -> torch.Tensor:
  """(T, N, ...) -> (T, K, ...) zero-padded trajectories (rsl-rl's layout)."""
  T = x.shape[0]
  out = x.new_zeros((T, lay["count"], *x.shape[2:]))
  out[lay["pos"].reshape(-1), lay["traj"].reshape(-1)] = x.reshape(T * x.shape[1], *x.shape[2:])
  return out


def recurrent_batches(storage: RolloutStorage, num_mini_batches: int, num_epochs: int) -> Generator[tuple[RolloutStorage.Batch, dict], None, None]:
  """rsl-rl's ``recurrent_mini_batch_generator`` by index: the same batches (same values, same
  order), each with an ``unpad`` dict (``index`` into the (K_b * T) flat trajectory-major output,
  ``lengths`` (K_b,) on the CPU, ``T``) for ``FastPPO``'s models."""
  st = storage
  if not 1 <= num_mini_batches <= st.num_envs:
    raise ValueError(f"num_mini_batches must be between 1 and the number of environments, got {num_mini_batches}")
  lay = padded_trajectories(st.dones, num_mini_batches)
  T = st.num_transitions_per_env
  obs = TensorDict({k: _pad(v, lay) for k, v in st.observations.items()}, batch_size=[T, lay["count"]], device=st.observations.device)
  masks = lay["pos"].new_zeros((T, lay["count"]), dtype=torch.bool)
  masks[lay["pos"].reshape(-1), lay["traj"].reshape(-1)] = True
  flat = (lay["traj"] * T + lay["pos"]).transpose(0, 1)  # (N, T): sample (e, t) in the (K*T) traj-major output
  st_env = lay["starts"].transpose(0, 1)  # (N, T)

  def hidden(saved):
    if saved is None:
      return None
    # (T, layers, N, H) -> the states at trajectory starts, env-major then time: (K, layers, H)
    hs = [h.permute(2, 0, 1, 3)[st_env] for h in saved]
    return hs

  start = getattr(st, "hidden_at_start", None)
  if start is not None:  # PolicyStep(hidden_at_start): the states at t = 0; after an episode end they are 0

    def hidden(h0):
      if h0 is None:
        return None
      out = h0.new_zeros(lay["count"], h0.shape[0], h0.shape[2])
      out[lay["traj"][0]] = h0.permute(1, 0, 2)
      return [out]

    ha, hc = hidden(start[0]), hidden(start[1])
  else:
    ha, hc = hidden(st.saved_hidden_state_a), hidden(st.saved_hidden_state_c)

  def pick(hs, first: int, last: int):
    if hs is None:
      return None
    b = [h[first:last].transpose(1, 0).contiguous() for h in hs]
    return b[0] if len(b) == 1 else tuple(b)

  lengths_cpu = lay["lengths"].cpu()
  for _ in range(num_epochs):
    for i, (first, last) in enumerate(lay["bounds"]):
      start, stop = lay["cuts"][i], lay["cuts"][i + 1]

      unpad = {"index": (flat[start:stop] - first * T).reshape(-1), "lengths": lengths_cpu[first:last], "T": T}
      yield (
        RolloutStorage.Batch(
          observations=obs[:, first:last],
          actions=st.actions[:, start:stop],
          values=st.values[:, start:stop],
          advantages=st.advantages[:, start:stop],
          returns=st.returns[:, start:stop],
          old_actions_log_prob=st.actions_log_prob[:, start:stop],
          old_distribution_params=tuple(p[:, start:stop] for p in st.distribution_params),
          hidden_states=(pick(ha, first, last), pick(hc, first, last)),
          masks=masks[:, first:last],
        ),
        unpad,
      )


@contextmanager
def _unpad_by_index(models, unpad: dict, packed: bool):
  """Lets aslam's RNNModel unpad by ``unpad['index']`` (and run packed) inside the block."""
  for m in models:
    m._fast_unpad = {**unpad, "packed": packed}
  try:
    yield
  finally:
    for m in models:
      m._fast_unpad = None


class FastPPO(PPO):
  """rsl-rl's PPO with the ``sync_free_update`` update (module docstring); with it off, ``update``
  is rsl-rl's.

  Args (besides rsl-rl PPO's):
    sync_free_update: the update by index, with device-side loss sums.
    packed_gru: the recurrent mini-batches' GRU on packed sequences (with sync_free_update).
  """

  def __init__(self, *args, sync_free_update: bool = False, packed_gru: bool = False, **kwargs):
    super().__init__(*args, **kwargs)
    self.sync_free_update = sync_free_update
    self.packed_gru = packed_gru

  def update(self) -> dict[str, float]:
    recurrent = self.actor.is_recurrent or self.critic.is_recurrent
    if not self.sync_free_update or self.rnd or self.symmetry or not recurrent:
      if getattr(self.storage, "hidden_at_start", None) is not None:
        raise RuntimeError("the rollout kept recurrent states at its start only (fast.hidden_at_start): rsl-rl's update cannot read them")
      return super().update()
    adaptive = self.desired_kl is not None and self.schedule == "adaptive"
    sums = torch.zeros(3, device=self.device)
    models = [m for m in (self._raw_actor, self._raw_critic) if getattr(m, "is_recurrent", False)]
    for batch, unpad in recurrent_batches(self.storage, self.num_mini_batches, self.num_learning_epochs):
      if self.normalize_advantage_per_mini_batch and batch.advantages.numel() > 1:
        with torch.no_grad():
          batch.advantages = (batch.advantages - batch.advantages.mean()) / (batch.advantages.std() + 1e-8)
      with (
        torch.amp.autocast(device_type=torch.device(self.device).type, enabled=self.use_mixed_precision, dtype=torch.bfloat16),
        _unpad_by_index(models, unpad, self.packed_gru),
      ):
        self.actor(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[0], stochastic_output=True)
        log_prob = self.actor.get_output_log_prob(batch.actions)
        values = self.critic(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[1])
        dist_params = self.actor.output_distribution_params
        entropy = self.actor.output_entropy
        if adaptive:  # the learning-rate rule reads the KL on the host (as in rsl-rl)
          self._adapt_learning_rate(batch.old_distribution_params, dist_params)
        ratio = torch.exp(log_prob - batch.old_actions_log_prob.squeeze(-1))
        adv = batch.advantages.squeeze(-1)
        surrogate_loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1.0 - self.clip_param, 1.0 + self.clip_param)).mean()
        if self.use_clipped_value_loss:
          value_clipped = batch.values + (values - batch.values).clamp(-self.clip_param, self.clip_param)
          value_loss = torch.max((values - batch.returns).pow(2), (value_clipped - batch.returns).pow(2)).mean()
        else:
          value_loss = (batch.returns - values).pow(2).mean()
        loss = surrogate_loss + self.value_loss_coef * value_loss - self.entropy_coef * entropy.mean()
      self.optimizer.zero_grad()
      loss.backward()
      if self.is_multi_gpu:
        self.reduce_parameters()
      nn.utils.clip_grad_norm_(self.actor.parameters(), self.max_grad_norm)
      nn.utils.clip_grad_norm_(self.critic.parameters(), self.max_grad_norm)
      self.optimizer.step()
      sums += torch.stack([value_loss.detach(), surrogate_loss.detach(), entropy.mean().detach()]).float()
    obs = self.storage.observations.flatten(0, 1)
    self.actor.update_normalization(obs)
    self.critic.update_normalization(obs)
    value, surrogate, ent = (sums / (self.num_learning_epochs * self.num_mini_batches)).tolist()
    self.storage.clear()
    return {"value": value, "surrogate": surrogate, "entropy": ent}

  def _adapt_learning_rate(self, old_params, new_params) -> None:
    with torch.inference_mode():
      kl_mean = torch.mean(self.actor.get_kl_divergence(old_params, new_params))
      if self.is_multi_gpu:
        torch.distributed.all_reduce(kl_mean, op=torch.distributed.ReduceOp.SUM)
        kl_mean /= self.gpu_world_size
      if self.gpu_global_rank == 0:
        if kl_mean > self.desired_kl * 2.0:
          self.learning_rate = max(1e-5, self.learning_rate / 1.5)
        elif kl_mean < self.desired_kl / 2.0 and kl_mean > 0.0:
          self.learning_rate = min(1e-2, self.learning_rate * 1.5)
      if self.is_multi_gpu:
        lr = torch.tensor(self.learning_rate, device=self.device)
        torch.distributed.broadcast(lr, src=0)
        self.learning_rate = lr.item()
      for g in self.optimizer.param_groups:
        g["lr"] = self.learning_rate


# --- CUDA graphs --------------------------------------------------------------------------------


class CudaGraph:
  """``fn`` captured as a torch CUDA graph on ``device`` (replayed by ``__call__``), or run eagerly
  when ``capture`` is False or the device is the CPU. ``generators``: torch generators the captured
  work draws from (registered with the graph so that each replay draws fresh numbers)."""

  def __init__(self, fn: Callable[[], None], device: torch.device, capture: bool = True, generators=(), warmup: Callable[[], None] | None = None):
    self.fn = fn
    self.graph = None
    if capture and torch.device(device).type == "cuda":
      if warmup is not None:
        s = torch.cuda.Stream(device)
        s.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(s):
          warmup()
        torch.cuda.current_stream(device).wait_stream(s)
      g = torch.cuda.CUDAGraph()
      for gen in generators:
        g.register_generator_state(gen)
      with torch.cuda.graph(g, capture_error_mode="thread_local"):
        fn()
      self.graph = g

  def __call__(self) -> None:
    if self.graph is not None:
      self.graph.replay()
    else:
      self.fn()


def _bind_hidden(model, h: torch.Tensor | None) -> None:
  rnn = getattr(model, "rnn", None)
  if rnn is not None and h is not None:
    rnn.hidden_state = h


class PolicyStep:
  """rsl-rl PPO's ``act`` + ``process_env_step`` over static buffers (module docstring).

  ``begin()`` at the start of a rollout, then per step ``actions = act(obs)``, the env step and
  ``process(rewards, dones, time_outs)``; ``end()`` after the last step (the storage is then full,
  as after rsl-rl's loop). ``after_update()`` once the learner changed the models (rebinds buffers
  that rsl-rl's update replaces instead of writing in place: the observation normalizer's sd).

  The stored transitions, the recurrent states and the random draws are those of rsl-rl's
  functions (same order of operations and of random numbers); on CUDA the two halves are CUDA
  graphs, captured on the first ``act`` (the eager first step also loads every kernel).
  """

  def __init__(self, alg: PPO, obs: TensorDict, capture: bool = True, hidden_at_start: bool = False):
    self.alg = alg
    st = alg.storage
    self.device = torch.device(alg.device)
    self.capture = capture and self.device.type == "cuda"
    actor, critic = alg._raw_actor, alg._raw_critic
    n = st.num_envs
    self.obs_in = obs.clone()
    self.rew_in = torch.zeros(n, device=self.device)
    self.done_in = torch.zeros(n, dtype=torch.long, device=self.device)
    self.tout_in = torch.zeros(n, dtype=torch.bool, device=self.device)
    self.idx = torch.zeros(1, dtype=torch.long, device=self.device)
    self.actions = torch.zeros(n, *st.actions.shape[2:], device=self.device)
    self.values = torch.zeros(n, 1, device=self.device)
    self.h = []
    for m in (actor, critic):
      rnn = getattr(m, "rnn", None)
      if rnn is None:
        self.h.append(None)
        continue
      if isinstance(rnn.hidden_state, tuple):
        raise NotImplementedError("PolicyStep supports GRU (single-tensor) recurrent states")
      h = rnn.hidden_state
      self.h.append(h.clone() if h is not None else torch.zeros(rnn.rnn.num_layers, n, rnn.rnn.hidden_size, device=self.device))
    ha, hc = self.h
    self.hidden_at_start = hidden_at_start
    self.h0 = [h.clone() if h is not None else None for h in self.h]
    """The recurrent states at the rollout's start (``hidden_at_start``: all the update needs)."""
    if hidden_at_start:
      st.hidden_at_start = self.h0
    else:
      if ha is not None and st.saved_hidden_state_a is None:
        st.saved_hidden_state_a = [torch.zeros(st.num_transitions_per_env, *ha.shape, device=self.device)]
      if hc is not None and st.saved_hidden_state_c is None:
        st.saved_hidden_state_c = [torch.zeros(st.num_transitions_per_env, *hc.shape, device=self.device)]
    self._act_graph: CudaGraph | None = None
    self._proc_graph: CudaGraph | None = None
    self._buffers: dict[str, torch.Tensor] = {}
    self.steps = 0
    self.capture_error: str | None = None
    """Why the capture failed (then both halves run eagerly), or None."""

  # the two halves (the functions a CUDA graph records) -------------------------------------------

  def _act(self) -> None:
    alg, st, i = self.alg, self.alg.storage, self.idx
    actor, critic = alg.actor, alg.critic
    ha, hc = self.h
    for m, h in ((alg._raw_actor, ha), (alg._raw_critic, hc)):
      _bind_hidden(m, h)
    if not self.hidden_at_start:
      if ha is not None:
        st.saved_hidden_state_a[0].index_copy_(0, i, ha[None])
      if hc is not None:
        st.saved_hidden_state_c[0].index_copy_(0, i, hc[None])
    actions = actor(self.obs_in, stochastic_output=True).detach()
    values = critic(self.obs_in).detach()
    log_prob = actor.get_output_log_prob(actions).detach()
    params = tuple(p.detach() for p in actor.output_distribution_params)
    if st.distribution_params is None:
      st.distribution_params = tuple(torch.zeros(st.num_transitions_per_env, *p.shape, device=self.device) for p in params)
    for k, v in self.obs_in.items():
      st.observations[k].index_copy_(0, i, v[None])
    st.actions.index_copy_(0, i, actions[None])
    st.values.index_copy_(0, i, values[None])
    st.actions_log_prob.index_copy_(0, i, log_prob.view(1, -1, 1))
    for buf, p in zip(st.distribution_params, params):
      buf.index_copy_(0, i, p[None])
    for m, h in ((alg._raw_actor, ha), (alg._raw_critic, hc)):
      if h is not None:
        h.copy_(m.rnn.hidden_state)
        m.rnn.hidden_state = h
    self.actions.copy_(actions)
    self.values.copy_(values)

  def _process(self) -> None:
    alg, st, i = self.alg, self.alg.storage, self.idx
    rewards = self.rew_in.clone()
    rewards += alg.gamma * torch.squeeze(self.values * self.tout_in.unsqueeze(1), 1)
    st.rewards.index_copy_(0, i, rewards.view(1, -1, 1))
    st.dones.index_copy_(0, i, self.done_in.view(1, -1, 1).to(st.dones.dtype))
    keep = (self.done_in == 0).to(torch.float32).view(1, -1, 1)
    for h in self.h:
      if h is not None:
        h.mul_(keep)
    self.idx += 1

  # the rollout API -----------------------------------------------------------------------------

  def begin(self) -> None:
    self.idx.zero_()
    self.steps = 0
    for h0, h in zip(self.h0, self.h):
      if h is not None:
        h0.copy_(h)
    if not self._buffers:  # the tensors the graphs will read (kept by after_update)
      self._buffers = self._snapshot()

  def act(self, obs: TensorDict) -> torch.Tensor:
    self.obs_in.update_(obs)
    if self.capture and self._act_graph is None and self.steps > 0:
      try:
        self._capture()
      except Exception as e:  # keep going eagerly (same functions), and say why
        self.capture, self._act_graph, self._proc_graph = False, None, None
        self.capture_error = f"{type(e).__name__}: {e}"
        print(f"PolicyStep: capture failed, running eagerly ({self.capture_error})", flush=True)
    (self._act_graph or self._act)()
    return self.actions

  def process(self, rewards: torch.Tensor, dones: torch.Tensor, time_outs: torch.Tensor) -> None:
    self.rew_in.copy_(rewards)
    self.done_in.copy_(dones)
    self.tout_in.copy_(time_outs)
    (self._proc_graph or self._process)()
    self.steps += 1

  def end(self) -> None:
    """The storage is full (rsl-rl's ``step`` counter) and the models hold the static states."""
    st = self.alg.storage
    st.step = st.num_transitions_per_env
    for m, h in zip((self.alg._raw_actor, self.alg._raw_critic), self.h):
      _bind_hidden(m, h)

  def _snapshot(self) -> dict[str, torch.Tensor]:
    out = {}
    for prefix, m in (("a.", self.alg._raw_actor), ("c.", self.alg._raw_critic)):
      for name, b in m.named_buffers():
        out[prefix + name] = b
    return out

  def _capture(self) -> None:
    saved = [h.clone() if h is not None else None for h in self.h]
    idx = self.idx.clone()

    def restore():
      for h, s in zip(self.h, saved):
        if h is not None:
          h.copy_(s)
      self.idx.copy_(idx)

    def warm():
      self._act()
      self._process()
      restore()

    try:
      self._act_graph = CudaGraph(self._act, self.device, warmup=warm)
      self._proc_graph = CudaGraph(self._process, self.device)
    finally:
      restore()
    self._buffers = self._snapshot()

  def after_update(self) -> None:
    """Copies buffers the update replaced (rsl-rl reassigns the normalizer's ``_std``) back into
    the tensors the graphs read, and rebinds them."""
    if not self._buffers:
      return
    now = self._snapshot()
    for name, old in self._buffers.items():
      new = now.get(name)
      if new is not None and new is not old:
        with torch.no_grad():
          old.copy_(new)
        prefix, path = name[:2], name[2:]
        model = self.alg._raw_actor if prefix == "a." else self.alg._raw_critic
        owner_path, _, attr = path.rpartition(".")
        owner = model.get_submodule(owner_path) if owner_path else model
        setattr(owner, attr, old)
