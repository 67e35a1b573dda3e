"""The run manifest, <run>/run.json: what rebuilds a run's agent, kept apart from where it came from.

  {"schema_version": 1,
   "settings": {...},       the trainer ConfigDict as a dict (the env's config under "env"):
                            exactly what rebuilds the agent (loading.config_from_settings)
   "provenance": {
     "physics": "jax",      the backend its env batch ran on in training (the env's `physics`)
     "env_steps_trained", "num_envs", "num_minibatches":
                            as trained: a slim export's settings keep 1 env and 1 minibatch;
                            num_minibatches null without minibatches (DDPG) or where an older
                            export did not record it
     "init_from": {...},    a warm start's source (train.py --init-from), or null
     "versions": {...},     mhsa_clppo, jax, mujoco, mujoco_mjx, brax, flax (and warp) last
                            trained with
     "commit": "...",       the git rev of the package's checkout (+ "-dirty" with uncommitted
                            changes to tracked files), or null (an installed package)
     "created": "..."}}     when the run started, ISO date-time UTC
                            (versions, commit, created: null in a folder migrated from config.json)

run.train writes it at the start and at each checkpoint (a resume carries init_from and created
on), slim.write for an export; loading, a resume and --init-from read it (`read`). Folders of
versions before 0.3.0 hold config.json instead (settings and provenance in one dict): `migrate`
converts them, the one place that knows those older layouts:

  python -m mhsa_clppo.training.manifest migrate DIR [DIR ...]
"""

from __future__ import annotations

import datetime
import importlib.metadata
import json
import pathlib
import shutil
import subprocess
import sys
from typing import Any, Dict, Optional, Tuple

from mhsa_clppo import utils

SCHEMA_VERSION = 1
FILE = "run.json"
OLD_FILE = "config.json"
MIGRATE = "python -m mhsa_clppo.training.manifest migrate"
# The packages whose versions a run records: {name in run.json: distribution name}.
PACKAGES = {"jax": "jax", "mujoco": "mujoco", "mujoco_mjx": "mujoco-mjx", "brax": "brax",
            "flax": "flax", "warp": "warp-lang"}
# The checkout the package runs from, if it is one (an installed package has none).
CHECKOUT = pathlib.Path(__file__).resolve().parents[2]


class ManifestError(ValueError):
  """A run folder without a manifest this version reads (one-line message)."""


def versions() -> Dict[str, str]:
  """{package: version} of this process: mhsa_clppo and PACKAGES (warp only where installed)."""
  import mhsa_clppo  # pylint: disable=import-outside-toplevel
  out = {"mhsa_clppo": mhsa_clppo.__version__}
  for name, dist in PACKAGES.items():
    try:
      out[name] = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
      pass
  return out


def commit() -> Optional[str]:
  """The git rev of the checkout the package runs from, with "-dirty" appended where tracked
  files differ from it (a copy of the tree whose git metadata lags its files reads so too);
  None for an installed package."""
  if not (CHECKOUT / ".git").exists():
    return None
  git = lambda *a: subprocess.run(["git", "-C", str(CHECKOUT), *a], capture_output=True,
                                  text=True, timeout=30, check=True).stdout.strip()
  try:
    rev = git("rev-parse", "HEAD")
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
  except (OSError, subprocess.SubprocessError):
    return None
  return (rev + ("-dirty" if dirty else "")) or None


def provenance(physics: str, env_steps_trained: Optional[int], num_envs: int,
               num_minibatches: Optional[int], init_from: Optional[Dict[str, Any]] = None,
               created: Optional[str] = None) -> Dict[str, Any]:
  """A provenance record of this process (versions, commit; `created` now unless carried on)."""
  now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
  return {"physics": physics, "env_steps_trained": env_steps_trained, "num_envs": num_envs,
          "num_minibatches": num_minibatches, "init_from": init_from, "versions": versions(),
          "commit": commit(), "created": created or now}


def write(folder: str | pathlib.Path, settings: Dict[str, Any], prov: Dict[str, Any]) -> None:
  """<folder>/run.json, atomically (utils.WriteError where it cannot be written)."""
  doc = {"schema_version": SCHEMA_VERSION, "settings": settings, "provenance": prov}
  utils.write_text(pathlib.Path(folder) / FILE, json.dumps(doc, indent=2) + "\n")


