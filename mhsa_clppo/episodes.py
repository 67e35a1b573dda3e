"""Episode runners for evaluation: batched MJX on the device, and plain MuJoCo on the CPU.

Both run N fresh episodes of a `loading.Loaded` policy with the env's final criterion and return
per-episode arrays (index, outcome, length, return, final/max delta_align), a few recorded
trajectories for video, and optionally the summed MHSA attention. Episode i's start state and
action noise depend only on (seed, i), so the same seed gives the same numbers, --num-envs changes
them at most through float rounding of batched maths, and the two backends start episode i from
the same state.

mjx: num_envs slots batched on the device (jit(vmap) env inside a lax.while_loop over the steps;
a slot whose episode ends starts the next episode index, CHUNK_ROUNDS x num_envs episodes per
chunk, in device calls of a quarter episode length each, between which the progress moves).
mujoco: the env's plain-MuJoCo twin (envs/hand_cube_mujoco.py), float64, a few episodes at a
time in a Python loop: a cross-check of the MJX physics that does not scale.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Callable, Dict

import jax
import jax.numpy as jnp
import numpy as np

from mhsa_clppo.envs import contract, hand_cube
from mhsa_clppo.training import acting
from mhsa_clppo.training.loading import Loaded

# Episode outcomes, per episode.
TIMEOUT, SUCCESS, DROPPED, UNSTABLE = 0, 1, 2, 3
OUTCOME_NAMES = {TIMEOUT: "timeout", SUCCESS: "success", DROPPED: "dropped", UNSTABLE: "unstable"}
RECORD_EPISODES = 4  # MJX: the first episodes of every chunk keep their qpos trajectory (--video)
CHUNK_ROUNDS = 8     # MJX: one chunk runs 8 x num_envs episodes (slots refill)
# After a held success, the episode runs on this many control steps (1 s) twice from the state
# it succeeded in: with the hand commanded to stay where it is (what a deployment does once the
# task reports done) and with the policy acting on. Does the cube still lie E-up at rest?
STAYS_STEPS = 50
# The env state fields a success is continued from (the rest are recomputed by the step).
SNAP_DATA = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "qfrc_actuator", "time")
SNAP_INFO = ("ctrl_queue", "dr", "rng", "hold")
# Per-episode arrays every runner returns.
PER_EPISODE = ("idx", "ret", "length", "outcome", "final_align", "max_align", "paper", "stays",
               "stays_policy")


class RunnerError(Exception):
  """An episode runner that cannot run this checkpoint (one-line message)."""


class Progress:
  """Finished episodes on stderr while a runner works: a tqdm bar (count, rate, time left) on a
  terminal; elsewhere (a log file, CI) a line at each further 10% of the episodes, at most one
  per 10 s, so that logs stay short. Disabled (library calls): nothing."""

  EVERY_FRACTION, EVERY_S = 0.1, 10.0

  def __init__(self, total: int, enabled: bool = True, stream=None):
    self.total, self.done = total, 0
    self.stream = stream or sys.stderr
    self.bar = None
    self.t0 = self.t_line = time.time()
    self.line_done = 0
    self.enabled = enabled
    if enabled and self.stream.isatty():
      from tqdm import tqdm  # pylint: disable=import-outside-toplevel
      self.bar = tqdm(total=total, unit="episode", file=self.stream, leave=False, dynamic_ncols=True)

  def update(self, done: int) -> None:
    """`done` episodes of `total` have finished (a running count, not an increment)."""
    new, self.done = done - self.done, done
    if not self.enabled or new <= 0:
      return
    if self.bar is not None:
      self.bar.update(new)
      return
    now = time.time()
    if (done - self.line_done >= self.EVERY_FRACTION * self.total and now - self.t_line >= self.EVERY_S
        and done < self.total):
      rate = done / max(now - self.t0, 1e-9)
      print(f"evaluated {done:,}/{self.total:,} episodes ({100 * done // self.total}%), "
            f"{rate:,.1f} episodes/s, about {(self.total - done) / rate:.0f} s left",
            file=self.stream, flush=True)
      self.t_line, self.line_done = now, done

  def close(self) -> None:
    if self.bar is not None:
      self.bar.close()


def outcome_code(success, dropped, unstable, xp=jnp):
  """Per-episode outcome code from the step's flags (success first, then drop, blow-up)."""
  return xp.where(success > 0, SUCCESS, xp.where(dropped > 0, DROPPED,
                  xp.where(unstable > 0, UNSTABLE, TIMEOUT)))


