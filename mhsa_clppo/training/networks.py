"""Policy and critic networks (the paper's Tables 1 and 2) and the observation normaliser.

Actor (MHSA variant): normalised state [.., 27] -> MHSA over the 27 state dimensions -> FC 256
ReLU -> mean head (Tanh, 12) and std head (Softplus, 12). Without MHSA the attention layer is
left out (PPO and CL-PPO rows of Table 4). Critic: normalised state -> FC 128 ReLU -> FC 256
ReLU -> 1.

The MHSA is real attention across the state's dimensions: each scalar feature s_i becomes a
token e_i = s_i * w_i + b_i (a learned per-feature embedding, [27, d]); h = 3 heads attend across
the 27 tokens; the heads are concatenated, projected by W^O and then back to one value per
token, so the layer maps (27) -> (27) as in Table 1. A residual connection (s + MHSA(s)) keeps
the layer near identity at initialisation. The attention weights [.., h, 27, 27] are sown as
`intermediates/attention` so analysis can read them (see `actor_attention`). The layer takes any
token count n: with the env's obs_history k the state has 27 k dimensions and as many tokens.
"""

from __future__ import annotations

from typing import Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from mhsa_clppo.training import pallas_attention


def _logits(s: jax.Array, p1, p2, p3, p4) -> jax.Array:
  """s [B, n], p* [h, n, n] -> logits [B, h, n(query i), n(key j)] of the factored form."""
  si = s[:, None, :, None]                                            # [B, 1, n, 1]
  sj = s[:, None, None, :]                                            # [B, 1, 1, n]
  return si * (sj * p1 + p2) + (sj * p3 + p4)


def factored_attention(s: jax.Array, p1, p2, p3, p4, a_v, b_v) -> Tuple[jax.Array, jax.Array]:
  """The factored layer without c and the residual; differentiated by plain autodiff.

  s [B, n], p1..p4 [h, n, n], a_v, b_v [h, n] -> (y [B, n], alpha [B, h, n, n]) with
  y_i = sum_h sum_j alpha[h, i, j] (s_j a_v[h, j] + b_v[h, j]).
  """
  alpha = jax.nn.softmax(_logits(s, p1, p2, p3, p4), axis=-1)
  vals = s[:, None, :] * a_v + b_v                                   # [B, h, n]
  # A multiply-and-sum that XLA can fuse with the softmax, not a batched [n, n] x [n] matvec.
  return jnp.sum(alpha * vals[:, :, None, :], axis=(1, 3)), alpha


def _logits_t(st: jax.Array, p1, p2, p3, p4) -> jax.Array:
  """st [n, B] (batch minor), p* [h, n, n] -> logits [h, n(query i), n(key j), B]."""
  si, sj = st[None, :, None, :], st[None, None, :, :]
  col = lambda p: p[..., None]
  return si * (sj * col(p1) + col(p2)) + (sj * col(p3) + col(p4))


# The per-sample core below works on the batch-minor layout [h, n, n, B]: every reduction over
# i or j then runs along a non-minor axis with the batch in the lanes (each thread owns samples
# and loops over 27 numbers), and the sums over the batch for the parameter cotangents are long
# row reductions. In the [B, h, n, n] layout the softmax's reductions run over a minor axis of
# 27, which the GPU does poorly: there the core took ~0.45 ms forward and ~1 ms forward +
# backward on 8,192 samples of an H100 (`benchmarks/mhsa_layer.py`), far above its
# arithmetic.
def _fused_fwd(s, p1, p2, p3, p4, a_v, b_v):
  """y [B, n] as factored_attention's, and what the backward pass needs: the inputs and two
  per-row statistics [h, n, B] (the logits' log-sum-exp, z = sum_j alpha vals); no [B, h, n, n]."""
  st = s.T                                                           # [n, B]
  logits = _logits_t(st, p1, p2, p3, p4)                             # [h, i, j, B]
  m = jnp.max(logits, axis=2)                                        # [h, i, B]
  e = jnp.exp(logits - m[:, :, None])
  l = jnp.sum(e, axis=2)
  vals = st[None] * a_v[..., None] + b_v[..., None]                  # [h, j, B]
  z = jnp.sum(e * vals[:, None], axis=2) / l                         # [h, i, B]
  lse = m + jnp.log(l)
  return jnp.sum(z, axis=0).T, (st, p1, p2, p3, p4, a_v, b_v, lse, z)


