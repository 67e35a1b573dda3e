#!/usr/bin/env python
"""Reproduce the paper's Tables 4 and 5: train every algorithm on several seeds, evaluate each
final checkpoint on 10,000 episodes, and regenerate docs/results.md and the learning curves.

  # all five rows, 3 seeds each (vmapped in one process per algo), same env-step budget
  python scripts/grid.py run --algos ddpg ppo mhsa-ppo cl-ppo mhsa-cl-ppo --seeds 3 \
      --total-steps 30000000 --num-envs 4096 --out runs/grid
  # the grid may run in parts (one algo per call); each part writes results/grid/<algo>.json;
  # --resume continues runs cut short (SIGTERM saves the last update). On MuJoCo Warp physics the
  # seeds train one after another (Warp trains one seed per run), elsewhere vmapped.
  python scripts/grid.py report                    # docs/results.md + docs/results_curves.png
  # one --results folder per env-step budget (default: results/grid_bench/*/, side by side)
  python scripts/grid.py report --results results/grid_bench/10m results/grid_bench/20m
  python scripts/grid.py export --best mhsa-cl-ppo --out checkpoints/mhsa-cl-ppo  # best seed

Everything in the report comes from the results JSON (the budgets' folders, results/robustness/,
results/grid_dr/, the appendix's results/grid/) and their NOTES.md: no number is typed in.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PAPER_TABLE4 = {"ddpg": 6.45, "ppo": 40.57, "mhsa-ppo": 48.39, "cl-ppo": 45.01, "mhsa-cl-ppo": 82.31}
PAPER_TABLE5 = {"ddpg": (44.2, 24), "ppo": (44.6, 24), "mhsa-ppo": (41.4, 21),
                "cl-ppo": (43.2, 23), "mhsa-cl-ppo": (40.8, 20)}
LABELS = {"ddpg": "DDPG (Baseline)", "ppo": "PPO (Baseline)", "mhsa-ppo": "MHSA-PPO",
          "cl-ppo": "CL-PPO", "mhsa-cl-ppo": "MHSA-CL-PPO (Proposed)"}
ORDER = ["ddpg", "ppo", "mhsa-ppo", "cl-ppo", "mhsa-cl-ppo"]


def physics_of(cfg) -> str:
  """The physics backend a trainer config's env will run on here ("jax" for envs without one)."""
  from mhsa_clppo.envs import hand_cube  # pylint: disable=import-outside-toplevel
  return hand_cube.resolve_impl(cfg.env.impl) if "impl" in cfg.env else "jax"


def cmd_run(args) -> int:
  os.environ.setdefault("XLA_FLAGS", "--xla_gpu_triton_gemm_any=true")
  import jax
  from mhsa_clppo import utils
  import train as train_cli

  utils.enable_compile_cache()
  defaults = train_cli.GPU_DEFAULTS if jax.default_backend() != "cpu" else train_cli.CPU_DEFAULTS
  results = pathlib.Path(args.results)
  results.mkdir(parents=True, exist_ok=True)
  with train_cli.stop_signals() as should_stop:
    return _run_algos(args, defaults, results, should_stop)