def episode_keys(root: jax.Array, idx: jax.Array):
  """Per-episode reset and action keys, from (seed key, episode index) only."""
  k_reset, k_act = jax.random.split(root)
  fold = jax.vmap(jax.random.fold_in, (None, 0))
  return fold(k_reset, idx), fold(k_act, idx)


def actions(loaded: Loaded, deterministic: bool, params, obs, act_keys, t):
  """The policy per episode, with a key from (episode key, step t of that episode [B] or [])
  each, so that actions don't depend on the batch. obs [B, n] -> actions [B, A]."""
  policy = loaded.module.make_policy(loaded.agent, params, deterministic)
  t = jnp.broadcast_to(jnp.asarray(t, jnp.int32), act_keys.shape[:1])
  keys = jax.vmap(jax.random.fold_in)(act_keys, t)
  return jax.vmap(lambda o, k: policy(o[None], k)[0][0])(obs, keys)


def _mjx_chunk_fns(loaded: Loaded, num_envs: int, deterministic: bool, with_attention: bool):
  """(start, advance), jitted, that run episodes e0 .. min(e0 + C, n_total) - 1 to the end.

  start(params, root_key, e0, n_total) -> carry: the chunk's first num_envs episodes reset.
  advance(params, root_key, e0, n_total, carry, t_stop) -> (carry, (ended, running)): the batch
  stepped on until every episode of the chunk has ended or the chunk's step counter reaches
  t_stop; ended counts its finished episodes. Called with t_stop rising in steps, it runs the
  same steps as one loop would, and the host reports progress in between.

  C = CHUNK_ROUNDS * num_envs episodes per chunk (static, so n_total does not recompile). The
  num_envs slots start with the first episodes; a slot whose episode ends takes the next index
  (reset with that episode's own key) until the chunk's episodes are all started, so slots idle
  only in the chunk's last episode length. Per-episode results (carry[-1]) are in episode order
  [C].
  """
  env = acting.wrap_env(loaded.env, loaded.episode_length, num_envs)
  B, C = num_envs, CHUNK_ROUNDS * num_envs
  R = min(RECORD_EPISODES, C)
  L = loaded.episode_length
  n_obs = loaded.env.observation_size

  target = jnp.full((B,), loaded.env.final_target, hand_cube.real_dtype())
  attention = loaded.attention_fn() if with_attention else None

  def parts(params, root, e0, n_total):
    end = jnp.minimum(e0 + C, n_total)
    attn = None if attention is None else (lambda obs: attention(params, obs))

    def fresh(idx):
      s = env.reset(episode_keys(root, idx)[0])
      return s.replace(info={**s.info, contract.TARGET: target})

    def body(carry):
      t, s, slot, nxt_idx, out = carry
      slot, out = dict(slot), dict(out)
      active = slot["active"]
      if attn is not None:
        w = active.astype(hand_cube.real_dtype())
        out["attn_sum"] = out["attn_sum"] + jnp.einsum("b,bhqk->hqk", w, attn(s.obs))
        out["attn_n"] = out["attn_n"] + w.sum()
      act_keys = episode_keys(root, slot["idx"])[1]
      stepped = env.step(s, actions(loaded, deterministic, params, s.obs, act_keys, slot["len"]))
      m, align = stepped.metrics, stepped.metrics["delta_align"]
      done = active & (stepped.done > 0)
      slot["len"] = slot["len"] + active
      slot["ret"] = slot["ret"] + jnp.where(active, stepped.reward, 0.0)
      slot["max_align"] = jnp.where(active, jnp.maximum(slot["max_align"], align), slot["max_align"])
      slot["paper"] = slot["paper"] | (active & (m["aligned"] > 0))
      local = slot["idx"] - e0
      rec = jnp.where(active & (local < R), local, R)          # R: out of range, dropped
      out["rec_qpos"] = out["rec_qpos"].at[slot["len"], rec].set(stepped.pipeline_state.qpos, mode="drop")
      out["rec_align"] = out["rec_align"].at[slot["len"], rec].set(align, mode="drop")
      code = outcome_code(m[contract.SUCCESS], m["dropped"], m["unstable"])
      at = jnp.where(done, local, C)
      for k, v in (("outcome", code), ("length", slot["len"]), ("ret", slot["ret"]),
                   ("final_align", align), ("max_align", slot["max_align"]),
                   ("paper", slot["paper"])):
        out[k] = out[k].at[at].set(v, mode="drop")
      won = jnp.where(done & (code == SUCCESS), local, C)
      out["snap"] = jax.tree.map(lambda buf, v: buf.at[won].set(v, mode="drop"), out["snap"],
                                 _snapshot(stepped))
      # Refill: the slots whose episode ended take the next episode indices, in slot order.
      new_idx = nxt_idx + jnp.cumsum(done, dtype=jnp.int32) - 1
      take = done & (new_idx < end)
      new = fresh(jnp.where(take, new_idx, 0))
      s = acting.swap_in_resets(stepped, new, take)
      s = s.replace(info={**s.info, contract.TARGET: target})
      slot["idx"] = jnp.where(take, new_idx, slot["idx"])
      slot["active"] = (active & ~done) | take
      slot["len"] = jnp.where(take, 0, slot["len"])
      slot["ret"] = jnp.where(take, 0.0, slot["ret"])
      slot["max_align"] = jnp.where(take, new.metrics["delta_align"], slot["max_align"])
      slot["paper"] = slot["paper"] & ~take
      local = jnp.where(take, new_idx - e0, R)
      out["rec_qpos"] = out["rec_qpos"].at[0, local].set(new.pipeline_state.qpos, mode="drop")
      out["rec_align"] = out["rec_align"].at[0, local].set(new.metrics["delta_align"], mode="drop")
      return t + 1, s, slot, nxt_idx + jnp.sum(done, dtype=jnp.int32), out

    return end, attn, fresh, body

  def start(params, root, e0, n_total):
    end, attn, fresh, _ = parts(params, root, e0, n_total)
    idx = e0 + jnp.arange(B, dtype=jnp.int32)
    s = fresh(idx)
    heads = jax.eval_shape(attn, s.obs).shape[1] if attn is not None else 1
    nq = s.pipeline_state.qpos.shape[-1]
    local = idx - e0
    rec_q = jnp.zeros((L + 1, R, nq)).at[0, local].set(s.pipeline_state.qpos, mode="drop")
    rec_a = jnp.zeros((L + 1, R)).at[0, local].set(s.metrics["delta_align"], mode="drop")
    zeros = jnp.zeros((B,))
    slot = dict(idx=idx, active=idx < end, len=jnp.zeros((B,), jnp.int32), ret=zeros,
                max_align=s.metrics["delta_align"], paper=jnp.zeros((B,), bool))
    blank = lambda x: jnp.zeros((C,) + x.shape[1:], x.dtype)
    out = dict(outcome=jnp.full((C,), -1, jnp.int32), length=jnp.zeros((C,), jnp.int32),
               ret=jnp.zeros((C,)), final_align=jnp.zeros((C,)), max_align=jnp.zeros((C,)),
               paper=jnp.zeros((C,), bool),
               rec_qpos=rec_q, rec_align=rec_a, attn_sum=jnp.zeros((heads, n_obs, n_obs)),
               attn_n=jnp.zeros(()), snap=jax.tree.map(blank, _snapshot(s)))
    return jnp.zeros((), jnp.int32), s, slot, e0 + B, out

  def advance(params, root, e0, n_total, carry, t_stop):
    body = parts(params, root, e0, n_total)[3]
    running = lambda c: jnp.any(c[2]["active"]) & (c[0] < (CHUNK_ROUNDS + 1) * L)
    carry = jax.lax.while_loop(lambda c: running(c) & (c[0] < t_stop), body, carry)
    return carry, (jnp.sum(carry[-1]["outcome"] >= 0), running(carry))

  return jax.jit(start), jax.jit(advance)


