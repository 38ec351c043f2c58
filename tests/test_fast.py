"""The throughput variants (issue 19) compute what the default path computes (CPU)."""

from __future__ import annotations

import pytest
import torch
from rsl_rl.storage import RolloutStorage
from rsl_rl.utils import split_and_pad_trajectories
from tensordict import TensorDict

from aslam.perf.learner import make_runner
from aslam.rl.fast import padded_trajectories, recurrent_batches


def _storage(n=6, t=9, seed=0) -> RolloutStorage:
  g = torch.Generator().manual_seed(seed)
  obs = TensorDict({"policy": torch.zeros(n, 5)}, batch_size=[n])
  st = RolloutStorage("rl", n, t, obs, [2], "cpu")
  st.observations["policy"].copy_(torch.randn(t, n, 5, generator=g))
  st.dones.copy_((torch.rand(t, n, 1, generator=g) < 0.3).byte())
  st.dones[:, 0] = 0  # an env without an episode end
  st.dones[-1, 1] = 1  # one that ends on the last step
  for name in ("actions", "values", "returns", "advantages", "actions_log_prob"):
    getattr(st, name).copy_(torch.randn(getattr(st, name).shape, generator=g))
  st.distribution_params = (torch.randn(t, n, 2, generator=g), torch.rand(t, n, 2, generator=g))
  st.saved_hidden_state_a = [torch.randn(t, 1, n, 4, generator=g)]
  st.saved_hidden_state_c = [torch.randn(t, 1, n, 4, generator=g)]
  st.step = t
  return st


def test_padded_trajectories_match_rsl_rl():
  st = _storage()
  padded, masks = split_and_pad_trajectories(st.observations, st.dones)
  lay = padded_trajectories(st.dones, 2)
  assert lay["count"] == masks.shape[1] and sum(b - a for a, b in lay["bounds"]) == lay["count"]
  mine = list(recurrent_batches(st, 2, 1))
  ref = list(st.recurrent_mini_batch_generator(2, 1))
  assert len(mine) == len(ref) == 2
  for (b, unpad), r in zip(mine, ref):
    assert torch.equal(b.observations["policy"], r.observations["policy"])
    assert torch.equal(b.masks, r.masks)
    for x, y in zip(b.hidden_states, r.hidden_states):
      assert torch.equal(x, y)
    for f in ("actions", "values", "advantages", "returns", "old_actions_log_prob"):
      assert torch.equal(getattr(b, f), getattr(r, f))
    # the index unpad gives rsl-rl's boolean-mask unpad
    from rsl_rl.utils import unpad_trajectories

    out = torch.randn(*b.masks.shape, 3)
    t = unpad["T"]
    flat = out.transpose(0, 1).reshape(-1, 3)[unpad["index"]].view(-1, t, 3).transpose(0, 1)
    assert torch.equal(flat, unpad_trajectories(out, b.masks))
  assert padded["policy"].shape[1] == lay["count"]


def _params(runner) -> torch.Tensor:
  alg = runner.alg
  return torch.cat([p.detach().reshape(-1) for m in (alg._raw_actor, alg._raw_critic) for p in m.state_dict().values() if p.is_floating_point()])


def _train(fast: dict, iterations: int = 1):
  # 6 envs x 12 steps, episodes end often (so mini-batches hold several trajectories per env)
  from aslam.rl.config import PPOConfig

  env, runner, _ = make_runner(6, 12, fast, "cpu", seed=3, done_rate=0.15, ppo=PPOConfig(num_mini_batches=2, num_learning_epochs=2))
  runner.learn(iterations)
  return runner


@pytest.fixture(scope="module")
def baseline():
  return _train({}, 2)


@pytest.mark.parametrize(
  "fast",
  [
    {"sync_free_update": True},
    {"graph_policy": True},
    {"graph_policy": True, "sync_free_update": True},
    {"graph_policy": True, "sync_free_update": True, "hidden_at_start": True},
  ],
)
def test_exact_variants_give_rsl_rl_parameters(baseline, fast):
  """Same seed -> the same parameters after two iterations (rollouts, returns, 2 x 2 mini-batches each)."""
  runner = _train(fast, 2)
  a, b = _params(baseline), _params(runner)
  assert a.shape == b.shape
  assert torch.allclose(a, b, rtol=0, atol=1e-5), (a - b).abs().max()
  assert baseline.last_stats["Loss/value"] == pytest.approx(runner.last_stats["Loss/value"], rel=1e-4)


def test_packed_gru_gives_the_same_update(baseline):
  runner = _train({"sync_free_update": True, "packed_gru": True}, 2)
  assert torch.allclose(_params(baseline), _params(runner), rtol=0, atol=1e-5)


@pytest.mark.slow
def test_bf16_is_close_but_not_equal(baseline):
  """bfloat16 autocast changes the arithmetic (8-bit mantissa): parameters move by about the same
  step but are not equal to 1e-5 (why the variant is a precision one, off by default)."""
  runner = _train({"bf16": True}, 2)
  a, b = _params(baseline), _params(runner)
  assert torch.isfinite(b).all()
  assert (a - b).abs().max() < 0.05


def test_graph_policy_rebinds_the_normalizer_buffers():
  """rsl-rl replaces the observation normalizer's sd tensor in every update; the policy step copies
  it back into the tensor its graphs read."""
  runner = _train({"graph_policy": True}, 1)
  ps = runner._policy_step
  norm = runner.alg._raw_actor.obs_normalizer
  std_before = norm._std
  assert ps._buffers["a.obs_normalizer._std"] is std_before
  runner.learn(1)
  assert norm._std is std_before
  assert torch.allclose(norm._std, torch.sqrt(norm._var))


def test_fast_flags_are_validated():
  from aslam.rl.config import FastConfig, resolve, rsl_rl_cfg, train_config

  with pytest.raises(ValueError, match="hidden_at_start needs"):
    FastConfig(hidden_at_start=True, sync_free_update=True)
  with pytest.raises(ValueError, match="packed_gru needs"):
    FastConfig(packed_gru=True)
  with pytest.raises(ValueError, match="compile"):
    FastConfig(compile="reduce-overhead")
  with pytest.raises(ValueError, match="compile"):
    FastConfig(compile="default", graph_policy=True)
  cfg = rsl_rl_cfg(resolve(train_config(device="cpu", fast=FastConfig(sync_free_update=True, bf16=True))), privileged=False)
  assert cfg["algorithm"]["class_name"] == "aslam.rl.fast:FastPPO" and cfg["algorithm"]["use_mixed_precision"]
  assert rsl_rl_cfg(resolve(train_config(device="cpu")), privileged=False)["algorithm"]["class_name"] == "PPO"


def test_hidden_at_start_keeps_no_per_step_states():
  runner = _train({"graph_policy": True, "sync_free_update": True, "hidden_at_start": True}, 1)
  st = runner.alg.storage
  assert st.saved_hidden_state_a is None and st.saved_hidden_state_c is None
  assert st.hidden_at_start[0].shape == (1, 6, 256) and st.hidden_at_start[1].shape == (1, 6, 256)
