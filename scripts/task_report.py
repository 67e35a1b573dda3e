#!/usr/bin/env python
"""docs/task.md's measured part and its learning-curve figure, from results/task/ (no typed numbers).

  python scripts/task_report.py                  # -> docs/task_results.md, docs/task_curves.png

Reads results/task/baselines_*.json (scripts/baselines.py --out), metrics_<algo>.jsonl (a
train.py run's metrics.jsonl) and eval_<algo>.json (python -m mhsa_clppo.evaluate --json, the
last line). docs/task.md (the hand, the task and how the region was chosen) links the output.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from mhsa_clppo.experiments import task_report

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--results", default=str(ROOT / "results" / "task"))
  p.add_argument("--doc", default=str(ROOT / "docs" / "task_results.md"))
  p.add_argument("--plot", default=str(ROOT / "docs" / "task_curves.png"))
  args = p.parse_args(argv)
  try:
    figures = task_report.write(args.results, args.doc, args.plot, ROOT)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"wrote {args.doc}" + (f" and {args.plot}" if figures else ""))
  return 0


if __name__ == "__main__":
  sys.exit(main())
