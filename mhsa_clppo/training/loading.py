"""Rebuild a trained policy from its checkpoint folder: config -> agent -> checked restore.

The saved config alone decides what is built (trainer module, networks, env and its config);
`checkpoint.restore` is the one restore path, with its shape and finite checks, here and in
train.py --resume alike.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Dict, Iterable, Mapping, Optional, Tuple

import jax
import ml_collections

from mhsa_clppo import config as config_lib, training
from mhsa_clppo.training import checkpoint, networks


# Written beside the trainer settings: by a slim export (slim.write: what was trained, on which
# backend), and the physics backend the saved env batch ran on (run.train).
METADATA_KEYS = ("env_steps_trained", "trained_num_envs", "trained_num_minibatches",
                 "trained_physics", "physics")
# Provenance beside the trainer settings that a resume carries on: a warm start's source
# (run.warm_start, train.py --init-from).
RECORD_KEYS = ("init_from",)
# Settings older runs saved that no longer exist (DDPG's placeholders for PPO-only keys).
LEGACY_KEYS = {"ddpg": ("num_minibatches", "num_epochs")}


class LoadError(Exception):
  """A checkpoint whose config cannot be turned back into an agent (one-line message)."""


def config_from_saved(saved: Dict[str, Any]) -> ml_collections.ConfigDict:
  """The trainer ConfigDict a run was saved with: its algo's defaults for its env, overridden by
  every saved value (type-checked). Runs saved before the env config lived under `env` kept
  only dotted `env_overrides`; those are applied to the env's defaults."""
  if not isinstance(saved, dict) or "algo" not in saved:
    raise LoadError("the saved config names no algo")
  saved = dict(saved)
  legacy = saved.pop("env_overrides", None)
  if legacy is not None and "env" not in saved:
    saved["env"] = {}
    # Before the env config moved under `env`, the benchmark name meant the first hand.
    if saved.get("env_name") == "UnderactuatedHandCubeFlip":
      saved["env_name"] = "UnderactuatedHandCubeFlipLegacy"
  for k in METADATA_KEYS + RECORD_KEYS + LEGACY_KEYS.get(saved["algo"], ()):
    saved.pop(k, None)
  init = saved.get("env", {}).get("init")
  if isinstance(init, dict):
    # Saved before the start region had a yaw centre and y slots: yaw was centred
    # on 0 and y uniform, whereas the benchmark's defaults are now pi and the finger grooves;
    # before the yaw gap existed every heading in the range was drawn.
    saved["env"] = dict(saved["env"], init={"cube_yaw": 0.0, "cube_y_slots": [],
                                            "cube_yaw_gap": 0.0, **init})
  try:
    cfg = training.default_config(saved["algo"], saved.get("env_name"))
    if "obs_quat" in cfg.env and "obs_quat" not in saved.get("env", {"obs_quat": None}):
      # Trained (before version 0.2) on the simulator's quaternion, either sign.
      saved["env"] = dict(saved["env"], obs_quat="raw")
    if legacy:
      cfg.env = config_lib.apply_overrides(cfg.env, legacy, what="env config")
    return config_lib.apply_overrides(cfg, config_lib.flatten(saved), what="saved config")
  except (ValueError, KeyError, TypeError) as e:
    msg = e.args[0] if isinstance(e, KeyError) and e.args else e
    raise LoadError(f"cannot rebuild the agent from its config: {msg}") from None


