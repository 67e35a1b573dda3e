"""docs/results.md and its learning curves, from the grid's results JSON alone (`scripts/grid.py
report`): Tables 4 and 5 per env-step budget with the paper's figures beside them, the paper's
ordering tested against the seeds' intervals, the training budget, the robustness tables
(robustness.py's JSON), the cross-task table and the folders' NOTES.md. No number is typed in.
"""

from __future__ import annotations

import json
import pathlib
from typing import Optional, Sequence

import numpy as np

from mhsa_clppo import utils
from mhsa_clppo.experiments import grid

PAPER_TABLE4 = {"ddpg": 6.45, "ppo": 40.57, "mhsa-ppo": 48.39, "cl-ppo": 45.01, "mhsa-cl-ppo": 82.31}
PAPER_TABLE5 = {"ddpg": (44.2, 24), "ppo": (44.6, 24), "mhsa-ppo": (41.4, 21),
                "cl-ppo": (43.2, 23), "mhsa-cl-ppo": (40.8, 20)}
LABELS = {"ddpg": "DDPG (Baseline)", "ppo": "PPO (Baseline)", "mhsa-ppo": "MHSA-PPO",
          "cl-ppo": "CL-PPO", "mhsa-cl-ppo": "MHSA-CL-PPO (Proposed)"}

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


