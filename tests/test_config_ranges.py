"""Every numeric trainer setting has a documented range (ppo.RANGES, ddpg.RANGES), checked in
the one config path: out of range is one line naming the key, the value and the range. The
whole table is tested, key by key, on both trainer modules (no compile: validate only)."""

from __future__ import annotations

import math

import pytest

from mhsa_clppo import config as config_lib, training
from mhsa_clppo.training import ddpg, ppo

MODULES = {"mhsa-cl-ppo": ppo, "ddpg": ddpg}


def _outside(lo, hi, lo_in, hi_in):
  """Values just outside a range, on each bounded side."""
  out = []
  if not math.isinf(lo):
    out.append(lo - 1 if lo_in else lo)
  if not math.isinf(hi):
    out.append(hi + 1 if hi_in else hi)
  return out


def _inside(lo, hi, lo_in, hi_in):
  if math.isinf(hi):
    return lo if lo_in else lo + 1
  return hi if hi_in else 0.5 * (lo + hi)


CASES = [(algo, key, r) for algo, mod in MODULES.items() for key, r in mod.RANGES.items()]


@pytest.mark.parametrize("algo,key,rng", CASES, ids=[f"{a}:{k}" for a, k, _ in CASES])
def test_every_range_rejects_values_outside_and_names_key_value_range(algo, key, rng):
  mod = MODULES[algo]
  cfg = training.default_config(algo, "UnderactuatedHandCubeFlipLegacy")
  mod.validate(cfg)     # the defaults lie inside every range
  for bad in _outside(*rng):
    c = config_lib.apply_overrides(cfg, {key: type(_get(cfg, key))(bad)}, what="test")
    with pytest.raises(config_lib.ConfigError) as e:
      mod.validate(c)
    msg = str(e.value)
    assert key in msg and "out of range" in msg and "\n" not in msg, msg
  good = _inside(*rng)
  c = config_lib.apply_overrides(cfg, {key: type(_get(cfg, key))(good)}, what="test")
  try:
    mod.validate(c)
  except ValueError as e:   # another rule may tie this key to others (e.g. divisibility)
    assert "out of range" not in str(e), str(e)


def _get(cfg, key):
  node = cfg
  for part in key.split("."):
    node = node[part]
  return node


def test_every_numeric_setting_has_a_range():
  """No number in a trainer config goes unchecked (the env's own config has validate_config)."""
  for algo, mod in MODULES.items():
    cfg = training.default_config(algo, "UnderactuatedHandCubeFlipLegacy")
    flat = config_lib.flatten(cfg.to_dict())
    numeric = {k for k, v in flat.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
               and not k.startswith("env.")}
    assert numeric == set(mod.RANGES), (algo, sorted(numeric ^ set(mod.RANGES)))


def test_train_cli_rejects_a_negative_learning_rate(capsys):
  from mhsa_clppo.training import cli  # pylint: disable=import-outside-toplevel
  assert cli.main(["--set", "lr_actor=-1", "--total-steps", "1000", "--num-envs", "4"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "lr_actor = -1.0 is out of range" in err[0], err
