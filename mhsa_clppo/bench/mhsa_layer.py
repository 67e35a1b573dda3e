"""The MHSA actor's pieces timed alone on one minibatch, per variant (benchmarks/mhsa_layer.py
says what each variant and measure is): rows of median microseconds, kernels in the compiled
program and matrix products in its jaxpr, and, for the cores that stand in for the fused one,
their distance from its values.
"""

from __future__ import annotations

import argparse
import re
import statistics
import time
from typing import Any, Callable, Dict, List, Sequence

import jax
import jax.numpy as jnp

from mhsa_clppo.bench import report
from mhsa_clppo.training import losses, networks
from mhsa_clppo.training import pallas_attention as pa

VARIANTS = ("mlp", "mhsa_fused", "mhsa_autodiff", "mhsa_pallas", "mhsa_saved", "mhsa_bf16")


def saved_attention():
  """An experiment, not the training path: `networks.fused_attention`'s values and cotangents,
  but the forward pass keeps alpha [h, n, n, B] (72 MB at B = 8,192) and the backward pass
  writes dl = dL/dlogits once (behind an optimisation barrier), so its reductions over i, over j
  and over the batch each read one buffer instead of recomputing exp(logits) inside their own
  fusions. On an H200 the XLA fusions holding the core took 0.28 ms of the 0.56 ms SGD step;
  at ~4 TB/s, one write and ~6 reads of 72 MB is ~0.1 ms. This variant tells
  whether that trade wins before the training path changes (the 0.7x target).
  """

  def fwd(s, p1, p2, p3, p4, a_v, b_v):
    st = s.T
    alpha = jax.nn.softmax(networks._logits_t(st, p1, p2, p3, p4), axis=2)   # [h, i, j, B]
    vals = st[None] * a_v[..., None] + b_v[..., None]                        # [h, j, B]
    z = jnp.sum(alpha * vals[:, None], axis=2)                               # [h, i, B]
    return jnp.sum(z, axis=0).T, (st, p1, p2, p3, a_v, vals, alpha, z)

  def bwd(res, g):
    return networks.core_cotangents(*res, g, hold_dl=True)

  core = jax.custom_vjp(lambda *x: fwd(*x)[0])
  core.defvjp(fwd, bwd)
  return core


def bf16_attention():
  """An experiment, not the training path: `networks.fused_attention` (its hand-written VJP
  included) on inputs cast to bfloat16, its output cast back to float32, so the per-sample
  [h, n, n, B] work runs in bfloat16 and the cotangents come back through the casts. The
  0.7x target needs the actor gradient ~1.6x faster inside the scan; this asks whether halving
  the core's number width buys that before anyone weighs what it does to learning.
  """
  fused = networks.fused_attention

  def core(*x):
    return fused(*(a.astype(jnp.bfloat16) for a in x)).astype(jnp.float32)
  return core


# Experiments that stand in for `networks.fused_attention` while their rows run (the actor rows
# too: MHSA looks fused_attention up when it is traced).
SWAPPED_CORES = {"mhsa_saved": saved_attention, "mhsa_bf16": bf16_attention}


def kernel_count(compiled) -> int:
  """Fusions and custom calls in the optimised HLO's entry computation (a proxy for launches)."""
  text = compiled.as_text()
  entry = text[text.find("ENTRY"):]
  return len(re.findall(r"=\s*\S+\s+(?:fusion|custom-call)\(", entry))


def _time(fn: Callable, args: tuple, repeats: int) -> Dict[str, Any]:
  compiled = jax.jit(fn).lower(*args).compile()
  jax.block_until_ready(compiled(*args))
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - t)
  eqns = jax.make_jaxpr(fn)(*args).jaxpr.eqns   # top level: a custom VJP's insides not counted
  return {"median_us": 1e6 * statistics.median(times), "kernels": kernel_count(compiled),
          "dot_generals": sum(e.primitive.name == "dot_general" for e in eqns)}


def parse_config(text: str) -> tuple:
  """'32x1' -> (block 32, num_warps 1, rows 32); '64x2x4' -> (64, 2, 4): samples per program,
  Triton warps, query rows per program (pallas_attention.ROWS); a clear error otherwise."""
  try:
    parts = [int(x) for x in text.lower().split("x")]
    if len(parts) not in (2, 3):
      raise ValueError
  except ValueError:
    raise argparse.ArgumentTypeError(
        f"expected BLOCKxWARPS or BLOCKxWARPSxROWS such as 32x1 or 64x2x4, got {text!r}") from None
  if any(v <= 0 or v & (v - 1) for v in parts):
    raise argparse.ArgumentTypeError(f"block, warps and rows must be powers of two, got {text!r}")
  return tuple(parts) + ((32,) if len(parts) == 2 else ())


def measure(variant: str, batch: int, repeats: int, seed: int = 0,
            pallas_config: tuple = (32, 1, 32)) -> List[Dict[str, Any]]:
  """Rows for one variant: actor_fwd, actor_grad and (MHSA variants) core_fwd, core_vjp."""
  if variant == "mhsa_pallas":   # read when the kernels are traced, i.e. by every jit below
    pa.BLOCK, pa.NUM_WARPS, pa.ROWS = pallas_config
  reference = networks.fused_attention   # what the Pallas and saved rows' max_err compare with
  if variant in SWAPPED_CORES:
    networks.fused_attention = SWAPPED_CORES[variant]()
    try:
      return _measure(variant, batch, repeats, seed, reference)
    finally:
      networks.fused_attention = reference
  return _measure(variant, batch, repeats, seed, reference)


