"""The MHSA layer's per-sample core as two Pallas kernels (forward, backward): one pass each.

Same values as `networks.factored_attention` / `networks.fused_attention`:
  y_i = sum_h sum_j alpha[h, i, j] (s_j a[h, j] + b[h, j]),
  alpha[h, i] = softmax_j(s_i s_j P1 + s_i P2 + s_j P3 + P4)[h, i],
for s [B, n] and P1..P4 [h, n, n], a, b [h, n] (parameter-only products, made outside).

Why a kernel: a profile of the SGD phase on an H200 found it device-bound (93% busy) at 0.525 ms of
kernels per SGD step against PPO's 0.170 ms, and the 0.7x target (MHSA-CL-PPO training on MuJoCo
Warp at >= 0.7x the env-only steps/s) needs that phase ~1.6x faster. Under XLA the [h, n, n, B]
work of the backward pass is spread over several fusions that each recompute or reread it. Here one
program owns BLOCK samples of one head and ROWS of its 27 query rows, keeps every [n, BLOCK] row in
registers and loops over its query rows, so each number of the [h, n, n, B] tensor is made once per
pass and never touches memory. The batch is the minor axis (one lane per sample, as in
`networks._fused_fwd`); the 27 tokens are padded to 32 because Triton's tensors have power-of-two
sizes, the padded keys given logit -1e30 so their weight is 0.

The grid is (B / BLOCK, h, ceil(27 / ROWS)). With every row in one program (ROWS 32, the kernel's
first layout) there were too few warps to hide latency and the kernels lost to XLA; split over 7
row chunks with 2 warps per 32 samples (32x2x4, the default) the SGD phase of an update at 4,096
envs took 48.9 ms against XLA's 76.6 ms in the same profile (an H100), and MHSA-CL-PPO training on
MuJoCo Warp ran at 0.70x the env-only rate (0.62x with XLA's layer). It is the trainer's default on
one GPU for observations of at most N floats (`ppo.uses_pallas`).

Lowered with Pallas's Triton backend on a GPU; elsewhere run by Pallas's interpreter (correct
but slow: for the tests). The batch's sums for the parameter cotangents are written per
(block, head, row chunk) and summed by XLA afterwards ([B / BLOCK, h, 4, 32, 32], small), as are
the per-chunk parts of ds through the keys ([h * chunks, 32, B]).
"""

from __future__ import annotations

import functools
from typing import Tuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

N = 32          # tokens padded to a power of two
NEG = -1e30     # logit of a padded key: exp(NEG - max) == 0 in float32
# Samples per program and Triton warps per program (a power of two each); benchmarks/
# mhsa_layer.py --pallas-configs and profile_sgd.py --pallas-config sweep them with ROWS. In the
# scanned SGD phase on an H100 (ms per phase): 32x2x4 48.9, 32x1x2 51.9, 64x2x4 51.9,
# 32x1x4 54.4, 128x4x4 54.3, 16x1x4 54.8, 32x1x8 62.2; XLA's layer 76.6-78.1.
BLOCK = 32
NUM_WARPS = 2
# Query rows per program (a power of two). 32: one program loops over all 27 rows of a head, so
# the grid has only B / BLOCK x h programs (768 warps at B = 8,192: ~6 per H100 SM, too few to
# hide latency; that kernel lost to XLA's fusions). 4 splits a head's rows over 7 programs (the
# backward pass then writes the key-side part of ds once per chunk and XLA sums those partials;
# timings above and in benchmarks/results/gpu_h100_profile_sgd_rows.json).
ROWS = 4


def _params(interpret: bool, num_warps: int):
  if interpret:
    return {"interpret": True}
  from jax.experimental.pallas import triton as pltriton  # pylint: disable=import-outside-toplevel
  return {"compiler_params": pltriton.CompilerParams(num_warps=num_warps, num_stages=1)}


def _interpret() -> bool:
  return jax.default_backend() != "gpu"


