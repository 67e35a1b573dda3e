#!/usr/bin/env python
"""Where one update's SGD phase spends its time, read from a JAX profiler trace.

`steps_per_second.py`'s sgd row times ppo.update's SGD phase (K epochs x M minibatches on a
random batch of one update's size) but not what runs inside it, and `mhsa_layer.py` times the
actor's pieces alone, whose gains did not carry over into the scanned update. This
script runs the same compiled SGD phase (`steps_per_second.sgd_phase`) under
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
import collections
import glob
import json
import pathlib
import statistics
import sys
import tempfile
import time
from typing import Any, Dict, List, Tuple

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import mhsa_layer  # noqa: E402  (the BLOCKxWARPS parser; imports no JAX)


def _union_ns(intervals: List[Tuple[float, float]]) -> float:
  """Total length of the union of [start, end) intervals (ns)."""
  total, end = 0.0, -1.0
  for s, e in sorted(intervals):
    if s > end:
      total += e - s
      end = e
    elif e > end:
      total += e - end
      end = e
  return total


def _leaves(events) -> List[Any]:
  """The events of one trace line that contain no other (a while loop's event spans its body's)."""
  evs = sorted(events, key=lambda e: (e.start_ns, -e.end_ns))
  return [e for e, nxt in zip(evs, evs[1:] + [None])
          if e.duration_ns > 0 and (nxt is None or nxt.start_ns >= e.end_ns)]


def read_trace(trace_dir: str, calls: int) -> Dict[str, Any]:
  """Kernel time, count and the top ops per call from the newest .xplane.pb under trace_dir."""
  from jax.profiler import ProfileData  # pylint: disable=import-outside-toplevel
  files = sorted(glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True))
  if not files:
    raise RuntimeError(f"no .xplane.pb written under {trace_dir}")
  data = ProfileData.from_file(files[-1])
  kernels: List[Tuple[float, float]] = []
  ops: Dict[str, List[float]] = collections.defaultdict(list)
  by_kernel: Dict[str, List[float]] = collections.defaultdict(list)
  source = "gpu"
  gpu = [p for p in data.planes if p.name.startswith("/device:GPU")]
  lines = sorted({line.name for plane in gpu for line in plane.lines})
  for plane in gpu:
    for line in plane.lines:
      if line.name == "XLA Ops":
        for ev in _leaves(line.events):
          ops[ev.name].append(ev.duration_ns)
      elif line.name.startswith("Stream"):
        kernels += [(ev.start_ns, ev.end_ns) for ev in line.events]
        for ev in line.events:
          by_kernel[ev.name].append(ev.duration_ns)
  if gpu and not ops:
    # An H200 trace (JAX 0.11) had no "XLA Ops" line: rank the kernels by name instead
    # (XLA names its kernels after the fusion they run, e.g. loop_reduce_fusion_12).
    ops, source = by_kernel, "gpu kernels"
  if not gpu:   # CPU: the XLA client's thunks stand in for kernels and ops
    source = "cpu"
    for plane in data.planes:
      if plane.name != "/host:CPU":
        continue
      for line in plane.lines:
        if line.name.startswith("tf_XLA"):
          for ev in _leaves(e for e in line.events if not e.name.startswith(
              ("Threadpool", "SlinkyThreadPool", "ThunkExecutor", "end:"))):
            kernels.append((ev.start_ns, ev.end_ns))
            ops[ev.name].append(ev.duration_ns)
  busy = _union_ns(kernels)
  top = sorted(ops.items(), key=lambda kv: -sum(kv[1]))[:15]
  return {"source": source, "trace_lines": lines, "busy_ms": busy / 1e6 / calls,
          "kernels": len(kernels) / calls,
          "top_ops": [{"op": name, "ms": sum(d) / 1e6 / calls, "count": len(d) / calls,
                       "share": sum(d) / busy if busy else None} for name, d in top]}


def profile(algo: str, num_envs: int, calls: int, fused_grad: bool = True,
            env_name: str = "UnderactuatedHandCubeFlip", pallas: bool = False) -> Dict[str, Any]:
  import jax  # pylint: disable=import-outside-toplevel
  import steps_per_second as sps  # pylint: disable=import-outside-toplevel
  ph = sps.sgd_phase(algo, num_envs, env_name, fused_grad=fused_grad, pallas=pallas)
  jax.block_until_ready(ph["call"]())               # one more untraced warm-up
  walls = []
  with tempfile.TemporaryDirectory() as d:
    with jax.profiler.trace(d):
      for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(ph["call"]())
        walls.append(time.perf_counter() - t0)
    got = read_trace(d, calls)
  cfg = ph["cfg"]
  steps = cfg.num_epochs * cfg.num_minibatches
  wall_ms = 1e3 * statistics.median(walls)
  return {"kind": "sgd_profile", "algo": algo, "env": env_name, "num_envs": num_envs,
          "mhsa_fused_grad": fused_grad, "mhsa_pallas": pallas, "sgd_steps": steps,
          "minibatch_size": ph["steps"] // cfg.num_minibatches, "calls": calls,
          "wall_ms": wall_ms, "wall_ms_per_step": wall_ms / steps,
          "busy_ms_per_step": got["busy_ms"] / steps, "kernels_per_step": got["kernels"] / steps,
          "idle_share": max(0.0, 1.0 - got["busy_ms"] / wall_ms), **got,
          "device": sps.device_info()}


def table(rows: List[Dict[str, Any]]) -> str:
  out = ["| algo | minibatch | wall ms / SGD phase | ms / step | busy ms / step | idle | kernels / step |",
         "|---|---|---|---|---|---|---|"]
  for r in rows:
    name = r["algo"] + (" (Pallas core)" if r.get("mhsa_pallas") else "")
    out.append(f"| {name} | {r['minibatch_size']} | {r['wall_ms']:.2f} | "
               f"{r['wall_ms_per_step']:.3f} | {r['busy_ms_per_step']:.3f} | "
               f"{100 * r['idle_share']:.0f}% | {r['kernels_per_step']:.0f} |")
  for r in rows:
    out += ["", f"{r['algo']}{' (Pallas core)' if r.get('mhsa_pallas') else ''}: top ops by device time ({r['source']}), per SGD phase",
            "| op | ms | count | share of busy |", "|---|---|---|---|"]
    for o in r["top_ops"]:
      share = "n/a" if o["share"] is None else f"{100 * o['share']:.1f}%"
      out.append(f"| `{o['op'][:70]}` | {o['ms']:.3f} | {o['count']:.0f} | {share} |")
  return "\n".join(out)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
  p.add_argument("--algos", nargs="+", default=["mhsa-cl-ppo", "ppo"],
                 choices=["ppo", "mhsa-ppo", "cl-ppo", "mhsa-cl-ppo"])
  p.add_argument("--num-envs", type=int, default=None,
                 help="envs per update (default 4096 on GPU, 64 on CPU)")
  p.add_argument("--calls", type=int, default=3, help="traced SGD phases per variant")
  p.add_argument("--env", default="UnderactuatedHandCubeFlip",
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
  import jax  # pylint: disable=import-outside-toplevel
  num_envs = args.num_envs or (4096 if jax.default_backend() == "gpu" else 64)
  from mhsa_clppo.training import pallas_attention  # pylint: disable=import-outside-toplevel
  if args.pallas_config:
    pallas_attention.BLOCK, pallas_attention.NUM_WARPS, pallas_attention.ROWS = args.pallas_config
  rows = []
  for algo in args.algos:
    variants = [(True, False)]
    if algo.startswith("mhsa"):
      variants += [(False, False)] * args.autodiff + [(True, True)] * args.pallas
    for fused, pallas in variants:
      row = profile(algo, num_envs, args.calls, fused, args.env, pallas)
      if pallas:
        row.update(block=pallas_attention.BLOCK, num_warps=pallas_attention.NUM_WARPS,
                   rows=pallas_attention.ROWS)
      print(json.dumps(row), flush=True)
      rows.append(row)
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps({"rows": rows}, indent=1))
  print(table(rows))
  return 0


if __name__ == "__main__":
  sys.exit(main())