def _run_algos(args, defaults, results, should_stop) -> int:
  """Trains, evaluates and records each of args.algos in turn (see cmd_run)."""
  import jax
  from mhsa_clppo import config as config_lib, training
  from mhsa_clppo import evaluate as ev
  from mhsa_clppo.plotting import read_jsonl
  from mhsa_clppo.training import checkpoint, run
  for algo in args.algos:
    cfg = training.default_config(algo, args.env)
    over = {k: v for k, v in defaults.items() if k in cfg}
    over.update(total_steps=args.total_steps, seed=args.seed)
    if args.num_envs:
      over["num_envs"] = args.num_envs
    over.update(config_lib.parse_sets(args.set, "--set"))
    over.update({f"env.{k}": v for k, v in config_lib.parse_sets(args.env_set, "--env-set").items()})
    cfg = config_lib.apply_overrides(cfg, over, what="trainer config")
    out = pathlib.Path(args.out) / algo
    physics = physics_of(cfg)
    one_by_one = physics == "warp" and args.seeds > 1
    print(f"=== {algo}: {args.seeds} seeds x {cfg.total_steps:,} env steps, {physics} physics"
          f"{', seeds one after another' if one_by_one else ''} ===", flush=True)
    t0 = time.time()
    if one_by_one:
      # MuJoCo Warp trains one seed per run (all worlds of a batch share its contact buffers):
      # the seeds run in turn, in the folders and with the seeds of the vmapped group (seed k
      # of a group is the run --seed seed+k), and the update compiles once for all of them.
      done = []
      for k, d in enumerate(run.seed_dirs(out, args.seeds)):
        seed_cfg = config_lib.apply_overrides(cfg, {"seed": cfg.seed + k}, what="trainer config")
        done.append(run.train(seed_cfg, d, resume=args.resume and checkpoint.latest(d) is not None,
                              plot=True, should_stop=should_stop))
        if done[-1]["interrupted"]:
          break
      res, stopped = done[0], done[-1]["interrupted"]
    else:
      first = run.seed_dirs(out, args.seeds)[0]
      res = run.train(cfg, out, num_seeds=args.seeds, plot=True, should_stop=should_stop,
                      resume=args.resume and checkpoint.latest(first) is not None)
      stopped = res["interrupted"]
    if stopped:   # SIGINT / SIGTERM: the runs are saved; no evaluation of half-trained policies
      print(f"interrupted: {algo} saved in {out}; continue with `scripts/grid.py run --resume` "
            f"and the same arguments", flush=True)
      return 130
    train_wall = time.time() - t0
    # Env steps trained by this process, all seeds (a resumed run: from where it resumed).
    trained = (sum(r["trained_env_steps"] for r in done) if one_by_one
               else res["trained_env_steps"] * args.seeds)
    seeds = []
    for k, d in enumerate(run.seed_dirs(out, args.seeds)):
      e = ev.evaluate(str(d), episodes=args.episodes, seed=1000 + k)
      # One point per update where the run wrote them (run.CURVE_FILE), else one per chunk.
      fine = d / run.CURVE_FILE
      curve = [{k: r[k] for k in ("env_steps", "episode_reward", "success_rate", "final_success_rate")}
               for r in read_jsonl(fine if fine.exists() else d / "metrics.jsonl")]
      seeds.append({"seed": cfg.seed + k, "eval": e, "curve": curve,
                    "final_train": {kk: curve[-1][kk] for kk in ("success_rate", "final_success_rate")}})
      steps = "n/a (no success)" if e["avg_steps"] is None else f"{e['avg_steps']:.1f}"
      print(f"  seed {cfg.seed + k}: success {e['success_rate']:.4f} avg_steps {steps}", flush=True)
    record = {"algo": algo, "seeds": seeds, "env_steps": res["env_steps"], "num_envs": cfg.num_envs,
              "num_seeds": args.seeds, "train_wall_s": train_wall,
              # A resumed run: wall time and rate are this process's part, from where it resumed.
              "resumed_at_env_steps": res["resumed_at_env_steps"],
              "train_steps_per_second": trained / max(train_wall, 1e-9),
              "device": jax.devices()[0].device_kind, "physics": physics,
              "episodes": args.episodes,
              "config": cfg.to_dict()}
    (results / f"{algo}.json").write_text(json.dumps(record, indent=1))
    print(f"wrote {results / f'{algo}.json'}", flush=True)
  return 0


def _rel(p: pathlib.Path) -> str:
  p = pathlib.Path(p).resolve()
  return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def _load(results: pathlib.Path):
  recs = {}
  for algo in ORDER:
    f = results / f"{algo}.json"
    if f.exists():
      recs[algo] = json.loads(f.read_text())
  return recs


def _seed_text(e) -> str:
  """'99.00' or, where the evaluation has one, '99.00 (98.78-99.19)': its 95% interval."""
  ci = e.get("success_ci95")
  return f"{100 * e['success_rate']:.2f}" + ("" if ci is None else
                                             f" ({100 * ci[0]:.2f}-{100 * ci[1]:.2f})")


# The paper's ordering (Table 4), as adjacent pairs: DDPG << PPO < CL-PPO ~ MHSA-PPO < MHSA-CL-PPO.
# Last, the headline that follows from them: the proposed method above the PPO baseline.
PAPER_PAIRS = (("ddpg", "ppo"), ("ppo", "cl-ppo"), ("ppo", "mhsa-ppo"), ("cl-ppo", "mhsa-cl-ppo"),
               ("mhsa-ppo", "mhsa-cl-ppo"), ("ppo", "mhsa-cl-ppo"))


def ordering_lines(recs) -> list:
  """For each pair the paper orders (lower, higher): is the difference larger than the seed
  spread and the evaluation intervals? 'separated' only when every seed of the higher row has its
  95% interval above every seed's interval of the lower row (a conservative test for 3 seeds)."""
  ev = lambda algo: [x["eval"] for x in recs[algo]["seeds"]]
  mean = lambda algo: 100 * sum(e["success_rate"] for e in ev(algo)) / len(ev(algo))
  # A record without intervals: its point estimates stand in for them.
  bounds = lambda algo, i, f: f(e.get("success_ci95", [e["success_rate"]] * 2)[i] for e in ev(algo))
  rows = []
  for lo, hi in PAPER_PAIRS:
    if lo not in recs or hi not in recs:
      continue
    up, down = bounds(hi, 0, min) > bounds(lo, 1, max), bounds(lo, 0, min) > bounds(hi, 1, max)
    verdict = ("separated, as the paper orders them" if up else
               "separated, in the opposite order" if down else "not separated (intervals overlap)")
    rows.append(f"| {LABELS[lo]} < {LABELS[hi]} | {mean(hi) - mean(lo):+.2f} | {verdict} |")
  if not rows:
    return []
  return ["", "Ordering (the paper's pairs; difference of the seed means in points; separated = "
          "every seed's 95% interval of one row lies above every seed's of the other):", "",
          "| paper's claim | ours: higher minus lower | ours |", "|---|---:|---|", *rows]


