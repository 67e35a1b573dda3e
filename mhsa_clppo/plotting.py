"""Learning-curve figures (matplotlib, headless).

  python -m mhsa_clppo.plotting runs/x/metrics.jsonl curve.png --title "MHSA-CL-PPO, 100M steps"
  # several runs on one figure (success against the curriculum target and the final criterion)
  python -m mhsa_clppo.plotting a.json b.json compare.png --labels "paper reward" "hold term"
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Dict, List, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import EngFormatter  # noqa: E402
import numpy as np  # noqa: E402


def read_jsonl(path: str | pathlib.Path) -> List[Dict]:
  """Rows of a train.py metrics.jsonl, or the curve of a grid row's JSON (scripts/grid.py run:
  one per update, first seed)."""
  path = pathlib.Path(path)
  if path.suffix == ".json":
    return json.loads(path.read_text())["seeds"][0]["curve"]
  rows = []
  for line in pathlib.Path(path).read_text().splitlines():
    if line.strip():
      rows.append(json.loads(line))
  return rows


def learning_curve(rows: Sequence[Dict], out_png: str | pathlib.Path, title: str = "") -> None:
  """Average episode reward and success rates against env steps, like the paper's figure."""
  steps = np.array([r["env_steps"] for r in rows])
  fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
  ax1.plot(steps, [r["episode_reward"] for r in rows], color="tab:blue")
  ax1.set_xlabel("env steps")
  ax1.set_ylabel("average episode reward")
  ax1.grid(alpha=0.3)
  ax2.plot(steps, [r["success_rate"] for r in rows], label="success (current target)")
  ax2.plot(steps, [r["final_success_rate"] for r in rows], label="success (final criterion)")
  if rows and "dropped_rate" in rows[0]:
    ax2.plot(steps, [r["dropped_rate"] for r in rows], label="drop", alpha=0.7)
  if rows and "align_target" in rows[0]:
    ax2.plot(steps, [r["align_target"] for r in rows], "k--", label="curriculum target", alpha=0.6)
  ax2.set_ylim(-0.02, 1.02)
  for ax in (ax1, ax2):
    ax.xaxis.set_major_formatter(EngFormatter())   # 200k, 50M: full numbers run together
  ax2.set_xlabel("env steps")
  ax2.set_ylabel("rate")
  ax2.grid(alpha=0.3)
  ax2.legend(fontsize=8, loc="lower right")
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(out_png, dpi=110)
  plt.close(fig)


def compare_curves(runs: Dict[str, Sequence[Dict]], out_png: str | pathlib.Path,
                   title: str = "") -> None:
  """Several runs' success rates against env steps: at the curriculum's current target (left)
  and at the final criterion (right), one colour per run (label -> rows)."""
  fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
  for i, (label, rows) in enumerate(runs.items()):
    steps = np.array([r["env_steps"] for r in rows])
    for ax, key in zip(axes, ("success_rate", "final_success_rate")):
      ax.plot(steps, [r[key] for r in rows], color=f"C{i}", label=label)
  for ax, name in zip(axes, ("success (current target)", "success (final criterion)")):
    ax.set_xlabel("env steps")
    ax.xaxis.set_major_formatter(EngFormatter())
    ax.set_title(name, fontsize=10)
    ax.grid(alpha=0.3)
  axes[0].set_ylabel("rate (training episodes)")
  axes[0].legend(fontsize=8, loc="upper left")
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(out_png, dpi=110)
  plt.close(fig)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description="Plot a run's metrics.jsonl (train.py's log) as its "
                              "learning curve: episode reward, success, drop, curriculum target.")
  p.add_argument("metrics", nargs="+", help="a metrics.jsonl written by train.py, or a grid "
                 "row's JSON (scripts/grid.py run; its first seed's curve); several: one "
                 "figure comparing their success rates")
  p.add_argument("out", help="the PNG to write")
  p.add_argument("--title", default="")
  p.add_argument("--labels", nargs="+", default=None, help="one legend label per input "
                 "(default: the file names)")
  args = p.parse_args(argv)
  if args.labels is not None and len(args.labels) != len(args.metrics):
    print(f"error: --labels gives {len(args.labels)} labels for {len(args.metrics)} inputs",
          file=sys.stderr)
    return 2
  runs = {}
  for i, path in enumerate(args.metrics):
    try:
      rows = read_jsonl(path)
    except (OSError, json.JSONDecodeError) as e:
      print(f"error: cannot read {path}: {e}", file=sys.stderr)
      return 2
    except (KeyError, IndexError, TypeError):
      print(f"error: {path} is neither a metrics.jsonl nor a grid row's JSON", file=sys.stderr)
      return 2
    if not rows:
      print(f"error: {path} has no rows", file=sys.stderr)
      return 2
    runs[args.labels[i] if args.labels else pathlib.Path(path).stem] = rows
  if len(runs) < len(args.metrics):
    print("error: two inputs share a label; give --labels", file=sys.stderr)
    return 2
  if len(runs) == 1:
    learning_curve(rows, args.out, args.title)
    print(f"wrote {args.out} ({len(rows)} points, {rows[-1]['env_steps']:,} env steps)")
  else:
    compare_curves(runs, args.out, args.title)
    print(f"wrote {args.out} ({len(runs)} runs compared)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
