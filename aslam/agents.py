"""Agents, all batched over the N envs of one ``ActiveSlamEnv``, and ``drive``: the one loop that
steps an env with an agent (used by ``aslam demo``, ``aslam eval``, the SLAM accuracy bench and the
validation rollouts).

Every agent returns commands (v, w) (N, 2) inside the action box v in [0, v_max], w in
[-w_max, w_max] (the paper's (0, 0.4) m/s and (-1, 1) rad/s) from ``act(env)``; ``reset(env)``
starts the episodes of all worlds.

- ``RandomAgent``: v and w uniform in the action box, drawn every ``hold`` steps.
- ``WanderAgent``: the scripted reactive wander (forward, turn away from the nearer side near
  obstacles), the fixed driver of the SLAM benchmarks and validation rollouts.
- ``FrontierAgent``: frontier-based exploration after Yamauchi (1997), on the SLAM's own
  log-odds map and pose estimate (never the ground truth). See ``FrontierAgent``.
- ``PolicyAgent``: an ``aslam train`` checkpoint, loaded with ``aslam.rl.export.load_policy``;
  the deterministic (mean) action unless ``stochastic``.
- ``MixedAgent``: several of these side by side in one env, each driving its own block of worlds.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import torch

from aslam.env.config import EnvConfig, action_to_command, obs_dim
from aslam.env.frontier import HINT_DIM, FrontierAgent, FrontierConfig
from aslam.gridplan import descend, wavefront, wavefront_reference

if TYPE_CHECKING:
  from aslam.env import ActiveSlamEnv

__all__ = [
  "Agent",
  "FrontierConfig",
  "RandomAgent",
  "WanderAgent",
  "wander",
  "FrontierAgent",
  "PolicyAgent",
  "MixedAgent",
  "make_agent",
  "drive",
  "wavefront",
  "wavefront_reference",
  "descend",
]


class Agent(Protocol):
  """What ``drive`` needs of an agent."""

  name: str

  def reset(self, env: ActiveSlamEnv) -> None:
    """Starts the episodes of all envs (called once before the first ``act``)."""
    ...

  def act(self, env: ActiveSlamEnv) -> torch.Tensor:
    """(N, 2) commands (v, w) for the env's current state."""
    ...


def drive(
  env: ActiveSlamEnv,
  agent: Agent,
  steps: int,
  on_step: Callable[[int, torch.Tensor], None] | None = None,
  freeze_finished: bool = True,
  check_every: int = 100,
) -> int:
  """Steps ``env`` with ``agent`` from the env's current state for up to ``steps`` control steps.

  Every step: ``cmd = agent.act(env)``, commands of finished envs zeroed (``freeze_finished``: an env
  whose episode ended by collision stands still from then on), ``env.step_command(cmd)``, then
  ``on_step(t, active)`` with t = 1, 2, ... and ``active`` (N,) bool the envs that were still running
  during step t. Every ``check_every`` steps (one host sync) the loop stops early once no env runs.
  Returns the number of steps taken.
  """
  agent.reset(env)
  active = torch.ones(env.num_envs, dtype=torch.bool, device=env.device)
  t = 0
  for t in range(1, steps + 1):
    cmd = agent.act(env).to(env.device, torch.float32)
    if freeze_finished:
      cmd = cmd * active[:, None]
    env.step_command(cmd)
    if on_step is not None:
      on_step(t, active)
    if freeze_finished:
      active = active & ~env.terminated
      if check_every and t % check_every == 0 and not bool(active.any()):
        break
  return t


class RandomAgent:
  """Uniform random commands in the action box (see the module docstring)."""

  name = "random"

  def __init__(self, seed: int = 0, v_max: float = 0.4, w_max: float = 1.0, hold: int = 1):
    if hold < 1:
      raise ValueError(f"hold must be >= 1, got {hold}")
    self.seed, self.v_max, self.w_max, self.hold = seed, v_max, w_max, hold
    self._cmd: torch.Tensor | None = None
    self._t = 0

  def base_env_config(self) -> EnvConfig:
    return EnvConfig()

  def reset(self, env) -> None:
    self._gen = torch.Generator(device=env.device)
    self._gen.manual_seed(self.seed)
    self._cmd = torch.zeros(env.num_envs, 2, device=env.device)
    self._t = 0

  def act(self, env) -> torch.Tensor:
    if self._t % self.hold == 0:
      u = torch.rand(env.num_envs, 2, generator=self._gen, device=env.device)
      self._cmd = torch.stack([self.v_max * u[:, 0], self.w_max * (2.0 * u[:, 1] - 1.0)], dim=-1)
    self._t += 1
    return self._cmd