def read(folder: str | pathlib.Path) -> Tuple[Dict[str, Any], Dict[str, Any]]:
  """(settings, provenance) of the run folder `folder`. ManifestError for a folder without
  run.json (naming the migrate command where an older version's config.json is there), an
  unreadable one, or a schema_version this version does not read."""
  folder = pathlib.Path(folder)
  f = folder / FILE
  if not f.exists():
    if (folder / OLD_FILE).exists():
      raise ManifestError(f"{folder} was written before version 0.3.0 ({OLD_FILE}, no {FILE}): "
                          f"convert it once with `{MIGRATE} {folder}`")
    raise ManifestError(f"no {FILE} in {folder} (expected a train.py --out folder)")
  try:
    doc = json.loads(f.read_text())
  except (OSError, ValueError) as e:
    raise ManifestError(f"unreadable {f}: {e.__class__.__name__}") from None
  version = doc.get("schema_version") if isinstance(doc, dict) else None
  if version != SCHEMA_VERSION:
    raise ManifestError(f"{f} has schema_version {version!r}; this version of mhsa_clppo reads "
                        f"{SCHEMA_VERSION}")
  if not (isinstance(doc.get("settings"), dict) and isinstance(doc.get("provenance"), dict)):
    raise ManifestError(f"{f} lacks its settings or provenance")
  return doc["settings"], doc["provenance"]


def is_export(settings: Dict[str, Any], prov: Dict[str, Any]) -> bool:
  """Whether the run is a slim export: its env batch cut to the one env of its settings."""
  return settings["num_envs"] != prov["num_envs"]


def as_trained(settings: Dict[str, Any], prov: Dict[str, Any]) -> Dict[str, Any]:
  """The settings with the env count and minibatches the run trained with (a slim export's
  settings keep 1 of each, for evaluation): a run resumed or warm-started from it trains on
  with them. ManifestError for an export that did not record its minibatches."""
  out = dict(settings, num_envs=prov["num_envs"])
  if "num_minibatches" in settings:
    if prov["num_minibatches"] is None:
      raise ManifestError("this slim export does not record the number of minibatches it trained "
                          "with (exported by an older version that did not record it): resume "
                          "from the full run instead")
    out["num_minibatches"] = prov["num_minibatches"]
  return out


def env_steps(settings: Dict[str, Any], prov: Dict[str, Any], update: int) -> int:
  """Env steps trained by the run's checkpoint at `update`: an export's as recorded, a run's from
  its update counter (num_envs x unroll_length per update, the Agent's steps_per_update)."""
  if is_export(settings, prov):
    return int(prov["env_steps_trained"])
  return int(update) * int(settings["num_envs"]) * int(settings["unroll_length"])


# --- migration of folders written before 0.3.0 ---------------------------------------------------

def from_config_json(saved: Dict[str, Any], latest_update: Optional[int]) -> Tuple[Dict, Dict]:
  """(settings, provenance) of an older version's config.json dict, with every patch its older
  layouts need (`latest_update`: the folder's latest checkpoint, for a run's env steps)."""
  from mhsa_clppo import config as config_lib, training  # pylint: disable=import-outside-toplevel
  if not isinstance(saved, dict) or "algo" not in saved:
    raise ValueError("the saved config names no algo")
  s = dict(saved)
  exported = "trained_num_envs" in s   # a slim export recorded what was trained as trained_*
  recorded_steps = s.pop("env_steps_trained", None)
  num_envs = s.pop("trained_num_envs", s.get("num_envs"))
  trained_minibatches = s.pop("trained_num_minibatches", None)
  # The backend its env batch ran on (an export: the one it trained on). Runs saved before this
  # was recorded ran on MJX-JAX, then the only backend.
  trained_physics, physics = s.pop("trained_physics", None), s.pop("physics", None)
  init_from = s.pop("init_from", None)
  if s["algo"] == "ddpg":   # DDPG saved placeholders for these PPO-only keys
    s.pop("num_minibatches", None)
    s.pop("num_epochs", None)
  legacy = s.pop("env_overrides", None)
  if legacy is not None and "env" not in s:
    # Before the env config lived under `env` (only dotted env_overrides were saved), the
    # benchmark's name meant the first hand.
    s["env"] = {}
    if s.get("env_name") == "UnderactuatedHandCubeFlip":
      s["env_name"] = "UnderactuatedHandCubeFlipLegacy"
  cfg = training.default_config(s["algo"], s.get("env_name"))
  if "env" in s:
    env = dict(s["env"])
    if "impl" in env:   # the physics backend's key before 0.3.0
      env["physics"] = env.pop("impl")
    if isinstance(env.get("init"), dict):
      # Saved before the start region had a yaw centre and y slots: yaw was centred on 0 and y
      # uniform (the defaults are now pi and the finger grooves); before the yaw gap existed
      # every heading in the range was drawn.
      env["init"] = {"cube_yaw": 0.0, "cube_y_slots": [], "cube_yaw_gap": 0.0, **env["init"]}
    if "obs_quat" in cfg.env and "obs_quat" not in env:
      env["obs_quat"] = "raw"   # trained (before version 0.2) on the simulator's quaternion
    s["env"] = env
  if legacy:
    cfg.env = config_lib.apply_overrides(cfg.env, legacy, what="env config")
  settings = config_lib.apply_overrides(cfg, config_lib.flatten(s), what="saved config").to_dict()
  minibatches = trained_minibatches if exported else settings.get("num_minibatches")
  prov = {"physics": trained_physics or physics or "jax", "env_steps_trained": recorded_steps,
          "num_envs": num_envs,
          "num_minibatches": minibatches if "num_minibatches" in settings else None,
          "init_from": init_from, "versions": None, "commit": None, "created": None}
  if not exported:
    prov["env_steps_trained"] = (None if latest_update is None else
                                 env_steps(settings, prov, latest_update))
  return settings, prov