def _measure(variant: str, batch: int, repeats: int, seed: int, reference) -> List[Dict[str, Any]]:
  pallas = variant == "mhsa_pallas"
  fused = variant == "mhsa_fused" or variant in SWAPPED_CORES   # the core is fused_attention
  k = jax.random.split(jax.random.PRNGKey(seed), 6)
  n, a = 27, 12
  actor = networks.Actor(action_size=a, use_mhsa=variant != "mlp",
                         mhsa_fused_grad=fused, mhsa_pallas=pallas)
  obs = jax.random.normal(k[0], (batch, n))
  params = actor.init(k[1], obs[:1])
  # Random, non-zero parameters: the zero-initialised to_state would make the layer trivial.
  leaves, tree = jax.tree.flatten(params)
  params = jax.tree.unflatten(tree, [0.1 * jax.random.normal(kk, x.shape) for kk, x in
                                     zip(jax.random.split(k[2], len(leaves)), leaves)])
  action = jax.random.normal(k[3], (batch, a))
  old_logp = jax.random.normal(k[4], (batch,))
  adv = jax.random.normal(k[5], (batch,))

  def loss(p, o):
    mean, std = actor.apply(p, o)
    logp = networks.gaussian_log_prob(action, mean, std)
    return losses.ppo_policy_loss(logp, old_logp, adv, 0.15)[0]

  work = {"actor_fwd": (lambda p, o: actor.apply(p, o), (params, obs)),
          "actor_grad": (jax.value_and_grad(loss), (params, obs))}
  if variant != "mlp":
    h = 3
    # SWAPPED_CORES' variants: networks.fused_attention is their core while this runs.
    core = (networks.fused_attention if fused else pa.pallas_attention if pallas
            else lambda *x: networks.factored_attention(*x)[0])
    kc = jax.random.split(k[2], 6)
    pn = [jax.random.normal(kc[i], (h, n, n)) for i in range(4)]
    av, bv = (jax.random.normal(kc[4], (h, n)), jax.random.normal(kc[5], (h, n)))
    core_args = (obs, *pn, av, bv)

    def vjp_of(fn):
      def core_vjp(*x):
        y, pull = jax.vjp(fn, *x)
        return pull(jnp.sin(y))   # a cotangent that differs per entry
      return core_vjp
    core_vjp = vjp_of(core)

    work["core_fwd"] = (core, core_args)
    work["core_vjp"] = (core_vjp, core_args)
  rows = []
  for name, (fn, args) in work.items():
    r = _time(fn, args, repeats)
    row = {"variant": variant, "measure": name, "batch": batch, **r,
           "ns_per_sample": 1e3 * r["median_us"] / batch}
    if pallas:
      row.update(block=pa.BLOCK, num_warps=pa.NUM_WARPS, rows=pa.ROWS)
    if pallas or variant in SWAPPED_CORES:
      ref = {"core_fwd": reference, "core_vjp": vjp_of(reference)}.get(name)
      if ref is not None:
        pairs = list(zip(jax.tree.leaves(jax.jit(fn)(*args)), jax.tree.leaves(jax.jit(ref)(*args))))
        row["max_err"] = max(float(jnp.max(jnp.abs(a - b))) for a, b in pairs)
        # per output, relative to its largest entry (the parameter cotangents are batch sums)
        row["rel_err"] = max(float(jnp.max(jnp.abs(a - b)) / jnp.maximum(jnp.max(jnp.abs(b)), 1e-30))
                             for a, b in pairs)
    rows.append(row)
  return rows


def table(rows: List[Dict[str, Any]]) -> str:
  out = ["| variant | measure | batch | median us | ns / sample | kernels | dot_generals | max_err "
         "| rel_err |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
  name = lambda r: r["variant"] + (f" {r['block']}x{r['num_warps']}x{r.get('rows', 32)}"
                                   if "block" in r else "")
  err = lambda r, k="max_err": f"{r[k]:.1e}" if k in r else ""
  out += [f"| {name(r)} | {r['measure']} | {r['batch']:,} | {r['median_us']:,.1f} | "
          f"{r['ns_per_sample']:.2f} | {r['kernels']} | {r['dot_generals']} | {err(r)} | "
          f"{err(r, 'rel_err')} |" for r in rows]
  return "\n".join(out)


def run(variants: Sequence[str], batch: int, repeats: int, pallas_configs: Sequence[tuple],
        argv: Sequence[str]) -> Dict[str, Any]:
  """{"meta": the device and the command `argv`, "results": the rows of every variant (of
  mhsa_pallas one set per BLOCKxWARPSxROWS config)}, each row printed as a JSON line."""
  # The JSON is committed: its recorded command must not name this machine's folders.
  meta = {"backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
          "jax": jax.__version__, "argv": [report.portable(a) for a in argv]}
  rows = []
  for v in variants:
    for cfg in (pallas_configs if v == "mhsa_pallas" else [None]):
      for r in measure(v, batch, repeats, pallas_config=cfg or (32, 1, 32)):
        report.emit(r)
        rows.append(r)
  return {"meta": meta, "results": rows}
