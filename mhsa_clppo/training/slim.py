"""The slim export: a run's latest checkpoint cut to what acting needs, small enough to commit.

`write` keeps the whole learner (networks, optimisers, normaliser, curriculum, counters) and one
env of the batch, and records what was trained as trained_* beside the settings (env count,
minibatches, physics); `as_trained` reads those back, so that a run resumed from an export
(train.py --resume, --init-from) trains on with the settings it was trained with.
`scripts/grid.py export` is its command line.
"""

from __future__ import annotations

import json
import pathlib
import shutil
from typing import Any, Dict

import jax

from mhsa_clppo import utils
from mhsa_clppo.training import checkpoint, loading


def is_slim(saved: Dict[str, Any]) -> bool:
  """Whether a saved config is a slim export's (its env batch cut to one env, what was trained
  recorded as trained_*)."""
  return "trained_num_envs" in saved


def as_trained(saved: Dict[str, Any]) -> Dict[str, Any]:
  """A saved config with the settings it was trained with. A slim export (one env, one
  minibatch, for evaluation) records those as trained_*; a run resumed from it trains on with
  them. Other configs come back unchanged."""
  if not is_slim(saved):
    return saved
  if "num_minibatches" in saved and "trained_num_minibatches" not in saved:
    raise loading.LoadError("this slim export does not record the number of minibatches it "
                            "trained with (exported by an older version that did not record it): "
                            "resume from the full run instead")
  out = {k: v for k, v in saved.items() if k not in loading.METADATA_KEYS}
  out["num_envs"] = saved["trained_num_envs"]
  if "num_minibatches" in saved:
    out["num_minibatches"] = saved["trained_num_minibatches"]
  out["physics"] = saved.get("trained_physics", saved.get("physics"))
  return out


def check_out(out: str | pathlib.Path) -> bool:
  """Whether `out` holds an earlier export, which `write` then replaces (False: empty or
  absent). Anything else there (a training run, a typo) is a ValueError."""
  out = pathlib.Path(out)
  replace = out.exists() and any(out.iterdir())
  prev = out / "config.json"
  if replace and not (prev.exists() and "env_steps_trained" in json.loads(prev.read_text())):
    raise ValueError(f"{out} is not empty and holds no earlier export; choose another --out")
  return replace


def write(run: str | pathlib.Path, out: str | pathlib.Path, root: str | pathlib.Path) -> pathlib.Path:
  """Exports the latest checkpoint of `run` (one seed's run folder, or a step folder) to `out`;
  returns that step folder. An earlier export in `out` is replaced once the new one has loaded
  (`check_out`). The checkpoint's commit markers name `out` relative to `root` (the project
  folder), so that a committed copy holds no machine's path. ValueError for an `out` that holds
  anything but an earlier export, or the run itself."""
  out = pathlib.Path(out)
  replace = check_out(out)
  src = pathlib.Path(run).resolve()
  if replace and out.resolve() in (src, *src.parents):
    raise ValueError(f"--out {out} holds the run to export; choose another --out")
  loaded = loading.load(run)    # agent rebuilt from the saved config, on MJX-JAX physics
  fresh = loaded.module.init_state(loaded.agent, jax.random.PRNGKey(0))
  # The learner only: the saved env batch's layout depends on the backend that simulated it
  # (a MuJoCo Warp run's cannot be read into a JAX template), and evaluation never reads it.
  learner = checkpoint.restore_learner(loaded.step_dir, fresh)
  cut = lambda t: jax.tree.map(lambda x: x[:1], t)
  slim = fresh.replace(**learner, env_state=cut(fresh.env_state), episode=cut(fresh.episode))
  cfg = loaded.config
  saved = checkpoint.read_config(loaded.step_dir)
  slim_cfg = dict(cfg.to_dict(), num_envs=1, env_steps_trained=loaded.env_steps,
                  trained_num_envs=saved.get("trained_num_envs", cfg.num_envs),
                  physics=getattr(loaded.agent.env, "impl", "jax"),
                  trained_physics=saved.get("trained_physics", saved.get("physics", "jax")))
  if "num_minibatches" in cfg:   # PPO-family: SGD over the one env's batch in one minibatch
    slim_cfg.update(num_minibatches=1, trained_num_minibatches=saved.get(
        "trained_num_minibatches", cfg.num_minibatches))
  if loaded.init_from:   # a warm-started run's source (train.py --init-from)
    slim_cfg["init_from"] = loaded.init_from
  if "impl" in saved.get("env", {}):
    # The backend asked for in training (the one slim env above is JAX's): a resume trains on it.
    slim_cfg["env"]["impl"] = saved["env"]["impl"]
  if replace:
    shutil.rmtree(out)
  mgr = checkpoint.manager(out, max_to_keep=1)
  checkpoint.save(mgr, loaded.step, slim, slim_cfg)
  mgr.close()
  (out / "config.json").write_text(json.dumps(slim_cfg, indent=2))
  # Orbax writes the absolute save path into its commit markers; keep the committed copy portable.
  for marker in out.rglob("commit_success.txt"):
    marker.write_text(marker.read_text().replace(str(out.resolve()), utils.relative(out, root)))
  return loaded.step_dir
