"""The learner's throughput variants timed in one process (``aslam bench --what learner``).

The learner's cost depends on the sizes (envs, steps, observation and network sizes) and on how
often episodes end (the recurrent mini-batches pad one trajectory per episode piece), not on the
observation values, so the rollout is driven by ``FakeEnv``: random observations of the real
env's sizes, episodes ending at ``done_rate`` per step. Each variant (``LEARNER_VARIANTS``, a
``FastConfig``) gets its own runner from the same seed; per variant the table has
- ``policy``: ms per rollout step (action sampling + transition storage for N envs),
- ``update``: ms per PPO update (returns + epochs x mini-batches over N x T samples),
- ``iteration``: ms per iteration (rollout + update) without a sync per step, i.e. as training
  runs (the fake env's own step is in it: a few random draws).
"""

from __future__ import annotations

import dataclasses
import gc
import statistics
import time
from typing import Any

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

__all__ = ["FakeEnv", "LEARNER_VARIANTS", "bench_learner", "make_runner"]

LEARNER_VARIANTS: dict[str, dict[str, Any]] = {
  "rsl-rl": {},
  "sync-free update": {"sync_free_update": True},
  "sync-free, packed gru": {"sync_free_update": True, "packed_gru": True},
  "graph policy": {"graph_policy": True},
  "exact (graph + sync-free)": {"graph_policy": True, "sync_free_update": True},
  "exact + hidden at start": {"graph_policy": True, "sync_free_update": True, "hidden_at_start": True},
  "tf32": {"tf32": True},
  "bf16 autocast": {"bf16": True},
  "exact + tf32": {"graph_policy": True, "sync_free_update": True, "hidden_at_start": True, "tf32": True},
  "exact + tf32 + packed": {"graph_policy": True, "sync_free_update": True, "hidden_at_start": True, "packed_gru": True, "tf32": True},
  "compile": {"compile": "default"},
}
"""Named ``FastConfig`` settings compared by ``bench --what learner``."""

DEFAULT_VARIANTS = tuple(k for k in LEARNER_VARIANTS if k != "compile")
"""All but torch.compile (its compilation takes minutes; name it to include it)."""


class FakeEnv(VecEnv):
  """Random observations with the sizes of ``ActiveSlamEnv`` and episodes that end at random
  (probability ``done_rate`` per step, or at ``max_episode_length``). For learner benchmarks and tests.

  Args:
    num_envs: N.
    obs_dim: size of the 'policy' group (130: 128 beams, yaw, U).
    privileged_dim: size of a 'privileged' group (0: none).
    done_rate: probability per env and step that an episode ends.
    max_episode_length: time-out (steps).
    device: torch device.
    seed: seeds the observations, rewards and episode ends.
  """

  def __init__(
    self,
    num_envs: int,
    obs_dim: int = 130,
    privileged_dim: int = 0,
    done_rate: float = 1 / 400,
    max_episode_length: int = 2048,
    device: str | torch.device = "cpu",
    seed: int = 0,
  ):
    if num_envs < 1 or obs_dim < 1 or not 0 <= done_rate <= 1:
      raise ValueError(f"FakeEnv: need num_envs >= 1, obs_dim >= 1 and done_rate in [0, 1], got {num_envs}, {obs_dim}, {done_rate}")
    self.num_envs, self.num_actions = num_envs, 2
    self.obs_dim, self.privileged_dim, self.done_rate = obs_dim, privileged_dim, done_rate
    self.max_episode_length = max_episode_length
    self.device = torch.device(device)
    self.cfg = {"fake": True, "done_rate": done_rate}
    self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long, device=self.device)
    self._gen = torch.Generator(device=self.device)
    self._gen.manual_seed(seed)
    self._obs = self._observe()

  def _observe(self) -> TensorDict:
    g = {"policy": torch.randn(self.num_envs, self.obs_dim, generator=self._gen, device=self.device)}
    if self.privileged_dim:
      g["privileged"] = torch.randn(self.num_envs, self.privileged_dim, generator=self._gen, device=self.device)
    return TensorDict(g, batch_size=[self.num_envs], device=self.device)

  def get_observations(self) -> TensorDict:
    return self._obs

  def step(self, actions: torch.Tensor):
    n = self.num_envs
    self.episode_length_buf += 1
    ended = torch.rand(n, generator=self._gen, device=self.device) < self.done_rate
    timeout = (self.episode_length_buf >= self.max_episode_length) & ~ended
    done = ended | timeout
    rewards = 0.1 * torch.randn(n, generator=self._gen, device=self.device) - 0.01 * actions.square().sum(-1)
    self.episode_length_buf.masked_fill_(done, 0)
    self._obs = self._observe()
    return self._obs, rewards, done.long(), {"time_outs": timeout, "log": {}}


