#!/usr/bin/env python
"""Where one update's SGD phase spends its time, read from a JAX profiler trace.

`steps_per_second.py`'s sgd row times ppo.update's SGD phase (K epochs x M minibatches on a
random batch of one update's size) but not what runs inside it, and `mhsa_layer.py` times the
actor's pieces alone, whose gains did not carry over into the scanned update. This
script runs the same compiled SGD phase (`mhsa_clppo.bench.measure.sgd_phase`) under
`jax.profiler.trace` and reads the trace back (`jax.profiler.ProfileData`, no TensorBoard):

  wall_ms      one SGD phase, host clock (median of the traced calls)
  busy_ms      time the device spent in kernels (the union of kernel intervals over all
               streams, per call); wall - busy = launch gaps, loop bookkeeping, host syncs
  kernels      kernels launched per call (per SGD step: kernels / (K * M))
  top ops      the XLA ops (fusions, custom calls, gemms) taking the most device time per call,
               with their count per call and share of busy time

On a CPU there are no device streams: the rows then come from the CPU client's thunk events
(useful to test this script, not to aim GPU work). Prints one JSON line per variant, then a
markdown table.

Examples:
  python benchmarks/profile_sgd.py                                  # GPU: MHSA-CL-PPO and PPO
  python benchmarks/profile_sgd.py --algos mhsa-cl-ppo --num-envs 64 --calls 2   # CPU check
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from mhsa_clppo.bench import measure, mhsa_layer, profile_sgd


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
  p.add_argument("--algos", nargs="+", default=["mhsa-cl-ppo", "ppo"],
                 choices=["ppo", "mhsa-ppo", "cl-ppo", "mhsa-cl-ppo"])
  p.add_argument("--num-envs", type=int, default=None,
                 help="envs per update (default 4096 on GPU, 64 on CPU)")
  p.add_argument("--calls", type=int, default=3, help="traced SGD phases per variant")
  p.add_argument("--env", default=measure.ENV_NAME,
                 help="registered env (only its observation and action sizes matter)")
  p.add_argument("--autodiff", action="store_true",
                 help="also MHSA under plain autodiff (mhsa_fused_grad false)")
  p.add_argument("--pallas", action="store_true",
                 help="also MHSA with its core as Pallas kernels (mhsa_pallas true)")
  p.add_argument("--pallas-config", type=mhsa_layer.parse_config, default=None,
                 metavar="BLOCKxWARPS[xROWS]", help="the kernels' samples per program x Triton "
                 "warps [x query rows per program, default 32 = all] (default: the module's, 32x2x4)")
  p.add_argument("--out", default=None, help="JSON file for all rows")
  args = p.parse_args(argv)
  if args.calls < 1 or (args.num_envs is not None and args.num_envs < 1):
    p.error("--calls and --num-envs must be positive")
  rows = profile_sgd.run(args.algos, args.num_envs, args.calls, args.env, args.autodiff,
                         args.pallas, args.pallas_config)
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps({"rows": rows}, indent=1))
  print(profile_sgd.table(rows))
  return 0


if __name__ == "__main__":
  sys.exit(main())
