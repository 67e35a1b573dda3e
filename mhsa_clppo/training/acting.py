"""Batched rollouts on the device: lax.scan over T steps of the vmapped, episode-wrapped env.

The env is wrapped as Brax does it (VmapWrapper inside EpisodeWrapper), and auto-reset happens
here rather than in Brax's AutoResetWrapper: a fresh, re-randomised batch of reset states is
drawn once per rollout (1/T of the cost of resetting every step) and swapped in where an episode
ended, info included (Brax's wrapper keeps the old info). The curriculum target is written into
every env's `info[contract.TARGET]` before each step, so it can change mid-rollout without a
recompile, and the curriculum sees every episode that finishes, in parallel ones included.
Everything read from the env is a key of mhsa_clppo.envs.contract.

Policies have one signature, Brax's: policy(obs [B, n_obs], key) -> (action [B, n_act], extras),
extras a dict of [B] arrays (PPO's stochastic policy puts "log_prob" there; it lands in
Transition.extras).
"""

from __future__ import annotations

import copy
from typing import Any, Callable, Dict, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper
from flax import struct

from mhsa_clppo.envs import contract
from mhsa_clppo.training import curriculum as cl, distributed

Policy = Callable[[jax.Array, jax.Array], Tuple[jax.Array, Dict[str, jax.Array]]]


def wrap_env(env: Env, episode_length: int, batch_size: int | None = None) -> Env:
  """Batched env with a time limit: reset(keys [B, 2]) and step(state, actions [B, A]).

  batch_size: B, for envs that allocate per batch (MuJoCo Warp's shared contact buffers).
  """
  if batch_size is not None and hasattr(env, "set_batch_size"):
    env = copy.copy(env)  # the caller's env keeps its own batch size
    env.set_batch_size(batch_size)
  return EpisodeWrapper(VmapWrapper(env), episode_length, action_repeat=1)


@struct.dataclass
class Transition:
  """One rollout, time-major: obs [T, B, n_obs], action [T, B, 12], the rest [T, B]."""
  obs: jax.Array
  action: jax.Array
  extras: Dict[str, jax.Array]  # the policy's extras, e.g. "log_prob" [T, B]
  reward: jax.Array
  done: jax.Array         # termination or time limit: ends the GAE recursion
  termination: jax.Array  # success, drop or blow-up: no bootstrap
  next_obs: jax.Array     # the obs step t really reached (pre-reset), for bootstrapping
  # With rollout(privileged=True): the env's info["privileged"] [T, B, P] at obs and at next_obs.
  privileged: Any = None
  next_privileged: Any = None


@struct.dataclass
class EpisodeAcc:
  """Per-env running return and length of the current episode, [B] each."""
  ret: jax.Array
  length: jax.Array


def episode_acc_init(batch: int) -> EpisodeAcc:
  return EpisodeAcc(jnp.zeros(batch), jnp.zeros(batch))


def constrain_batch(tree: Any, mesh: Any, batch: int) -> Any:
  """Shards leaves whose leading axis is the env batch over mesh axis "batch"; others replicate.

  A no-op without a mesh (one device), so the single-device path stays exactly as it was.
  """
  if mesh is None:
    return tree
  from jax.sharding import NamedSharding, PartitionSpec as P
  def one(x):
    spec = P("batch") if (getattr(x, "ndim", 0) >= 1 and x.shape[0] == batch) else P()
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))
  return jax.tree.map(one, tree)


def place(state: Any, mesh: Any, batch: int) -> Any:
  """Learner-state placement: env batch and per-env accumulators sharded, the rest replicated."""
  if mesh is None:
    return state
  from jax.sharding import NamedSharding, PartitionSpec as P
  rep = lambda tree: jax.tree.map(
      lambda x: jax.lax.with_sharding_constraint(x, NamedSharding(mesh, P())), tree)
  batched = {"env_state", "episode"}
  return state.replace(**{f: constrain_batch(getattr(state, f), mesh, batch) if f in batched
                          else rep(getattr(state, f)) for f in state.__dataclass_fields__})


