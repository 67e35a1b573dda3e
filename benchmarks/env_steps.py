#!/usr/bin/env python
"""Env-only throughput: random actions, jit(vmap(step)) inside lax.scan, no learning.

Prints one JSON object per batch size and a markdown table. Example:
  python benchmarks/env_steps.py --num-envs 64 256            # CPU
  python benchmarks/env_steps.py --num-envs 8192 32768 --steps 200   # GPU
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_gpu_triton_gemm_any=true")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from mhsa_clppo import envs  # noqa: E402
from mhsa_clppo.training import acting  # noqa: E402


def env_steps_per_second(env, num_envs: int, steps: int, repeats: int = 3) -> dict:
  """Time `steps` env steps of `num_envs` envs (uniform random actions, auto-reset)."""
  wrapped = acting.wrap_env(env, env.config.episode_length)

  @jax.jit
  def run(state, reset_state, key):
    def body(s, k):
      a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
      nxt = wrapped.step(s, a)
      return acting.swap_in_resets(nxt, reset_state, nxt.done), nxt.done.sum()
    s, dones = jax.lax.scan(body, state, jax.random.split(key, steps))
    return s, dones.sum()

  keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
  state = jax.jit(wrapped.reset)(keys)
  t0 = time.perf_counter()
  out = run(state, state, jax.random.PRNGKey(1))
  jax.block_until_ready(out)
  compile_s = time.perf_counter() - t0
  best = float("inf")
  for r in range(repeats):
    t0 = time.perf_counter()
    s, d = run(out[0], state, jax.random.PRNGKey(2 + r))
    jax.block_until_ready(d)
    best = min(best, time.perf_counter() - t0)
  return {"num_envs": num_envs, "steps": steps, "env_steps_per_second": num_envs * steps / best,
          "compile_plus_first_run_s": compile_s, "device": jax.devices()[0].device_kind,
          "backend": jax.default_backend()}


def main():
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--num-envs", type=int, nargs="+", default=[64])
  p.add_argument("--steps", type=int, default=100, help="env steps per timed scan")
  p.add_argument("--env", default="UnderactuatedHandCubeFlip")
  args = p.parse_args()
  env = envs.load(args.env)
  rows = []
  for n in args.num_envs:
    r = env_steps_per_second(env, n, args.steps)
    rows.append(r)
    print(json.dumps(r), flush=True)
  print("\n| num_envs | env steps/s | compile+first (s) | device |\n|---:|---:|---:|---|")
  for r in rows:
    print(f"| {r['num_envs']} | {r['env_steps_per_second']:,.0f} | {r['compile_plus_first_run_s']:.1f} | {r['device']} |")


if __name__ == "__main__":
  main()
