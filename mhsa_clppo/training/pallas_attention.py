"""The MHSA layer's per-sample core as two Pallas kernels (forward, backward): one pass each.

Same values as `networks.factored_attention` / `networks.fused_attention`:
  y_i = sum_h sum_j alpha[h, i, j] (s_j a[h, j] + b[h, j]),
  alpha[h, i] = softmax_j(s_i s_j P1 + s_i P2 + s_j P3 + P4)[h, i],
for s [B, n] and P1..P4 [h, n, n], a, b [h, n] (parameter-only products, made outside).

Why a kernel: session 13's profile of the SGD phase on an H200 found it device-bound (93% busy)
at 0.525 ms of kernels per SGD step against PPO's 0.170 ms, and issue 13's 0.7x target needs that
phase ~1.6x faster. Under XLA the [h, n, n, B] work of the backward pass is spread over several
fusions that each recompute or reread it. Here one program owns BLOCK samples of one head, keeps
every [n, BLOCK] row in registers and loops over the 27 query rows, so each number of the
[h, n, n, B] tensor is made once per pass and never touches memory. The batch is the minor axis
(one lane per sample, as in `networks._fused_fwd`); the 27 tokens are padded to 32 because
Triton's tensors have power-of-two sizes, the padded keys given logit -1e30 so their weight is 0.

Lowered with Pallas's Triton backend on a GPU; elsewhere run by Pallas's interpreter (correct
but slow: for the tests). The batch's sums for the parameter cotangents are written per
(block, head) and summed by XLA afterwards ([B / BLOCK, h, 4, 32, 32], small).
"""

from __future__ import annotations

import functools
from typing import Tuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

N = 32          # tokens padded to a power of two
NEG = -1e30     # logit of a padded key: exp(NEG - max) == 0 in float32
BLOCK = 32      # samples per program; benchmarks/mhsa_layer.py --pallas-configs sweeps it
NUM_WARPS = 1


def _params(interpret: bool, num_warps: int):
  if interpret:
    return {"interpret": True}
  from jax.experimental.pallas import triton as pltriton  # pylint: disable=import-outside-toplevel
  return {"compiler_params": pltriton.CompilerParams(num_warps=num_warps, num_stages=1)}


def _interpret() -> bool:
  return jax.default_backend() != "gpu"


def _logit_row(S, si, p_ref, i):
  """Logits of query row i for every key: [N, BLOCK] (keys along the rows, samples along lanes)."""
  col = lambda k: p_ref[k, i, :][:, None]
  return si[None, :] * (S * col(0) + col(1)) + (S * col(2) + col(3))


def _fwd_kernel(n, st_ref, p_ref, v_ref, z_ref, *lse_ref):
  """One (block, head): z[i] = sum_j alpha[i, j] vals_j for the n query rows; lse[i] if asked."""
  S = st_ref[...]                                                  # [N, BLOCK]
  vals = S * v_ref[0, :][:, None] + v_ref[1, :][:, None]           # [N, BLOCK]
  for i in range(n):
    logit = _logit_row(S, st_ref[i, :], p_ref, i)
    m = jnp.max(logit, axis=0)                                     # [BLOCK]
    e = jnp.exp(logit - m[None, :])
    l = jnp.sum(e, axis=0)
    z_ref[i, :] = jnp.sum(e * vals, axis=0) / l
    if lse_ref:
      lse_ref[0][i, :] = m + jnp.log(l)


def _bwd_kernel(n, st_ref, gt_ref, lse_ref, z_ref, p_ref, v_ref, ds_ref, dp_ref, dv_ref):
  """One (block, head): this head's part of ds [N, BLOCK] and the block's sums dP [4, N, N],
  dV [2, N] (the formulas of `networks._fused_bwd`, one query row at a time)."""
  S = st_ref[...]
  vals = S * v_ref[0, :][:, None] + v_ref[1, :][:, None]
  rows = jax.lax.broadcasted_iota(jnp.int32, S.shape, 0)
  dvals = jnp.zeros_like(S)        # sum_i ga            [N(j), BLOCK]
  ds = jnp.zeros_like(S)           # ds through s_i and s_j
  for i in range(n):
    si = st_ref[i, :]
    alpha = jnp.exp(_logit_row(S, si, p_ref, i) - lse_ref[i, :][None, :])
    ga = alpha * gt_ref[i, :][None, :]
    dvals = dvals + ga
    dl = ga * (vals - z_ref[i, :][None, :])                        # d loss / d logit[i, j]
    col = lambda k: p_ref[k, i, :][:, None]
    dsi = jnp.sum(dl * (S * col(0) + col(1)), axis=0)              # by s_i   [BLOCK]
    ds = ds + dl * (si[None, :] * col(0) + col(2)) + jnp.where(rows == i, dsi[None, :], 0.0)
    dls = dl * si[None, :]
    dp_ref[0, i, :] = jnp.sum(dls * S, axis=1)                     # [N(j)]
    dp_ref[1, i, :] = jnp.sum(dls, axis=1)
    dp_ref[2, i, :] = jnp.sum(dl * S, axis=1)
    dp_ref[3, i, :] = jnp.sum(dl, axis=1)
  ds_ref[...] = ds + dvals * v_ref[0, :][:, None]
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