def dr_note(recs) -> str:
  """Why a DR policy's column is the same task as the nominal ones (robustness.py pins its ranges)."""
  return ("" if not any(d["env"].endswith("DR") for d in recs) else
          " (the DR policy's randomisation ranges and observation noise pinned at their nominal "
          "values, so its column meets the nominal task with one factor moved)")


def env_set_note(recs) -> str:
  """Which columns met another env than their policy's own (robustness.py --env-set)."""
  return ("" if not any(d.get("env_set") for d in recs) else
          ". Each column meets the env its policy was trained on (named as on that day: before "
          "the yaw gap `UnderactuatedHandCubeFlip` meant today's `...Wide`) unless its heading "
          "names --env-set overrides")


def _trained(d) -> str:
  """A robustness record's training, every stage of a warm-started policy (train.py --init-from),
  first to last: "182.8M steps on Flip, then 3.0M steps on FlipDR"."""
  own = f"{d['env_steps_trained'] / 1e6:.1f}M steps"
  if not d.get("init_from"):
    return own
  short = lambda e: e.replace("UnderactuatedHandCube", "")
  stages, src = [(own, d["env"])], d["init_from"]
  while src:   # a warm start of a warm start: its source's own source is nested in it
    stages.append((f"{(src.get('env_steps_trained') or 0) / 1e6:.1f}M steps", src.get("env_name")))
    src = src.get("init_from")
  return ", then ".join(f"{n} on {short(e or '?')}" for n, e in reversed(stages))


def _reruns(record) -> str:
  """The cells a robustness.py JSON had rerun ("updates"), rows that share their engines
  together: "nominal, friction x0.5 (mjx), latency +1 step (mujoco)"."""
  cells = {}   # row -> engines rerun, in order
  for u in record["updates"]:
    for r in u["rows"]:
      cells[r] = list(dict.fromkeys(cells.get(r, []) + u["backends"]))
  groups = []  # ([rows], engines), consecutive rows with the same engines merged
  for r, b in cells.items():
    if groups and groups[-1][1] == b:
      groups[-1][0].append(r)
    else:
      groups.append(([r], b))
  return ", ".join(f"{', '.join(rs)} ({', '.join(b)})" for rs, b in groups)


# What an evaluation written before version 0.2 (no success_rule in it) counted.
INSTANT_RULE = ("the instantaneous rule of version 0.1 (delta_align > 0.9 at one control step, "
                "not dropped), which the 0.1 policies met by throwing the cube (docs/task.md, "
                "\"Success\")")


def robustness_lines(files) -> list:
  """The one-factor robustness table from `scripts/robustness.py` JSON files: one column pair (MJX,
  plain MuJoCo) per policy, success % with its 95% interval."""
  recs = [json.loads(pathlib.Path(f).read_text()) for f in files]
  if not recs:
    return []
  cell = lambda r, b: ("n/a" if b not in r else f"{100 * r[b]['success_rate']:.1f} "
                       f"({100 * r[b]['success_ci95'][0]:.1f}-{100 * r[b]['success_ci95'][1]:.1f})")
  sets = lambda d: "".join(f"; --env-set {kv}" for kv in d.get("env_set") or [])
  head = " | ".join(f"{pathlib.Path(f).stem} ({_trained(d)}{sets(d)}): MJX | plain MuJoCo"
                    for f, d in zip(files, recs))
  lines = ["", "## Robustness: one factor at a time (`scripts/robustness.py`)", "",
           f"Success % (95% interval), {', '.join(sorted({str(d['episodes']) for d in recs}))} "
           f"episodes per cell, the same episode seeds in every row, on "
           f"{' / '.join(f'`{e}`' for e in dict.fromkeys(d['env'] for d in recs))}"
           f"{dr_note(recs)}{env_set_note(recs)}.", "",
           f"| perturbation | {head} |", "|---|" + "---:|" * (2 * len(recs))]
  # Rows by name: a file written with `robustness.py --rows ...` holds only some of them.
  by_name = [{r["name"]: r for r in d["rows"]} for d in recs]
  names = list(dict.fromkeys(r["name"] for d in recs for r in d["rows"]))
  for name in names:
    cells = " | ".join(f"{cell(rows.get(name, {}), 'mjx')} | {cell(rows.get(name, {}), 'mujoco')}"
                       for rows in by_name)
    lines.append(f"| {name} | {cells} |")
  # Cells rerun later (robustness.py --update, e.g. after a physics fix): say which.
  reruns = [f"{pathlib.Path(f).stem}: {_reruns(d)}" for f, d in zip(files, recs) if d.get("updates")]
  if reruns:
    lines += ["", "Cells rerun after the table was first written (`scripts/robustness.py --update`): "
              + "; ".join(reruns) + "."]
  return lines + [""]