def _snapshot(state) -> Dict[str, Any]:
  """The batched fields [B, ...] of an env state that a continuation starts from."""
  ps = state.pipeline_state
  return dict(data={f: getattr(ps, f) for f in SNAP_DATA},
              info={k: state.info[k] for k in SNAP_INFO}, obs=state.obs)


def _mjx_stays_fn(loaded: Loaded, num_envs: int, deterministic: bool, steps: int):
  """jit(fn(params, root, snap [B, ...], idx [B], t0 [B], use_policy [])) -> stays [B] bool.

  Runs the episodes idx on from their snapshots for `steps` control steps, each with the hold
  action of its success state (env.hold_action) or, with use_policy, the policy's actions
  (keyed by episode and step t0 + k, as in the episode). stays: never dropped or blown up, and
  env.flipped_at_rest at the end.
  """
  env = acting.wrap_env(loaded.env, loaded.episode_length, num_envs)
  rules = loaded.env
  target = jnp.full((num_envs,), rules.final_target, hand_cube.real_dtype())

  def fn(params, root, snap, idx, t0, use_policy):
    s = env.reset(episode_keys(root, idx)[0])
    s = s.replace(pipeline_state=s.pipeline_state.replace(**snap["data"]), obs=snap["obs"],
                  info={**s.info, **snap["info"], contract.TARGET: target})
    hold = rules.hold_action(snap["data"]["qpos"][:, rules.qadr])
    act_keys = episode_keys(root, idx)[1]

    def body(k, carry):
      s, bad = carry
      a = jnp.where(use_policy, actions(loaded, deterministic, params, s.obs, act_keys, t0 + k), hold)
      s = env.step(s, a)
      s = s.replace(info={**s.info, contract.TARGET: target})
      return s, bad | (s.metrics["dropped"] > 0) | (s.metrics["unstable"] > 0)

    s, bad = jax.lax.fori_loop(0, steps, body, (s, jnp.zeros((num_envs,), bool)))
    ps = s.pipeline_state
    return ~bad & jax.vmap(rules.flipped_at_rest)(ps.qpos, ps.qvel)

  return jax.jit(fn)