def _specs(block):
  data = pl.BlockSpec((N, block), lambda b, h: (0, b))
  per_head = pl.BlockSpec((None, N, block), lambda b, h: (h, 0, b))
  return (data, per_head, pl.BlockSpec((None, 4, N, N), lambda b, h: (h, 0, 0, 0)),
          pl.BlockSpec((None, 2, N), lambda b, h: (h, 0, 0)))


def _forward(s, p1, p2, p3, p4, a_v, b_v, block, num_warps, residuals):
  """-> y [B, n] and, if residuals, (st, P, V, z, lse) for the backward pass."""
  b, n = s.shape
  h = p1.shape[0]
  st, P, V = _pad(s, p1, p2, p3, p4, a_v, b_v, block)
  bp = st.shape[1]
  data, per_head, p_spec, v_spec = _specs(block)
  head_rows = jax.ShapeDtypeStruct((h, N, bp), s.dtype)
  out = pl.pallas_call(
      functools.partial(_fwd_kernel, n), grid=(bp // block, h),
      in_specs=[data, p_spec, v_spec], out_specs=[per_head] * (2 if residuals else 1),
      out_shape=[head_rows] * (2 if residuals else 1), name="mhsa_core_fwd",
      **_params(_interpret(), num_warps))(st, P, V)
  z = out[0]
  y = jnp.sum(z[:, :n, :b], axis=0).T
  return y, ((st, P, V, z, out[1]) if residuals else None)


def pallas_attention(s, p1, p2, p3, p4, a_v, b_v, block: int | None = None,
                     num_warps: int | None = None) -> jax.Array:
  """`networks.fused_attention`'s y [B, n] from Pallas kernels; s [B, n], p* [h, n, n], a_v,
  b_v [h, n]. block: samples per program, a power of two (default the module's BLOCK, read at
  trace time so a benchmark can sweep it); num_warps: Triton warps per program (NUM_WARPS)."""
  block = BLOCK if block is None else int(block)
  if block <= 0 or block & (block - 1):
    raise ValueError(f"block must be a power of two, got {block}")
  return _core(s, p1, p2, p3, p4, a_v, b_v, block, NUM_WARPS if num_warps is None else int(num_warps))


@functools.partial(jax.custom_vjp, nondiff_argnums=(7, 8))
def _core(s, p1, p2, p3, p4, a_v, b_v, block, num_warps):
  return _forward(s, p1, p2, p3, p4, a_v, b_v, block, num_warps, residuals=False)[0]


def _vjp_fwd(s, p1, p2, p3, p4, a_v, b_v, block, num_warps):
  return _forward(s, p1, p2, p3, p4, a_v, b_v, block, num_warps, residuals=True)


def _vjp_bwd(block, num_warps, res, g) -> Tuple[jax.Array, ...]:
  st, P, V, z, lse = res
  b, n = g.shape
  h, bp = z.shape[0], st.shape[1]
  nb = bp // block
  gt = jnp.pad(g.T, ((0, N - n), (0, bp - b)))
  data, per_head, p_spec, v_spec = _specs(block)
  ds, dp, dv = pl.pallas_call(
      functools.partial(_bwd_kernel, n), grid=(nb, h),
      in_specs=[data, data, per_head, per_head, p_spec, v_spec],
      out_specs=[per_head, pl.BlockSpec((None, None, 4, N, N), lambda b_, h_: (b_, h_, 0, 0, 0)),
                 pl.BlockSpec((None, None, 2, N), lambda b_, h_: (b_, h_, 0, 0))],
      out_shape=[jax.ShapeDtypeStruct((h, N, bp), g.dtype),
                 jax.ShapeDtypeStruct((nb, h, 4, N, N), g.dtype),
                 jax.ShapeDtypeStruct((nb, h, 2, N), g.dtype)],
      name="mhsa_core_bwd", **_params(_interpret(), num_warps))(st, gt, lse, z, P, V)
  ds = jnp.sum(ds, axis=0)[:n, :b].T
  dp = jnp.sum(dp[:, :, :, :n, :n], axis=0)                        # [h, 4, n, n]
  dv = jnp.sum(dv[:, :, :, :n], axis=0)                            # [h, 2, n]
  return (ds, dp[:, 0], dp[:, 1], dp[:, 2], dp[:, 3], dv[:, 0], dv[:, 1])


_core.defvjp(_vjp_fwd, _vjp_bwd)
