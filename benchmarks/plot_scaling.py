#!/usr/bin/env python
"""Scaling plot: env steps/s against num_envs (log-log) from steps_per_second.py result files.

One colour per result file (device), one line style per measurement: env only, our training
(MHSA-CL-PPO, PPO) and Brax's PPO training. Measurements that did not finish (OOM, skipped) are
left out; an OOM is marked with an x at its num_envs on the env-only line's level.
When the rows carry more than one physics backend ("physics": jax / warp, steps_per_second.py
--physics), the line style tells the backend (jax solid, warp dashed; hollow markers for warp),
the marker the measurement, and the legend names both.

  python benchmarks/plot_scaling.py benchmarks/results/cpu_quick.json results_gpu.json -o docs/scaling.png
"""

from __future__ import annotations

import argparse
import sys

from mhsa_clppo.bench import plot_scaling


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("results", nargs="+", help="JSON files written by steps_per_second.py --out")
  p.add_argument("-o", "--out", default="docs/scaling.png", help="PNG path (default docs/scaling.png)")
  p.add_argument("--title", default="")
  args = p.parse_args(argv)
  print(plot_scaling.plot(args.results, args.out, args.title))
  return 0


if __name__ == "__main__":
  sys.exit(main())
