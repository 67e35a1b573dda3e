"""Environment registry, in the style of MuJoCo Playground: load an env by name with overrides."""

from __future__ import annotations

from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import ml_collections

from mhsa_clppo.envs import hand_cube
from mhsa_clppo.envs.hand_cube import HandCubeFlip

_REGISTRY: Dict[str, Tuple[Callable[..., Any], Callable[[], ml_collections.ConfigDict]]] = {
    "UnderactuatedHandCubeFlip": (HandCubeFlip, hand_cube.default_config),
}

ALL_ENVS = tuple(_REGISTRY)


def register(name: str, env_cls: Callable[..., Any],
             default_config_fn: Callable[[], ml_collections.ConfigDict]) -> None:
  """Adds an env class (taking a ConfigDict) under `name`, e.g. a test problem."""
  _REGISTRY[name] = (env_cls, default_config_fn)


def registered() -> Tuple[str, ...]:
  return tuple(_REGISTRY)


def get_default_config(name: str) -> ml_collections.ConfigDict:
  """The default ConfigDict of a registered env."""
  _check(name)
  return _REGISTRY[name][1]()


def apply_overrides(config: ml_collections.ConfigDict,
                    overrides: Optional[Mapping[str, Any]]) -> ml_collections.ConfigDict:
  """Returns a copy of `config` with dotted-key overrides, e.g. {"init.cube_yaw_noise": 0.1}."""
  config = ml_collections.ConfigDict(config.to_dict())
  for key, value in (overrides or {}).items():
    node, *path = config, *key.split(".")
    for part in path[:-1]:
      if part not in node:
        raise KeyError(f"unknown config key {key!r}")
      node = node[part]
    if path[-1] not in node:
      raise KeyError(f"unknown config key {key!r}")
    node[path[-1]] = value
  return config


def load(name: str, config: Optional[ml_collections.ConfigDict] = None,
         config_overrides: Optional[Mapping[str, Any]] = None):
  """Builds the env `name` from `config` (default: its default_config) plus dotted overrides."""
  _check(name)
  env_cls, default = _REGISTRY[name]
  return env_cls(apply_overrides(config if config is not None else default(), config_overrides))


def _check(name: str) -> None:
  if name not in _REGISTRY:
    raise ValueError(f"unknown env {name!r}; registered: {', '.join(_REGISTRY)}")