def transfer_lines(folder: pathlib.Path) -> list:
  """Policies trained on `...DR` and on the benchmark, each evaluated on both tasks: a table per
  `<folder>/<budget>/transfer.json`.

  transfer.json: {"about": "<how it ran>", "evals": [{"policy", "trained_on", "training_seed",
  "evaluated_on", "env_set": [KEY=VALUE, ..], "command", and "eval" (evaluate --json's record) or
  "record" (a `grid.py run` JSON beside it, whose single seed's evaluation it is)}, ..]}.
  """
  lines = []
  for spec in sorted(pathlib.Path(folder).glob("*/transfer.json")):
    t = json.loads(spec.read_text())
    lines += [f"## Trained on the DR task, and across tasks (`{_rel(spec)}`)", "", t["about"], "",
              "| policy | trained on (seed) | evaluated on | success % (95% interval) | drop % | "
              "timeout % | average steps | episodes (eval seed) | device |",
              "|---|---|---|---:|---:|---:|---:|---:|---|"]
    short = lambda e: f"`{e.replace('UnderactuatedHandCube', '...')}`"
    trained = []   # how each policy trained here was trained
    for x in t["evals"]:
      if "record" in x:
        rec = json.loads((spec.parent / x["record"]).read_text())
        if rec["num_seeds"] != 1:
          raise ValueError(f"{spec}: {x['record']} has {rec['num_seeds']} seeds; a row names one")
        e = rec["seeds"][0]["eval"]
        trained.append(f"seed {x['training_seed']} {rec['env_steps'] / 1e6:.1f}M env steps in "
                       f"{rec['train_wall_s']:.0f} s, {rec['train_steps_per_second']:,.0f} env steps/s "
                       f"({_physics(rec)}, {rec['device']})")
      else:
        e = x["eval"]
        if "training" in x:
          tr = x["training"]
          trained.append(f"seed {x['training_seed']} in {tr['wall_s']:.0f} s, "
                         f"{tr['env_steps_per_second']:,.0f} env steps/s (`{tr['command']}`)")
      seed = "" if x.get("training_seed") is None else f" ({x['training_seed']})"
      # The checkpoint's own env, made into the other task by --env-set overrides.
      sets = f" (as {short(e['env'])} + {len(x['env_set'])} --env-set)" if x.get("env_set") else ""
      det = {True: "yes", False: "no"}.get(e.get("deterministic_gpu_ops"), "n/a")
      lines.append(f"| `{x['policy']}` | {short(x['trained_on'])}{seed} | {short(x['evaluated_on'])}"
                   f"{sets} | {_seed_text(e)} | {100 * e['drop_rate']:.2f} | "
                   f"{100 * e['timeout_rate']:.2f} | {e['avg_steps']:.1f} | {e['episodes']:,} "
                   f"({e['seed']}) | {e['device']}, deterministic ops {det} |")
    if trained:
      lines += ["", "Training: " + "; ".join(trained) + "."]
    lines += ["", "Commands, one per row: " + "; ".join(f"`{x['command']}`" for x in t["evals"]) + ".", ""]
  return lines


# What must agree for files to be seeds of one recipe (a wrong file in a group is an error).
_RECIPE_KEYS = ("algo", "env", "env_set", "env_steps_trained", "episodes", "seed")


