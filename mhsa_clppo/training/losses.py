"""GAE and the PPO-Clip / Smooth-L1 losses (the paper's section 1.1, Table 3)."""

from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp


def compute_gae(rewards: jax.Array, values: jax.Array, next_values: jax.Array,
                terminations: jax.Array, dones: jax.Array, gamma: float,
                lam: float) -> Tuple[jax.Array, jax.Array]:
  """Generalised advantage estimates by a reverse lax.scan over time.

  All inputs are [T, B]. `next_values` is V(s_{t+1}) of the state that step t really reached
  (before any auto-reset), so a time-limit truncation bootstraps from it; `terminations` (success,
  drop, blow-up) cut the bootstrap; `dones` (terminations or truncations) cut the recursion at
  the episode boundary. Returns (advantages [T, B], returns = advantages + values [T, B]).
  """
  deltas = rewards + gamma * (1.0 - terminations) * next_values - values

  def backward(acc, xs):
    delta, done = xs
    acc = delta + gamma * lam * (1.0 - done) * acc
    return acc, acc

  _, adv = jax.lax.scan(backward, jnp.zeros_like(values[0]), (deltas, dones), reverse=True)
  return adv, adv + values


def ppo_policy_loss(logp: jax.Array, logp_old: jax.Array, advantages: jax.Array,
                    clip_eps: float) -> Tuple[jax.Array, jax.Array]:
  """-E[min(rho A, clip(rho, 1-eps, 1+eps) A)]; also returns the fraction of clipped ratios."""
  ratio = jnp.exp(logp - logp_old)
  unclipped = ratio * advantages
  clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
  clip_frac = jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32))
  return -jnp.mean(jnp.minimum(unclipped, clipped)), clip_frac


def smooth_l1(pred: jax.Array, target: jax.Array, beta: float = 1.0) -> jax.Array:
  """Mean Smooth-L1 (Huber with delta=beta, divided by beta, as torch.nn.SmoothL1Loss)."""
  diff = jnp.abs(pred - target)
  return jnp.mean(jnp.where(diff < beta, 0.5 * diff * diff / beta, diff - 0.5 * beta))
