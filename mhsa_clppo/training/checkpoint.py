"""Orbax checkpoints of the whole learner state.

Layout: <run>/checkpoints/<update>/state, beside the run's manifest <run>/run.json (its settings
and provenance: manifest.py). Orbax writes each step to a temporary folder
(<update>.orbax-checkpoint-tmp) and renames it when complete, so a kill during a save leaves the
previous step as the latest readable one (an unfinished step is never listed); a save that fails
(a full disk) removes its temporary folder, and a new manager removes those a kill left.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pathlib
import re
import shutil
import threading
from typing import Any, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from mhsa_clppo import utils


class CheckpointError(Exception):
  """A path that is not a readable checkpoint of this project (one-line message)."""


def manager(run_dir: str | pathlib.Path, max_to_keep: int = 3) -> ocp.CheckpointManager:
  path = pathlib.Path(run_dir).resolve() / "checkpoints"
  return ocp.CheckpointManager(path, options=ocp.CheckpointManagerOptions(
      max_to_keep=max_to_keep, create=True, cleanup_tmp_directories=True))


def _flat(tree: Any) -> Dict[str, Any]:
  """{"actor_params/params/fc/kernel": array, ...}: named leaves, zero-size ones left out
  (orbax can't write those; MJX data has several, e.g. `act` with no activation states)."""
  out = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
    if getattr(leaf, "size", 1):
      out[jax.tree_util.keystr(path, simple=True, separator="/")] = leaf
  return out


def _unflat(flat: Dict[str, Any], template: Any) -> Any:
  leaves = []
  for path, leaf in jax.tree_util.tree_flatten_with_path(template)[0]:
    name = jax.tree_util.keystr(path, simple=True, separator="/")
    leaves.append(flat[name] if getattr(leaf, "size", 1) else leaf)
  return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)


def save(mgr: ocp.CheckpointManager, step: int, state: Any) -> None:
  """Saves `state` (any pytree of arrays) as step `step`.

  A failed save raises utils.WriteError (one line) and leaves no trace of `step`; the steps
  saved before are untouched (orbax deletes old steps only after a save completes)."""
  absl = logging.getLogger("absl")
  level = absl.level
  absl.setLevel(logging.CRITICAL)   # orbax's threads log each failed write with a traceback
  try:
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_flat(state))), force=True)
    mgr.wait_until_finished()
  except Exception as e:  # pylint: disable=broad-except  (TensorStore's errors are ValueErrors)
    with contextlib.suppress(Exception):
      mgr.wait_until_finished()
    # The first failed write is raised while orbax's other writer threads go on filling the
    # step's temporary folder: wait for them before removing it.
    for t in threading.enumerate():
      if type(t).__module__.startswith("orbax.") and t is not threading.current_thread():
        t.join(timeout=60)
    root = pathlib.Path(str(mgr.directory))
    for tmp in root.glob(f"{step}.orbax-checkpoint-tmp*"):
      shutil.rmtree(tmp, ignore_errors=True)
    raise utils.WriteError(f"cannot write checkpoint {root / str(step)}: {_write_reason(e)}") from None
  finally:
    absl.setLevel(level)


def _write_reason(e: Exception) -> str:
  """'No space left on device' out of TensorStore's error text (its os_error_code), else the
  exception's first line."""
  code = re.search(r"os_error_code='?(\d+)", str(e))
  return os.strerror(int(code.group(1))) if code else utils.os_reason(e)


def find_step_dir(path: str | pathlib.Path) -> pathlib.Path:
  """A run folder (its latest step), its checkpoints/ folder, or one step's folder -> step folder."""
  p = pathlib.Path(path)
  if not p.exists():
    raise CheckpointError(f"no such path: {p}")
  if not p.is_dir():
    raise CheckpointError(f"not a checkpoint folder: {p}")
  if (p / "state").is_dir():
    return p
  root = p / "checkpoints" if (p / "checkpoints").is_dir() else p
  steps = sorted((int(d.name), d) for d in root.iterdir()
                 if d.is_dir() and d.name.isdigit() and (d / "state").is_dir())
  if not steps:
    seeds = sorted(d.name for d in p.glob("seed*") if d.is_dir())
    if seeds:
      raise CheckpointError(
          f"{p} holds a multi-seed run ({', '.join(seeds[:4])}{', ...' if len(seeds) > 4 else ''}): "
          f"pass one seed's folder, e.g. {p / seeds[0]}")
    raise CheckpointError(f"no checkpoint found in {p} (expected a train.py --out folder)")
  return steps[-1][1]