def _migrated(folder: pathlib.Path) -> Tuple[Dict, Dict]:
  """(settings, provenance) for `folder`'s run.json, from its config.json; ManifestError."""
  from mhsa_clppo.training import checkpoint  # pylint: disable=import-outside-toplevel
  if (folder / FILE).exists():
    raise ManifestError(f"{folder} holds {FILE} already: nothing to migrate")
  if not (folder / OLD_FILE).is_file():
    raise ManifestError(f"no {OLD_FILE} in {folder} (expected a run folder of a version before "
                        f"0.3.0)")
  try:
    saved = json.loads((folder / OLD_FILE).read_text())
  except (OSError, ValueError) as e:
    raise ManifestError(f"unreadable {folder / OLD_FILE}: {e.__class__.__name__}") from None
  latest = checkpoint.latest(folder)
  try:
    return from_config_json(saved, None if latest is None else latest[0])
  except (ValueError, KeyError, TypeError) as e:
    msg = e.args[0] if isinstance(e, KeyError) and e.args else e
    raise ManifestError(f"{folder}: cannot migrate {OLD_FILE}: {msg}") from None


def migrate(folder: str | pathlib.Path) -> pathlib.Path:
  """Turns a run folder of a version before 0.3.0 into one of this version: run.json from its
  config.json (`from_config_json`); config.json and the per-step copies of it (orbax's `config`
  item of each step) are removed. Returns run.json's path. ManifestError (nothing written) for
  a folder without config.json, with run.json already, or whose config no longer builds."""
  folder = pathlib.Path(folder)
  settings, prov = _migrated(folder)
  write(folder, settings, prov)
  _drop_old(folder)
  return folder / FILE


def _drop_old(folder: pathlib.Path) -> None:
  """Removes config.json and each step's orbax `config` item (the same dict, now in run.json)."""
  (folder / OLD_FILE).unlink()
  for meta in sorted(folder.glob("checkpoints/*/_CHECKPOINT_METADATA")):
    shutil.rmtree(meta.parent / "config", ignore_errors=True)
    doc = json.loads(meta.read_text())
    if "config" in doc.get("item_handlers", {}):
      doc["item_handlers"].pop("config")
      meta.write_text(json.dumps(doc))


def main(argv=None) -> int:
  """`migrate DIR...`: every folder checked first; one bad folder: one line, exit 2, nothing
  written."""
  p = utils.OneLineParser(prog="python -m mhsa_clppo.training.manifest",
                          description=__doc__.split("\n\n")[0])
  sub = p.add_subparsers(dest="command", required=True)
  m = sub.add_parser("migrate", help="turn run folders of versions before 0.3.0 (config.json) "
                                     "into this version's (run.json)")
  m.add_argument("dirs", nargs="+", metavar="DIR")
  try:
    args = p.parse_args(argv)
    todo = list(dict.fromkeys(pathlib.Path(d) for d in args.dirs))
    for folder in todo:
      _migrated(folder)
  except (utils.ArgError, ManifestError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  for folder in todo:
    migrate(folder)
    print(f"{folder}: {OLD_FILE} -> {FILE}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