def _row_count(n: int, rows: int) -> Tuple[int, int]:
  """(chunks, rows looped per program): one chunk loops over the n real rows only; several
  cover ceil(n / rows) * rows rows, the padded ones with s = 0 and g = 0 (no contribution)."""
  chunks = -(-n // rows)
  return chunks, (n if chunks == 1 else rows)


def _logit_row(S, si, p_ref, k):
  """Logits of query row k of the block for every key: [N, BLOCK] (keys along the rows, samples
  along lanes)."""
  col = lambda x: p_ref[x, k, :][:, None]
  return si[None, :] * (S * col(0) + col(1)) + (S * col(2) + col(3))


def _fwd_kernel(rows, st_ref, q_ref, p_ref, v_ref, z_ref, *lse_ref):
  """One (block, head, row chunk): z[k] = sum_j alpha[k, j] vals_j for its query rows; lse[k]
  if asked."""
  S = st_ref[...]                                                  # [N, BLOCK]
  vals = S * v_ref[0, :][:, None] + v_ref[1, :][:, None]           # [N, BLOCK]
  for k in range(rows):
    logit = _logit_row(S, q_ref[k, :], p_ref, k)
    m = jnp.max(logit, axis=0)                                     # [BLOCK]
    e = jnp.exp(logit - m[None, :])
    l = jnp.sum(e, axis=0)
    z_ref[k, :] = jnp.sum(e * vals, axis=0) / l
    if lse_ref:
      lse_ref[0][k, :] = m + jnp.log(l)


def _bwd_kernel(rows, st_ref, q_ref, gt_ref, lse_ref, z_ref, p_ref, v_ref,
                dsk_ref, dsq_ref, dp_ref, dv_ref):
  """One (block, head, row chunk): ds through the keys [N, BLOCK] and through its query rows
  [rows, BLOCK], and the block's sums dP [4, rows, N], dV [2, N] (the formulas of
  `networks._fused_bwd`, one query row at a time)."""
  S = st_ref[...]
  vals = S * v_ref[0, :][:, None] + v_ref[1, :][:, None]
  dvals = jnp.zeros_like(S)        # sum_i ga            [N(j), BLOCK]
  dsk = jnp.zeros_like(S)          # ds through s_j
  for k in range(rows):
    si = q_ref[k, :]
    alpha = jnp.exp(_logit_row(S, si, p_ref, k) - lse_ref[k, :][None, :])
    ga = alpha * gt_ref[k, :][None, :]
    dvals = dvals + ga
    dl = ga * (vals - z_ref[k, :][None, :])                        # d loss / d logit[i, j]
    col = lambda x: p_ref[x, k, :][:, None]
    dsq_ref[k, :] = jnp.sum(dl * (S * col(0) + col(1)), axis=0)    # by s_i   [BLOCK]
    dsk = dsk + dl * (si[None, :] * col(0) + col(2))
    dls = dl * si[None, :]
    dp_ref[0, k, :] = jnp.sum(dls * S, axis=1)                     # [N(j)]
    dp_ref[1, k, :] = jnp.sum(dls, axis=1)
    dp_ref[2, k, :] = jnp.sum(dl * S, axis=1)
    dp_ref[3, k, :] = jnp.sum(dl, axis=1)
  dsk_ref[...] = dsk + dvals * v_ref[0, :][:, None]
  dv_ref[0, :] = jnp.sum(dvals * S, axis=1)
  dv_ref[1, :] = jnp.sum(dvals, axis=1)


def _pad(s, p1, p2, p3, p4, a_v, b_v, block):
  """s [B, n] -> st [N, Bp] (batch minor, zero padded); P [h, 4, N, N]; V [h, 2, N]."""
  b, n = s.shape
  if n > N:
    raise ValueError(f"the Pallas MHSA core handles at most {N} tokens, got {n}")
  bp = -(-b // block) * block
  st = jnp.pad(s.T, ((0, N - n), (0, bp - b)))
  P = jnp.pad(jnp.stack([p1, p2, p3, p4], axis=1), ((0, 0), (0, 0), (0, N - n), (0, N - n)))
  P = P.at[:, 3, :, n:].set(NEG)
  V = jnp.pad(jnp.stack([a_v, b_v], axis=1), ((0, 0), (0, 0), (0, N - n)))
  return st, P, V


def _specs(block, rows):
  """BlockSpecs over the grid (sample block b, head h, row chunk c)."""
  keys = pl.BlockSpec((N, block), lambda b, h, c: (0, b))
  query = pl.BlockSpec((rows, block), lambda b, h, c: (c, b))
  head_rows = pl.BlockSpec((None, rows, block), lambda b, h, c: (h, c, b))
  p_spec = pl.BlockSpec((None, 4, rows, N), lambda b, h, c: (h, 0, c, 0))
  v_spec = pl.BlockSpec((None, 2, N), lambda b, h, c: (h, 0, 0))
  return keys, query, head_rows, p_spec, v_spec


def _forward(s, p1, p2, p3, p4, a_v, b_v, block, num_warps, rows, residuals):
  """-> y [B, n] and, if residuals, (st, P, V, z, lse) for the backward pass."""
  b, n = s.shape
  h = p1.shape[0]
  chunks, looped = _row_count(n, rows)
  st, P, V = _pad(s, p1, p2, p3, p4, a_v, b_v, block)
  bp = st.shape[1]
  keys, query, head_rows, p_spec, v_spec = _specs(block, rows)
  per_row = jax.ShapeDtypeStruct((h, N, bp), s.dtype)
  out = pl.pallas_call(
      functools.partial(_fwd_kernel, looped), grid=(bp // block, h, chunks),
      in_specs=[keys, query, p_spec, v_spec], out_specs=[head_rows] * (2 if residuals else 1),
      out_shape=[per_row] * (2 if residuals else 1), name="mhsa_core_fwd",
      **_params(_interpret(), num_warps))(st, st, P, V)
  z = out[0]
  y = jnp.sum(z[:, :n, :b], axis=0).T
  return y, ((st, P, V, z, out[1]) if residuals else None)


def pallas_attention(s, p1, p2, p3, p4, a_v, b_v, block: int | None = None,
                     num_warps: int | None = None, rows: int | None = None) -> jax.Array:
  """`networks.fused_attention`'s y [B, n] from Pallas kernels; s [B, n], p* [h, n, n], a_v,
  b_v [h, n]. block: samples per program, a power of two (default the module's BLOCK, read at
  trace time so a benchmark can sweep it); num_warps: Triton warps per program (NUM_WARPS);
  rows: query rows per program, a power of two (ROWS)."""
  block = BLOCK if block is None else int(block)
  rows = ROWS if rows is None else int(rows)
  for name, v in (("block", block), ("rows", rows)):
    if v <= 0 or v & (v - 1):
      raise ValueError(f"{name} must be a power of two, got {v}")
  return _core(s, p1, p2, p3, p4, a_v, b_v, block,
               NUM_WARPS if num_warps is None else int(num_warps), min(rows, N))


@functools.partial(jax.custom_vjp, nondiff_argnums=(7, 8, 9))
def _core(s, p1, p2, p3, p4, a_v, b_v, block, num_warps, rows):
  return _forward(s, p1, p2, p3, p4, a_v, b_v, block, num_warps, rows, residuals=False)[0]


def _vjp_fwd(s, p1, p2, p3, p4, a_v, b_v, block, num_warps, rows):
  return _forward(s, p1, p2, p3, p4, a_v, b_v, block, num_warps, rows, residuals=True)


def _vjp_bwd(block, num_warps, rows, res, g) -> Tuple[jax.Array, ...]:
  st, P, V, z, lse = res
  b, n = g.shape
  h, bp = z.shape[0], st.shape[1]
  nb = bp // block
  chunks, looped = _row_count(n, rows)
  gt = jnp.pad(g.T, ((0, N - n), (0, bp - b)))
  keys, query, head_rows, p_spec, v_spec = _specs(block, rows)
  dsk, dsq, dp, dv = pl.pallas_call(
      functools.partial(_bwd_kernel, looped), grid=(nb, h, chunks),
      in_specs=[keys, query, query, head_rows, head_rows, p_spec, v_spec],
      out_specs=[pl.BlockSpec((None, N, block), lambda b_, h_, c_: (h_ * chunks + c_, 0, b_)),
                 head_rows,
                 pl.BlockSpec((None, None, 4, rows, N), lambda b_, h_, c_: (b_, h_, 0, c_, 0)),
                 pl.BlockSpec((None, None, 2, N), lambda b_, h_, c_: (b_, h_ * chunks + c_, 0, 0))],
      out_shape=[jax.ShapeDtypeStruct((h * chunks, N, bp), g.dtype),
                 jax.ShapeDtypeStruct((h, N, bp), g.dtype),
                 jax.ShapeDtypeStruct((nb, h, 4, N, N), g.dtype),
                 jax.ShapeDtypeStruct((nb, h * chunks, 2, N), g.dtype)],
      name="mhsa_core_bwd", **_params(_interpret(), num_warps))(st, st, gt, lse, z, P, V)
  # Rows past n of dsq and dp may be unwritten (the last chunk's padding): sliced off first.
  ds = (jnp.sum(dsk[:, :n, :b], axis=0) + jnp.sum(dsq[:, :n, :b], axis=0)).T
  dp = jnp.sum(dp[:, :, :, :n, :n], axis=0)                        # [h, 4, n, n]
  dv = jnp.sum(dv[:, :, :, :n], axis=0).reshape(h, chunks, 2, n).sum(axis=1)   # [h, 2, n]
  return (ds, dp[:, 0], dp[:, 1], dp[:, 2], dp[:, 3], dv[:, 0], dv[:, 1])


_core.defvjp(_vjp_fwd, _vjp_bwd)