@dataclasses.dataclass
class Loaded:
  """A restored checkpoint: what acting needs, rebuilt from the saved config alone."""
  step_dir: pathlib.Path
  config: ml_collections.ConfigDict   # the trainer config
  module: Any                         # the trainer module (ppo.py, ddpg.py)
  agent: Any
  params: networks.PolicyParams       # actor params + observation normaliser
  step: int                           # the checkpoint's step (updates done)
  env_steps: Optional[int]            # env steps trained
  init_from: Optional[Dict[str, Any]] = None   # a warm start's source (train.py --init-from)
  env_set: Tuple[str, ...] = ()       # the --env-set 'KEY=VALUE' strings that changed the saved env
  cache: Dict = dataclasses.field(default_factory=dict)   # compiled runners, by their settings

  @property
  def algo(self) -> str:
    return str(self.config.algo)

  @property
  def env(self):
    """The env, unwrapped (the agent's is batched and episode-wrapped)."""
    return self.agent.env.unwrapped

  @property
  def episode_length(self) -> int:
    return int(self.env.config.episode_length)

  def policy(self, deterministic: bool = True):
    """policy(obs [B, n], key) -> (action [B, A], extras), traced over self.params."""
    return self.module.make_policy(self.agent, self.params, deterministic)

  def attention_fn(self):
    """fn(params, obs [B, n]) -> attention [B, heads, n, n], or None without an MHSA layer."""
    actor = self.agent.actor
    if not (isinstance(actor, networks.Actor) and actor.use_mhsa):
      return None
    return lambda params, obs: networks.actor_attention(
        actor, params.actor_params, networks.normalize(params.normalizer, obs))


def load(path, impl: Optional[str] = "jax") -> Loaded:
  """Finds the step folder, rebuilds the agent from its saved config and restores the policy.

  impl: the physics backend to act in, whatever the run trained with (default "jax": MJX is
  bit-reproducible with deterministic GPU ops, MuJoCo Warp is not); None keeps the saved one.
  """
  step_dir = checkpoint.find_step_dir(path)
  saved = checkpoint.read_config(step_dir)
  try:
    cfg = config_from_saved(saved)
    if impl is not None and "impl" in cfg.env:
      cfg.env.impl = impl
    if cfg.get("mhsa_pallas"):
      # The Pallas kernels pay only in a GPU's SGD phase; acting from a checkpoint (evaluation,
      # ONNX export, the MuJoCo twin) uses the XLA layer: the same values on every backend.
      cfg.mhsa_pallas = False
    module = training.trainer_module(cfg.algo)
    agent = module.make_agent(cfg)
  except (LoadError, ValueError, KeyError, TypeError) as e:
    msg = e.args[0] if isinstance(e, KeyError) and e.args else e
    raise LoadError(f"{step_dir}: {msg}") from None
  dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  full = jax.eval_shape(lambda k: module.init_state(agent, k), jax.random.PRNGKey(0))
  # Only what a policy needs is read: the checkpoint's env batch (MJX physics state, whose
  # layout depends on the physics backend and the env version) is left on disk.
  template = {"actor_params": full.actor_params, "normalizer": full.normalizer,
              "update": full.update}     # the learner state's names, hence its saved keys
  template = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=dev), template)
  got = checkpoint.restore(step_dir, template, partial=True)
  params = networks.PolicyParams(got["actor_params"], got["normalizer"])
  update = int(got["update"])
  step = int(step_dir.name) if step_dir.name.isdigit() else update
  # An exported (slim) checkpoint keeps one env of the batch; it records what was trained.
  env_steps = saved.get("env_steps_trained", update * int(agent.steps_per_update))
  return Loaded(step_dir, cfg, module, agent, params, step, env_steps, saved.get("init_from"))


def load_with_env_set(path, env_set: Optional[Iterable[str]]) -> Loaded:
  """`load`, then `with_env` from --env-set style 'KEY=VALUE' strings (none: the saved env)."""
  loaded = load(path)
  if not env_set:
    return loaded
  changed = with_env(loaded, config_lib.parse_sets(env_set, "--env-set"))
  return dataclasses.replace(changed, env_set=tuple(env_set))


def with_env(loaded: Loaded, overrides: Mapping[str, Any]) -> Loaded:
  """The same policy acting in an env whose config differs by dotted `overrides` (e.g. a
  robustness perturbation {"randomize.friction": (0.5, 0.5)}): agent rebuilt, params kept."""
  try:
    cfg = config_lib.apply_overrides(loaded.config, {f"env.{k}": v for k, v in overrides.items()},
                                     what="env config")
    agent = loaded.module.make_agent(cfg)
  except (ValueError, KeyError, TypeError) as e:
    msg = e.args[0] if isinstance(e, KeyError) and e.args else e
    raise LoadError(f"{loaded.step_dir}: {msg}") from None
  return dataclasses.replace(loaded, config=cfg, agent=agent, cache={})