def wander(ranges: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
  """The scripted reactive wander (v (N,), w (N,)) from a scan (N, n_beams) at step k: v = 0.3 m/s
  while the front third of the scan reads at least 0.6 m, else 0.05 m/s turning at 1 rad/s toward
  the more open side third; while clear, a slow weave w = 0.4 sin(k / 25). Deterministic."""
  nb = ranges.shape[1]
  front = ranges[:, nb // 3 : 2 * nb // 3].min(1).values
  left = ranges[:, 2 * nb // 3 :].min(1).values
  right = ranges[:, : nb // 3].min(1).values
  turn = torch.where(left > right, 1.0, -1.0)
  near = front < 0.6
  v = torch.where(near, torch.full_like(front, 0.05), torch.full_like(front, 0.3))
  w = torch.where(near, turn, 0.4 * torch.sin(torch.full_like(front, k / 25.0)))
  return v, w


class WanderAgent:
  """``wander`` as an agent (the fixed driver of the SLAM accuracy bench and the validation rollouts)."""

  name = "wander"

  def __init__(self):
    self._k = 0

  def base_env_config(self) -> EnvConfig:
    return EnvConfig()

  def reset(self, env) -> None:
    self._k = 0

  def act(self, env) -> torch.Tensor:
    v, w = wander(env.sim.ranges, self._k)
    self._k += 1
    return torch.stack([v, w], dim=-1)


class PolicyAgent:
  """A trained policy (rsl-rl recurrent actor) from an ``aslam train`` checkpoint.

  The evaluation environment is built from the checkpoint's own environment configuration
  (``base_env_config``), so observations match training; the actor's raw action goes through the
  training action mapping to (v, w).
  """

  def __init__(self, checkpoint: str | Path, device: str | torch.device = "cpu", stochastic: bool = False):
    from aslam.rl.export import load_policy
    from aslam.rl.runner import find_checkpoint

    self.path = find_checkpoint(str(checkpoint))
    self.actor, self.train_cfg, self.infos = load_policy(self.path, device=device)
    self.stochastic = stochastic
    self._obs_dim = obs_dim(self.train_cfg.env)
    self.name = f"ppo_{self.train_cfg.env.variant}:{self.path.parent.name}/{self.path.stem}"

  def base_env_config(self) -> EnvConfig:
    return self.train_cfg.env

  def reset(self, env) -> None:
    self.actor.reset()

  def act(self, env) -> torch.Tensor:
    obs = env.get_observations()
    own = self._obs_dim
    if obs["policy"].shape[-1] == own + HINT_DIM and getattr(env, "planner", None) is not None:
      # an env shared with a map policy that sees the frontier planner's hint (aslam demo): that hint
      # ends the observation, what is before it is this policy's own observation
      obs = obs.clone(recurse=False)
      obs["policy"] = obs["policy"][:, :own]
    with torch.inference_mode():
      actions = self.actor(obs, stochastic_output=self.stochastic)
    return action_to_command(actions.clone(), self.train_cfg.env.action)


class MixedAgent:
  """Several agents side by side in one env: ``agents[j]`` drives worlds ``j * block .. (j + 1) * block - 1``.

  Every agent acts on all worlds (they are batched; its commands for the other blocks are dropped).
  Recurrent and planner states are per world, so a world is driven by its agent alone, with one
  caveat shared with any batched run: a decision an agent makes for all worlds at once (the frontier
  explorer replans every world when any world reaches or gives up its goal) may come at other
  moments than in an env of its own block. On the CPU one env of k blocks costs little more than one of a block
  (the simulator's time is mostly per launch, not per world), so ``aslam demo`` runs its agents this
  way. The env is built from ``env_config`` (the agents' shared environment: e.g. the map variant's,
  whose 'policy' group is the uncertainty variant's observation)."""

  def __init__(self, agents: list, block: int, env_config: EnvConfig):
    if not agents or block < 1:
      raise ValueError("MixedAgent needs at least one agent and block >= 1")
    self.agents, self.block, self.env_config = list(agents), int(block), env_config
    self.name = "+".join(a.name for a in self.agents)

  def base_env_config(self) -> EnvConfig:
    return self.env_config

  def worlds(self, j: int) -> range:
    """The worlds agent j drives."""
    return range(j * self.block, (j + 1) * self.block)

  def reset(self, env) -> None:
    if env.num_envs != self.block * len(self.agents):
      raise ValueError(f"MixedAgent: {len(self.agents)} agents x {self.block} worlds need {self.block * len(self.agents)} envs, got {env.num_envs}")
    for a in self.agents:
      a.reset(env)

  def act(self, env) -> torch.Tensor:
    cmds = [a.act(env).to(env.device, torch.float32) for a in self.agents]
    return torch.cat([c[j * self.block : (j + 1) * self.block] for j, c in enumerate(cmds)], dim=0)


def make_agent(spec: str, device: str | torch.device = "cpu", seed: int = 0, frontier: FrontierConfig = FrontierConfig(), stochastic: bool = False):
  """'random', 'wander', 'frontier' or a checkpoint (a model_<k>.pt, a run folder, 'latest' or a shipped policy's name)."""
  if spec == "random":
    return RandomAgent(seed=seed)
  if spec == "wander":
    return WanderAgent()
  if spec == "frontier":
    return FrontierAgent(frontier)
  return PolicyAgent(spec, device=device, stochastic=stochastic)