def _fused_bwd(res, g):
  """Cotangents of (s, p1..p4, a_v, b_v) from g = dL/dy [B, n], alpha recomputed elementwise."""
  st, p1, p2, p3, p4, a_v, b_v, lse, z = res
  alpha = jnp.exp(_logits_t(st, p1, p2, p3, p4) - lse[:, :, None])  # [h, i, j, B]
  vals = st[None] * a_v[..., None] + b_v[..., None]                  # [h, j, B]
  return core_cotangents(st, p1, p2, p3, a_v, vals, alpha, z, g)


def core_cotangents(st, p1, p2, p3, a_v, vals, alpha, z, g, hold_dl: bool = False):
  """The core's cotangents (s, p1..p4, a_v, b_v) from alpha [h, i, j, B], vals [h, j, B],
  z [h, i, B] and g = dL/dy [B, n].

  With ga = g_i alpha[h, i, j]: dvals[h, j] = sum_i ga; the softmax's backward gives
  dlogits = ga (vals_j - z_i) (as sum_j alpha vals = z); the logits' partial derivatives are
  s_j p1 + p2 (by s_i), s_i p1 + p3 (by s_j) and s_i s_j, s_i, s_j, 1 (by p1..p4).
  hold_dl: write dlogits to memory once (an optimisation barrier) so that XLA cannot fuse its
  recomputation into each reduction; only `benchmarks/mhsa_layer.py`'s mhsa_saved experiment
  (slower than without it: core VJP 1,060 vs 995 us on an H100).
  """
  si, sj = st[None, :, None, :], st[None, None, :, :]
  col = lambda p: p[..., None]
  ga = alpha * g.T[None, :, None, :]
  dvals = jnp.sum(ga, axis=1)                                        # [h, j, B]
  dl = ga * (vals[:, None] - z[:, :, None])                          # [h, i, j, B]
  if hold_dl:
    dl = jax.lax.optimization_barrier(dl)
  ds = (jnp.sum(dl * (sj * col(p1) + col(p2)), axis=(0, 2)) + jnp.sum(dl * (si * col(p1) + col(p3)), axis=(0, 1))
        + jnp.sum(dvals * col(a_v), axis=0))                         # [n, B]
  dls = dl * si
  return (ds.T, jnp.sum(dls * sj, axis=-1), jnp.sum(dls, axis=-1), jnp.sum(dl * sj, axis=-1),
          jnp.sum(dl, axis=-1), jnp.sum(dvals * st[None], axis=-1), jnp.sum(dvals, axis=-1))


@jax.custom_vjp
def fused_attention(s, p1, p2, p3, p4, a_v, b_v) -> jax.Array:
  """factored_attention's y [B, n] with a hand-written backward pass (custom VJP).

  Autodiff of the softmax keeps [B, h, n, n] float32 tensors (alpha and its products) between
  the passes and makes more in its backward pass: the SGD phase is memory-bound on them. Here
  the forward pass keeps only [n, B] and [h, n, B] arrays and the parameter tensors; the
  backward recomputes alpha from them elementwise, inside the expressions of its cotangents, so
  that XLA can fuse the [h, n, n, B] work into the reductions that consume it.
  """
  return _fused_fwd(s, p1, p2, p3, p4, a_v, b_v)[0]


fused_attention.defvjp(_fused_fwd, _fused_bwd)


