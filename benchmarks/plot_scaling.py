#!/usr/bin/env python
"""Scaling plot: env steps/s against num_envs (log-log) from steps_per_second.py result files.

One colour per result file (device), one line style per measurement: env only, our training
(MHSA-CL-PPO, PPO) and Brax's PPO training. Measurements that did not finish (OOM, skipped) are
left out; an OOM is marked with an x at its num_envs on the env-only line's level.

  python benchmarks/plot_scaling.py benchmarks/results/cpu_quick.json results_gpu.json -o docs/scaling.png
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

SERIES = (  # (label, predicate, line style, marker)
    ("env only", lambda r: r["kind"] == "env" and r.get("actions", "uniform") == "uniform", "-", "o"),
    ("env only, N(0, 0.6) actions", lambda r: r["kind"] == "env" and r.get("actions") == "gaussian",
     "-", "."),
    ("train: ours MHSA-CL-PPO", lambda r: r["kind"] == "train" and r.get("algo") == "mhsa-cl-ppo", "--", "s"),
    ("train: ours PPO", lambda r: r["kind"] == "train" and r.get("algo") == "ppo", "-.", "^"),
    ("train: Brax PPO", lambda r: r["kind"] == "train" and r.get("impl") == "brax", ":", "D"),
)


def load(path: str):
  data = json.loads(pathlib.Path(path).read_text())
  meta = data.get("meta", {})
  device, backend = meta.get("device", "?"), meta.get("backend", "?")
  label = backend.upper() if device.lower() == backend.lower() else f"{device}"
  return label, data.get("results", [])


def plot(paths, out: str, title: str = "") -> pathlib.Path:
  fig, ax = plt.subplots(figsize=(10.5, 5.5))
  colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
  drawn = 0
  loaded = [load(p) for p in paths]
  labels = [lab for lab, _ in loaded]
  for i, (path, (label, results)) in enumerate(zip(paths, loaded)):
    if labels.count(label) > 1:  # two files from the same kind of device: name the files
      label = f"{label} [{pathlib.Path(path).stem}]"
    color = colors[i % len(colors)]
    for name, pred, ls, marker in SERIES:
      pts = sorted((r["num_envs"], r["steps_per_s"]) for r in results
                   if pred(r) and r.get("status") == "ok")
      if pts:
        xs, ys = zip(*pts)
        ax.plot(xs, ys, ls, marker=marker, color=color, label=f"{label}: {name}")
        drawn += 1
      ooms = [r["num_envs"] for r in results if pred(r) and r.get("status") == "oom"]
      if ooms and pts:
        ax.plot(ooms, [pts[-1][1]] * len(ooms), "x", color=color, markersize=10,
                label=f"{label}: {name} OOM")
  if not drawn:
    raise SystemExit("no finished measurements in " + ", ".join(paths))
  ax.set_xscale("log", base=2)
  ax.set_yscale("log")
  ax.set_xlabel("num_envs (parallel envs)")
  ax.set_ylabel("env steps per second")
  ax.set_title(title or "UnderactuatedHandCubeFlip throughput")
  ax.grid(True, which="both", alpha=0.3)
  ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
  fig.tight_layout()
  out_path = pathlib.Path(out)
  out_path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(out_path, dpi=130)
  plt.close(fig)
  return out_path


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("results", nargs="+", help="JSON files written by steps_per_second.py --out")
  p.add_argument("-o", "--out", default="docs/scaling.png", help="PNG path (default docs/scaling.png)")
  p.add_argument("--title", default="")
  args = p.parse_args(argv)
  print(plot(args.results, args.out, args.title))
  return 0


if __name__ == "__main__":
  sys.exit(main())
