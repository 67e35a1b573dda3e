"""Where one update's SGD phase spends its time, read from a JAX profiler trace of
measure.sgd_phase (benchmarks/profile_sgd.py says what each field is).
"""

from __future__ import annotations

import collections
import glob
import statistics
import tempfile
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import jax
from jax.profiler import ProfileData

from mhsa_clppo.bench import measure, report
from mhsa_clppo.training import pallas_attention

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
            env_name: str = measure.ENV_NAME, pallas: bool = False) -> Dict[str, Any]:
  """One row: `calls` traced SGD phases of `algo` at `num_envs` envs."""
  ph = measure.sgd_phase(algo, num_envs, env_name, fused_grad=fused_grad, pallas=pallas)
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
          "device": measure.device_info()}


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


def run(algos: Sequence[str], num_envs: Optional[int], calls: int, env_name: str,
        autodiff: bool = False, pallas: bool = False,
        pallas_config: Optional[tuple] = None) -> List[Dict[str, Any]]:
  """The rows of every algo (MHSA ones also under plain autodiff / with the Pallas core when
  asked), each printed as a JSON line. num_envs None: 4096 on a GPU, 64 on a CPU;
  pallas_config (block, num_warps, rows) replaces pallas_attention's for this process."""
  num_envs = num_envs or (4096 if jax.default_backend() == "gpu" else 64)
  if pallas_config:
    pallas_attention.BLOCK, pallas_attention.NUM_WARPS, pallas_attention.ROWS = pallas_config
  rows = []
  for algo in algos:
    variants = [(True, False)]
    if algo.startswith("mhsa"):
      variants += [(False, False)] * autodiff + [(True, True)] * pallas
    for fused, with_pallas in variants:
      row = profile(algo, num_envs, calls, fused, env_name, with_pallas)
      if with_pallas:
        row.update(block=pallas_attention.BLOCK, num_warps=pallas_attention.NUM_WARPS,
                   rows=pallas_attention.ROWS)
      report.emit(row)
      rows.append(row)
  return rows
