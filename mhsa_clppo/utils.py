"""Small shared helpers for the command-line tools."""

from __future__ import annotations

import argparse
import logging
import os
import pathlib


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


def print_now(line: str) -> None:
  """Prints a progress line flushed, so that a job's log shows it while the job runs on."""
  print(line, flush=True)


def relative(path, root) -> str:
  """`path` relative to the folder `root` where it lies inside it, else absolute: how reports
  and committed files name a file, without the folder of the machine that wrote them."""
  path, root = pathlib.Path(path).resolve(), pathlib.Path(root).resolve()
  return str(path.relative_to(root)) if path.is_relative_to(root) else str(path)


class ArgError(Exception):
  """A command-line error, raised instead of argparse's usage dump (printed as one line)."""


class OneLineParser(argparse.ArgumentParser):
  """argparse that raises ArgError: the module CLIs print every error as one line, exit 2."""

  def error(self, message):
    raise ArgError(message)


def checkpoint_parser(prog: str, description: str) -> OneLineParser:
  """The module CLIs' parser: one-line errors, the docstring as help, and --checkpoint."""
  p = OneLineParser(prog=prog, description=description,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", required=True,
                 help="train.py --out folder (latest step), its checkpoints/ folder or a step folder")
  return p


def quiet_logs() -> None:
  """absl / orbax / jax2onnx / onnxruntime warnings would break the one-line error contract."""
  try:
    from absl import logging as absl_logging  # pylint: disable=import-outside-toplevel
    absl_logging.set_verbosity(absl_logging.ERROR)
  except ImportError:
    pass
  for name in ("absl", "orbax", "jax2onnx"):
    logging.getLogger(name).setLevel(logging.ERROR)
  try:
    import onnxruntime as ort  # pylint: disable=import-outside-toplevel
    ort.set_default_logger_severity(3)
  except ImportError:
    pass