def seed_spread_lines(folder: pathlib.Path) -> list:
  """A table per group of `seed_groups.json` in `folder`: the robustness rows of one training
  recipe's seeds side by side, with mean ± std and the range (max - min) over seeds per engine.

  seed_groups.json: {"<recipe, in words>": {"<seed label>": "<robustness JSON in folder>", ..}}.
  The files must share algo, env, env_set, training steps, its warm start, episodes and the
  evaluation seed (so every row holds the same episodes); else ValueError names the field.
  """
  import numpy as np
  spec = folder / "seed_groups.json"
  if not spec.exists():
    return []
  lines = []
  for recipe, members in json.loads(spec.read_text()).items():
    recs = {label: json.loads((folder / f).read_text()) for label, f in members.items()}
    if len(recs) < 2:
      raise ValueError(f"{spec}: group {recipe!r} needs two or more seeds")
    first_label, first = next(iter(recs.items()))
    # An empty --env-set list and none are the same recipe.
    key = lambda d: ([d.get(k) if k != "env_set" else list(d.get(k) or []) for k in _RECIPE_KEYS]
                     + [(d.get("init_from") or {}).get("checkpoint")])
    for label, d in recs.items():
      for name, a, b in zip(_RECIPE_KEYS + ("init_from",), key(d), key(first)):
        if a != b:
          raise ValueError(f"{spec}: {recipe!r}: {members[label]} has {name}={a!r}, "
                           f"{members[first_label]} {b!r}: not seeds of one recipe")
    by_name = {label: {r["name"]: r for r in d["rows"]} for label, d in recs.items()}
    names = [n for n in dict.fromkeys(r["name"] for d in recs.values() for r in d["rows"])
             if all(n in rows for rows in by_name.values())]
    labels = list(recs)
    lines += [f"### Seed spread: {recipe}", "",
              f"Success % of each seed ({', '.join(f'{l}: `{members[l]}`' for l in labels)}), "
              f"{first['episodes']:,} episodes per cell, the same episodes in every column; mean ± "
              "std (population, as everywhere here) and range (max - min) over the seeds. Rows that "
              "some seed lacks are left out; the last row is each seed's mean over the rows above.",
              "",
              "| perturbation | " + " | ".join(f"{e} {l}" for e in ("MJX", "MuJoCo") for l in labels)
              + " | MJX mean ± std | MJX range | MuJoCo mean ± std | MuJoCo range |",
              "|---|" + "---:|" * (2 * len(labels) + 4)]
    complete = {"mjx": [], "mujoco": []}   # [row][seed] success %, rows every seed has in it

    def row(name, per_engine):
      cells, stats = [], []
      for eng in ("mjx", "mujoco"):
        v = per_engine[eng]
        cells += ["n/a" if x is None else f"{x:.1f}" for x in v]
        if None not in v:
          stats += [f"{np.mean(v):.1f} ± {np.std(v):.1f}", f"{max(v) - min(v):.1f}"]
        else:
          stats += ["n/a", "n/a"]
      return f"| {name} | " + " | ".join(cells + stats) + " |"

    for n in names:
      per_engine = {eng: [None if r.get(eng, {}).get("success_rate") is None
                          else 100 * r[eng]["success_rate"] for r in (by_name[l][n] for l in labels)]
                    for eng in ("mjx", "mujoco")}
      for eng, v in per_engine.items():
        if None not in v:
          complete[eng].append(v)
      lines.append(row(n, per_engine))
    if any(complete.values()):   # else no row has every seed in either engine: no summary
      # A seed's mean over the rows is one number per policy, so seeds compare without the
      # row-to-row noise of single cells; rows some seed lacks in an engine are left out of it.
      lines.append(row(f"mean of the rows (MJX {len(complete['mjx'])}, MuJoCo "
                       f"{len(complete['mujoco'])})",
                       {e: list(np.mean(c, 0)) if c else [None] * len(labels)
                        for e, c in complete.items()}))
      ranges = {e: [max(v) - min(v) for v in c] for e, c in complete.items() if c}
      lines += ["", "Largest range over the seeds in a row: " + ", ".join(
          f"{'MJX' if e == 'mjx' else 'plain MuJoCo'} {max(r):.1f} points (median {np.median(r):.1f})"
          for e, r in ranges.items()) + "."]
    lines += [""]
  return lines


def _budget(recs) -> int:
  """A results folder's env-step budget per seed (its rows' largest)."""
  return max(r["env_steps"] for r in recs.values())


def _mean_std(values) -> str:
  import numpy as np
  return f"{np.mean(values):.2f} ± {np.std(values):.2f}"


def table_lines(recs, heading: str) -> list:
  """Tables 4 and 5, the ordering and the training budget for one results folder (one budget)."""
  import numpy as np
  episodes = sorted({r["episodes"] for r in recs.values()})
  eps = ", ".join(f"{e:,}" for e in episodes)
  lines = [f"## Table 4{heading}: success rate ({eps} evaluation episodes per seed, final "
           "criterion delta_align > 0.9 and not dropped, deterministic policy)", "",
           "| Algorithm | ours: success % (mean ± std over seeds) | per seed (95% interval) | "
           "drop % | timeout % | paper |", "|---|---:|---|---:|---:|---:|"]
  for algo, r in recs.items():
    e = [x["eval"] for x in r["seeds"]]
    lines.append(f"| {LABELS[algo]} | {_mean_std([100 * x['success_rate'] for x in e])} | "
                 f"{', '.join(_seed_text(x) for x in e)} | "
                 f"{_mean_std([100 * x['drop_rate'] for x in e])} | "
                 f"{_mean_std([100 * x['timeout_rate'] for x in e])} | {PAPER_TABLE4[algo]:.2f} |")
  lines += ordering_lines(recs)
  lines += ["", f"## Table 5{heading}: steps to complete the task (successful episodes)", "",
            "| Algorithm | ours: average steps | ours: minimum steps | paper: average | paper: minimum |",
            "|---|---:|---:|---:|---:|"]
  for algo, r in recs.items():
    avg = [x["eval"]["avg_steps"] for x in r["seeds"] if x["eval"]["success_rate"] > 0]
    mn = [x["eval"]["min_steps"] for x in r["seeds"] if x["eval"]["success_rate"] > 0]
    pa, pm = PAPER_TABLE5[algo]
    avg_s = f"{np.mean(avg):.1f} ± {np.std(avg):.1f}" if avg else "n/a"
    mn_s = f"{int(min(mn))}" if mn else "n/a"
    lines.append(f"| {LABELS[algo]} | {avg_s} | {mn_s} | {pa} | {pm} |")
  lines += ["", f"## Training budget{heading}", "",
            "| Algorithm | seeds | envs | env steps per seed | wall time (all seeds, incl. compile) | "
            "env steps/s (all seeds) | training physics | device |",
            "|---|---:|---:|---:|---:|---:|---|---|"]
  for algo, r in recs.items():
    # Env steps the process that wrote this file trained, all seeds (a resumed run: its part).
    # Derived from the rate: resumed_at_env_steps is seed 0's alone where seeds ran one by one.
    trained = round(r["train_steps_per_second"] * r["train_wall_s"])
    total = r["env_steps"] * r["num_seeds"]
    part, rate = "", f"{r['train_steps_per_second']:,.0f}"
    if trained < r["num_envs"]:
      # A process stopped between training and writing this file: the one that wrote it trained
      # nothing, so its wall time is evaluation alone and no rate was measured.
      part, rate = " (trained by an earlier, stopped process; this figure is evaluation only)", "n/a"
    elif trained < 0.999 * total:
      part = (f" (resumed: the last process trained {trained:,} of the {total:,} env steps; "
              "wall time and rate are its part's)")
    lines.append(f"| {LABELS[algo]} | {r['num_seeds']} | {r['num_envs']} | {r['env_steps']:,} | "
                 f"{r['train_wall_s']:.0f} s{part} | {rate} | {_physics(r)} | {r['device']} |")
  return lines + [""]


