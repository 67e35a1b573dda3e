#!/usr/bin/env python
"""Is the task hard? Policies that need no learning, on the env's own rules (docs/task.md).

  python scripts/baselines.py                                  # benchmark env, 1,000 starts
  python scripts/baselines.py --env UnderactuatedHandCubeFlipEasy --starts 256
  python scripts/baselines.py --search 400 --starts 1000 --out results/task/baselines.json

Measured, each on the same `--starts` start states of the env (seed `--seed`), with the env's
success rule (delta_align > 0.9 and not dropped, within the time limit):
  constant  the best of `--search` constant actions (structured: each finger group curled to
            a level with the thumb at a level, at full or zero velocity target; and uniform
            random ones), searched on `--search-starts` starts, the best 5 then on all starts;
  scripted  the open-loop flip of mhsa_clppo/scripted.py (index + middle curl ramp);
  random    uniform random actions every step.
Runs batched through the MJX env (jit(vmap) of env.step, all candidates at once): a minute on
a GPU, longer on a CPU (use fewer --search / --starts there). Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def structured_actions(np):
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


CONSTANT, SCRIPTED, RANDOM = 0, 1, 2


def make_runner(env, chunk: int, length: int, jax, jnp):
  """One compiled program for every baseline: run(modes [chunk], consts [chunk, 12], keys
  [chunk, 2]) -> success [chunk]; each env plays its mode (constant action, the scripted flip,
  or uniform random actions) from its start key. Calls always have `chunk` envs (padded), so
  nothing recompiles."""
  from mhsa_clppo import scripted  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.training import acting  # pylint: disable=import-outside-toplevel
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
    return __import__("numpy").concatenate(out)
  return run


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog=__doc__.split("\n\n", 1)[1])
  p.add_argument("--env", default="UnderactuatedHandCubeFlip", help="registered env name")
  p.add_argument("--starts", type=int, default=1000, help="start states per baseline (default 1000)")
  p.add_argument("--search", type=int, default=400,
                 help="constant actions searched: all structured ones + random ones up to this")
  p.add_argument("--search-starts", type=int, default=64, help="starts per candidate in the search")
  p.add_argument("--chunk", type=int, default=32768, help="envs per device call")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE",
                 help="override an env config key by dotted name, as in train.py, e.g. "
                      "--env-set init.cube_xy_noise=0.001,0.01 (repeatable)")
  p.add_argument("--out", default=None, help="JSON file to write (default: print only)")
  args = p.parse_args(argv)
  for k in ("starts", "search", "search_starts", "chunk"):
    if getattr(args, k) <= 0:
      print(f"error: --{k.replace('_', '-')} must be positive", file=sys.stderr)
      return 2
  if args.out and not pathlib.Path(args.out).parent.exists():
    print(f"error: no such folder {pathlib.Path(args.out).parent}", file=sys.stderr)
    return 2
  if os.environ.get("JAX_PLATFORMS", "") != "cpu":
    os.environ.setdefault("XLA_FLAGS", "--xla_gpu_triton_gemm_any=true")
  sys.path.insert(0, str(ROOT))
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel
  from mhsa_clppo import envs, utils  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.config import ConfigError, parse_sets  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.evaluate import start_region, wilson_interval  # pylint: disable=import-outside-toplevel
  utils.enable_compile_cache()
  try:
    env = envs.load(args.env, config_overrides=parse_sets(args.env_set, "--env-set"))
  except (ValueError, ConfigError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  t0 = time.time()
  length = int(env.config.episode_length)
  print(f"{args.env} (physics {env.impl}) on {jax.devices()[0].device_kind}: {args.starts} starts, "
        f"{length} steps", flush=True)
  keys = jax.random.split(jax.random.PRNGKey(args.seed), args.starts)
  rng = np.random.default_rng(args.seed)
  structured = structured_actions(np)[:args.search]
  extra = max(args.search - len(structured), 0)
  cands = np.concatenate([structured, rng.uniform(-1, 1, (extra, 12))])
  run = make_runner(env, min(args.chunk, len(cands) * args.search_starts, 5 * args.starts + 2 * args.starts),
                    length, jax, jnp)
  S = min(args.search_starts, args.starts)
  ok = run(np.zeros(len(cands) * S, np.int32), np.repeat(cands, S, axis=0),
           jnp.tile(keys[:S], (len(cands), 1)))
  rates = ok.reshape(len(cands), S).mean(axis=1)
  print(f"  searched {len(cands)} constant actions on {S} starts: best {rates.max():.3f} "
        f"({time.time() - t0:.0f} s)", flush=True)
  top = np.argsort(rates)[::-1][:5]
  n_top, N = len(top), args.starts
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
  res = {"env": args.env, "env_set": list(args.env_set), "start": start_region(env),
         "physics": env.impl,
         "device": jax.devices()[0].device_kind,
         "seed": args.seed, "starts": args.starts, "episode_length": length,
         "searched": int(len(cands)), "structured": int(len(cands) - extra),
         "search_starts": args.search_starts, "wall_s": time.time() - t0,
         "baselines": [row("best constant action", const_ok,
                           {"action": cands[top[best]].round(4).tolist(),
                            "structured": bool(top[best] < len(structured)),
                            "search_success_rate": float(rates[top[best]])}),
                       row("open-loop scripted flip", scripted_ok),
                       row("random actions", random_ok)]}
  print(f"\n| baseline | success ({args.starts:,} starts) | 95% CI |\n|---|---:|---:|")
  for b in res["baselines"]:
    print(f"| {b['name']} | {100 * b['success_rate']:.1f}% | {100 * b['ci95'][0]:.1f}-"
          f"{100 * b['ci95'][1]:.1f}% |")
  print(f"(searched {len(cands)} constant actions on {args.search_starts} starts; {res['wall_s']:.0f} s)")
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
