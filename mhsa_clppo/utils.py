"""Small shared helpers for the command-line tools."""

from __future__ import annotations

import os


def enable_compile_cache() -> None:
  """Persistent XLA compilation cache: a second `python train.py` skips the MJX compile.

  Off with MHSA_CLPPO_NO_CACHE=1; the folder is $MHSA_CLPPO_CACHE or ~/.cache/mhsa_clppo/xla.
  """
  if os.environ.get("MHSA_CLPPO_NO_CACHE"):
    return
  import jax
  path = os.environ.get("MHSA_CLPPO_CACHE", os.path.expanduser("~/.cache/mhsa_clppo/xla"))
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
