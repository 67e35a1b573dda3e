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
`intermediates/attention` so analysis can read them (see `actor_attention`).
"""

from __future__ import annotations

from typing import Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct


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
  an H100 it made the SGD phase of an MHSA-CL-PPO update 2.9x faster (benchmarks/, issue 6). The
  parameters (names, shapes, initialisers) are those of the plain layer, which
  `tests/test_training.py` keeps as the reference it must match.
  """
  num_heads: int = 3
  head_dim: int = 16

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

    def token_affine(name):
      """(A, B) [n, h, d] of projection `name`: proj(e_i) = s_i A_i + B_i."""
      f = dense(name)
      return f(w) - f(jnp.zeros_like(w)), f(b)

    aq, bq = token_affine("query")
    ak, bk = token_affine("key")
    av, bv = token_affine("value")
    g = lambda z: to_state(out(z))[..., 0]                             # [..., h, d] -> [...]
    c = g(jnp.zeros((h, d)))
    eye = jnp.eye(h)[:, None, :, None]                                 # head mask [h, 1, h, 1]
    a_v = (g(eye * av[None]) - c)                                      # [h, n]
    b_v = (g(eye * bv[None]) - c)
    pair = lambda x, y: jnp.einsum("ihd,jhd->hij", x, y, precision=hi) / jnp.sqrt(d)
    p1, p2, p3, p4 = pair(aq, ak), pair(aq, bk), pair(bq, ak), pair(bq, bk)
    si = s[..., None, :, None]                                          # [..., 1, n, 1]
    sj = s[..., None, None, :]                                          # [..., 1, 1, n]
    logits = si * (sj * p1 + p2) + (sj * p3 + p4)                      # [..., h, n, n]
    alpha = jax.nn.softmax(logits, axis=-1)
    self.sow("intermediates", "attention", alpha)
    vals = s[..., None, :] * a_v + b_v                                 # [..., h, n]
    # A multiply-and-sum that XLA can fuse with the softmax, not a batched [n, n] x [n] matvec.
    y = jnp.sum(alpha * vals[..., :, None, :], axis=(-3, -1)) + c
    return s + y


class Actor(nn.Module):
  """Diagonal Gaussian policy: returns (mean [.., A], std [.., A])."""
  action_size: int = 12
  hidden: int = 256
  use_mhsa: bool = True
  num_heads: int = 3
  head_dim: int = 16
  init_std: float = 0.6
  min_std: float = 1e-3

  @nn.compact
  def __call__(self, s: jax.Array) -> Tuple[jax.Array, jax.Array]:
    x = MHSA(self.num_heads, self.head_dim, name="mhsa")(s) if self.use_mhsa else s
    x = nn.relu(nn.Dense(self.hidden, name="fc")(x))
    mean = jnp.tanh(nn.Dense(self.action_size, kernel_init=nn.initializers.orthogonal(0.01),
                             name="mean")(x))
    # softplus(bias) = init_std at initialisation.
    bias0 = jnp.log(jnp.expm1(self.init_std - self.min_std))
    std = jax.nn.softplus(nn.Dense(self.action_size, kernel_init=nn.initializers.orthogonal(0.01),
                                   bias_init=nn.initializers.constant(bias0), name="std")(x))
    return mean, std + self.min_std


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
  mean: jax.Array     # [27]
  m2: jax.Array       # [27] sum of squared deviations (Welford / Chan parallel update)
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
  """Attention weights [..., heads, 27, 27] of an MHSA actor on normalised states s_norm [..., 27]."""
  _, inter = actor.apply(params, s_norm, mutable=["intermediates"])
  return inter["intermediates"]["mhsa"]["attention"][0]


@struct.dataclass
class PolicyParams:
  """What acting needs and nothing else: actor params and the observation normaliser. The
  trainers' make_policy takes this or their whole learner state (same two fields)."""
  actor_params: dict
  normalizer: NormalizerState
