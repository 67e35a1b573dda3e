"""Environment registry, in the style of MuJoCo Playground: load an env by name with overrides.

Every registered env follows mhsa_clppo.envs.contract (the keys the trainers read).
"""

from __future__ import annotations

from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import ml_collections

from mhsa_clppo.config import apply_overrides
from mhsa_clppo.envs import hand_cube
from mhsa_clppo.envs.hand_cube import HandCubeFlip

# One env class, config presets (docs/task.md): the benchmark, with domain randomisation, the
# previous benchmark (every heading but those a curl solves), the easy start (a curl
# solves it), the overhang start behind the knuckle line (the first RH56DFX benchmark,
# unsolved), and the first hand of this project.
_REGISTRY: Dict[str, Tuple[Callable[..., Any], Callable[[], ml_collections.ConfigDict]]] = {
    "UnderactuatedHandCubeFlip": (HandCubeFlip, hand_cube.default_config),
    "UnderactuatedHandCubeFlipDR": (HandCubeFlip, hand_cube.dr_config),
    "UnderactuatedHandCubeFlipWide": (HandCubeFlip, hand_cube.wide_config),
    "UnderactuatedHandCubeFlipEasy": (HandCubeFlip, hand_cube.easy_config),
    "UnderactuatedHandCubeFlipOverhang": (HandCubeFlip, hand_cube.overhang_config),
    "UnderactuatedHandCubeFlipLegacy": (HandCubeFlip, hand_cube.legacy_config),
}

ALL_ENVS = tuple(_REGISTRY)
DEFAULT_ENV = "UnderactuatedHandCubeFlip"


def register(name: str, env_cls: Callable[..., Any],
             default_config_fn: Callable[[], ml_collections.ConfigDict]) -> None:
  """Adds an env class (taking a ConfigDict) under `name`, e.g. a test problem."""
  _REGISTRY[name] = (env_cls, default_config_fn)


def get_default_config(name: str) -> ml_collections.ConfigDict:
  """The default ConfigDict of a registered env."""
  _check(name)
  return _REGISTRY[name][1]()


def load(name: str, config: Optional[ml_collections.ConfigDict] = None,
         config_overrides: Optional[Mapping[str, Any]] = None):
  """Builds the env `name` from `config` (default: its default_config) plus dotted overrides."""
  _check(name)
  env_cls, default = _REGISTRY[name]
  base = config if config is not None else default()
  return env_cls(apply_overrides(base, config_overrides, what="env config"))


def _check(name: str) -> None:
  if name not in _REGISTRY:
    raise ValueError(f"unknown env {name!r}; registered: {', '.join(_REGISTRY)}")