def _run_stays_mjx(loaded: Loaded, snaps: Dict[str, Any], idx: np.ndarray, t0: np.ndarray,
                   root: jax.Array, deterministic: bool, num_envs: int, steps: int):
  """(stays, stays_policy) [K] bool for K successes' snapshots, num_envs at a time."""
  key = ("stays", num_envs, deterministic, steps, jax.config.jax_default_matmul_precision)
  if key not in loaded.cache:
    loaded.cache[key] = _mjx_stays_fn(loaded, num_envs, deterministic, steps)
  fn = loaded.cache[key]
  K = len(idx)
  res = {True: [], False: []}
  for b0 in range(0, K, num_envs):
    sl = slice(b0, min(b0 + num_envs, K))
    pad = lambda x: np.concatenate([x[sl], np.repeat(x[sl][:1], num_envs - (sl.stop - sl.start), 0)])
    snap = jax.tree.map(pad, snaps)
    for use_policy in (False, True):
      out = fn(loaded.params, root, snap, jnp.asarray(pad(idx)), jnp.asarray(pad(t0)),
               jnp.asarray(use_policy))
      res[use_policy].append(np.asarray(out)[:sl.stop - sl.start])
  cat = lambda v: np.concatenate(v) if v else np.zeros(0, bool)
  return cat(res[False]), cat(res[True])


def _stays_columns(outcome: np.ndarray, won: np.ndarray, stays: np.ndarray, stays_policy: np.ndarray):
  """Per-episode stays / stays_policy: 1 or 0 for a success that was continued, -1 otherwise."""
  a, b = np.full(outcome.shape, -1, np.int32), np.full(outcome.shape, -1, np.int32)
  a[won], b[won] = stays, stays_policy
  return a, b