class MHSA(nn.Module):
  """Multi-head self-attention over the feature dimensions of a state vector.

  Computed in a factored form that is exactly the textbook layer of the module docstring
  (tokens -> Q, K, V -> softmax -> W^O -> one value per token), reassociated. Every
  token is affine in its one scalar (e_i = s_i w_i + b_i), so its query, key and value are too:
  q_i = s_i Aq_i + Bq_i with Aq = w Wq, Bq = b Wq + bq ([n, h, d], parameters only). Hence
    logits[h, i, j] = (s_i s_j P1 + s_i P2 + s_j P3 + P4)[h, i, j] / sqrt(d),  P* = [h, n, n]
  and since W^O and the to-state projection are one affine map (per head: u_h [d], c []),
    y_i = c + sum_h sum_j alpha[h, i, j] (s_j a[h, j] + b[h, j]),  a, b = [h, n].
  Per sample this touches [h, n, n] numbers and no [n, h*d] tensor or tiny batched matmul; on
  an H100 it made the SGD phase of an MHSA-CL-PPO update 2.9x faster (benchmarks/). The
  parameters (names, shapes, initialisers) are those of the plain layer, which
  `tests/test_training.py` keeps as the reference it must match.

  fused_grad: the per-sample part (logits -> softmax -> y) gets its gradients from
  `fused_attention`'s hand-written VJP; False: plain autodiff of `factored_attention` (same
  values; the reference the tests hold it to). pallas: the core forward and backward from the
  Pallas kernels of `pallas_attention` instead (same values; wins over fused_grad). Parameter-only
  products (P*, a, b, c) stay under autodiff either way. The attention weights are computed only
  when `intermediates` is mutable.
  """
  num_heads: int = 3
  head_dim: int = 16
  fused_grad: bool = True
  pallas: bool = False

  @nn.compact
  def __call__(self, s: jax.Array) -> jax.Array:
    """s: [..., n] -> [..., n]; sows attention weights [..., heads, n(query), n(key)]."""
    n, h, d = s.shape[-1], self.num_heads, self.head_dim
    model_dim = h * d
    hi = jax.lax.Precision.HIGHEST   # parameter-only products: tiny, so keep them exact
    w = self.param("embed_w", nn.initializers.normal(1.0), (n, model_dim))
    b = self.param("embed_b", nn.initializers.normal(0.1), (n, model_dim))
    dense = lambda name: nn.DenseGeneral((h, d), name=name, precision=hi)
    out = nn.DenseGeneral(model_dim, axis=(-2, -1), name="out", precision=hi)
    # Zero init so the layer starts as the identity.
    to_state = nn.Dense(1, kernel_init=nn.initializers.zeros, name="to_state", precision=hi)

    # Parameter-only products, each projection applied once to its inputs stacked: on a GPU
    # every separate tiny product is a kernel launch in the forward pass and two more in the
    # backward. Batched, the actor's gradient has 27 dot_generals instead of 62 (its MLP alone
    # has 8; `benchmarks/mhsa_layer.py` counts them): on an H100 the MHSA SGD step took ~0.4 ms over PPO's per minibatch, far
    # more than its [B, 3, 27, 27] arithmetic, which is what launch latency would explain.
    def token_affine(name):
      """(A, B) [n, h, d] of projection `name`: proj(e_i) = s_i A_i + B_i."""
      r = dense(name)(jnp.stack([w, b, jnp.zeros_like(w)]))           # [3, n, h, d]
      return r[0] - r[2], r[1]

    aq, bq = token_affine("query")
    ak, bk = token_affine("key")
    av, bv = token_affine("value")
    eye = jnp.eye(h)[:, None, :, None]                                 # head mask [h, 1, h, 1]
    z = jnp.concatenate([jnp.zeros((1, h, d)), (eye * av[None]).reshape(-1, h, d),
                         (eye * bv[None]).reshape(-1, h, d)])          # [1 + 2 h n, h, d]
    gz = to_state(out(z))[..., 0]                                      # [1 + 2 h n]
    c = gz[0]
    a_v = gz[1:1 + h * n].reshape(h, n) - c                            # [h, n]
    b_v = gz[1 + h * n:].reshape(h, n) - c
    pairs = jnp.einsum("xihd,yjhd->xyhij", jnp.stack([aq, bq]), jnp.stack([ak, bk]),
                       precision=hi) / jnp.sqrt(d)                     # [2, 2, h, n, n]
    args = (s.reshape(-1, n), pairs[0, 0], pairs[0, 1], pairs[1, 0], pairs[1, 1], a_v, b_v)
    if self.pallas:
      y = pallas_attention.pallas_attention(*args)
    else:
      y = fused_attention(*args) if self.fused_grad else factored_attention(*args)[0]
    if self.is_mutable_collection("intermediates"):   # analysis only: training never builds it
      alpha = factored_attention(*args)[1]
      self.sow("intermediates", "attention", alpha.reshape(s.shape[:-1] + alpha.shape[1:]))
    return s + y.reshape(s.shape) + c