def run_dir(step_dir: pathlib.Path) -> pathlib.Path:
  """The run folder a step folder belongs to (<run>/checkpoints/<update>), where its run.json is."""
  return step_dir.parent.parent


def saved_shapes(step_dir: pathlib.Path) -> Optional[Dict[str, Tuple[int, ...]]]:
  """{name: shape} of the arrays saved in a step folder, or None if the metadata is unreadable."""
  try:
    with ocp.StandardCheckpointer() as ckptr:
      meta = ckptr.metadata(step_dir.resolve() / "state")
    meta = getattr(meta, "item_metadata", meta)
    return {k: tuple(v.shape) for k, v in meta.items()}
  except Exception:  # pylint: disable=broad-except  (restore() reports unreadable files)
    return None


def _check_shapes(step_dir: pathlib.Path, want: Dict[str, Tuple[int, ...]]) -> None:
  """One-line error naming the first array whose saved shape differs from what is asked for."""
  have = saved_shapes(step_dir)
  if have is None:
    return
  order = lambda k: ("_opt" in k or "target" in k, k)   # name a network's own array first
  groups = {k.split("/")[0] for k in want}   # a partial restore checks only its own groups
  missing = sorted(set(want) - set(have), key=order)
  extra = sorted((k for k in set(have) - set(want) if k.split("/")[0] in groups), key=order)
  differ = sorted((k for k in set(want) & set(have) if want[k] != have[k]), key=order)
  if not (missing or extra or differ):
    return
  if differ:
    k = differ[0]
    detail = f"{k} is {have[k]} in the files but {want[k]} in the network the config builds"
  elif missing:
    detail = f"{missing[0]} is missing from the files"
  else:
    detail = f"the files hold {extra[0]}, which the network the config builds has not"
  n = len(missing) + len(extra) + len(differ)
  raise CheckpointError(
      f"{step_dir}: the saved arrays do not match the network/observation size of its config: "
      f"{detail}" + (f" ({n - 1} more arrays differ)" if n > 1 else ""))


def _check_finite(step_dir: pathlib.Path, state: Any) -> None:
  """Damaged array files can restore without an error; non-finite or absurd weights catch that."""
  for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
    # Spread over several processes' devices: each checks the shards it holds.
    a = (np.asarray(leaf) if getattr(leaf, "is_fully_addressable", True) else
         np.concatenate([np.ravel(s.data) for s in leaf.addressable_shards]))
    if a.size == 0 or not np.issubdtype(a.dtype, np.floating):
      continue
    name = jax.tree_util.keystr(path, simple=True, separator="/")
    if not np.all(np.isfinite(a)):
      raise CheckpointError(f"{step_dir}: corrupted checkpoint, {name} holds NaN/Inf")
    if "params" in name and np.max(np.abs(a)) > 1e6:
      raise CheckpointError(f"{step_dir}: corrupted checkpoint, {name} holds |x| = {np.max(np.abs(a)):.3g}")


