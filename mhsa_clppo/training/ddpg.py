"""DDPG baseline (the paper's Table 4 first row), on-device in the same style as ppo.py.

One update = rollout of T steps of B envs with Gaussian exploration noise (acting.rollout) ->
insert the B*T transitions into a circular replay buffer that lives on the device -> G gradient
steps on uniformly sampled minibatches (critic: TD target from target networks; actor: maximise
Q(s, mu(s))) -> Polyak update of the target networks. No curriculum (fixed 0.9 target).

Hyperparameters (the paper gives none): Lillicrap et al. 2016 ("Continuous control with deep
reinforcement learning") for lr_actor 1e-4, lr_critic 1e-3, gamma 0.99; Fujimoto et al. 2018
(TD3 paper's "our DDPG") for Gaussian exploration noise 0.1, tau 0.005 and minibatch 256.
Networks have the PPO rows' sizes: actor FC 256 ReLU -> Tanh 12; critic Q(s, a) FC 128 ReLU ->
FC 256 ReLU -> 1. With thousands of envs, `grad_steps` gradient steps follow each rollout
(default: one per 64 transitions collected, i.e. replay ratio 1/64 at batch 256 = 4 samples of
each transition on average); documented in `default_config`.
"""

from __future__ import annotations

import functools
from typing import Any, Dict, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import optax
from brax.envs.base import Env, State
from flax import struct

from mhsa_clppo import config as config_lib, envs
from mhsa_clppo.training import acting, curriculum as cl, networks, ppo

summarize = acting.summarize


# DDPG has no curriculum: the fixed final criterion (cl.update returns at once when disabled).
CURRICULUM_OFF = dict(enabled=False, window=1.0, advance_threshold=1.0, min_phase_episodes=0.0,
                      ramp_episodes=1.0, final=1.0)


def default_config(algo: str = "ddpg", env_name: str = envs.DEFAULT_ENV) -> ml_collections.ConfigDict:
  if algo != "ddpg":
    raise ValueError(f"ddpg.default_config got algo {algo!r}")
  c = ml_collections.ConfigDict()
  c.algo = "ddpg"
  c.use_cl = False
  c.env_name = env_name
  c.env = envs.get_default_config(env_name)
  c.seed = 0
  c.num_envs = 64
  c.unroll_length = 32
  c.lr_actor = 1e-4
  c.lr_critic = 1e-3
  c.gamma = 0.99
  c.tau = 0.005
  c.batch_size = 256
  c.exploration_noise = 0.1
  c.buffer_size = 100_000
  c.learning_starts = 10_000     # transitions in the buffer before gradient steps begin
  c.grad_steps = 32              # per update; num_envs*unroll/grad_steps transitions per step
  c.hidden = 256
  c.max_grad_norm = 10.0
  c.total_steps = 1_000_000
  c.updates_per_call = 5
  c.checkpoint_every = 50
  c.num_devices = 1               # >1: shard the env batch over that many local devices
  return c


# Every numeric setting's valid range (as ppo.RANGES).
RANGES = {
    **ppo.COMMON_RANGES,
    **dict.fromkeys(("batch_size", "buffer_size", "grad_steps"), ppo.COUNT),
    **dict.fromkeys(("exploration_noise", "learning_starts"), ppo.NONNEG),
    "tau": ppo.RATE,
}


def validate(c: ml_collections.ConfigDict) -> None:
  """Raises ValueError with a one-line reason for settings the trainer can't run."""
  config_lib.check_ranges(c, RANGES)
  if c.buffer_size < c.num_envs * c.unroll_length:
    raise ValueError(f"buffer_size ({c.buffer_size}) must hold one rollout "
                     f"({c.num_envs * c.unroll_length} transitions)")


class DetActor(nn.Module):
  """Deterministic policy mu(s) in [-1, 1]^A."""
  action_size: int = 12
  hidden: int = 256

  @nn.compact
  def __call__(self, s):
    x = nn.relu(nn.Dense(self.hidden)(s))
    return jnp.tanh(nn.Dense(self.action_size)(x))


class QCritic(nn.Module):
  @nn.compact
  def __call__(self, s, a):
    x = jnp.concatenate([s, a], -1)
    x = nn.relu(nn.Dense(128)(x))
    x = nn.relu(nn.Dense(256)(x))
    return nn.Dense(1)(x)[..., 0]


