#!/usr/bin/env python
"""Is the task hard? Policies that need no learning, on the env's own rules (docs/task.md).

  python scripts/baselines.py                                  # benchmark env, 1,000 starts
  python scripts/baselines.py --env UnderactuatedHandCubeFlipEasy --starts 256
  python scripts/baselines.py --search 400 --starts 1000 --out results/task/baselines.json

Measured, each on the same `--starts` start states of the env (seed `--seed`), with the env's
success rule (delta_align > 0.9 and not dropped, within the time limit):
  constant  the best of `--search` constant actions (structured: each finger group curled to
            a level with the thumb at a level, at full or zero velocity target; and uniform
            random ones), searched on `--search-starts` starts, the best 5 then on all starts;
  scripted  the open-loop flip of mhsa_clppo/scripted.py (index + middle curl ramp);
  random    uniform random actions every step.
Runs batched through the MJX env (jit(vmap) of env.step, all candidates at once): a minute on
a GPU, longer on a CPU (use fewer --search / --starts there). Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

from mhsa_clppo import envs, utils
from mhsa_clppo.config import ConfigError, parse_sets
from mhsa_clppo.experiments import baselines


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog=__doc__.split("\n\n", 1)[1])
  p.add_argument("--env", default="UnderactuatedHandCubeFlip", help="registered env name")
  p.add_argument("--starts", type=int, default=1000, help="start states per baseline (default 1000)")
  p.add_argument("--search", type=int, default=400,
                 help="constant actions searched: all structured ones + random ones up to this")
  p.add_argument("--search-starts", type=int, default=64, help="starts per candidate in the search")
  p.add_argument("--chunk", type=int, default=32768, help="envs per device call")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE",
                 help="override an env config key by dotted name, as in train.py, e.g. "
                      "--env-set init.cube_xy_noise=0.001,0.01 (repeatable)")
  p.add_argument("--out", default=None, help="JSON file to write (default: print only)")
  args = p.parse_args(argv)
  for k in ("starts", "search", "search_starts", "chunk"):
    if getattr(args, k) <= 0:
      print(f"error: --{k.replace('_', '-')} must be positive", file=sys.stderr)
      return 2
  if args.out and not pathlib.Path(args.out).parent.exists():
    print(f"error: no such folder {pathlib.Path(args.out).parent}", file=sys.stderr)
    return 2
  if os.environ.get("JAX_PLATFORMS", "") != "cpu":   # XLA reads it when its first backend starts
    os.environ.setdefault("XLA_FLAGS", "--xla_gpu_triton_gemm_any=true")
  utils.enable_compile_cache()
  try:
    env = envs.load(args.env, config_overrides=parse_sets(args.env_set, "--env-set"))
  except (ValueError, ConfigError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  res = baselines.measure(env, args.env, args.env_set, args.starts, args.search,
                          args.search_starts, args.chunk, args.seed)
  print("\n".join(baselines.table_lines(res)))
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
