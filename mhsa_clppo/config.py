"""The one path for config overrides: dotted keys, type checks, unknown-key errors.

Trainer configs and env configs are `ml_collections.ConfigDict`s; the trainer's holds the env's
whole config under `env`, so `--env-set init.cube_yaw_noise=0.1` is the same override as
`--set env.init.cube_yaw_noise=0.1`. Every caller (train.py and the grid through
training/cli.py, envs.load, the checkpoint loader) goes through `apply_overrides`, so a typo or a
wrong type is one clear `ConfigError` everywhere.
"""

from __future__ import annotations

import ast
import difflib
from typing import Any, Iterable, Mapping, Optional

import ml_collections


class ConfigError(ValueError):
  """A bad override (unknown key, wrong type, bad KEY=VALUE text), with a one-line message."""


def parse_value(text: str) -> Any:
  """'1e-4' -> 1e-4, '(0.1, 0.2)' -> (0.1, 0.2), 'True' -> True, anything else -> the string."""
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError):
    return text


def parse_sets(items: Optional[Iterable[str]], flag: str = "--set") -> dict:
  """['a.b=1', 'c=x'] -> {'a.b': 1, 'c': 'x'}."""
  out = {}
  for item in items or []:
    if "=" not in item:
      raise ConfigError(f"{flag} expects KEY=VALUE, got {item!r}")
    k, v = item.split("=", 1)
    if not k.strip():
      raise ConfigError(f"{flag} expects KEY=VALUE, got {item!r}")
    out[k.strip()] = parse_value(v.strip())
  return out


# Keys renamed in a release: an override by the old name is refused with the new one.
RENAMED = {"impl": "physics"}   # 0.3.0: the env's physics backend

# Tuple fields whose length is free (a list of values, not a vector): any count of numbers.
VARIABLE_LENGTH = ("cube_y_slots",)


def _coerce(key: str, old: Any, value: Any) -> Any:
  """`value` in the type of the field it replaces (ints widen to floats), or ConfigError."""
  if key.split(".")[-1] in VARIABLE_LENGTH and isinstance(old, (tuple, list)):
    vals = tuple(value) if isinstance(value, (tuple, list)) else (value,)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
      raise ConfigError(f"{key} takes numbers, got {value!r}")
    return tuple(float(v) for v in vals)
  if isinstance(old, bool) and isinstance(value, str) and value.lower() in ("true", "false"):
    return value.lower() == "true"   # shell habit: --set mhsa_fused_grad=false
  if isinstance(old, bool) or isinstance(value, bool):
    if isinstance(old, bool) and isinstance(value, bool):
      return value
  elif isinstance(old, float) and isinstance(value, (int, float)):
    return float(value)
  elif isinstance(old, int) and isinstance(value, int):
    return value
  elif isinstance(old, str) and isinstance(value, str):
    return value
  elif isinstance(old, (tuple, list)) and isinstance(value, (tuple, list)):
    if len(value) != len(old):
      raise ConfigError(f"{key} takes {len(old)} values like {tuple(old)}, got {tuple(value)}")
    return type(old)(_coerce(f"{key}[{i}]", o, v) for i, (o, v) in enumerate(zip(old, value)))
  elif old is None:
    return value
  raise ConfigError(f"{key} must be {type(old).__name__} like {old!r}, got {value!r}")


def apply_overrides(config: ml_collections.ConfigDict, overrides: Optional[Mapping[str, Any]],
                    what: str = "config") -> ml_collections.ConfigDict:
  """A copy of `config` with dotted-key overrides, e.g. {"env.init.cube_yaw_noise": 0.1}.

  Unknown keys and values of the wrong type raise ConfigError naming the key (and the nearest
  known key, for typos). A whole sub-config may be replaced by a mapping of its keys.
  """
  config = ml_collections.ConfigDict(config.to_dict())
  for key, value in (overrides or {}).items():
    node, parts = config, str(key).split(".")
    for depth, part in enumerate(parts):
      if not isinstance(node, ml_collections.ConfigDict) or part not in node:
        known = list(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
        near = difflib.get_close_matches(part, known, n=1)
        where = ".".join(parts[:depth]) or what
        hint = f" (did you mean {'.'.join(parts[:depth] + near)!r}?)" if near else ""
        if RENAMED.get(part) in known:
          hint = f": the key is now {RENAMED[part]!r}"
        raise ConfigError(f"unknown {what} key {key!r}: {where} has no {part!r}{hint}")
      if depth < len(parts) - 1:
        node = node[part]
    last = parts[-1]
    if isinstance(node[last], ml_collections.ConfigDict):
      if not isinstance(value, Mapping):
        raise ConfigError(f"{what} key {key!r} is a group of settings; give one of its keys "
                          f"({', '.join(node[last].keys())})")
      node[last] = apply_overrides(node[last], value, what=f"{what} {key}")
    else:
      node[last] = _coerce(key, node[last], value)
  return config


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict:
  """{"a": {"b": 1}, "c": [1, 2]} -> {"a.b": 1, "c": (1, 2)}: a saved (JSON) config as dotted
  overrides, so that re-applying it goes through the type checks."""
  out = {}
  for k, v in d.items():
    if isinstance(v, Mapping):
      out.update(flatten(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = tuple(v) if isinstance(v, list) else v
  return out


# A value range: (lo, hi, lo included, hi included); None for no bound on that side.
INF = float("inf")


def check_ranges(cfg: ml_collections.ConfigDict, ranges: Mapping[str, tuple], what: str = "") -> None:
  """Raises ConfigError naming the key, its value and its documented range for the first dotted
  key of `ranges` whose value in `cfg` lies outside (lo, hi, lo_closed, hi_closed). Tuple
  values are checked element by element."""
  for key, (lo, hi, lo_in, hi_in) in ranges.items():
    node = cfg
    for part in key.split("."):
      node = node[part]
    for v in (node if isinstance(node, (tuple, list)) else (node,)):
      ok = ((v >= lo if lo_in else v > lo) and (v <= hi if hi_in else v < hi))
      if not ok:
        rng = f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"
        raise ConfigError(f"{what}{key} = {node!r} is out of range: it must lie in {rng}")