def make_runner(
  num_envs: int, steps_per_env: int, fast: dict[str, Any] | None = None, device: str = "cpu", seed: int = 0, done_rate: float = 1 / 400, **train_kw
):
  """A TrainConfig-built AslamRunner over a FakeEnv (policy, PPO and fast settings as in training)."""
  from aslam.rl.config import FastConfig, resolve, rsl_rl_cfg, train_config
  from aslam.rl.runner import AslamRunner

  cfg = resolve(train_config(num_envs=num_envs, steps_per_env=steps_per_env, device=device, seed=seed, fast=FastConfig(**(fast or {})), **train_kw))
  torch.manual_seed(cfg.seed)
  env = FakeEnv(num_envs, device=device, seed=seed, done_rate=done_rate)
  runner = AslamRunner(env, rsl_rl_cfg(cfg, privileged=False), log_dir=None, device=device, progress=lambda s: None, fast=cfg.fast)
  return env, runner, cfg


def _sync(device: torch.device) -> None:
  if device.type == "cuda":
    torch.cuda.synchronize(device)


def bench_learner(
  sizes=(8192,),
  steps_per_env: int = 64,
  variants=DEFAULT_VARIANTS,
  device: str = "cpu",
  repeats: int = 3,
  num_mini_batches: int = 4,
  done_rate: float = 1 / 400,
  on_variant=None,
) -> list[dict[str, Any]]:
  """Rows (stage, n, variant, ms, ...) for every size and variant (see the module docstring); a
  variant that fails gets a row with ``error`` instead of stopping the others. ``on_variant(rows)``
  is called after each variant (e.g. to save what a time-out would lose)."""
  from aslam.rl.config import PPOConfig
  from aslam.rl.fast import set_tf32

  rows: list[dict[str, Any]] = []
  dev = torch.device(device)
  for n in sizes:
    for name in variants:
      if name not in LEARNER_VARIANTS:
        raise ValueError(f"unknown learner variant {name!r}; known: {', '.join(LEARNER_VARIANTS)}")
      fast = LEARNER_VARIANTS[name]
      prev = set_tf32(bool(fast.get("tf32")))
      try:
        _, runner, cfg = make_runner(n, steps_per_env, fast, device, done_rate=done_rate, ppo=PPOConfig(num_mini_batches=num_mini_batches))
        runner.learn(1)  # warm-up: kernels, cuDNN plans, graph capture
        _sync(dev)
        walls, pol, upd = [], [], []
        for _ in range(repeats):
          t0 = time.perf_counter()
          runner.learn(1)
          _sync(dev)
          walls.append(time.perf_counter() - t0)
          runner.learn(1, profile=True)
          pol.append(runner.timings["policy"])
          upd.append(runner.timings["update"])
        why = runner.capture_errors().get("graph_policy")
        extra = {"capture_error": why} if why else {}
        t = steps_per_env
        base = {"n": n, "variant": name, "steps_per_env": t, "fast": dataclasses.asdict(cfg.fast), **extra}
        rows.append({"stage": "policy", "ms": 1e3 * statistics.median(pol) / t, **base})
        rows.append({"stage": "update", "ms": 1e3 * statistics.median(upd), "us_per_env_step": 1e6 * statistics.median(upd) / (n * t), **base})
        rows.append({"stage": "iteration", "ms": 1e3 * statistics.median(walls), "env_steps_per_s": n * t / statistics.median(walls), **base})
        if dev.type == "cuda":
          rows[-1]["max_memory_mb"] = torch.cuda.max_memory_allocated(dev) / 2**20
        print(f"  done learner N={n} {name}: update {rows[-2]['ms']:.1f} ms, policy {rows[-3]['ms']:.3f} ms/step", flush=True)
      except Exception as e:  # one failing variant must not hide the others' numbers
        rows.append({"stage": "update", "n": n, "variant": name, "ms": float("nan"), "error": f"{type(e).__name__}: {e}"})
        print(f"  FAILED learner N={n} {name}: {type(e).__name__}: {e}", flush=True)
      finally:
        set_tf32(prev[0])
        torch.backends.cudnn.allow_tf32 = prev[1]
        runner = None
        gc.collect()
        if dev.type == "cuda":
          torch.cuda.empty_cache()
          torch.cuda.reset_peak_memory_stats(dev)
      if on_variant is not None:
        on_variant(rows)
  return rows


def format_learner(rows: list[dict[str, Any]]) -> str:
  """The learner table: per size and variant, policy ms/step, update ms, iteration env-steps/s."""
  by: dict[tuple, dict[str, dict]] = {}
  for r in rows:
    by.setdefault((r["n"], r["variant"]), {})[r["stage"]] = r
  lines = [
    f"| {'N':>6} | {'variant':<28} | {'policy ms/step':>14} | {'update ms':>10} | {'iteration env-steps/s':>22} | note",
    f"|{'-' * 8}|{'-' * 30}|{'-' * 16}|{'-' * 12}|{'-' * 24}|-----",
  ]
  for (n, v), st in by.items():
    err = next((s.get("error") or s.get("capture_error") for s in st.values() if s.get("error") or s.get("capture_error")), "")
    pol = st.get("policy", {}).get("ms", float("nan"))
    upd = st.get("update", {}).get("ms", float("nan"))
    it = st.get("iteration", {}).get("env_steps_per_s", float("nan"))
    lines.append(f"| {n:>6} | {v[:28]:<28} | {pol:>14.3f} | {upd:>10.1f} | {it:>22,.0f} | {err[:80]}")
  return "\n".join(lines)