PHYSICS = {"jax": "MJX-JAX", "warp": "MuJoCo Warp"}


def _physics(rec) -> str:
  """The physics a grid row trained on: as `run` resolved it, or (records written before it
  recorded that) as the config asked."""
  impl = rec.get("physics") or rec.get("config", {}).get("env", {}).get("impl", "jax")
  return PHYSICS.get(impl, impl)


# Said once in the report because a reader cannot tell from "± std" alone, and with 2-3 seeds
# the two conventions differ by 22-41%.
STD_NOTE = ("Every \"± std\" over seeds in this report is the population std (`np.std`, ddof=0); "
            "the sample std (ddof=1) is sqrt(n/(n-1)) larger: 1.22x with 3 seeds, 1.41x with 2.")


def summary_lines(budgets, eps: str) -> list:
  """Success % (mean ± std over seeds) of every row at every budget: sample efficiency at a glance."""
  head = " | ".join(f"{_budget(recs) / 1e6:.1f}M env steps" for recs in budgets)
  lines = [f"## Success at each budget (mean ± std over seeds, {eps}-episode evaluations)", "",
           STD_NOTE, "",
           f"| Algorithm | {head} | paper |", "|---|" + "---:|" * (len(budgets) + 1)]
  for algo in ORDER:
    if not any(algo in recs for recs in budgets):
      continue
    cells = " | ".join(_mean_std([100 * x["eval"]["success_rate"] for x in recs[algo]["seeds"]])
                       if algo in recs else "not run" for recs in budgets)
    lines.append(f"| {LABELS[algo]} | {cells} | {PAPER_TABLE4[algo]:.2f} |")
  trained_on = "; ".join(f"{_budget(recs) / 1e6:.1f}M: "
                         + ", ".join(sorted({_physics(r) for r in recs.values()})) for recs in budgets)
  lines += ["", f"Training physics by budget: {trained_on}. Every evaluation runs on MJX-JAX "
            "(`scripts/grid.py run` evaluates there whatever the row trained on)."]
  return lines + [""]


def plot_curves(budgets, path: pathlib.Path, eps: str) -> None:
  """Left: training success (final criterion) vs env steps, each algo's longest run, mean ± std
  over seeds. Right: evaluation success vs budget (`eps` episodes per seed), mean ± std."""
  import numpy as np
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
  for i, algo in enumerate(ORDER):
    mine = [recs[algo] for recs in budgets if algo in recs]
    if not mine:
      continue
    color = f"C{i}"
    r = max(mine, key=lambda r: r["env_steps"])
    curves = [x["curve"] for x in r["seeds"]]
    n = min(len(c) for c in curves)
    steps = np.array([c["env_steps"] for c in curves[0][:n]])
    y = 100 * np.array([[c["final_success_rate"] for c in cur[:n]] for cur in curves])
    ax.plot(steps, y.mean(0), color=color, label=LABELS[algo])
    ax.fill_between(steps, np.clip(y.mean(0) - y.std(0), 0, 100),
                    np.clip(y.mean(0) + y.std(0), 0, 100), color=color, alpha=0.2)
    pts = sorted((m["env_steps"], [100 * x["eval"]["success_rate"] for x in m["seeds"]]) for m in mine)
    bx.errorbar([p[0] for p in pts], [np.mean(p[1]) for p in pts], yerr=[np.std(p[1]) for p in pts],
                color=color, marker="o", capsize=4, label=LABELS[algo])
  ax.set_xlabel("env steps (per seed)")
  ax.set_ylabel("training success % (final criterion)")
  ax.set_xlim(left=0)
  ax.set_title("Training episodes, mean ± std over seeds")
  bx.set_xlabel("env-step budget (per seed)")
  bx.set_ylabel("evaluation success %")
  bx.set_title(f"Final policies, {eps} episodes per seed")
  for a in (ax, bx):
    a.grid(alpha=0.3)
    a.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def appendix_lines(folder: pathlib.Path) -> list:
  """A short table of an older grid (the easy first task) kept for the record."""
  recs = _load(folder)
  if not recs:
    return []
  lines = ["## Appendix: the grid on the first, easy task", "",
           f"From `{_rel(folder)}/*.json` ({_budget(recs):,} env steps per seed, "
           f"{', '.join(sorted({r['device'] for r in recs.values()}))}); that task "
           "(now `UnderactuatedHandCubeFlipLegacy`) is solved by a constant action, so every row "
           f"is near 100%; see `{_rel(folder)}/NOTES.md`.", "",
           "| Algorithm | success % (mean ± std over seeds) | average steps | paper |",
           "|---|---:|---:|---:|"]
  for algo, r in recs.items():
    e = [x["eval"] for x in r["seeds"]]
    lines.append(f"| {LABELS[algo]} | {_mean_std([100 * x['success_rate'] for x in e])} | "
                 f"{sum(x['avg_steps'] for x in e) / len(e):.1f} | {PAPER_TABLE4[algo]:.2f} |")
  return lines + [""]


