"""Small shared helpers for the command-line tools, and their file writes.

Every output file is written so that a failed write (a full disk, an I/O error, a kill) never
leaves a truncated file or replaces a good one: whole files go to a temporary name in the same
folder and are renamed into place (`atomic_write`), logs grow by whole rows (`append`).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import pathlib
import tempfile
import uuid
from typing import Iterator, Optional, Union

# Exit codes of the command lines: 2 for bad input (nothing done, nothing written), EX_IOERR
# (sysexits.h) for an output that could not be written during the run (a full disk, ...).
EX_USAGE = 2
EX_IOERR = 74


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


class WriteError(Exception):
  """An output file that could not be written during a run (one-line message; nothing of it
  is left half-written). The command lines exit with EX_IOERR."""


def first_line(e: BaseException) -> str:
  """An exception's message as one line (its first), or its type's name."""
  text = str(e).strip()
  return text.splitlines()[0] if text else type(e).__name__


def os_reason(e: BaseException) -> str:
  """'No space left on device' from an OSError, else the exception's first line."""
  return e.strerror if isinstance(e, OSError) and e.strerror else first_line(e)


def unwritable(folder: Union[str, os.PathLike]) -> Optional[str]:
  """Why no file can be created in `folder` (made with its parents if missing), or None.

  Probes the nearest existing folder with an unnamed temporary file (nothing visible is
  written); os.access alone says yes to root in a read-only folder and no on some network
  file systems that would accept the write."""
  f = pathlib.Path(folder).absolute()
  while not f.exists() and f != f.parent:
    f = f.parent
  if not f.is_dir():
    return f"{f} is a file, not a folder"
  try:
    tempfile.TemporaryFile(dir=f).close()
  except OSError as e:
    return f"cannot write in {f} ({os_reason(e)})"
  return None


def _write_all(fd: int, data: bytes) -> None:
  view = memoryview(data)
  while view:
    view = view[os.write(fd, view):]


@contextlib.contextmanager
def atomic_write(path: Union[str, os.PathLike]) -> Iterator[pathlib.Path]:
  """Yields a temporary path beside `path` (same suffix, so writers that go by it pick the same
  format) for the caller to write; renames it onto `path` when the block ends without an error,
  else removes it. An OSError in the block becomes a WriteError naming `path`."""
  path = pathlib.Path(path)
  tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
  try:
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))   # umask applies
    yield tmp
    fd = os.open(tmp, os.O_RDONLY)
    try:
      os.fsync(fd)   # the data on disk before the name: a crash leaves the old file or the new
    finally:
      os.close(fd)
    os.replace(tmp, path)
  except OSError as e:
    tmp.unlink(missing_ok=True)
    raise WriteError(f"cannot write {path}: {os_reason(e)}") from None
  except BaseException:
    tmp.unlink(missing_ok=True)
    raise


def write_text(path: Union[str, os.PathLike], text: str) -> None:
  """The whole file `path`, atomically (atomic_write)."""
  with atomic_write(path) as tmp:
    fd = os.open(tmp, os.O_WRONLY | os.O_TRUNC)
    try:
      _write_all(fd, text.encode())
    finally:
      os.close(fd)


def append(path: Union[str, os.PathLike], data: Union[str, bytes]) -> None:
  """Appends `data` (whole log rows) to `path` in one go; if the write fails the file is cut
  back to its previous end, so a log never holds half a row. Raises WriteError."""
  data = data.encode() if isinstance(data, str) else data
  try:
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
  except OSError as e:
    raise WriteError(f"cannot write {path}: {os_reason(e)}") from None
  try:
    end = os.fstat(fd).st_size
    try:
      _write_all(fd, data)
    except OSError as e:
      os.ftruncate(fd, end)
      raise WriteError(f"cannot write {path}: {os_reason(e)}") from None
  finally:
    os.close(fd)
