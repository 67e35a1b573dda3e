"""Is the task hard? Policies that need no learning, on the env's own rules (`scripts/baselines.py`).

Each measured on the same start states of the env with its success rule: the best constant
action of a search (structured ones a person would try, then uniform random ones), the open-loop
scripted flip (scripted.py) and uniform random actions, all batched through the MJX env.
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mhsa_clppo import scripted, utils
from mhsa_clppo.evaluate import start_region, wilson_interval
from mhsa_clppo.training import acting

CONSTANT, SCRIPTED, RANDOM = 0, 1, 2


def structured_actions() -> np.ndarray:
  """Constant actions [K, 12] that a person would try: curl groups of fingers to a level, thumb
  rotated / flexed to a level, velocity targets 0 or full."""
  levels = (-1.0, -0.5, 0.0, 0.5, 1.0)
  groups = {"index+middle": (2, 3), "all fingers": (2, 3, 4, 5), "index": (2,),
            "middle+ring": (3, 4)}
  out = []
  for idx in groups.values():
    for curl in levels[1:]:
      for rot in (-1.0, 0.0, 1.0):
        for flex in (-1.0, 0.0, 1.0):
          for vel in (0.0, 1.0):
            a = np.full(12, 0.0)
            a[:6] = -1.0
            a[list(idx)] = curl
            a[0], a[1] = rot, flex
            a[[i + 6 for i in idx]] = vel
            out.append(a)
  return np.array(out)


def make_runner(env, chunk: int, length: int):
  """One compiled program for every baseline: run(modes [N], consts [N, 12], keys [N, 2]) ->
  success [N]; each env plays its mode (constant action, the scripted flip, or uniform random
  actions) from its start key. Device calls always have `chunk` envs (padded), so nothing
  recompiles."""
  wrapped = acting.wrap_env(env, length, chunk)

  @jax.jit
  def go(modes, consts, keys):
    state = wrapped.reset(keys)

    def body(carry, t):
      s, ok, over = carry
      flip = jnp.broadcast_to(scripted.flip_action(t, env), consts.shape)
      rand = jax.random.uniform(jax.random.fold_in(jax.random.PRNGKey(7), t), consts.shape,
                                minval=-1.0, maxval=1.0)
      act = jnp.where((modes == CONSTANT)[:, None], consts,
                      jnp.where((modes == SCRIPTED)[:, None], flip, rand))
      s = wrapped.step(s, act)
      ok = ok | ((s.metrics["final_success"] > 0) & ~over)
      over = over | (s.done > 0)
      return (s, ok, over), None

    z = jnp.zeros(modes.shape, bool)
    (_, ok, _), _ = jax.lax.scan(body, (state, z, z), jnp.arange(length))
    return ok

  def run(modes, consts, keys):
    n = len(modes)
    out = []
    for i in range(0, n, chunk):
      m, c, k = modes[i:i + chunk], consts[i:i + chunk], keys[i:i + chunk]
      pad = chunk - len(m)
      m, c = jnp.pad(jnp.asarray(m), (0, pad)), jnp.pad(jnp.asarray(c, jnp.float32), ((0, pad), (0, 0)))
      k = jnp.concatenate([k, jnp.broadcast_to(k[:1], (pad,) + k.shape[1:])])
      out.append(jax.device_get(go(m, c, k))[:chunk - pad])
    return np.concatenate(out)
  return run


def measure(env, env_name: str, env_set: Sequence[str], starts: int, search: int,
            search_starts: int, chunk: int, seed: int,
            log: Callable[[str], None] = utils.print_now) -> dict:
  """The three baselines of `env` (registered as `env_name`, changed by the --env-set strings
  `env_set`) on `starts` start states of `seed`: the result dict `scripts/baselines.py` writes.
  The constant action is the best of `search` (structured first) on `search_starts` starts,
  the best 5 of them then run on all starts."""
  t0 = time.time()
  length = int(env.config.episode_length)
  log(f"{env_name} (physics {env.physics}) on {jax.devices()[0].device_kind}: {starts} starts, "
      f"{length} steps")
  keys = jax.random.split(jax.random.PRNGKey(seed), starts)
  rng = np.random.default_rng(seed)
  structured = structured_actions()[:search]
  extra = max(search - len(structured), 0)
  cands = np.concatenate([structured, rng.uniform(-1, 1, (extra, 12))])
  run = make_runner(env, min(chunk, len(cands) * search_starts, 5 * starts + 2 * starts), length)
  S = min(search_starts, starts)
  ok = run(np.zeros(len(cands) * S, np.int32), np.repeat(cands, S, axis=0),
           jnp.tile(keys[:S], (len(cands), 1)))
  rates = ok.reshape(len(cands), S).mean(axis=1)
  log(f"  searched {len(cands)} constant actions on {S} starts: best {rates.max():.3f} "
      f"({time.time() - t0:.0f} s)")
  top = np.argsort(rates)[::-1][:5]
  n_top, N = len(top), starts
  modes = np.concatenate([np.zeros(n_top * N, np.int32), np.full(N, SCRIPTED, np.int32),
                          np.full(N, RANDOM, np.int32)])
  consts = np.concatenate([np.repeat(cands[top], N, axis=0), np.zeros((2 * N, 12))])
  ok = run(modes, consts, jnp.tile(keys, (n_top + 2, 1)))
  full = ok[:n_top * N].reshape(n_top, N)
  best = int(np.argmax(full.mean(axis=1)))
  const_ok, scripted_ok, random_ok = full[best], ok[n_top * N:(n_top + 1) * N], ok[(n_top + 1) * N:]

  def row(name, ok, extra=None):
    k, n = int(ok.sum()), int(ok.size)
    return dict(name=name, successes=k, starts=n, success_rate=k / n, ci95=wilson_interval(k, n),
                **(extra or {}))
  return {"env": env_name, "env_set": list(env_set), "start": start_region(env),
          "physics": env.physics,
          "device": jax.devices()[0].device_kind,
          "seed": seed, "starts": starts, "episode_length": length,
          "searched": int(len(cands)), "structured": int(len(cands) - extra),
          "search_starts": search_starts, "wall_s": time.time() - t0,
          "baselines": [row("best constant action", const_ok,
                            {"action": cands[top[best]].round(4).tolist(),
                             "structured": bool(top[best] < len(structured)),
                             "search_success_rate": float(rates[top[best]])}),
                        row("open-loop scripted flip", scripted_ok),
                        row("random actions", random_ok)]}


def table_lines(res: dict) -> list:
  """The printed table of a `measure` result, with the search it came from."""
  lines = [f"\n| baseline | success ({res['starts']:,} starts) | 95% CI |", "|---|---:|---:|"]
  for b in res["baselines"]:
    lines.append(f"| {b['name']} | {100 * b['success_rate']:.1f}% | {100 * b['ci95'][0]:.1f}-"
                 f"{100 * b['ci95'][1]:.1f}% |")
  lines.append(f"(searched {res['searched']} constant actions on {res['search_starts']} starts; "
               f"{res['wall_s']:.0f} s)")
  return lines