def default_results() -> list:
  """Every budget folder of the benchmark grid (results/grid_bench/<budget>/ with results)."""
  return [str(d) for d in sorted((ROOT / "results" / "grid_bench").glob("*")) if _load(d)]


ROBUSTNESS_DEFAULT = str(ROOT / "results" / "robustness")
TRANSFER_DEFAULT = str(ROOT / "results" / "grid_dr")


def _folder_flag(flag: str, value: str, default: str) -> str:
  """The report command's echo of a folder option: nothing for its default, '' for none."""
  return ("" if value == default else f" {flag} ''" if not value
          else f" {flag} {_rel(pathlib.Path(value))}")


def cmd_report(args) -> int:
  folders = [pathlib.Path(f) for f in (args.results or default_results())]
  budgets = [_load(f) for f in folders]
  missing = [f for f, recs in zip(folders, budgets) if not recs]
  if not folders or missing:
    print(f"error: no results in {missing[0] if missing else 'results/grid_bench/'}; run "
          f"`scripts/grid.py run` first", file=sys.stderr)
    return 2
  order = sorted(range(len(folders)), key=lambda i: _budget(budgets[i]))
  folders, budgets = [folders[i] for i in order], [budgets[i] for i in order]
  doc = pathlib.Path(args.doc)
  doc_arg = "" if doc.resolve() == (ROOT / "docs" / "results.md") else f" --doc {_rel(doc)}"
  res_arg = "" if not args.results else " --results " + " ".join(_rel(f) for f in folders)
  app = pathlib.Path(args.appendix) if args.appendix else None
  extra = (" --appendix ''" if app is None else "" if app.resolve() == ROOT / "results" / "grid"
             else f" --appendix {_rel(app)}")
  extra += _folder_flag("--transfer", args.transfer, TRANSFER_DEFAULT)
  extra += _folder_flag("--robustness", args.robustness, ROBUSTNESS_DEFAULT)
  sources = ", ".join(f"`{_rel(f)}/*.json`" for f in folders)
  lines = ["# Results: the paper's Tables 4 and 5, rerun", "",
           f"Generated by `python scripts/grid.py report{res_arg}{doc_arg}{extra}` from {sources} "
           "(written by `scripts/grid.py run`); do not edit by hand.", ""]
  devices = sorted({r["device"] for recs in budgets for r in recs.values()})
  envs = sorted({r.get("config", {}).get("env_name", "?") for recs in budgets for r in recs.values()})
  eps = "/".join(f"{e:,}" for e in sorted({r["episodes"] for recs in budgets for r in recs.values()}))
  rules = sorted({s["eval"].get("success_rule", INSTANT_RULE) for recs in budgets
                  for r in recs.values() for s in r["seeds"]})
  lines += [f"Task (its name when these rows ran): {', '.join(f'`{e}`' for e in envs)}. "
            f"Device: {', '.join(devices)}.", "",
            f"Success rule of these evaluations: {'; '.join(rules)}.", ""]
  fig_path = doc.with_name(doc.stem + "_curves.png")
  if len(budgets) > 1:
    lines += summary_lines(budgets, eps)
  lines += [f"![learning curves]({fig_path.name})", "",
            "Left: the training episodes' success under the final criterion (stochastic policy), "
            "mean ± std over seeds, each row's longest run. The curriculum rows read 0 until their "
            "curriculum reaches its Final phase, because until then their episodes end at the "
            f"phase's lower target. Right: the {eps}-episode evaluations of the final policies.", ""]
  for folder, recs in zip(folders, budgets):
    heading = "" if len(budgets) == 1 else f", {_budget(recs) / 1e6:.1f}M env steps per seed"
    lines += table_lines(recs, heading)
  if args.robustness:
    lines += robustness_lines(sorted(pathlib.Path(args.robustness).glob("benchmark-*.json")))
    lines += seed_spread_lines(pathlib.Path(args.robustness))
  if args.transfer:
    lines += transfer_lines(pathlib.Path(args.transfer))
  # The analysis: --notes, else each folder's NOTES.md and the one above them (all budgets').
  notes = [pathlib.Path(args.notes)] if args.notes else [f / "NOTES.md" for f in folders + [folders[0].parent]]
  for f in notes:
    if f.exists() and f.read_text() not in lines:
      lines += [f.read_text()]
  if app is not None:
    lines += appendix_lines(app)
  (ROOT / "docs").mkdir(exist_ok=True)
  plot_curves(budgets, fig_path, eps)
  doc.write_text("\n".join(lines) + "\n")
  print(f"wrote {doc} and {fig_path}")
  return 0


