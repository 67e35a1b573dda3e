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
  """Multi-head self-attention over the feature dimensions of a state vector."""
  num_heads: int = 3
  head_dim: int = 16

  @nn.compact
  def __call__(self, s: jax.Array) -> jax.Array:
    """s: [..., n] -> [..., n]; sows attention weights [..., heads, n(query), n(key)]."""
    n, h, d = s.shape[-1], self.num_heads, self.head_dim
    model_dim = h * d
    w = self.param("embed_w", nn.initializers.normal(1.0), (n, model_dim))
    b = self.param("embed_b", nn.initializers.normal(0.1), (n, model_dim))
    tokens = s[..., None] * w + b                                   # [..., n, h*d]
    q = nn.DenseGeneral((h, d), name="query")(tokens)               # [..., n, h, d]
    k = nn.DenseGeneral((h, d), name="key")(tokens)
    v = nn.DenseGeneral((h, d), name="value")(tokens)
    logits = jnp.einsum("...qhd,...khd->...hqk", q, k) / jnp.sqrt(d)
    alpha = jax.nn.softmax(logits, axis=-1)                         # [..., h, n, n]
    self.sow("intermediates", "attention", alpha)
    z = jnp.einsum("...hqk,...khd->...qhd", alpha, v)               # [..., n, h, d]
    out = nn.DenseGeneral(model_dim, axis=(-2, -1), name="out")(z)  # W^O: [..., n, h*d]
    # Back to one value per state dimension; zero init so the layer starts as identity.
    y = nn.Dense(1, kernel_init=nn.initializers.zeros, name="to_state")(out)[..., 0]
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