class Actor(nn.Module):
  """Diagonal Gaussian policy: returns (mean [.., A], std [.., A])."""
  action_size: int = 12
  hidden: int = 256
  use_mhsa: bool = True
  num_heads: int = 3
  head_dim: int = 16
  init_std: float = 0.6
  min_std: float = 1e-3
  # > 0: std capped there. The env clips actions to [-1, 1], so without a cap an entropy bonus
  # is maximised by an ever wider Gaussian at no cost in the env (measured: std -> about e^18).
  max_std: float = 0.0
  mhsa_fused_grad: bool = True    # MHSA.fused_grad: its hand-written VJP (False: plain autodiff)
  mhsa_pallas: bool = False       # MHSA.pallas: its core as Pallas kernels

  @nn.compact
  def __call__(self, s: jax.Array) -> Tuple[jax.Array, jax.Array]:
    x = (MHSA(self.num_heads, self.head_dim, fused_grad=self.mhsa_fused_grad,
              pallas=self.mhsa_pallas, name="mhsa")(s)
         if self.use_mhsa else s)
    x = nn.relu(nn.Dense(self.hidden, name="fc")(x))
    mean = jnp.tanh(nn.Dense(self.action_size, kernel_init=nn.initializers.orthogonal(0.01),
                             name="mean")(x))
    # softplus(bias) = init_std at initialisation.
    bias0 = jnp.log(jnp.expm1(self.init_std - self.min_std))
    std = jax.nn.softplus(nn.Dense(self.action_size, kernel_init=nn.initializers.orthogonal(0.01),
                                   bias_init=nn.initializers.constant(bias0), name="std")(x))
    std = std + self.min_std
    return mean, (jnp.minimum(std, self.max_std) if self.max_std > 0 else std)


class Critic(nn.Module):
  """State value: FC 128 ReLU -> FC 256 ReLU -> 1. Returns [..]."""

  @nn.compact
  def __call__(self, s: jax.Array) -> jax.Array:
    x = nn.relu(nn.Dense(128)(s))
    x = nn.relu(nn.Dense(256)(x))
    return nn.Dense(1)(x)[..., 0]


# --- Gaussian policy helpers ------------------------------------------------------------------
def gaussian_log_prob(action: jax.Array, mean: jax.Array, std: jax.Array) -> jax.Array:
  """log N(action; mean, std) summed over the last axis."""
  z = (action - mean) / std
  return jnp.sum(-0.5 * z * z - jnp.log(std) - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def gaussian_entropy(std: jax.Array) -> jax.Array:
  return jnp.sum(0.5 + 0.5 * jnp.log(2 * jnp.pi) + jnp.log(std), axis=-1)


# --- Observation normaliser (running mean / variance, on-device) -------------------------------
@struct.dataclass
class NormalizerState:
  mean: jax.Array     # [n]
  m2: jax.Array       # [n] sum of squared deviations (Welford / Chan parallel update)
  count: jax.Array    # [] float32


def normalizer_init(size: int) -> NormalizerState:
  return NormalizerState(jnp.zeros(size), jnp.zeros(size), jnp.zeros(()))


def normalizer_update(st: NormalizerState, x: jax.Array) -> NormalizerState:
  """Merge a batch x [..., size] into the running statistics (Chan et al.'s parallel form)."""
  x = x.reshape(-1, x.shape[-1])
  n = jnp.asarray(x.shape[0], jnp.float32)
  b_mean = x.mean(0)
  b_m2 = ((x - b_mean) ** 2).sum(0)
  tot = st.count + n
  delta = b_mean - st.mean
  mean = st.mean + delta * n / tot
  m2 = st.m2 + b_m2 + delta ** 2 * st.count * n / tot
  return NormalizerState(mean, m2, tot)


def normalize(st: NormalizerState, x: jax.Array, clip: float = 10.0) -> jax.Array:
  var = jnp.where(st.count > 1, st.m2 / jnp.maximum(st.count - 1, 1.0), 1.0)
  # Features that never vary (e.g. the drop flag early on) keep unit scale instead of blowing up.
  std = jnp.sqrt(jnp.maximum(var, 1e-6))
  return jnp.clip((x - st.mean) / std, -clip, clip)


def actor_attention(actor: Actor, params, s_norm: jax.Array) -> jax.Array:
  """Attention weights [..., heads, n, n] of an MHSA actor on normalised states s_norm [..., n]."""
  _, inter = actor.apply(params, s_norm, mutable=["intermediates"])
  return inter["intermediates"]["mhsa"]["attention"][0]


@struct.dataclass
class PolicyParams:
  """What acting needs and nothing else: actor params and the observation normaliser. The
  trainers' make_policy takes this or their whole learner state (same two fields)."""
  actor_params: dict
  normalizer: NormalizerState