def cmd_export(args) -> int:
  """Slim copy of a run's latest checkpoint for evaluation: the env batch cut to one env."""
  import jax
  from mhsa_clppo.training import checkpoint, loading, run

  out = pathlib.Path(args.out)
  # An earlier export in --out (e.g. scripts/gpu_grid.sh run again on a warm machine) is
  # replaced once the new one has loaded; anything else there (a training run, a typo) is refused.
  replace = out.exists() and any(out.iterdir())
  prev = out / "config.json"
  if replace and not (prev.exists() and "env_steps_trained" in json.loads(prev.read_text())):
    print(f"error: {out} is not empty and holds no earlier export; choose another --out",
          file=sys.stderr)
    return 2
  if args.best:
    rec = _load(pathlib.Path(args.results)).get(args.best)
    if rec is None:
      print(f"error: no {args.best}.json in {args.results}; run `scripts/grid.py run` first",
            file=sys.stderr)
      return 2
    k = max(range(len(rec["seeds"])), key=lambda i: rec["seeds"][i]["eval"]["success_rate"])
    args.run = str(run.seed_dirs(pathlib.Path(args.runs) / args.best, rec["num_seeds"])[k])
    print(f"best {args.best} seed: {rec['seeds'][k]['seed']} "
          f"({rec['seeds'][k]['eval']['success_rate']:.4f} success) in {args.run}")
  src = pathlib.Path(args.run).resolve()
  if replace and out.resolve() in (src, *src.parents):
    print(f"error: --out {out} holds the run to export; choose another --out", file=sys.stderr)
    return 2
  loaded = loading.load(args.run)    # agent rebuilt from the saved config, on MJX-JAX physics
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
    marker.write_text(marker.read_text().replace(str(out.resolve()), _rel(out)))
  print(f"exported {loaded.step_dir} -> {out}")
  return 0


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = p.add_subparsers(dest="cmd", required=True)
  r = sub.add_parser("run", help="train + evaluate algorithms, write results/grid/<algo>.json")
  r.add_argument("--algos", nargs="+", default=ORDER, choices=ORDER)
  r.add_argument("--seeds", type=int, default=3)
  r.add_argument("--seed", type=int, default=0)
  r.add_argument("--total-steps", type=int, default=30_000_000)
  r.add_argument("--num-envs", type=int, default=None)
  r.add_argument("--episodes", type=int, default=10_000)
  r.add_argument("--out", default="runs/grid")
  r.add_argument("--results", default=str(ROOT / "results" / "grid"))
  r.add_argument("--set", action="append", metavar="KEY=VALUE", help="trainer config override")
  r.add_argument("--env-set", action="append", metavar="KEY=VALUE",
                 help="env config override by dotted key (= --set env.KEY=VALUE)")
  r.add_argument("--env", default=None, help="registered env name (default: the benchmark env)")
  r.add_argument("--resume", action="store_true",
                 help="continue each algo's runs from their latest checkpoints (where they have "
                      "one) up to --total-steps, e.g. over several short GPU jobs")
  g = sub.add_parser("report", help="docs/results.md + docs/results_curves.png from the results JSON")
  g.add_argument("--results", nargs="+", default=None, metavar="FOLDER",
                 help="results folders, one per env-step budget (default: every folder under "
                      "results/grid_bench/)")
  g.add_argument("--appendix", default=str(ROOT / "results" / "grid"),
                 help="an older grid's folder to summarise at the end ('' for none)")
  g.add_argument("--doc", default=str(ROOT / "docs" / "results.md"), help="markdown to write")
  g.add_argument("--robustness", default=ROBUSTNESS_DEFAULT,
                 help="folder of scripts/robustness.py JSON: benchmark-*.json become a table, "
                      "seed_groups.json's groups a seed-spread table each ('' for none)")
  g.add_argument("--transfer", default=TRANSFER_DEFAULT,
                 help="folder of <budget>/transfer.json (policies trained on ...DR and on the "
                      "benchmark, evaluated on both) to tabulate ('' for none)")
  g.add_argument("--notes", default=None,
                 help="markdown appended to the report (the analysis)")
  e = sub.add_parser("export", help="slim, committable copy of a run's latest checkpoint")
  w = e.add_mutually_exclusive_group(required=True)
  w.add_argument("--run", help="a run directory (one seed's) to export")
  w.add_argument("--best", choices=ORDER, metavar="ALGO",
                 help="export the seed of ALGO with the best evaluation in --results")
  e.add_argument("--runs", default="runs/grid", help="where `run --out` put the runs (--best)")
  e.add_argument("--results", default=str(ROOT / "results" / "grid"))
  e.add_argument("--out", required=True)
  args = p.parse_args(argv)
  return {"run": cmd_run, "report": cmd_report, "export": cmd_export}[args.cmd](args)


if __name__ == "__main__":
  sys.exit(main())