def jit_entry_points(init_fn: Callable, update_fn: Callable) -> Tuple[Callable, ...]:
  """The jitted functions every trainer module exposes, from its init and update functions.

  init_state(agent, key) and train_chunk(agent, state, n, count=None): `count` whole updates
  (a traced int32, at most n; None: n) in one on-device loop, metrics stacked [n] (rows from
  `count` on are zeros); init_state_seeds(agent, keys [S, 2]) and train_chunk_seeds(agent,
  state [S, ...], n, count=None): the same for S seeds vmapped. The agent and n are static; the
  state is donated. Because `count` is traced, one compiled program runs a short first call
  (train.py logs its first update after one update, not after n) and every full call after it.
  """
  # Jitted on its own so that the metrics' shapes (eval_shape) and the loop body share one
  # trace of the update: the update is traced once, as with a plain scan.
  update = jax.jit(update_fn, static_argnums=(0,))

  def chunk(agent, state, n, count=None):
    count = jnp.minimum(jnp.asarray(n if count is None else count, jnp.int32), n)
    shapes = jax.eval_shape(update, agent, state)[1]
    rows = jax.tree.map(lambda a: jnp.zeros((n,) + a.shape, a.dtype), shapes)

    def body(i, carry):
      s, rows = carry
      s, m = update(agent, s)
      return s, jax.tree.map(lambda r, x: r.at[i].set(x), rows, m)
    return jax.lax.fori_loop(0, count, body, (state, rows))
  return (jax.jit(init_fn, static_argnums=(0,)),
          jax.jit(chunk, static_argnums=(0, 2), donate_argnums=(1,)),
          jax.jit(lambda agent, keys: jax.vmap(lambda k: init_fn(agent, k))(keys),
                  static_argnums=(0,)),
          jax.jit(lambda agent, state, n, count=None: jax.vmap(lambda s: chunk(agent, s, n, count))(state),
                  static_argnums=(0, 2), donate_argnums=(1,)))


def make_mesh(num_devices: int):
  """A 1-D mesh ("batch") over the first num_devices devices, or None for one device; with
  several processes, over all of their devices (distributed.global_mesh)."""
  if jax.process_count() > 1:
    return distributed.global_mesh(num_devices)
  if num_devices <= 1:
    return None
  devices = jax.devices()
  if num_devices > len(devices):
    raise ValueError(f"--devices {num_devices}: only {len(devices)} devices are visible")
  return jax.sharding.Mesh(np.array(devices[:num_devices]), ("batch",))


def placeholder_env_batch(env: Env, key: jax.Array, num_envs: int, mesh: Any) -> State:
  """Zeros in the shape of env.reset's batch [B, ...]: the first update swaps real resets in for
  every env (`first` in the trainers' update), which saves compiling the MJX reset a second time
  (a minute on a laptop CPU)."""
  shapes = jax.eval_shape(env.reset, jax.random.split(key, num_envs))
  return constrain_batch(jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes), mesh, num_envs)


def where_batch(done: jax.Array, fresh: Any, cur: Any) -> Any:
  """Per leaf: `fresh` where done [B], else `cur`. Leaves whose leading axis is not the batch are
  left as they are: MuJoCo Warp's Data holds buffers shared by all worlds (as MuJoCo
  Playground's auto-reset does)."""
  batch = done.shape[0]

  def pick(f, c):
    if c.ndim == 0 or c.shape[0] != batch:
      return c
    return jnp.where(done.reshape(done.shape + (1,) * (c.ndim - 1)), f, c)
  return jax.tree.map(pick, fresh, cur)


def swap_in_resets(stepped: State, fresh: State, done: jax.Array) -> State:
  """Where done [B], take the fresh reset (physics, obs, info); keep reward/done/metrics."""
  return stepped.replace(pipeline_state=where_batch(done, fresh.pipeline_state, stepped.pipeline_state),
                         obs=where_batch(done, fresh.obs, stepped.obs),
                         info=where_batch(done, fresh.info, stepped.info))


def episode_end_stats(env: Env, nxt: State, done: jax.Array, ep: EpisodeAcc) -> Dict[str, jax.Array]:
  """Sums over the episodes that ended at this step, for logging (contract keys only)."""
  m = nxt.metrics
  succ = m[contract.SUCCESS] * done
  out = {
      "episodes": done.sum(),
      "return_sum": (ep.ret * done).sum(),
      "length_sum": (ep.length * done).sum(),
      "success": succ.sum(),
      "success_length_sum": (ep.length * succ).sum(),
      "final_success": (m[contract.FINAL_SUCCESS] * done).sum(),
      "timeout": (nxt.info["truncation"] * done).sum(),
  }
  out.update({f"fail/{k}": (m[k] * done).sum() for k in env.failure_modes})
  return out


