"""docs/task.md's measured part and its learning-curve figure, from the result files of
results/task/ alone (`scripts/task_report.py`): the no-learning baselines (baselines.py), trained
policies' evaluations, the paired MJX / MuJoCo checks (checks.paired), the start map's bands
(start_map.py) and the training curves of metrics_<run>.jsonl files.
"""

from __future__ import annotations

import json
import math
import pathlib

from mhsa_clppo import utils
from mhsa_clppo.evaluate import wilson_interval


def start_text(e) -> str:
  """'x 12.5-17.5 mm, y -15..+15 mm, yaw +-0.5' from a result's start region (or its env name)."""
  st = e.get("start")
  if not st:
    return e.get("env", "n/a")
  (x, y, _), (dx, dy) = st["cube_pos"], st["cube_xy_noise"]
  slots = st.get("cube_y_slots") or []
  ys = (f"y {'/'.join(f'{1e3 * s:+g}' for s in slots)} +-{1e3 * dy:g} mm" if slots else
        f"y {1e3 * (y - dy):+g}..{1e3 * (y + dy):+g} mm")
  yaw0, dyaw = float(st.get("cube_yaw", 0.0)), float(st["cube_yaw_noise"])
  gap = float(st.get("cube_yaw_gap", 0.0))
  # No '|' in the text: it goes into markdown tables.
  yaw = (f"yaw +-{dyaw:.3g}" if yaw0 == 0 and not gap else
         f"abs(yaw) {abs(yaw0) - dyaw:.2g}-{math.pi - gap:.3g}" if abs(abs(yaw0) - math.pi) < 1e-4 else
         f"yaw {yaw0:.3g} +-[{gap:.3g}, {dyaw:.3g}]" if gap else f"yaw {yaw0:.3g} +-{dyaw:.3g}")
  return f"x {1e3 * (x - dx):g}-{1e3 * (x + dx):g} mm, {ys}, {yaw}"


def start_map_bands(d) -> list:
  """Success by band of the start region (scripts/start_map.py --json): which part of the region
  a policy solves, the evidence for where to move the region."""
  ok = [o == 1 for o in d["outcome"]]
  bands = [("x", "x_mm", (12.5, 15.0)), ("x", "x_mm", (15.0, 17.5)),
           ("y", "y_mm", (-15.0, -5.0)), ("y", "y_mm", (-5.0, 5.0)), ("y", "y_mm", (5.0, 15.0)),
           ("yaw", "yaw", (-0.5, 0.0)), ("yaw", "yaw", (0.0, 0.5))]
  out = ["## Where the trained policy succeeds, by band of the start region (`results/task/start_map.json`)", "",
         f"{d['algo']} after {d['env_steps_trained']:,} env steps, {len(ok):,} starts of `{d['env']}`.", "",
         "| band | starts | successes | success | 95% CI |", "|---|---:|---:|---:|---:|"]
  for name, key, (lo, hi) in bands:
    sel = [k for k, v in zip(ok, d[key]) if lo <= v < hi]
    n, k = len(sel), sum(sel)
    lo_ci, hi_ci = wilson_interval(k, n) if n else (0.0, 0.0)
    unit = " rad" if name == "yaw" else " mm"
    out.append(f"| {name} in [{lo:g}, {hi:g}){unit} | {n} | {k} | {100 * k / max(n, 1):.1f}% | "
               f"{100 * lo_ci:.1f}-{100 * hi_ci:.1f}% |")
  return out + [""]


WINDOWS = ((5, 10), (15, 20), (35, 41), (60, 67))   # M env steps: early, mid, the probe's end, 67M
SMOOTH = 10   # logged points per running mean in the curves: single logs are a few episodes each


def smooth(v: list, k: int = SMOOTH) -> list:
  """Trailing running mean over up to k points (the first points average what there is)."""
  return [sum(v[max(0, i - k + 1):i + 1]) / (i + 1 - max(0, i - k + 1)) for i in range(len(v))]


