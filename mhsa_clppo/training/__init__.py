"""Trainers: on-device PPO variants (ppo.py) and a DDPG baseline (ddpg.py), Brax-style modules.

The algorithm registry and the contract every trainer module meets live here, outside the host
loop (run.py), so that train.py, evaluation, export and the benchmarks pick a module by name.

A trainer module provides (`TrainerModule`):
  default_config(algo, env_name) -> ConfigDict   its settings, with the env's config under `env`
  make_agent(cfg, env=None, mesh=None) -> agent  static parts (env, networks, optimisers); the
                                                 agent has steps_per_update and final_target
  init_state(agent, key) -> state                jitted; a flax.struct learner state with at
                                                 least actor_params, normalizer, update
  train_chunk(agent, state, n, count=None)       jitted; `count` (traced, <= n; None: n) whole
    -> (state, m [n])                            updates in one on-device loop
  init_state_seeds / train_chunk_seeds           the same for S seeds vmapped
  make_policy(agent, params, deterministic)      policy(obs, key) -> (action, extras), params
                                                 a learner state or networks.PolicyParams
  summarize(metrics) -> dict                     host-side rates of a chunk's metrics
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any, Callable, Protocol

ALGORITHMS = {
    "ppo": "mhsa_clppo.training.ppo",
    "mhsa-ppo": "mhsa_clppo.training.ppo",
    "cl-ppo": "mhsa_clppo.training.ppo",
    "mhsa-cl-ppo": "mhsa_clppo.training.ppo",
    "ddpg": "mhsa_clppo.training.ddpg",
}


class TrainerModule(Protocol):
  default_config: Callable[..., Any]
  make_agent: Callable[..., Any]
  init_state: Callable[..., Any]
  train_chunk: Callable[..., Any]
  init_state_seeds: Callable[..., Any]
  train_chunk_seeds: Callable[..., Any]
  make_policy: Callable[..., Any]
  summarize: Callable[..., Any]


def trainer_module(algo: str) -> ModuleType:
  """The trainer module for an algo name (ppo.py for the PPO family, ddpg.py for DDPG)."""
  if algo not in ALGORITHMS:
    raise ValueError(f"unknown algo {algo!r}; choose from {', '.join(ALGORITHMS)}")
  return importlib.import_module(ALGORITHMS[algo])


def default_config(algo: str, env_name: str | None = None):
  """The trainer config of `algo` (for `env_name`, default the benchmark env)."""
  mod = trainer_module(algo)
  return mod.default_config(algo) if env_name is None else mod.default_config(algo, env_name)