def rollout(env: Env, policy: Policy,
            env_state: State, reset_state: State, curric: cl.CurriculumState, ep: EpisodeAcc,
            key: jax.Array, unroll_length: int, curriculum_kwargs: Dict, privileged: bool = False,
            ) -> Tuple[State, cl.CurriculumState, EpisodeAcc, Transition, Dict[str, jax.Array]]:
  """Runs `unroll_length` steps of `policy(obs [B, n_obs], key) -> (action [B, 12], extras)`.

  Returns the env state to continue from, the curriculum and episode accumulators after the
  rollout, the Transition batch [T, B, ...] and metric sums over the rollout. privileged: the
  Transition also keeps info["privileged"] (an asymmetric critic's input; the policy never sees it).
  """
  def step(carry, key_t):
    env_state, curric, ep = carry
    action, extras = policy(env_state.obs, key_t)
    target = jnp.broadcast_to(curric.target, env_state.reward.shape)
    env_state = env_state.replace(info={**env_state.info, contract.TARGET: target})
    nxt = env.step(env_state, action)
    done = nxt.done
    trunc = nxt.info["truncation"]
    ep = EpisodeAcc(ep.ret + nxt.reward, ep.length + 1.0)
    stats = episode_end_stats(env, nxt, done, ep)
    stats.update({k: v.sum() for k, v in nxt.metrics.items() if k.startswith(contract.REWARD_PREFIX)})
    stats["reward_sum"] = nxt.reward.sum()
    if "overflow" in nxt.metrics:   # MuJoCo Warp ran out of contact / constraint buffers
      stats["overflow"] = nxt.metrics["overflow"].sum()
    curric = cl.update(curric, stats["episodes"], stats["success"], **curriculum_kwargs)
    priv = (env_state.info["privileged"], nxt.info["privileged"]) if privileged else (None, None)
    tr = Transition(obs=env_state.obs, action=action, extras=extras, reward=nxt.reward, done=done,
                    termination=done * (1.0 - trunc), next_obs=nxt.obs, privileged=priv[0],
                    next_privileged=priv[1])
    ep = EpisodeAcc(ep.ret * (1.0 - done), ep.length * (1.0 - done))
    return (swap_in_resets(nxt, reset_state, done), curric, ep), (tr, stats)

  keys = jax.random.split(key, unroll_length)
  (env_state, curric, ep), (traj, stats) = jax.lax.scan(step, (env_state, curric, ep), keys)
  return env_state, curric, ep, traj, jax.tree.map(jnp.sum, stats)


def summarize(metrics: Dict[str, Any]) -> Dict[str, float]:
  """Host-side rates from one update's metrics, or a chunk's stacked [U] metrics.

  "sum/..." entries are summed over the chunk and turned into per-episode or per-step means;
  the others (losses, curriculum) are the last update's values.
  """
  sums = {k[4:]: float(np.sum(v)) for k, v in metrics.items() if k.startswith("sum/")}
  eps = max(sums["episodes"], 1.0)
  out = {
      "episodes": sums["episodes"],
      "episode_reward": sums["return_sum"] / eps,
      "episode_length": sums["length_sum"] / eps,
      "success_rate": sums["success"] / eps,
      "final_success_rate": sums["final_success"] / eps,
      "timeout_rate": sums["timeout"] / eps,
      "avg_success_steps": sums["success_length_sum"] / max(sums["success"], 1.0),
      "step_reward": sums["reward_sum"] / max(sums["steps"], 1.0),
  }
  if "overflow" in sums:
    out["overflow_steps"] = sums["overflow"]
  out.update({f"{k[5:]}_rate": v / eps for k, v in sums.items() if k.startswith("fail/")})
  out.update({k: v / max(sums["steps"], 1.0) for k, v in sums.items()
              if k.startswith(contract.REWARD_PREFIX)})
  out.update({k: float(np.asarray(v).reshape(-1)[-1]) for k, v in metrics.items()
              if not k.startswith("sum/")})
  return out
