#!/usr/bin/env python
"""MJX vs plain MuJoCo on the same episodes: how often does a policy's episode end the same way?

  python scripts/paired_check.py --checkpoint runs/x --episodes 200 [--out results/task/paired.json]

Runs the checkpoint's deterministic policy on episodes 0..N-1 (same start states: the MJX env's
reset of each episode's key) once with MJX and once with the env's plain-MuJoCo twin, and
reports both success rates, the share of episodes with the same outcome (success / drop /
timeout / blow-up) and the agreement among episodes where either succeeded.

  python scripts/paired_check.py --checkpoint runs/x --episodes 1000 --against mjx-batch

instead runs MJX twice, the second time with another batch size (--other-num-envs): the same
physics with floating-point sums in another order. How often those agree is the ceiling that
chaos alone puts on the MJX vs MuJoCo agreement.

  python scripts/paired_check.py --checkpoint runs/x --episodes 500 --x64

runs MJX in float64 (jax_enable_x64; the policy's weights stay float32), as plain MuJoCo does:
if the agreement stays put, float32 rounding is not what separates the two simulators.

  python -m mhsa_clppo.export --checkpoint runs/x --onnx policy.onnx
  python scripts/paired_check.py --checkpoint runs/x --against onnx --onnx policy.onnx

runs the exported policy on plain MuJoCo (onnx_runner --same-starts) and the checkpoint's on
plain MuJoCo and on MJX: does the deployment path reproduce the JAX evaluation episode by episode?
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import jax

from mhsa_clppo import evaluate as ev, onnx_runner
from mhsa_clppo.experiments import checks


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--checkpoint", required=True)
  p.add_argument("--episodes", type=int, default=200)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", default=None)
  p.add_argument("--against", choices=["mujoco", "mjx-batch", "onnx"], default="mujoco",
                 help="the second run: plain MuJoCo (default), MJX with --other-num-envs, or "
                      "the --onnx export on plain MuJoCo (against both JAX backends)")
  p.add_argument("--onnx", default=None, help="with --against onnx: the policy's ONNX export")
  p.add_argument("--other-num-envs", type=int, default=250,
                 help="with --against mjx-batch: episodes at once in the second MJX run")
  p.add_argument("--env-set", action="append", metavar="KEY=VALUE",
                 help="both runs in an env whose config differs from the checkpoint's by a "
                      "dotted key, as in train.py (repeatable)")
  p.add_argument("--x64", action="store_true",
                 help="run MJX (and the policy's inputs) in float64, like plain MuJoCo")
  args = p.parse_args(argv)
  if args.episodes <= 0 or args.other_num_envs <= 0:
    print("error: --episodes and --other-num-envs must be positive", file=sys.stderr)
    return 2
  if (args.against == "onnx") != (args.onnx is not None):
    print("error: --against onnx and --onnx FILE go together", file=sys.stderr)
    return 2
  if args.x64:
    jax.config.update("jax_enable_x64", True)
  try:
    loaded = ev.loading.load_with_env_set(args.checkpoint, args.env_set)
    log = lambda m: print(m, file=sys.stderr, flush=True)   # progress; stdout keeps the JSON
    res = (checks.paired_onnx(loaded, args.onnx, args.episodes, args.seed, log=log) if args.onnx
           else checks.paired(loaded, args.episodes, args.seed, args.against, args.other_num_envs,
                              log=log))
  except ev.ERRORS + (ev.EvaluationError, onnx_runner.RunnerError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(json.dumps(res, indent=1))
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps(res, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