@struct.dataclass
class Replay:
  """Circular buffer on the device: obs/next_obs [N, n_obs], action [N, 12], reward/term [N]."""
  obs: jax.Array
  action: jax.Array
  reward: jax.Array
  next_obs: jax.Array
  termination: jax.Array
  pos: jax.Array    # [] int32, next write index
  size: jax.Array   # [] int32, filled entries


@struct.dataclass
class DDPGState:
  actor_params: Any
  critic_params: Any
  target_actor: Any
  target_critic: Any
  actor_opt: Any
  critic_opt: Any
  normalizer: networks.NormalizerState
  curriculum: cl.CurriculumState
  env_state: State
  episode: acting.EpisodeAcc
  replay: Replay
  rng: jax.Array
  update: jax.Array


# The static parts (cfg, env, actor, critic, two optimisers, mesh) are the PPO agent's fields;
# ppo.Agent's curriculum_kwargs is simply never used here.
DDPGAgent = ppo.Agent


def make_agent(cfg: ml_collections.ConfigDict, env: Env | None = None, mesh: Any = None) -> DDPGAgent:
  validate(cfg)
  base = env if env is not None else envs.load(cfg.env_name, config=cfg.env)
  tx = lambda lr: optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr))
  if mesh is not None and cfg.num_envs % mesh.size:
    raise ValueError(f"num_envs ({cfg.num_envs}) must be divisible by the {mesh.size} devices")
  return DDPGAgent(ml_collections.FrozenConfigDict(cfg), acting.wrap_env(base, base.config.episode_length, cfg.num_envs),
                   DetActor(base.action_size, cfg.hidden), QCritic(), tx(cfg.lr_actor),
                   tx(cfg.lr_critic), mesh)


