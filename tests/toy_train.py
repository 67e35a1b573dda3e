"""train.py on the toy env: `python tests/toy_train.py <train.py flags> --env ToyReach`, a worker
of tests/test_distributed.py (started by mhsa_clppo.launch --script tests/toy_train.py).

With TOY_DIGESTS=<path>, each process appends to <path>.<process index> one line per call of
updates: a digest of the learner state it holds (everything but the env batch, which is
sharded), so that a test can compare what every process holds after every update.
"""

import hashlib
import os
import sys

import jax
import numpy as np

from mhsa_clppo import envs
from mhsa_clppo.training import checkpoint, cli, ppo
from tests.toy_env import ToyReach, default_config


def digest(state) -> str:
  """sha256 of this process's copy of every replicated field of a learner state."""
  h = hashlib.sha256()
  for f in state.__dataclass_fields__:
    if f not in checkpoint.ENV_BATCH_FIELDS:
      for leaf in jax.tree.leaves(getattr(state, f)):
        h.update(np.asarray(leaf.addressable_shards[0].data).tobytes())
  return h.hexdigest()


def record_digests(path: str) -> None:
  chunk = ppo.train_chunk

  def recorded(agent, state, n, count=None):
    state, metrics = chunk(agent, state, n, count)
    with open(f"{path}.{jax.process_index()}", "a", encoding="ascii") as f:
      f.write(digest(state) + "\n")
    return state, metrics
  ppo.train_chunk = recorded


if __name__ == "__main__":
  envs.register("ToyReach", ToyReach, default_config)
  if os.environ.get("TOY_DIGESTS"):
    record_digests(os.environ["TOY_DIGESTS"])
  sys.exit(cli.main())