def _finish(fig, axes, path, plt) -> None:
  """Writes a figure of curves over env steps (its axes labelled, gridded, with legends)."""
  for ax in axes:
    ax.set_xlabel("env steps (millions)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


LEVERS = ("kl02", "ent01")   # probe runs that change the update size (scripts/gpu_task_probe.sh)


def lever_figure(curves: dict, path: pathlib.Path, plt) -> list:
  """Success at the target and policy entropy of the update-size probe runs beside the runs at
  the paper's settings on the same start region; markdown lines for the figure ([] if none)."""
  runs = [k for k in curves if any(t in k for t in LEVERS)]
  if not runs:
    return []
  bases = {k.split("-")[1] + "-s0" for k in runs}
  runs = [k for k in curves if k in {f"probe-{b}" for b in bases}] + runs
  fig, axes = plt.subplots(1, 2, figsize=(12, 4))
  colour = {b.split("-")[0]: f"C{i}" for i, b in enumerate(sorted(bases))}   # one per region
  for k in runs:
    rows = curves[k]
    x = [r["env_steps"] / 1e6 for r in rows]
    lever = k.split("-")[-1]
    style = dict(s0="--", kl02="-", ent01=":").get(lever, "-.")   # -. : both levers
    kw = dict(color=colour[k.split("-")[1]], label=k)
    axes[0].plot(x, smooth([100 * r["success_rate"] for r in rows]), style, **kw)
    axes[1].plot(x, [r["entropy"] for r in rows], style, **kw)
  axes[0].set_title(f"training success at the 0.7 target, % (running mean of {SMOOTH})", fontsize=10)
  axes[1].set_title("policy entropy, nats (log scale; 12 x 0.9 at init)", fontsize=10)
  axes[1].set_yscale("log")
  _finish(fig, axes, path, plt)
  return ["## The update-size probe (colour: start region; dashed: the paper's settings, solid: "
          "target_kl 0.02, dotted: entropy_coef 0.01, dash-dot: both)", "",
          f"![update-size levers]({path.name})", ""]


def write(results: pathlib.Path, doc: pathlib.Path, plot: pathlib.Path, root: pathlib.Path) -> bool:
  """Writes the markdown `doc` from the files in `results` (named relative to the project folder
  `root`) and, where there are training curves, the figure `plot` (and the update-size probe's
  beside it); returns whether it wrote figures. ValueError where `results` is no folder."""
  res = pathlib.Path(results)
  if not res.is_dir():
    raise ValueError(f"no results folder {res}")
  lines = ["# The benchmark task, measured", "",
           f"Generated by `python scripts/task_report.py` from `{utils.relative(res, root)}/`.", "",
           "Env names are those of the day a result was made: the start region beside each says which "
           "region it is (the benchmark is now abs(yaw) 0.8-2.34 in the grooves; "
           "abs(yaw) 0.8-3.14 in the grooves is now `UnderactuatedHandCubeFlipWide`).", ""]
  base = sorted(res.glob("baselines_*.json"))
  if base:
    lines += ["## Policies that need no learning (`scripts/baselines.py`)", "",
              "| env | baseline | success | 95% CI | starts | device |", "|---|---|---:|---:|---:|---|"]
    for f in base:
      b = json.loads(f.read_text())
      env = (f"{b['env']}: {start_text(b)}" if b.get("start") else
             b["env"] + "".join(f" `{o}`" for o in b.get("env_set", [])))
      for r in b["baselines"]:
        lines.append(f"| {env} | {r['name']} | {100 * r['success_rate']:.1f}% | "
                     f"{100 * r['ci95'][0]:.1f}-{100 * r['ci95'][1]:.1f}% | {r['starts']:,} | "
                     f"{b['device']} ({b['physics']}) |")
      lines.append(f"| | (searched {b['searched']} constant actions: {b['structured']} structured, "
                   f"{b['searched'] - b['structured']} random, on {b['search_starts']} starts) | | | | |")
    lines.append("")
  evals = sorted(res.glob("eval_*.json")) + sorted(res.glob("probe_*.json"))
  if evals:
    lines += ["## Trained policies (`python -m mhsa_clppo.evaluate`)", "",
              "eval_*: single runs; probe_*: `bash scripts/gpu_task_probe.sh` (several start regions "
              "trained at once on one GPU).", "",
              "| run | algo | start region | env steps trained | episodes | success | 95% CI | drop | "
              "timeout | avg / min steps | device |",
              "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for f in evals:
      e = json.loads(f.read_text())
      steps = "n/a" if e["avg_steps"] is None else f"{e['avg_steps']:.1f} / {e['min_steps']}"
      lines.append(f"| {f.stem} | {e['algo']} | {start_text(e)} | {e['env_steps_trained']:,} | "
                   f"{e.get('episodes', 'n/a'):,} | {100 * e['success_rate']:.2f}% | "
                   f"{100 * e['success_ci95'][0]:.2f}-{100 * e['success_ci95'][1]:.2f}% | "
                   f"{100 * e['drop_rate']:.2f}% | {100 * e['timeout_rate']:.2f}% | {steps} | {e['device']} |")
    lines.append("")
  paired = sorted(res.glob("paired_*.json"))
  if paired:
    lines += ["## MJX vs plain MuJoCo (and vs itself), same episodes (`python scripts/paired_check.py`)", ""]
  for f in paired:
    d = json.loads(f.read_text())
    either = d["same_outcome_where_either_succeeded"]
    # Files written by older versions do not name the float width: float32.
    extras = [x for x in (d["physics"], d.get("mjx_float", "float32"))
              if x not in ("jax", "float32")]
    mjx = "MJX" + (f" ({', '.join(extras)})" if extras else "")
    lines += [f"{f.stem}: {d['episodes']} episodes of `{d['env']}`"
              f"{' (' + start_text(d) + ')' if 'start' in d else ''} ({d['checkpoint']}): success "
              f"{100 * d['mjx_success_rate']:.1f}% with {mjx}, "
              f"{100 * d.get('mujoco_success_rate', d.get('other_success_rate')):.1f}% with "
              f"{d.get('against', 'plain MuJoCo')}; **{100 * d['same_outcome']:.1f}% of episodes end "
              f"the same way**; of the "
              f"{d['episodes_with_a_success']} episodes where either simulator succeeded, "
              f"{'n/a' if either is None else f'{100 * either:.0f}%'} succeeded on both.", ""]
  smap = res / "start_map.json"
  if smap.exists():
    lines += start_map_bands(json.loads(smap.read_text()))
  curves = {f.stem[len("metrics_"):]: [json.loads(l) for l in f.read_text().splitlines() if l.strip()]
            for f in sorted(res.glob("metrics_*.jsonl"))}
  if curves:
    import matplotlib  # pylint: disable=import-outside-toplevel
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for algo, rows in curves.items():
      x = [r["env_steps"] / 1e6 for r in rows]
      axes[0].plot(x, smooth([r["final_success_rate"] for r in rows]), label=algo)
      axes[1].plot(x, smooth([r["success_rate"] for r in rows]), label=algo)
      axes[2].plot(x, smooth([r["episode_reward"] for r in rows]), label=algo)
    for ax, t in zip(axes, ("training success, final criterion (delta_align > 0.9)",
                            "training success at the curriculum's current target",
                            "mean episode reward")):
      t += f"\n(running mean of {SMOOTH} logged points)"
      ax.set_title(t, fontsize=10)
    _finish(fig, axes, plot, plt)
    lines += ["## Learning curves", "", f"![learning curves]({pathlib.Path(plot).name})", "",
              "| algo | env steps | last logged final-criterion success | at the curriculum target | "
              "target | wall (s) | env steps/s |", "|---|---:|---:|---:|---:|---:|---:|"]
    for algo, rows in curves.items():
      r = rows[-1]
      lines.append(f"| {algo} | {r['env_steps']:,} | {r['final_success_rate']:.4f} | {r['success_rate']:.4f} | "
                   f"{r['align_target']:.2f} | {r['wall_s']:.0f} | {r['steps_per_second']:,.0f} |")
    lines.append("")
    lines += [f"Means over the logged updates in each window of env steps (comparable across runs and "
              f"physics backends at the same budget; a run has no row for a window it did not reach):", "",
              "| run | window (M env steps) | updates | success at target | final criterion | "
              "entropy | approx. KL | epochs run |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for algo, rows in curves.items():
      for lo, hi in WINDOWS:
        w = [r for r in rows if lo * 1e6 <= r["env_steps"] < hi * 1e6]
        if not w:
          continue
        # Runs logged before the epochs metric existed ran all of the paper's K = 8 epochs.
        m = lambda k, d=float("nan"): sum(r.get(k, d) for r in w) / len(w)
        lines.append(f"| {algo} | {lo:g}-{hi:g} | {len(w)} | {100 * m('success_rate'):.2f}% | "
                     f"{100 * m('final_success_rate'):.3f}% | {m('entropy'):.2f} | "
                     f"{m('approx_kl'):.4f} | {m('epochs', 8.0):.1f} |")
    lines.append("")
    lines += lever_figure(curves, pathlib.Path(plot).with_name("task_probe_levers.png"), plt)
  pathlib.Path(doc).write_text("\n".join(lines))
  return bool(curves)