def restore(step_dir: pathlib.Path, template: Any, partial: bool = False) -> Any:
  """The one restore path (resume and evaluation): the state saved in `step_dir`, in the
  structure and shapes of `template` (arrays or ShapeDtypeStructs), after checking the saved
  shapes against it, and with every float array checked finite. Raises CheckpointError.

  partial: `template` names only some of the saved arrays (e.g. networks.PolicyParams, whose
  field names are the learner state's): only those are read, so what else was saved (the
  physics state of the env batch, which differs between MJX backends) does not matter.
  """
  _quiet_orbax_logs()
  flat = _flat(template)
  _check_shapes(step_dir, {k: tuple(v.shape) for k, v in flat.items()})
  abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, flat)
  path = step_dir.resolve() / "state"
  try:
    if partial:
      restore_args = jax.tree.map(lambda x: ocp.ArrayRestoreArgs(sharding=x.sharding), abstract)
      with ocp.PyTreeCheckpointer() as ckptr:
        restored = ckptr.restore(path, args=ocp.args.PyTreeRestore(
            item=abstract, restore_args=restore_args, partial_restore=True))
    else:
      with ocp.StandardCheckpointer() as ckptr:
        restored = ckptr.restore(path, abstract)
    state = _unflat(restored, template)
  except Exception as e:  # orbax raises many types for mismatched or damaged files
    raise CheckpointError(f"cannot restore {step_dir}: {_short_reason(e, step_dir)}") from None
  # Zero-size leaves are not saved; the template's stand in for them.
  state = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype) if isinstance(x, jax.ShapeDtypeStruct)
                       else x, state)
  _check_finite(step_dir, state)
  return state


# Parts of a learner state whose layout depends on the physics backend (MJX vs MuJoCo Warp
# Data) and on the env batch size, not on what was learned.
ENV_BATCH_FIELDS = ("env_state", "episode")


def restore_learner(step_dir: pathlib.Path, template: Any) -> Dict[str, Any]:
  """{field: value} of every field of the saved learner state (a flax.struct dataclass like
  `template`) except the env batch (ENV_BATCH_FIELDS): params, optimisers, normaliser,
  curriculum, counters, RNG. Reads the same checkpoint whichever backend simulated its envs."""
  learner = {f: getattr(template, f) for f in template.__dataclass_fields__
             if f not in ENV_BATCH_FIELDS}
  return restore(step_dir, learner, partial=True)


def _short_reason(e: Exception, step_dir: pathlib.Path) -> str:
  """A one-line reason from orbax / TensorStore's nested error text: the array and the file it
  could not read, and the error code, instead of the whole driver chain."""
  text = " ".join(str(e).split()) or e.__class__.__name__
  arrays = re.findall(r'Error reading "([^"]+?)/\.zarray"', text)
  files = re.findall(r'local file "([^"]+)"', text)
  code = re.match(r"([A-Z_]{4,}):", text)
  if arrays or files:
    f = files[-1] if files else ""
    try:
      f = str(pathlib.Path(f).resolve().relative_to(step_dir.resolve()))
    except ValueError:
      pass
    what = f"array {arrays[0]}" if arrays else "an array"
    return (f"{what} could not be read from {f or 'its files'}: damaged or truncated"
            + (f" ({code.group(1)})" if code else "")
            + "; use another step folder of the run (train.py --resume-from-intact picks the "
            "newest intact one)")
  return text[:200]


def _quiet_orbax_logs() -> None:
  """Orbax logs absl warnings for harmless absences (e.g. "Metadata file does not exist" for
  checkpoints written without a CheckpointManager); errors are raised, so keep only those."""
  import logging  # pylint: disable=import-outside-toplevel
  logging.getLogger("absl").setLevel(logging.ERROR)


def older_steps(step_dir: pathlib.Path) -> list:
  """[(step, folder)] of the complete checkpoints beside `step_dir` older than it, newest first."""
  root = step_dir.parent
  return sorted(((int(d.name), d) for d in root.iterdir()
                 if d.is_dir() and d.name.isdigit() and (d / "state").is_dir()
                 and int(d.name) < int(step_dir.name)), reverse=True)


def set_aside(step_dir: pathlib.Path) -> pathlib.Path:
  """Renames a damaged step folder to <step>.damaged (kept for inspection, no longer a step
  orbax or a resume would pick up); returns the new path."""
  dest = step_dir.with_name(step_dir.name + ".damaged")
  n = 1
  while dest.exists():
    dest = step_dir.with_name(f"{step_dir.name}.damaged{n}")
    n += 1
  step_dir.rename(dest)
  return dest


def latest(run_dir: str | pathlib.Path) -> Optional[Tuple[int, pathlib.Path]]:
  """(step, folder) of the latest complete checkpoint under run_dir, or None."""
  try:
    d = find_step_dir(run_dir)
  except CheckpointError:
    return None
  return int(d.name), d