def transfer_lines(folder: pathlib.Path, root: pathlib.Path) -> list:
  """Policies trained on `...DR` and on the benchmark, each evaluated on both tasks: a table per
  `<folder>/<budget>/transfer.json` (named relative to the project folder `root`).

  transfer.json: {"about": "<how it ran>", "evals": [{"policy", "trained_on", "training_seed",
  "evaluated_on", "env_set": [KEY=VALUE, ..], "command", and "eval" (evaluate --json's record) or
  "record" (a `grid.py run` JSON beside it, whose single seed's evaluation it is)}, ..]}.
  """
  lines = []
  for spec in sorted(pathlib.Path(folder).glob("*/transfer.json")):
    t = json.loads(spec.read_text())
    lines += [f"## Trained on the DR task, and across tasks (`{utils.relative(spec, root)}`)", "", t["about"], "",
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
  return f"{np.mean(values):.2f} ± {np.std(values):.2f}"


def table_lines(recs, heading: str) -> list:
  """Tables 4 and 5, the ordering and the training budget for one results folder (one budget)."""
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
  """The physics a grid row trained on, as `run` resolved it."""
  return PHYSICS.get(rec["physics"], rec["physics"])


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
  for algo in grid.ORDER:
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
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
  for i, algo in enumerate(grid.ORDER):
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


def appendix_lines(folder: pathlib.Path, root: pathlib.Path) -> list:
  """A short table of an older grid (the easy first task) kept for the record."""
  recs = grid.load(folder)
  if not recs:
    return []
  lines = ["## Appendix: the grid on the first, easy task", "",
           f"From `{utils.relative(folder, root)}/*.json` ({_budget(recs):,} env steps per seed, "
           f"{', '.join(sorted({r['device'] for r in recs.values()}))}); that task "
           "(now `UnderactuatedHandCubeFlipLegacy`) is solved by a constant action, so every row "
           f"is near 100%; see `{utils.relative(folder, root)}/NOTES.md`.", "",
           "| Algorithm | success % (mean ± std over seeds) | average steps | paper |",
           "|---|---:|---:|---:|"]
  for algo, r in recs.items():
    e = [x["eval"] for x in r["seeds"]]
    lines.append(f"| {LABELS[algo]} | {_mean_std([100 * x['success_rate'] for x in e])} | "
                 f"{sum(x['avg_steps'] for x in e) / len(e):.1f} | {PAPER_TABLE4[algo]:.2f} |")
  return lines + [""]


# What the report reads and writes unless told otherwise, under the project folder.
DEFAULTS = {"doc": "docs/results.md", "budgets": "results/grid_bench", "appendix": "results/grid",
            "robustness": "results/robustness", "transfer": "results/grid_dr"}


def default(root: pathlib.Path, name: str) -> str:
  """The default path of one of DEFAULTS under the project folder `root`."""
  return str(pathlib.Path(root).resolve() / DEFAULTS[name])


def default_results(root: pathlib.Path) -> list:
  """Every budget folder of the benchmark grid (results/grid_bench/<budget>/ with results)."""
  return [str(d) for d in sorted(pathlib.Path(default(root, "budgets")).glob("*")) if grid.load(d)]


def _folder_flag(flag: str, value: str, default_value: str, root: pathlib.Path) -> str:
  """The report command's echo of a folder option: nothing for its default, '' for none."""
  return ("" if value == default_value else f" {flag} ''" if not value
          else f" {flag} {utils.relative(value, root)}")


def write(root: pathlib.Path, results: Optional[Sequence[str]] = None, doc: Optional[str] = None,
          appendix: Optional[str] = None, robustness: Optional[str] = None,
          transfer: Optional[str] = None, notes: Optional[str] = None) -> tuple:
  """Writes the report `doc` and its curves beside it (<doc stem>_curves.png); returns both paths.

  results: folders of `grid.run` JSON, one per env-step budget (None: every folder under
  results/grid_bench/); appendix, robustness, transfer: folders (None: their DEFAULTS, '' none);
  notes: markdown appended instead of the folders' NOTES.md. Paths in the text, and the command
  that regenerates it, are relative to the project folder `root`. ValueError where a results
  folder holds no results.
  """
  root = pathlib.Path(root).resolve()
  doc = pathlib.Path(doc or default(root, "doc"))
  appendix = default(root, "appendix") if appendix is None else appendix
  robustness = default(root, "robustness") if robustness is None else robustness
  transfer = default(root, "transfer") if transfer is None else transfer
  folders = [pathlib.Path(f) for f in (results or default_results(root))]
  budgets = [grid.load(f) for f in folders]
  missing = [f for f, recs in zip(folders, budgets) if not recs]
  if not folders or missing:
    raise ValueError(f"no results in {missing[0] if missing else 'results/grid_bench/'}; run "
                     f"`scripts/grid.py run` first")
  order = sorted(range(len(folders)), key=lambda i: _budget(budgets[i]))
  folders, budgets = [folders[i] for i in order], [budgets[i] for i in order]
  doc_arg = ("" if doc.resolve() == pathlib.Path(default(root, "doc"))
             else f" --doc {utils.relative(doc, root)}")
  res_arg = "" if not results else " --results " + " ".join(utils.relative(f, root) for f in folders)
  app = pathlib.Path(appendix) if appendix else None
  extra = (" --appendix ''" if app is None else
           "" if app.resolve() == pathlib.Path(default(root, "appendix"))
           else f" --appendix {utils.relative(app, root)}")
  extra += _folder_flag("--transfer", transfer, default(root, "transfer"), root)
  extra += _folder_flag("--robustness", robustness, default(root, "robustness"), root)
  sources = ", ".join(f"`{utils.relative(f, root)}/*.json`" for f in folders)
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
  for recs in budgets:
    heading = "" if len(budgets) == 1 else f", {_budget(recs) / 1e6:.1f}M env steps per seed"
    lines += table_lines(recs, heading)
  if robustness:
    lines += robustness_lines(sorted(pathlib.Path(robustness).glob("benchmark-*.json")))
    lines += seed_spread_lines(pathlib.Path(robustness))
  if transfer:
    lines += transfer_lines(pathlib.Path(transfer), root)
  # The analysis: `notes`, else each folder's NOTES.md and the one above them (all budgets').
  note_files = ([pathlib.Path(notes)] if notes else
                [f / "NOTES.md" for f in folders + [folders[0].parent]])
  for f in note_files:
    if f.exists() and f.read_text() not in lines:
      lines += [f.read_text()]
  if app is not None:
    lines += appendix_lines(app, root)
  doc.parent.mkdir(parents=True, exist_ok=True)
  plot_curves(budgets, fig_path, eps)
  doc.write_text("\n".join(lines) + "\n")
  return doc, fig_path
