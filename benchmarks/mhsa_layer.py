#!/usr/bin/env python
"""Where the MHSA actor's SGD time goes: the actor's pieces timed alone on one minibatch.

On an H100 one SGD step of MHSA-CL-PPO on a minibatch of 8,192 samples took about
0.6 ms against 0.19 ms for PPO's actor without attention, and the hand-written backward pass
(`mhsa_fused_grad`) cut only 6% of it. This script splits that time so the next optimisation
is aimed, not guessed. Per variant (the actor without attention = PPO's; MHSA with the fused
VJP; MHSA under plain autodiff; MHSA with its core as the Pallas kernels of
`training/pallas_attention.py`, once per --pallas-configs entry; MHSA with `saved_attention`'s
core, which stores alpha and dL/dlogits instead of recomputing them; MHSA with `bf16_attention`'s
core, the fused one computed in bfloat16) it times, on random inputs of --batch samples:

  actor_fwd   the actor's forward pass (mean, std)                      [B, 27] -> [B, 12] x 2
  actor_grad  value_and_grad of a PPO-like actor loss w.r.t. all actor params (one SGD step's
              actor work, without Adam)
  core_fwd    the per-sample attention core alone (s, P1..P4, a, b -> y)  [B, 27] -> [B, 27]
  core_vjp    its forward + backward w.r.t. every input (MHSA variants only)

Each is jit-compiled ahead of time, run once, then timed --repeats times; the row gives the
median in microseconds, nanoseconds per sample, the number of kernels (fusions and custom
calls) in the compiled program and of matrix products (dot_general) in its jaxpr: many small
kernels, not the [B, 3, 27, 27] arithmetic, are the suspect. Pallas rows also give max_err, the
largest absolute difference from the fused variant's outputs (core_fwd: y; core_vjp: every
cotangent), and rel_err, the same per output over that output's largest entry, so a kernel that
is fast but wrong shows; so do mhsa_saved and mhsa_bf16 rows (bfloat16 keeps 8 bits of
mantissa: its rel_err is ~1e-2, not float32's ~1e-6).

Examples:
  python benchmarks/mhsa_layer.py                       # GPU: minibatch 8,192 (the GPU default)
  python benchmarks/mhsa_layer.py --batch 512 --repeats 5 --out /tmp/mhsa_layer.json   # CPU
  python benchmarks/mhsa_layer.py --variants mhsa_fused mhsa_pallas --pallas-configs 32x1 64x2x4 16x1x8
  (on a CPU the Pallas rows run Pallas's interpreter: correct, far slower, not a timing)
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from mhsa_clppo.bench import mhsa_layer


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              epilog=__doc__[__doc__.find("Examples:"):],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--batch", type=int, default=8192,
                 help="samples per minibatch (default 8,192: 4,096 envs x 32 steps / 16)")
  p.add_argument("--repeats", type=int, default=20, help="timed calls per measurement (median)")
  p.add_argument("--variants", nargs="+", choices=mhsa_layer.VARIANTS,
                 default=list(mhsa_layer.VARIANTS))
  p.add_argument("--pallas-configs", nargs="+", type=mhsa_layer.parse_config, default=[(32, 1, 32)],
                 metavar="BLOCKxWARPS[xROWS]", help="mhsa_pallas: samples per program x Triton "
                 "warps [x query rows per program, default 32 = all], one set of rows each "
                 "(default 32x1x32)")
  p.add_argument("--out", help="write {meta, results} to this JSON file")
  return p


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  if args.batch <= 0 or args.repeats <= 0:
    print("error: --batch and --repeats must be positive", file=sys.stderr)
    return 2
  data = mhsa_layer.run(args.variants, args.batch, args.repeats, args.pallas_configs,
                        sys.argv[1:] if argv is None else argv)
  meta = data["meta"]
  print(f"\nDevice: {meta['device']} ({meta['backend']}), jax {meta['jax']}\n\n"
        f"{mhsa_layer.table(data['results'])}")
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps(data, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
