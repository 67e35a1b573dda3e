"""Rebuild a trained policy from its run folder: run.json's settings -> agent -> checked restore.

The manifest's settings alone decide what is built (trainer module, networks, env and its
config); `checkpoint.restore` is the one restore path, with its shape and finite checks, here
and in train.py --resume alike.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Dict, Iterable, Mapping, Optional, Tuple

import jax
import ml_collections

from mhsa_clppo import config as config_lib, training
from mhsa_clppo.training import checkpoint, manifest, networks


class LoadError(Exception):
  """A checkpoint whose manifest cannot be turned back into an agent (one-line message)."""


def config_from_settings(settings: Dict[str, Any]) -> ml_collections.ConfigDict:
  """The trainer ConfigDict of a run's settings: its algo's defaults for its env, overridden by
  every saved value (type-checked; a setting added after the run was saved keeps its default)."""
  if not isinstance(settings, dict) or "algo" not in settings:
    raise LoadError("the saved settings name no algo")
  try:
    cfg = training.default_config(settings["algo"], settings.get("env_name"))
    return config_lib.apply_overrides(cfg, config_lib.flatten(settings), what="saved config")
  except (ValueError, KeyError, TypeError) as e:
    msg = e.args[0] if isinstance(e, KeyError) and e.args else e
    raise LoadError(f"cannot rebuild the agent from its settings: {msg}") from None


def read(step_dir: pathlib.Path) -> Tuple[Dict[str, Any], Dict[str, Any]]:
  """(settings, provenance) of the run a step folder belongs to; LoadError (one line)."""
  try:
    return manifest.read(checkpoint.run_dir(step_dir))
  except manifest.ManifestError as e:
    raise LoadError(str(e)) from None


@dataclasses.dataclass
class Loaded:
  """A restored checkpoint: what acting needs, rebuilt from its run's settings alone."""
  step_dir: pathlib.Path
  config: ml_collections.ConfigDict   # the trainer config
  module: Any                         # the trainer module (ppo.py, ddpg.py)
  agent: Any
  params: networks.PolicyParams       # actor params + observation normaliser
  step: int                           # the checkpoint's step (updates done)
  env_steps: int                      # env steps trained
  provenance: Dict[str, Any]          # run.json's (manifest.py)
  env_set: Tuple[str, ...] = ()       # the --env-set 'KEY=VALUE' strings that changed the saved env
  cache: Dict = dataclasses.field(default_factory=dict)   # compiled runners, by their settings

  @property
  def init_from(self) -> Optional[Dict[str, Any]]:
    """A warm start's source (train.py --init-from), or None."""
    return self.provenance["init_from"]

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


def load(path, physics: Optional[str] = "jax") -> Loaded:
  """Finds the step folder, rebuilds the agent from its run's settings and restores the policy.

  physics: the backend to act in, whatever the run trained with (default "jax": MJX is
  bit-reproducible with deterministic GPU ops, MuJoCo Warp is not); None keeps the saved one.
  """
  step_dir = checkpoint.find_step_dir(path)
  settings, prov = read(step_dir)
  try:
    cfg = config_from_settings(settings)
    if physics is not None and "physics" in cfg.env:
      cfg.env.physics = physics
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
  return Loaded(step_dir, cfg, module, agent, params, step,
                manifest.env_steps(settings, prov, update), prov)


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
  n_obs, trained = agent.env.observation_size, loaded.params.normalizer.mean.shape[-1]
  if n_obs != trained:   # e.g. another obs_history: the policy's inputs are fixed
    raise LoadError(f"{loaded.step_dir}: the policy reads {trained} observation floats, the "
                    f"changed env gives {n_obs} (keep obs_history as trained)")
  return dataclasses.replace(loaded, config=cfg, agent=agent, cache={})
