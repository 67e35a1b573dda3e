"""Orbax checkpoints of the whole learner state plus the run config as JSON.

Layout: <run>/checkpoints/<update>/{state, config}. Orbax writes each step to a temporary folder
and renames it when complete, so a kill during a save leaves the previous step as the latest
readable one (an unfinished step is never listed).
"""

from __future__ import annotations

import json
import pathlib
from typing import Any, Dict, Optional, Tuple

import jax
import orbax.checkpoint as ocp


class CheckpointError(Exception):
  """A path that is not a readable checkpoint of this project (one-line message)."""


def manager(run_dir: str | pathlib.Path, max_to_keep: int = 3) -> ocp.CheckpointManager:
  path = pathlib.Path(run_dir).resolve() / "checkpoints"
  return ocp.CheckpointManager(path, options=ocp.CheckpointManagerOptions(
      max_to_keep=max_to_keep, create=True))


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


def save(mgr: ocp.CheckpointManager, step: int, state: Any, config: Dict[str, Any]) -> None:
  """Saves `state` (any pytree of arrays) and `config` (JSON-able dict) as step `step`."""
  mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_flat(state)),
                                         config=ocp.args.JsonSave(config)), force=True)
  mgr.wait_until_finished()


def find_step_dir(path: str | pathlib.Path) -> pathlib.Path:
  """A run folder (its latest step), its checkpoints/ folder, or one step's folder -> step folder."""
  p = pathlib.Path(path)
  if not p.exists():
    raise CheckpointError(f"no such path: {p}")
  if not p.is_dir():
    raise CheckpointError(f"not a checkpoint folder: {p}")
  if (p / "state").is_dir() and (p / "config").is_dir():
    return p
  root = p / "checkpoints" if (p / "checkpoints").is_dir() else p
  steps = sorted((int(d.name), d) for d in root.iterdir()
                 if d.is_dir() and d.name.isdigit() and (d / "state").is_dir())
  if not steps:
    raise CheckpointError(f"no checkpoint found in {p} (expected a train.py --out folder)")
  return steps[-1][1]


def read_config(step_dir: pathlib.Path) -> Dict[str, Any]:
  f = step_dir / "config" / "metadata"
  try:
    return json.loads(f.read_text())
  except (OSError, ValueError) as e:
    raise CheckpointError(f"unreadable checkpoint config {f}: {e.__class__.__name__}") from None


def restore(step_dir: pathlib.Path, template: Any) -> Any:
  """Restores the state saved in `step_dir` into the structure/shapes of `template`."""
  abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _flat(template))
  try:
    with ocp.StandardCheckpointer() as ckptr:
      return _unflat(ckptr.restore(step_dir.resolve() / "state", abstract), template)
  except Exception as e:  # orbax raises many types for mismatched or damaged files
    msg = str(e).strip().splitlines()[0] if str(e).strip() else e.__class__.__name__
    raise CheckpointError(f"cannot restore {step_dir}: {msg[:300]}") from None


def latest(run_dir: str | pathlib.Path) -> Optional[Tuple[int, pathlib.Path]]:
  """(step, folder) of the latest complete checkpoint under run_dir, or None."""
  try:
    d = find_step_dir(run_dir)
  except CheckpointError:
    return None
  return int(d.name), d