def run_mjx(loaded: Loaded, n: int, seed: int, deterministic: bool, num_envs: int,
             with_attention: bool, log: Callable[[str], None],
             stays_steps: int = STAYS_STEPS) -> Dict[str, Any]:
  key = (num_envs, deterministic, with_attention, jax.config.jax_default_matmul_precision)
  if key not in loaded.cache:
    loaded.cache[key] = [_mjx_chunk_fns(loaded, *key[:3]), None]
  entry = loaded.cache[key]
  root = jax.random.PRNGKey(seed)
  args = (loaded.params, root, jnp.int32(0), jnp.int32(n))
  t0 = time.time()
  if entry[1] is None:
    start, advance = entry[0]
    carry = jax.eval_shape(start, *args)
    entry[1] = (start.lower(*args).compile(),
                advance.lower(*args, carry, jnp.int32(0)).compile())
  start, advance = entry[1]
  compile_s = time.time() - t0
  C = CHUNK_ROUNDS * num_envs
  chunks = math.ceil(n / C)
  # Steps per device call: the progress bar moves every quarter of an episode's time limit.
  piece = max(1, loaded.episode_length // 4)
  per = {k: [] for k in PER_EPISODE[:7]}
  snaps = []
  records, attn_sum, attn_n, steps = [], None, 0.0, 0
  t0 = time.time()
  bar = Progress(n, enabled=log is not None)
  for c in range(chunks):
    e0 = c * C
    e = (loaded.params, root, jnp.int32(e0), jnp.int32(n))
    carry, t_stop, running = start(*e), 0, True
    while running:
      t_stop += piece
      carry, (ended, running) = advance(*e, carry, jnp.int32(t_stop))
      bar.update(e0 + int(ended))
    o = jax.device_get(dict(carry[-1], steps_run=carry[0]))
    m = min(C, n - e0)
    if np.any(o["outcome"][:m] < 0):
      raise RunnerError("internal: an episode of the chunk did not finish")
    per["idx"].append(e0 + np.arange(m))
    for k in PER_EPISODE[1:7]:
      per[k].append(o[k][:m])
    won = np.flatnonzero(o["outcome"][:m] == SUCCESS)
    snaps.append(jax.tree.map(lambda x: x[won], o["snap"]))
    for j in range(min(o["rec_qpos"].shape[1], m)):
      length = int(o["length"][j])
      records.append(dict(index=e0 + j, qpos=o["rec_qpos"][:length + 1, j],
                          align=o["rec_align"][:length + 1, j], length=length,
                          outcome=int(o["outcome"][j])))
    if with_attention:
      attn_sum = o["attn_sum"] if attn_sum is None else attn_sum + o["attn_sum"]
      attn_n += float(o["attn_n"])
    steps += int(o["steps_run"])
  bar.close()
  per_ep = {k: np.concatenate(v) for k, v in per.items()}
  won = per_ep["outcome"] == SUCCESS
  stays = stays_policy = np.zeros(0, bool)
  if stays_steps > 0 and won.any():
    if log is not None:   # a phase of its own (and a compile), after the bar has ended
      log(f"stays flipped: running the {int(won.sum()):,} successes on for {stays_steps} steps, "
          f"hand held still and policy acting")
    snap = jax.tree.map(lambda *x: np.concatenate(x), *snaps)
    stays, stays_policy = _run_stays_mjx(loaded, snap, per_ep["idx"][won].astype(np.int32),
                                         per_ep["length"][won].astype(np.int32), root,
                                         deterministic, num_envs, stays_steps)
  if stays_steps > 0:
    per_ep["stays"], per_ep["stays_policy"] = _stays_columns(per_ep["outcome"], won, stays, stays_policy)
  return dict(per_episode=per_ep, records=records, attn_sum=attn_sum, attn_n=attn_n,
              compile_s=compile_s, run_s=time.time() - t0, rounds=chunks, loop_steps=steps)


def _run_stays_mujoco(loaded: Loaded, sim, act_fn, params, won, batch: int, steps: int):
  """(stays, stays_policy) [K] bool for K <= batch plain-MuJoCo successes won = [(episode copy,
  obs [n_obs], action key, t0)], stepped in lockstep: one policy call per step on a batch padded
  to `batch` rows (the shape the episode loop compiled)."""
  env, K = loaded.env, len(won)
  pad = lambda x: np.concatenate([x, np.repeat(x[:1], batch - K, 0)])
  out = {}
  for use_policy in (False, True):
    eps = [w[0].copy() for w in won]
    obs = np.stack([w[1] for w in won])
    keys = jnp.asarray(pad(np.stack([np.asarray(w[2]) for w in won])))
    t0 = pad(np.array([w[3] for w in won], np.int32))
    if not use_policy:
      out[False] = hold_still(sim, eps, steps)
      continue
    bad = np.zeros(K, bool)
    for k in range(steps):
      act = np.asarray(act_fn(params, jnp.asarray(pad(obs), jnp.float32), keys, jnp.asarray(t0 + k)))
      for i, ep in enumerate(eps):
        obs[i], _, _, f = sim.step(ep, act[i])
        bad[i] |= bool(f["dropped"] or f["unstable"])
    out[True] = ~bad & flipped_at_rest(env, eps)
  return out[False], out[True]


def flipped_at_rest(env, eps) -> np.ndarray:
  """[K] bool: each plain-MuJoCo episode's cube lies E up at rest on the hand now."""
  return np.array([bool(env.flipped_at_rest(ep.data.qpos, ep.data.qvel, xp=np)) for ep in eps], bool)


def hold_still(sim, eps, steps: int = STAYS_STEPS) -> np.ndarray:
  """[K] bool: plain-MuJoCo episodes eps (stepped in place) still lie E up at rest on the hand
  after `steps` control steps with the hand commanded to stay where it is, never dropped."""
  env = sim.env
  hold = [env.hold_action(ep.data.qpos[env.qadr], xp=np) for ep in eps]
  bad = np.zeros(len(eps), bool)
  for _ in range(steps):
    for i, ep in enumerate(eps):
      _, _, _, f = sim.step(ep, hold[i])
      bad[i] |= bool(f["dropped"] or f["unstable"])
  return ~bad & flipped_at_rest(env, eps)


def start_fns(env):
  """The jitted pieces of evaluation's starts: (episode_keys, the env's batched reset)."""
  return jax.jit(episode_keys), jax.jit(jax.vmap(env.reset))


def evaluation_starts(sim, seed: int, idx: np.ndarray, fns=None):
  """Plain-MuJoCo episodes idx [B] of evaluation `seed` on sim (a HandCubeMujoco), started
  where the MJX runner starts them (the env's reset of episode_keys(PRNGKey(seed), idx)), each
  with its own observation-noise rng from (seed, index): (episodes [B], obs [B, n_obs] float64,
  action keys [B, 2]). fns: start_fns(sim.env), to reuse its compiles."""
  keys, reset = start_fns(sim.env) if fns is None else fns
  reset_keys, act_keys = keys(jax.random.PRNGKey(seed), jnp.asarray(idx, jnp.int32))
  s = reset(reset_keys)
  qpos0, ctrl0 = np.asarray(s.pipeline_state.qpos), np.asarray(s.pipeline_state.ctrl)
  dr0 = jax.tree.map(np.asarray, s.info["dr"])
  eps, obs = [], np.zeros((len(idx), sim.env.observation_size))
  for i, e in enumerate(idx):
    ep, obs[i] = sim.start(qpos0[i], ctrl0[i], {k: v[i] for k, v in dr0.items()},
                           np.random.default_rng([seed, int(e)]))
    eps.append(ep)
  return eps, obs, act_keys


def run_mujoco(loaded: Loaded, n: int, seed: int, deterministic: bool, num_envs: int,
               with_attention: bool, log: Callable[[str], None],
               stays_steps: int = STAYS_STEPS) -> Dict[str, Any]:
  from mhsa_clppo.envs import hand_cube_mujoco  # pylint: disable=import-outside-toplevel
  if not isinstance(loaded.env, hand_cube.HandCubeFlip):
    raise RunnerError(f"--backend mujoco supports the hand-cube env only, not {loaded.config.env_name}")
  sim = hand_cube_mujoco.HandCubeMujoco(loaded.env)
  length = loaded.episode_length
  if "mujoco" not in loaded.cache:   # jit compiles lazily
    attention = loaded.attention_fn()
    loaded.cache["mujoco"] = dict(
        starts=start_fns(loaded.env),
        act={d: jax.jit(lambda p, o, k, t, d=d: actions(loaded, d, p, o, k, t)) for d in (True, False)},
        attn=None if attention is None else jax.jit(attention))
  fns = loaded.cache["mujoco"]
  B = num_envs
  per = {k: [] for k in PER_EPISODE}
  records, attn_sum, attn_n = [], None, 0.0
  t0 = time.time()
  rounds = math.ceil(n / B)
  bar = Progress(n, enabled=log is not None)
  for r in range(rounds):
    idx = r * B + np.arange(B, dtype=np.int32)
    eps, obs, act_keys = evaluation_starts(sim, seed, idx, fns["starts"])
    active = idx < n
    ret, steps = np.zeros(B), np.zeros(B, np.int32)
    outcome = np.full(B, -1, np.int32)
    final_align = np.asarray(obs[:, 0], np.float64).copy()
    max_align = final_align.copy()
    paper = np.zeros(B, bool)
    won = {}   # episode slot -> (episode copy, obs, action key, steps) at its success
    traj = [[eps[i].data.qpos.copy()] for i in range(B)]
    aligns = [[float(obs[i, 0])] for i in range(B)]
    for t in range(length):
      if not active.any():
        break
      obs_j = jnp.asarray(obs, jnp.float32)
      if with_attention:
        a_t = np.asarray(fns["attn"](loaded.params, obs_j))
        w = active.astype(np.float64)
        s_t = np.einsum("b,bhqk->hqk", w, a_t)
        attn_sum = s_t if attn_sum is None else attn_sum + s_t
        attn_n += w.sum()
      act = np.asarray(fns["act"][deterministic](loaded.params, obs_j, act_keys, jnp.int32(t)))
      flags = {k: np.zeros(B) for k in ("align", "success", "aligned", "dropped", "unstable")}
      reward = np.zeros(B)
      for i in np.flatnonzero(active):
        obs[i], reward[i], _, f = sim.step(eps[i], act[i])
        for k in flags:
          flags[k][i] = f[k]
        traj[i].append(eps[i].data.qpos.copy())
        aligns[i].append(f["align"])
        if f["success"] and stays_steps > 0:
          won[i] = (eps[i].copy(), obs[i].copy(), act_keys[i], t + 1)
      ret += np.where(active, reward, 0.0)
      steps += active
      paper |= active & (flags["aligned"] > 0)
      terminated = (flags["success"] + flags["dropped"] + flags["unstable"]) > 0
      done = active & (terminated | (t + 1 >= length))
      code = outcome_code(flags["success"], flags["dropped"], flags["unstable"], xp=np)
      outcome = np.where(done, code, outcome)
      final_align = np.where(done, flags["align"], final_align)
      max_align = np.where(active, np.maximum(max_align, flags["align"]), max_align)
      active = active & ~done
      bar.update(r * B + int(np.sum((idx < n) & ~active)))
    stays = {}
    if won:
      slots = sorted(won)
      a, b = _run_stays_mujoco(loaded, sim, fns["act"][deterministic], loaded.params,
                               [won[i] for i in slots], B, stays_steps)
      stays = {i: (int(a[j]), int(b[j])) for j, i in enumerate(slots)}
    for i in np.flatnonzero(idx < n):
      per["idx"].append(idx[i])
      per["ret"].append(ret[i])
      per["length"].append(steps[i])
      per["outcome"].append(outcome[i])
      per["final_align"].append(final_align[i])
      per["max_align"].append(max_align[i])
      per["paper"].append(paper[i])
      per["stays"].append(stays.get(i, (-1, -1))[0])
      per["stays_policy"].append(stays.get(i, (-1, -1))[1])
      records.append(dict(index=int(idx[i]), qpos=np.array(traj[i]), align=np.array(aligns[i]),
                          length=int(steps[i]), outcome=int(outcome[i])))
  bar.close()
  per_ep = {k: np.asarray(v) for k, v in per.items()}
  if stays_steps <= 0:
    del per_ep["stays"], per_ep["stays_policy"]
  return dict(per_episode=per_ep, records=records, attn_sum=attn_sum, attn_n=attn_n,
              compile_s=0.0, run_s=time.time() - t0, rounds=rounds)
