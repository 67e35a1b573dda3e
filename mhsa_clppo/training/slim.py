"""The slim export: a run's latest checkpoint cut to what acting needs, small enough to commit.

`write` keeps the whole learner (networks, optimisers, normaliser, curriculum, counters) and one
env of the batch; its run.json's settings say 1 env (and 1 minibatch), its provenance what was
trained (env count, minibatches, physics, env steps), so that a run resumed from an export
(train.py --resume, --init-from) trains on with the settings it was trained with
(manifest.as_trained). `scripts/grid.py export` is its command line.
"""

from __future__ import annotations

import pathlib
import shutil

import jax

from mhsa_clppo import utils
from mhsa_clppo.training import checkpoint, loading, manifest


def check_out(out: str | pathlib.Path) -> bool:
  """Whether `out` holds an earlier export, which `write` then replaces (False: empty or
  absent). Anything else there (a training run, a typo) is a ValueError."""
  out = pathlib.Path(out)
  replace = out.exists() and any(out.iterdir())
  if replace:
    try:
      earlier = manifest.is_export(*manifest.read(out))
    except manifest.ManifestError:
      earlier = False
    if not earlier:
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
  loaded = loading.load(run)    # agent rebuilt from the run's settings, on MJX-JAX physics
  fresh = loaded.module.init_state(loaded.agent, jax.random.PRNGKey(0))
  # The learner only: the saved env batch's layout depends on the backend that simulated it
  # (a MuJoCo Warp run's cannot be read into a JAX template), and evaluation never reads it.
  learner = checkpoint.restore_learner(loaded.step_dir, fresh)
  cut = lambda t: jax.tree.map(lambda x: x[:1], t)
  slim = fresh.replace(**learner, env_state=cut(fresh.env_state), episode=cut(fresh.episode))
  # The run's settings (its physics as asked for in training, which a resume trains on) with
  # SGD over the one env's batch in one minibatch (PPO-family); its provenance, as trained.
  settings, prov = loading.read(loaded.step_dir)
  prov = dict(prov, env_steps_trained=loaded.env_steps)
  settings = dict(settings, num_envs=1)
  if "num_minibatches" in settings:
    settings["num_minibatches"] = 1
  if replace:
    shutil.rmtree(out)
  mgr = checkpoint.manager(out, max_to_keep=1)
  checkpoint.save(mgr, loaded.step, slim)
  mgr.close()
  manifest.write(out, settings, prov)
  # Orbax writes the absolute save path into its commit markers; keep the committed copy portable.
  for marker in out.rglob("commit_success.txt"):
    marker.write_text(marker.read_text().replace(str(out.resolve()), utils.relative(out, root)))
  return loaded.step_dir
