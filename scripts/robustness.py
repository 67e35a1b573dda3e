#!/usr/bin/env python
"""Robustness of a trained policy to one physics factor at a time, in MJX and plain MuJoCo.

  python scripts/robustness.py --checkpoint runs/x --episodes 1000 \
      --out results/robustness/x.json --plot docs/robustness_x.png
  python scripts/robustness.py --checkpoint runs/x --rows nominal "friction x0.5" --backends mjx
  python scripts/robustness.py --checkpoint runs/x --rows "cube edge 2.2 cm" --backends mujoco \
      --out results/robustness/x.json --update     # rerun one cell of an existing table

Every row evaluates the checkpoint's deterministic policy on the same episode seeds in the env
it was trained on, with every domain-randomisation range pinned at its nominal value (so that a
policy trained on `UnderactuatedHandCubeFlipDR` meets one factor at a time) and observation noise
off, and then one factor moved (issue 14's table): contact friction x 0.5 / 0.7 / 1.5, cube mass
x 0.5 / 2, cube edge 1.8 / 2.2 cm, the start position and yaw ranges x 2, the DR variant's
observation noise, one extra control step of latency, servo gain x 0.7. The factors act through
the env's own rules (`sample_dr`, `model_fields`, `observation`, the latency queue), which MJX and
the plain-MuJoCo twin share. Writes JSON (and a bar chart with 95% intervals) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any, Dict

ROOT = pathlib.Path(__file__).resolve().parents[1]


def one_factor(env_cfg) -> Dict[str, Dict[str, Any]]:
  """{row name: env-config overrides (dotted keys)} for an env config of the hand-cube env."""
  from mhsa_clppo.envs import hand_cube  # pylint: disable=import-outside-toplevel
  lat = int(env_cfg.latency_steps)
  edge = hand_cube.NOMINAL_EDGE
  pin = lambda v: (v, v)
  base = {"randomize.enabled": True, "randomize.friction": pin(1.0), "randomize.cube_mass": pin(1.0),
          "randomize.cube_edge": pin(edge), "randomize.actuator_gain": pin(1.0),
          "randomize.damping": pin(1.0), "randomize.latency": pin(lat),
          **{f"obs_noise.{k}": 0.0 for k in hand_cube.NOISE_SLICES}}
  (dx, dy), dyaw = env_cfg.init.cube_xy_noise, float(env_cfg.init.cube_yaw_noise)
  noise = hand_cube.dr_config().obs_noise
  rows = {
      "nominal": {},
      "friction x0.5": {"randomize.friction": pin(0.5)},
      "friction x0.7": {"randomize.friction": pin(0.7)},
      "friction x1.5": {"randomize.friction": pin(1.5)},
      "cube mass x0.5": {"randomize.cube_mass": pin(0.5)},
      "cube mass x2": {"randomize.cube_mass": pin(2.0)},
      "cube edge 1.8 cm": {"randomize.cube_edge": pin(0.018)},
      "cube edge 2.2 cm": {"randomize.cube_edge": pin(0.022)},
      "start ranges x2": {"init.cube_xy_noise": (2 * dx, 2 * dy), "init.cube_yaw_noise": 2 * dyaw},
      "observation noise": {f"obs_noise.{k}": float(noise[k]) for k in hand_cube.NOISE_SLICES},
      "latency +1 step": {"randomize.latency": pin(lat + 1)},
      "actuator gain x0.7": {"randomize.actuator_gain": pin(0.7)},
  }
  return {name: {**base, **over} for name, over in rows.items()}


def mismatch(old: Dict[str, Any], new: Dict[str, Any]) -> str:
  """Why a saved table `old` cannot take cells of the run `new` (another policy, env, episode
  count or seed), or "" where it can."""
  for k in ("checkpoint", "env", "episodes", "seed"):
    if old.get(k) != new[k]:
      return f"{k} differs: {old.get(k)!r} in the file, {new[k]!r} now"
  if list(old.get("env_set") or []) != new["env_set"]:
    return f"env_set differs: {old.get('env_set')!r} in the file, {new['env_set']!r} now"
  return ""


def merge(old: Dict[str, Any], new: Dict[str, Any]) -> Dict[str, Any]:
  """`old` with `new`'s cells (row x backend) put in: a rerun of some cells of a saved table
  (`mismatch` says whether it may), recorded under "updates"."""
  out = dict(old, rows=[dict(r) for r in old["rows"]])
  by_name = {r["name"]: r for r in out["rows"]}
  for row in new["rows"]:
    if row["name"] in by_name:
      by_name[row["name"]].update(row)
    else:
      out["rows"].append(row)
  out["backends"] = list(dict.fromkeys(list(old.get("backends", [])) + new["backends"]))
  out["updates"] = list(old.get("updates", [])) + [
      {"rows": [r["name"] for r in new["rows"]], "backends": new["backends"], "wall_s": new["wall_s"]}]
  return out


def plot(result: Dict[str, Any], path: pathlib.Path) -> None:
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel
  rows, backends = result["rows"], result["backends"]
  x = np.arange(len(rows))
  width = 0.8 / len(backends)
  fig, ax = plt.subplots(figsize=(max(6, 0.8 * len(rows)), 4))
  nan = {"success_rate": np.nan, "success_ci95": (np.nan, np.nan)}   # a cell not run
  for i, b in enumerate(backends):
    rate = np.array([100 * r.get(b, nan)["success_rate"] for r in rows])
    lo = np.array([100 * r.get(b, nan)["success_ci95"][0] for r in rows])
    hi = np.array([100 * r.get(b, nan)["success_ci95"][1] for r in rows])
    ax.bar(x + (i - (len(backends) - 1) / 2) * width, rate, width, yerr=[rate - lo, hi - rate],
           capsize=2, label={"mjx": "MJX", "mujoco": "plain MuJoCo"}.get(b, b))
  ax.set_xticks(x, [r["name"] for r in rows], rotation=35, ha="right", fontsize=8)
  ax.set_ylabel("success (%), 95% interval")
  ax.set_title(f"{result['algo']} on {result['env']}, {result['episodes']} episodes per bar", fontsize=10)
  ax.grid(axis="y", alpha=0.3)
  ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
  p.add_argument("--checkpoint", required=True, help="a train.py --out folder or a step folder")
  p.add_argument("--episodes", type=int, default=1000, help="episodes per row and backend")
  p.add_argument("--backends", nargs="+", default=["mjx", "mujoco"], choices=["mjx", "mujoco"])
  p.add_argument("--rows", nargs="+", default=None, metavar="NAME",
                 help="only these rows (default: all; names as printed, e.g. \"friction x0.5\")")
  p.add_argument("--seed", type=int, default=0, help="evaluation seed (the same for every row)")
  p.add_argument("--out", default=None, help="write the result JSON here")
  p.add_argument("--plot", default=None, help="write a bar chart (PNG) here")
  p.add_argument("--update", action="store_true",
                 help="merge these rows and backends into the existing --out JSON (same checkpoint, "
                      "env, episodes and seed), keep its other cells and record the rerun under "
                      "\"updates\"; the printed table and --plot show the merged result")
  p.add_argument("--env-set", action="append", metavar="KEY=VALUE",
                 help="the nominal env differs from the checkpoint's by a dotted key, as in "
                      "train.py (repeatable), e.g. init.cube_yaw_gap=0.8: a policy trained on "
                      "...Wide on the benchmark of session 13")
  args = p.parse_args(argv)
  if args.episodes <= 0:
    print("error: --episodes must be positive", file=sys.stderr)
    return 2
  old = None
  if args.update:
    if not args.out or not pathlib.Path(args.out).is_file():
      print("error: --update needs --out naming an existing result JSON", file=sys.stderr)
      return 2
    old = json.loads(pathlib.Path(args.out).read_text())
  sys.path.insert(0, str(ROOT))
  from mhsa_clppo import evaluate as ev  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.training import loading  # pylint: disable=import-outside-toplevel
  try:
    loaded = loading.load_with_env_set(args.checkpoint, args.env_set)
  except ev.ERRORS as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if "randomize" not in loaded.env.config:
    print(f"error: {loaded.config.env_name} has no physics randomisation to perturb", file=sys.stderr)
    return 2
  table = one_factor(loaded.env.config)
  unknown = [r for r in args.rows or [] if r not in table]
  if unknown:
    print(f"error: unknown row {unknown[0]!r}; rows: {', '.join(table)}", file=sys.stderr)
    return 2
  names = args.rows or list(table)
  result = {"checkpoint": str(loaded.step_dir), "algo": loaded.algo, "env": str(loaded.config.env_name),
            "env_set": list(args.env_set or []),
            "env_steps_trained": loaded.env_steps, "episodes": args.episodes, "seed": args.seed,
            "backends": args.backends, "rows": []}
  if loaded.init_from:   # a warm-started policy (train.py --init-from): what it was trained on before
    result["init_from"] = loaded.init_from
  why = mismatch(old, result) if old is not None else ""
  if why:   # before any episode is run
    print(f"error: --update: {why}", file=sys.stderr)
    return 2
  t0 = time.time()
  for i, name in enumerate(names):
    row = {"name": name, "overrides": table[name]}
    try:
      here = loading.with_env(loaded, table[name])
      for b in args.backends:
        e = ev.evaluate(here, episodes=args.episodes, seed=args.seed, backend=b)
        row[b] = {k: e[k] for k in ("success_rate", "success_ci95", "drop_rate", "timeout_rate",
                                    "avg_steps", "device")}
    except ev.ERRORS + (ev.EvaluationError,) as e:
      print(f"error: {name}: {e}", file=sys.stderr)
      return 2
    result["rows"].append(row)
    print(f"[{i + 1}/{len(names)}, {time.time() - t0:.0f} s] {name}: " + ", ".join(
        f"{b} {100 * row[b]['success_rate']:.1f}%" for b in args.backends), file=sys.stderr, flush=True)
  result["wall_s"] = time.time() - t0
  if old is not None:
    result = merge(old, result)
  head = "| perturbation | " + " | ".join(f"{b} success (95% CI) | {b} drop" for b in result["backends"]) + " |"
  print(head)
  print("|---|" + "---:|---:|" * len(result["backends"]))
  cell = lambda r, b: (f"{100 * r[b]['success_rate']:.1f}% ({100 * r[b]['success_ci95'][0]:.1f}-"
                       f"{100 * r[b]['success_ci95'][1]:.1f}) | {100 * r[b]['drop_rate']:.1f}%"
                       if b in r else "- | -")
  for r in result["rows"]:
    print(f"| {r['name']} | " + " | ".join(cell(r, b) for b in result["backends"]) + " |")
  if args.out:
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(json.dumps(result, indent=1))
  if args.plot:
    plot(result, pathlib.Path(args.plot))
  return 0


if __name__ == "__main__":
  sys.exit(main())