def _init_state(agent: DDPGAgent, key: jax.Array) -> DDPGState:
  cfg = agent.cfg
  k_a, k_c, k_env, key = jax.random.split(key, 4)
  obs_n, act_n = agent.env.observation_size, agent.env.action_size
  actor_params = agent.actor.init(k_a, jnp.zeros((1, obs_n)))
  critic_params = agent.critic.init(k_c, jnp.zeros((1, obs_n)), jnp.zeros((1, act_n)))
  env_state = acting.placeholder_env_batch(agent.env, k_env, cfg.num_envs, agent.mesh)
  n = cfg.buffer_size
  replay = Replay(jnp.zeros((n, obs_n)), jnp.zeros((n, act_n)), jnp.zeros(n), jnp.zeros((n, obs_n)),
                  jnp.zeros(n), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
  return acting.place(DDPGState(
      actor_params, critic_params, actor_params, critic_params,
      agent.actor_tx.init(actor_params), agent.critic_tx.init(critic_params),
      networks.normalizer_init(obs_n), cl.init(False, agent.final_target), env_state,
      acting.episode_acc_init(cfg.num_envs), replay, key, jnp.zeros((), jnp.int32)),
      agent.mesh, cfg.num_envs)


def replay_insert(rb: Replay, batch: Dict[str, jax.Array]) -> Replay:
  """Writes M transitions ([M, ...] each) at pos, wrapping around."""
  m = batch["reward"].shape[0]
  cap = rb.reward.shape[0]
  idx = (rb.pos + jnp.arange(m)) % cap
  rb = rb.replace(**{k: getattr(rb, k).at[idx].set(v) for k, v in batch.items()})
  return rb.replace(pos=(rb.pos + m) % cap, size=jnp.minimum(rb.size + m, cap))


def make_policy(agent: DDPGAgent, params, deterministic: bool = False) -> acting.Policy:
  """policy(obs [B, n_obs], key) -> (action [B, 12], {}): mu(s), plus Gaussian exploration noise
  unless deterministic. params: a DDPGState or networks.PolicyParams."""
  def policy(obs, key):
    a = agent.actor.apply(params.actor_params, networks.normalize(params.normalizer, obs))
    if deterministic:
      return a, {}
    return jnp.clip(a + agent.cfg.exploration_noise * jax.random.normal(key, a.shape), -1, 1), {}
  return policy


def _grad_step(agent: DDPGAgent, rb: Replay, norm: networks.NormalizerState, carry, key):
  """One critic + actor step on a minibatch sampled from rb; carry = networks and optimisers."""
  actor_p, critic_p, t_actor, t_critic, a_opt, c_opt = carry
  cfg = agent.cfg
  idx = jax.random.randint(key, (cfg.batch_size,), 0, jnp.maximum(rb.size, 1))
  s, a = networks.normalize(norm, rb.obs[idx]), rb.action[idx]
  s2 = networks.normalize(norm, rb.next_obs[idx])
  q_next = agent.critic.apply(t_critic, s2, agent.actor.apply(t_actor, s2))
  y = jax.lax.stop_gradient(rb.reward[idx] + cfg.gamma * (1.0 - rb.termination[idx]) * q_next)

  def critic_loss(p):
    return jnp.mean((agent.critic.apply(p, s, a) - y) ** 2)

  def actor_loss(p):
    return -jnp.mean(agent.critic.apply(critic_p, s, agent.actor.apply(p, s)))

  c_loss, c_g = jax.value_and_grad(critic_loss)(critic_p)
  a_loss, a_g = jax.value_and_grad(actor_loss)(actor_p)
  c_up, c_opt = agent.critic_tx.update(c_g, c_opt, critic_p)
  a_up, a_opt = agent.actor_tx.update(a_g, a_opt, actor_p)
  critic_p = optax.apply_updates(critic_p, c_up)
  actor_p = optax.apply_updates(actor_p, a_up)
  t_actor = optax.incremental_update(actor_p, t_actor, cfg.tau)
  t_critic = optax.incremental_update(critic_p, t_critic, cfg.tau)
  return (actor_p, critic_p, t_actor, t_critic, a_opt, c_opt), dict(
      critic_loss=c_loss, actor_loss=a_loss, q_mean=jnp.mean(y))


def update(agent: DDPGAgent, state: DDPGState) -> Tuple[DDPGState, Dict[str, jax.Array]]:
  cfg = agent.cfg
  key, k_roll, k_reset, k_sgd = jax.random.split(state.rng, 4)
  reset_state = acting.constrain_batch(agent.env.reset(jax.random.split(k_reset, cfg.num_envs)),
                                       agent.mesh, cfg.num_envs)
  first = jnp.broadcast_to(state.update == 0, (cfg.num_envs,))
  env_state = acting.swap_in_resets(state.env_state, reset_state, first)
  env_state, curric, ep, traj, stats = acting.rollout(
      agent.env, make_policy(agent, state), env_state, reset_state, state.curriculum,
      state.episode, k_roll, cfg.unroll_length, CURRICULUM_OFF)
  normalizer = networks.normalizer_update(state.normalizer, traj.obs)
  n = agent.steps_per_update
  flat = lambda x: x.reshape((n,) + x.shape[2:])
  rb = replay_insert(state.replay, dict(obs=flat(traj.obs), action=flat(traj.action),
                                        reward=flat(traj.reward), next_obs=flat(traj.next_obs),
                                        termination=flat(traj.termination)))
  # The buffer and normaliser are read-only here: closed over, not carried (nor selected below).
  carry = (state.actor_params, state.critic_params, state.target_actor, state.target_critic,
           state.actor_opt, state.critic_opt)
  new_carry, sgd = jax.lax.scan(functools.partial(_grad_step, agent, rb, normalizer), carry,
                                jax.random.split(k_sgd, cfg.grad_steps))
  # Before learning_starts transitions, keep collecting without learning (random-ish policy).
  learn = rb.size >= cfg.learning_starts
  carry = jax.tree.map(lambda new, old: jnp.where(learn, new, old), new_carry, carry)
  actor_p, critic_p, t_actor, t_critic, a_opt, c_opt = carry
  new_state = DDPGState(actor_p, critic_p, t_actor, t_critic, a_opt, c_opt, normalizer, curric,
                        env_state, ep, rb, key, state.update + 1)
  stats["steps"] = jnp.asarray(n, jnp.float32)
  metrics = {**{f"sum/{k}": v for k, v in stats.items()}, **jax.tree.map(jnp.mean, sgd),
             "phase": curric.phase, "align_target": curric.target,
             "replay_size": rb.size.astype(jnp.float32)}
  return new_state, metrics


init_state, train_chunk, init_state_seeds, train_chunk_seeds = acting.jit_entry_points(
    _init_state, update)
