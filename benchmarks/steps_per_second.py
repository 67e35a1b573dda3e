#!/usr/bin/env python
"""Steps per second: the env alone, our trainer (MHSA-CL-PPO, PPO) and Brax's PPO.

Measurements (each prints one JSON line; a summary JSON line and markdown tables come last):
  env    env steps/s of the vmapped, episode-wrapped env under lax.scan, uniform random
         actions, auto-reset as the trainer does it (one reset batch swapped in where done)
  train  training env steps/s of ppo.train_chunk (impl "ours", algo mhsa-cl-ppo and ppo) and of
         brax.training.agents.ppo.train (impl "brax") on the same env and batch; on one GPU our
         MHSA layer's core runs as the config's default Pallas kernels (--mhsa-xla: XLA's
         layer instead), and every train and sgd row records mhsa_pallas (and pallas_config)
  sgd    the SGD phase of one of our updates alone (K epochs x M minibatches on a random batch of
         the same size): its time over the whole update's time is the "SGD share". With
         --sgd-autodiff MHSA-CL-PPO's is timed twice, its MHSA layer's gradients from the
         hand-written VJP (mhsa_fused_grad true, the default) and from plain autodiff (false);
         every sgd row records mhsa_fused_grad, and the share uses the default's
  startup  `python train.py` (default args, fresh --out) from launch to its first log line,
         cold (empty compile cache) and warm (the cache the cold run wrote)

Physics (--impl jax warp auto, default auto): the env config's `impl`; every env and training
row is measured once per backend, one after the other at each size, in the same run on the same
card, and records "physics" (the resolved env.impl; "n/a" for an env without that setting).
The env is built with envs.load(name, config_overrides={"impl": ...}) and batched for its
num_envs (MuJoCo Warp allocates the contacts of all worlds at once: naconmax * num_envs); our
trainer gets cfg.env.impl; Brax's PPO on Warp gets a wrap_env_fn whose auto-reset leaves alone
the leaves shared by all worlds (brax_batch_axis_wrap_fn). Warp env rows also record
overflow_frac (env steps in episodes that overflowed Warp's contact/constraint buffers). The
summary adds, with both backends, warp/jax ratios (env only, training) at each num_envs and
the MuJoCo Warp targets: MHSA-CL-PPO training on Warp >= 0.7 x Warp env-only, and >= 2 x JAX
MHSA-CL-PPO training at 4,096 envs (this run's, and beside it a fixed reference of 255,000 env
steps/s measured earlier on an H200).

Per-update settings are train.py's GPU_DEFAULTS: unroll 32, 16 minibatches, 8 epochs; with fewer
than 16 envs the minibatch count is gcd(16, num_envs) so that Brax's batch_size stays whole.
Brax mapping, so that one Brax training step is exactly one of our updates:
  num_envs = ours, unroll_length = 32, num_minibatches = M, batch_size = num_envs / M
  (batch_size * num_minibatches = num_envs: one unroll of every env per training step),
  num_updates_per_batch = 8 (our epochs); each SGD step sees batch_size x 32 = num_envs*32/M
  samples in both. Policy MLP (256,), value MLP (128, 256), observation normalisation on,
  grad-norm clip 0.5, gamma 0.99, GAE lambda 0.95, clip 0.15, one device, evals off.

Timing: a measurement compiles (ahead of time where we own the function), runs one warm-up call
(its first result), then `--repeats` timed calls; steps/s = env steps per call / median call
time (steps_per_s_mean: over all timed calls). compile_s = time to first result - one steady
call. Brax: one training epoch per eval interval, `--updates` training steps each; epoch times
from its progress_fn's 'training/walltime' (the clock of its 'training/sps', also recorded),
the first epoch being the warm-up.
On a GPU the programs are first compiled `--precompile` at a time in worker processes into a
fresh XLA cache (cold_compile_s), then measured one at a time alone on the device (compile_s is
then the cache-load time). `--time-budget` (420 s on GPU) skips what would end past it.
peak_bytes = memory_stats()['peak_bytes_in_use'] of device 0 (null on CPU); with --isolate (the
default except for --quick) every measurement runs in its own process, so this is its own peak.
xla_bytes = argument + output + temp - alias bytes of our compiled program (CPU too).
After an OOM (or a timeout) the larger sizes of that series are skipped and recorded.

Examples:
  python benchmarks/steps_per_second.py --quick --out benchmarks/results/cpu_quick.json
  python benchmarks/steps_per_second.py --out benchmarks/results/gpu.json          # GPU sweep
  python benchmarks/steps_per_second.py --num-envs 8 16 --train-num-envs 8 --updates 2
  python benchmarks/steps_per_second.py --skip-brax --no-env --train-num-envs 4096 16384
  python benchmarks/steps_per_second.py --skip-brax --num-envs 4096 --train-num-envs 4096 \
      --sgd-autodiff --out benchmarks/results/gpu_mhsa_vjp.json    # MHSA VJP vs autodiff, GPU
  python benchmarks/steps_per_second.py --impl jax warp --num-envs 4096 16384 32768 \
      --train-num-envs 4096 16384 32768 --out benchmarks/results/gpu_impl.json  # Warp targets, GPU
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import re
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional

REPO = pathlib.Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
  sys.path.insert(0, str(REPO))

ENV_NAME = "UnderactuatedHandCubeFlip"
CPU_ENV_SWEEP = (1, 4, 16, 64, 256)
QUICK_ENV_SWEEP = (4, 64, 256)   # each size is one more MJX compile, ~45 s on 2 cores
GPU_ENV_SWEEP = (1024, 4096, 8192, 16384, 32768, 65536)
CPU_TRAIN_SWEEP = (64,)
GPU_TRAIN_SWEEP = (4096, 16384)
UNROLL, MINIBATCHES, EPOCHS = 32, 16, 8      # train.py GPU_DEFAULTS per-update settings
OURS_ALGOS = ("mhsa-cl-ppo", "ppo")
IMPLS = ("jax", "warp", "auto")   # the env config's physics backend (--impl)
TARGET_TRAIN_OVER_ENV = 0.6    # ours_train / ours_env, one GPU
TARGET_OURS_OVER_BRAX = 1.5    # ours_train / brax_train, one GPU
# MuJoCo Warp targets, one GPU: MHSA-CL-PPO training on Warp >= 0.7 x Warp env-only steps/s,
# and >= 2 x the JAX (MJX) MHSA-CL-PPO training rate at 4,096 envs.
TARGET_WARP_TRAIN_OVER_WARP_ENV = 0.7
TARGET_WARP_OVER_JAX_TRAIN = 2.0
WARP_TARGET_NUM_ENVS = 4096
REFERENCE_JAX_TRAIN_SPS = 255_000.0   # env steps/s
REFERENCE_JAX_TRAIN_NOTE = ("MHSA-CL-PPO training on JAX (MJX) physics at 4,096 envs on one H200, "
                            "measured earlier, with version 0.1 (a fixed reference, not this run)")
TARGET_STARTUP_S = 60.0        # python train.py -> first finished update, CPU
RESULT_TAG = "@@RESULT@@ "
OOM_PATTERNS = ("RESOURCE_EXHAUSTED", "Out of memory", "out of memory", "OOM when allocating")


def num_minibatches(num_envs: int) -> int:
  return math.gcd(MINIBATCHES, num_envs)


def is_oom(text: str) -> bool:
  return any(p in text for p in OOM_PATTERNS)


# ---------------------------------------------------------------------------------------------
# Measurements (run in this process or in a worker process). JAX is imported lazily.
# ---------------------------------------------------------------------------------------------
_ENVS: Dict[tuple, Any] = {}


def _jax():
  import jax
  return jax


def env_has_impl(name: str = ENV_NAME) -> bool:
  """Whether the env's config has a physics backend setting (`impl`); test envs have none."""
  from mhsa_clppo import envs
  return "impl" in envs.get_default_config(name)


def resolve_impls(requested, name: str = ENV_NAME) -> List[Optional[str]]:
  """The distinct backends ("jax" / "warp") that the requested impls give here, in order;
  [None] for an env without an `impl` setting (every --impl is then the same env)."""
  if not env_has_impl(name):
    return [None]
  from mhsa_clppo.envs import hand_cube
  out: List[Optional[str]] = []
  for impl in requested or ("auto",):
    r = hand_cube.resolve_impl(impl)
    if r not in out:
      out.append(r)
  return out


def _env(name: str = ENV_NAME, impl: Optional[str] = None):
  """The env `name` with physics `impl` (None: its default config), built once per pair."""
  key = (name, impl)
  if key not in _ENVS:
    from mhsa_clppo import envs
    if impl is None or not env_has_impl(name):
      _ENVS[key] = envs.load(name)
    else:
      _ENVS[key] = envs.load(name, config_overrides={"impl": impl})
  return _ENVS[key]


def physics_of(env) -> str:
  """The env's resolved physics backend (env.impl), "n/a" for an env without one."""
  return getattr(env, "impl", None) or "n/a"


def device_info() -> Dict[str, Any]:
  jax = _jax()
  d = jax.devices()[0]
  return {"backend": jax.default_backend(), "device": d.device_kind, "num_devices": jax.device_count(),
          "jax": jax.__version__}


def memory() -> Dict[str, Optional[int]]:
  """Device 0's allocator peak and limit (None on CPU, which reports no memory stats)."""
  stats = _jax().devices()[0].memory_stats() or {}
  return {"peak_bytes": stats.get("peak_bytes_in_use"), "bytes_limit": stats.get("bytes_limit")}


def xla_bytes(compiled) -> Optional[int]:
  try:
    m = compiled.memory_analysis()
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
               - m.alias_size_in_bytes)
  except Exception:  # not every backend reports it
    return None


def _block(x):
  return _jax().block_until_ready(x)


def _timed_calls(call, repeats: int) -> List[float]:
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    _block(call())
    times.append(time.perf_counter() - t0)
  return times


def _finish(row: Dict[str, Any], t_start: float, t_first: float, times: List[float],
            steps_per_call: int) -> Dict[str, Any]:
  steady = statistics.median(times)
  row.update(
      steps_per_s=steps_per_call / steady,            # median call: robust to one slow call
      steps_per_s_mean=steps_per_call * len(times) / sum(times),
      slow_calls=sum(t > 2.0 * steady for t in times),
      steps_per_call=steps_per_call, timed_calls=len(times),
      call_s=[round(t, 4) for t in times],
      time_to_first_result_s=t_first - t_start,
      compile_s=max(t_first - t_start - steady, 0.0),
      **memory(), status="ok")
  return row


def measure_env(num_envs: int, steps: int, repeats: int, actions: str = "uniform",
                env_name: str = ENV_NAME, compile_only: bool = False,
                impl: Optional[str] = None) -> Dict[str, Any]:
  """(a) Env-only: `steps` env steps of `num_envs` envs per call, random actions, auto-reset.

  actions: "uniform" in [-1, 1] (the default), or "gaussian": N(0, 0.6) like our untrained
  policy (MJX's Newton solver stops early when it converges, so the step cost depends on the
  state that the actions lead to).
  impl: the env's physics backend ("jax" / "warp"; None: the env config's default). With Warp
  the call also counts env steps that overflowed its contact / constraint buffers
  (overflow_frac: a rate measured with dropped contacts is not the real one).
  """
  jax = _jax()
  import jax.numpy as jnp
  from mhsa_clppo.training import acting
  env = _env(env_name, impl)
  physics = physics_of(env)
  # The batch size matters to Warp: its contact buffers are shared by the batch's worlds.
  wrapped = acting.wrap_env(env, env.config.episode_length, num_envs)
  count_overflow = physics == "warp"   # the JAX program stays as it was

  def run(state, reset_state, key):
    def body(s, k):
      if actions == "gaussian":
        a = 0.6 * jax.random.normal(k, (num_envs, env.action_size))
      else:
        a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
      nxt = wrapped.step(s, a)
      out = (nxt.done.sum(), nxt.metrics["overflow"].sum()) if count_overflow else nxt.done.sum()
      return acting.swap_in_resets(nxt, reset_state, nxt.done), out
    s, out = jax.lax.scan(body, state, jax.random.split(key, steps))
    return s, jax.tree.map(jnp.sum, out)

  row = {"kind": "env", "impl": "ours", "algo": None, "num_envs": num_envs, "steps": steps,
         "actions": actions, "physics": physics, "env_impl": impl}
  keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
  if compile_only:
    t0 = time.perf_counter()
    reset_state = jax.eval_shape(wrapped.reset, keys)
    jax.jit(run, donate_argnums=(0,)).lower(reset_state, reset_state, jax.random.PRNGKey(1)).compile()
    return dict(row, status="compiled", cold_compile_s=time.perf_counter() - t0)
  t_start = time.perf_counter()
  reset_state = jax.jit(wrapped.reset)(keys)
  state = jax.tree.map(jnp.copy, reset_state)
  t0 = time.perf_counter()
  compiled = jax.jit(run, donate_argnums=(0,)).lower(state, reset_state, jax.random.PRNGKey(1)).compile()
  xla_compile_s = time.perf_counter() - t0
  state, dones = _block(compiled(state, reset_state, jax.random.PRNGKey(1)))
  t_first = time.perf_counter()
  box = {"s": state, "k": 2, "dones": 0.0}

  def call():
    box["s"], box["out"] = compiled(box["s"], reset_state, jax.random.PRNGKey(box["k"]))
    box["k"] += 1
    return box["out"]

  times = _timed_calls(call, repeats)
  row.update(xla_compile_s=xla_compile_s, xla_bytes=xla_bytes(compiled))
  if count_overflow:  # env steps of the last call in episodes whose Warp buffers overflowed
    row["overflow_frac"] = float(box["out"][1]) / (num_envs * steps)
  return _finish(row, t_start, t_first, times, num_envs * steps)


XLA_MHSA_ENV = "MHSA_CLPPO_BENCH_XLA_MHSA"


def _ours_cfg(algo: str, num_envs: int, env_name: str, impl: Optional[str] = None):
  from mhsa_clppo.training import ppo
  cfg = ppo.default_config(algo, env_name)
  if impl is not None and "impl" in cfg.env:  # the trainer config holds the env's whole config
    cfg.env.impl = impl
  cfg.num_envs = num_envs
  cfg.unroll_length = UNROLL
  cfg.num_minibatches = num_minibatches(num_envs)
  cfg.num_epochs = EPOCHS
  # --mhsa-xla (carried to isolated workers by the environment): the MHSA layer from XLA's
  # fusions instead of the config's default Pallas kernels (which run on one GPU only).
  if os.environ.get(XLA_MHSA_ENV) == "1":
    cfg.mhsa_pallas = False
  return cfg


def _pallas_fields(cfg) -> Dict[str, Any]:
  """{"mhsa_pallas": whether the MHSA core ran as Pallas kernels, and if so their shape, e.g.
  "pallas_config": "32x2x4"}."""
  from mhsa_clppo.training import ppo
  if not (cfg.use_mhsa and ppo.uses_pallas(cfg)):
    return {"mhsa_pallas": False}
  from mhsa_clppo.training import pallas_attention as pa
  return {"mhsa_pallas": True, "pallas_config": f"{pa.BLOCK}x{pa.NUM_WARPS}x{pa.ROWS}"}


def measure_train_ours(algo: str, num_envs: int, updates: int, repeats: int,
                       env_name: str = ENV_NAME, compile_only: bool = False,
                       impl: Optional[str] = None) -> Dict[str, Any]:
  """(b) Our trainer: `updates` whole updates per ppo.train_chunk call."""
  jax = _jax()
  from mhsa_clppo.training import ppo
  cfg = _ours_cfg(algo, num_envs, env_name, impl)
  env = _env(env_name, impl)
  agent = ppo.make_agent(cfg, env=env)   # wraps the env for cfg.num_envs (Warp's batch size)
  physics = physics_of(env)
  if compile_only:
    t0 = time.perf_counter()
    state = jax.eval_shape(lambda k: ppo.init_state(agent, k), jax.random.PRNGKey(0))
    ppo.train_chunk.lower(agent, state, updates).compile()
    return {"kind": "train", "impl": "ours", "algo": algo, "num_envs": num_envs, "updates": updates,
            "physics": physics, "env_impl": impl,
            "status": "compiled", "cold_compile_s": time.perf_counter() - t0}
  t_start = time.perf_counter()
  state = _block(ppo.init_state(agent, jax.random.PRNGKey(0)))
  t0 = time.perf_counter()
  compiled = ppo.train_chunk.lower(agent, state, updates).compile()
  xla_compile_s = time.perf_counter() - t0
  state, _ = _block(compiled(state))
  t_first = time.perf_counter()
  box = {"s": state}

  def call():
    box["s"], m = compiled(box["s"])
    return m

  times = _timed_calls(call, repeats)
  row = {"kind": "train", "impl": "ours", "algo": algo, "num_envs": num_envs, "updates": updates,
         "physics": physics, "env_impl": impl, **_pallas_fields(cfg),
         "unroll_length": UNROLL, "num_minibatches": cfg.num_minibatches, "num_epochs": EPOCHS,
         "xla_compile_s": xla_compile_s, "xla_bytes": xla_bytes(compiled)}
  return _finish(row, t_start, t_first, times, updates * agent.steps_per_update)


def sgd_phase(algo: str, num_envs: int, env_name: str = ENV_NAME, impl: Optional[str] = None,
              fused_grad: bool = True, pallas: Optional[bool] = None) -> Dict[str, Any]:
  """ppo.update's SGD phase (K epochs x M minibatches) compiled ahead of time on a random batch of
  one update's size [num_envs * 32, ...], warmed up once. Returns {"call": a no-argument function
  running it once more (carry donated and kept), "cfg", "steps" (env steps of one update),
  "physics", "xla_compile_s", "xla_bytes", "t_start", "t_first"}. No physics runs here."""
  jax = _jax()
  import jax.numpy as jnp
  from mhsa_clppo.training import ppo
  cfg = _ours_cfg(algo, num_envs, env_name, impl)
  cfg.mhsa_fused_grad = fused_grad
  if pallas is not None:
    cfg.mhsa_pallas = pallas
  env = _env(env_name, impl)
  agent = ppo.make_agent(cfg, env=env)
  n = agent.steps_per_update
  obs_size, act_size = agent.env.observation_size, agent.env.action_size
  t_start = time.perf_counter()
  st = ppo.init_state(agent, jax.random.PRNGKey(0))
  ks = jax.random.split(jax.random.PRNGKey(1), 5)
  data = {"obs": jax.random.normal(ks[0], (n, obs_size)),
          "action": jax.random.uniform(ks[1], (n, act_size), minval=-1.0, maxval=1.0),
          "logp": -jax.random.uniform(ks[2], (n,)) * 10.0,
          "adv": jax.random.normal(ks[3], (n,)), "ret": jax.random.normal(ks[4], (n,))}
  carry = (st.actor_params, st.critic_params, st.actor_opt, st.critic_opt)

  def sgd(carry, data, key):  # ppo.update's SGD phase itself
    c, metrics = ppo.sgd(agent, carry, data, key)
    return c, jax.tree.map(jnp.mean, metrics)

  t0 = time.perf_counter()
  compiled = jax.jit(sgd, donate_argnums=(0,)).lower(carry, data, jax.random.PRNGKey(2)).compile()
  xla_compile_s = time.perf_counter() - t0
  carry, _ = _block(compiled(carry, data, jax.random.PRNGKey(2)))
  t_first = time.perf_counter()
  box = {"c": carry, "k": 3}

  def call():
    box["c"], mt = compiled(box["c"], data, jax.random.PRNGKey(box["k"]))
    box["k"] += 1
    return mt

  return {"call": call, "cfg": cfg, "steps": n, "physics": physics_of(env),
          "xla_compile_s": xla_compile_s, "xla_bytes": xla_bytes(compiled), "t_start": t_start,
          "t_first": t_first}


def measure_sgd(algo: str, num_envs: int, repeats: int, env_name: str = ENV_NAME,
                impl: Optional[str] = None, fused_grad: bool = True) -> Dict[str, Any]:
  """The SGD phase of one update (as in ppo.update) on a random batch of the same size.

  No physics runs here: one measurement serves every impl of the same (algo, num_envs).
  fused_grad: the config's mhsa_fused_grad (False: the MHSA layer under plain autodiff).
  """
  # Plain autodiff is an XLA layer: the Pallas core (which takes precedence) is off for it.
  ph = sgd_phase(algo, num_envs, env_name, impl, fused_grad, pallas=None if fused_grad else False)
  cfg, n = ph["cfg"], ph["steps"]
  m = cfg.num_minibatches
  times = _timed_calls(ph["call"], repeats)
  row = {"kind": "sgd", "impl": "ours", "algo": algo, "num_envs": num_envs,
         "physics": ph["physics"], "env_impl": impl, "num_minibatches": m,
         "num_epochs": cfg.num_epochs, "minibatch_size": n // m, "mhsa_fused_grad": fused_grad,
         **_pallas_fields(cfg), "sgd_s_per_update": statistics.median(times),
         "xla_compile_s": ph["xla_compile_s"], "xla_bytes": ph["xla_bytes"]}
  # steps_per_s here = env steps of one update / SGD seconds (what SGD alone would allow).
  return _finish(row, ph["t_start"], ph["t_first"], times, n)


def install_brax_shims() -> List[str]:
  """Brax 0.14.2's PPO calls jax.device_put_replicated, which JAX >= 0.10 removed.

  The replacement stacks each leaf once per device and places it with the sharding that
  Brax's jax.pmap gives its own outputs (a 1-d mesh named like the pmap axis, 'i'): with any
  other sharding the second training epoch compiles the whole program again.
  """
  jax = _jax()
  if hasattr(jax, "device_put_replicated"):
    return []
  import jax.numpy as jnp
  import numpy as np
  from brax.training.agents.ppo import train as brax_ppo_train
  axis = getattr(brax_ppo_train, "_PMAP_AXIS_NAME", "i")

  def device_put_replicated(x, devices):
    devices = list(devices)
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), (axis,)),
                                          jax.sharding.PartitionSpec(axis))
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)),
                                                 sharding), x)

  jax.device_put_replicated = device_put_replicated
  return ["jax.device_put_replicated"]


def brax_batch_axis_wrap_fn(batch_size: int):
  """A `wrap_env_fn` for Brax's ppo.train on an env with per-batch buffers (MuJoCo Warp).

  As brax.envs.wrappers.training.wrap (VmapWrapper, EpisodeWrapper, AutoResetWrapper), but the
  env gets its batch size first (on a copy, as acting.wrap_env does: Warp allocates the contacts
  of all worlds at once), and the auto-reset swaps in only the leaves whose leading axis is the
  batch, as acting.swap_in_resets does: Warp's Data also holds buffers shared by all worlds.
  """
  import copy
  from brax.envs.wrappers import training as brax_training
  import jax.numpy as jnp
  from mhsa_clppo.training import acting

  class BatchAxisAutoReset(brax_training.AutoResetWrapper):
    def step(self, state, action):
      if "steps" in state.info:
        steps = state.info["steps"]
        state.info.update(steps=jnp.where(state.done, jnp.zeros_like(steps), steps))
      state = state.replace(done=jnp.zeros_like(state.done))
      state = self.env.step(state, action)
      return state.replace(
          pipeline_state=acting.where_batch(state.done, state.info["first_pipeline_state"],
                                            state.pipeline_state),
          obs=acting.where_batch(state.done, state.info["first_obs"], state.obs))

  def wrap(env, episode_length: int = 1000, action_repeat: int = 1, randomization_fn=None):
    if randomization_fn is not None:
      raise ValueError("brax_batch_axis_wrap_fn: no domain-randomisation vmap")
    if hasattr(env, "set_batch_size"):
      env = copy.copy(env)  # the cached env keeps its own batch size
      env.set_batch_size(batch_size)
    env = brax_training.EpisodeWrapper(brax_training.VmapWrapper(env), episode_length,
                                       action_repeat)
    return BatchAxisAutoReset(env)

  return wrap


def measure_train_brax(num_envs: int, updates: int, repeats: int,
                       env_name: str = ENV_NAME, compile_only: bool = False,
                       impl: Optional[str] = None) -> Dict[str, Any]:
  """(c) Brax's PPO trainer on our env; one epoch = `updates` training steps = our updates.

  On MuJoCo Warp physics Brax gets brax_batch_axis_wrap_fn as its wrap_env_fn; on JAX physics
  its own wrappers, as before.
  """
  import functools
  shims = install_brax_shims()
  from brax.training.agents.ppo import networks as brax_networks
  from brax.training.agents.ppo import train as brax_ppo_train
  env = _env(env_name, impl)
  physics = physics_of(env)
  extra = {"wrap_env_fn": brax_batch_axis_wrap_fn(num_envs)} if physics == "warp" else {}
  m = num_minibatches(num_envs)
  per_step = num_envs * UNROLL
  # 1 warm-up (compile) + timed epochs. The epoch program depends on updates per epoch only, so
  # the precompile's 2-epoch run leaves in the cache what the measurement loads (also a second
  # variant, should the second epoch's input shardings differ from the first's).
  epochs = 2 if compile_only else 1 + repeats
  marks: List[Dict[str, float]] = []

  def progress(step, metrics):
    marks.append({"t": time.perf_counter(), "step": int(step),
                  "sps": float(metrics.get("training/sps", float("nan"))),
                  "walltime": float(metrics.get("training/walltime", float("nan")))})

  network_factory = functools.partial(brax_networks.make_ppo_networks,
                                      policy_hidden_layer_sizes=(256,),
                                      value_hidden_layer_sizes=(128, 256))
  kwargs = dict(num_timesteps=epochs * updates * per_step, num_envs=num_envs,
                episode_length=int(env.config.episode_length), action_repeat=1,
                unroll_length=UNROLL, batch_size=num_envs // m, num_minibatches=m,
                num_updates_per_batch=EPOCHS, num_evals=epochs + 1, run_evals=False,
                learning_rate=1e-4, entropy_cost=0.0, discounting=0.99, gae_lambda=0.95,
                clipping_epsilon=0.15, normalize_observations=True, max_grad_norm=0.5,
                reward_scaling=1.0, network_factory=network_factory, max_devices_per_host=1,
                progress_fn=progress, seed=0, **extra)
  t_start = time.perf_counter()
  brax_ppo_train.train(env, **kwargs)
  t_end = time.perf_counter()
  if len(marks) != epochs:
    raise RuntimeError(f"Brax PPO called progress_fn {len(marks)} times; expected {epochs}")
  if compile_only:
    return {"kind": "train", "impl": "brax", "algo": "brax-ppo", "num_envs": num_envs,
            "updates": updates, "physics": physics, "env_impl": impl, "status": "compiled",
            "cold_compile_s": marks[0]["t"] - t_start}
  epoch_s = [marks[0]["walltime"]] + [b["walltime"] - a["walltime"] for a, b in zip(marks, marks[1:])]
  times = epoch_s[1:]
  row = {"kind": "train", "impl": "brax", "algo": "brax-ppo", "num_envs": num_envs,
         "updates": updates, "physics": physics, "env_impl": impl,
         "brax_wrap_env_fn": "brax_batch_axis_wrap_fn" if extra else None,
         "unroll_length": UNROLL, "num_minibatches": m,
         "batch_size": num_envs // m, "num_updates_per_batch": EPOCHS,
         "brax_sps_reported": [round(x["sps"], 1) for x in marks], "shims": shims,
         "train_call_s": t_end - t_start}
  out = _finish(row, t_start, marks[0]["t"], times, updates * per_step)
  out["first_epoch_s"] = epoch_s[0]
  return out


def warm_warp_kernels(env_name: str = ENV_NAME, num_envs: int = 2) -> Dict[str, Any]:
  """Runs one reset and one step on Warp physics (2 envs), so that Warp builds its kernels into
  its disk cache (~/.cache/warp): an XLA compile alone does not build them, and they do not
  depend on the batch size. In the precompile phase, beside the XLA compiles."""
  jax = _jax()
  import jax.numpy as jnp
  from mhsa_clppo.training import acting
  t0 = time.perf_counter()
  env = _env(env_name, "warp")
  wrapped = acting.wrap_env(env, env.config.episode_length, num_envs)
  state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), num_envs))
  _block(jax.jit(wrapped.step)(state, jnp.zeros((num_envs, env.action_size))))
  return {"kind": "warp_kernels", "num_envs": num_envs, "physics": physics_of(env),
          "env_impl": "warp", "status": "compiled", "cold_compile_s": time.perf_counter() - t0}


def set_compile_cache(path: str) -> None:
  """Persistent XLA cache for every compile (the precompile workers fill it)."""
  jax = _jax()
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _quiet_imports() -> None:
  """mujoco.mjx prints 'Failed to import warp' on stdout without warp-lang: keep stdout JSON."""
  import contextlib
  with contextlib.redirect_stdout(sys.stderr):
    from mujoco import mjx  # noqa: F401


def measure(spec: Dict[str, Any]) -> Dict[str, Any]:
  _quiet_imports()
  kind, name = spec["kind"], spec.get("env", ENV_NAME)
  if spec.get("cache_dir"):
    set_compile_cache(spec["cache_dir"])
  only = bool(spec.get("compile_only"))
  impl = spec.get("env_impl")
  if kind == "env":
    r = measure_env(spec["num_envs"], spec["steps"], spec["repeats"], spec.get("actions", "uniform"),
                    name, compile_only=only, impl=impl)
  elif kind == "train" and spec["impl"] == "ours":
    r = measure_train_ours(spec["algo"], spec["num_envs"], spec["updates"], spec["repeats"], name,
                           compile_only=only, impl=impl)
  elif kind == "train" and spec["impl"] == "brax":
    r = measure_train_brax(spec["num_envs"], spec["updates"], spec["repeats"], name,
                           compile_only=only, impl=impl)
  elif kind == "sgd":
    r = measure_sgd(spec["algo"], spec["num_envs"], spec["repeats"], name, impl=impl,
                    fused_grad=spec.get("mhsa_fused_grad", True))
  elif kind == "warp_kernels":
    r = warm_warp_kernels(name, spec.get("num_envs", 2))
  elif kind == "probe":
    r = {"kind": "probe", "status": "ok"}
  else:
    raise ValueError(f"unknown measurement {spec}")
  r.update(device_info(), env=name, env_impl=impl)
  return r


def worker_main(spec_json: str) -> int:
  spec = json.loads(spec_json)
  try:
    r = measure(spec)
  except Exception as e:  # report, don't crash: the orchestrator records it
    text = f"{type(e).__name__}: {e}"
    r = dict(spec, status="oom" if is_oom(text) else "error", error=text[-2000:])
  print(RESULT_TAG + json.dumps(r), flush=True)
  return 0


# ---------------------------------------------------------------------------------------------
# (3) python train.py: launch -> first finished update
# ---------------------------------------------------------------------------------------------
def portable(text: str) -> str:
  """A recorded command or path without this machine's folders (results files are committed)."""
  text = text.replace(str(REPO) + os.sep, "").replace(tempfile.gettempdir() + os.sep, "$TMPDIR/")
  return re.sub(r"(^|\s)/\S*/([^/\s]+\.json)", r"\1\2", text)


FIRST_LOG = re.compile(r"^\s*update\s+\d+/\d+\s*\|")
FIRST_UPDATE_LINE = re.compile(r"first update finished (\d+(?:\.\d+)?) s after start")


def train_py_first_update(label: str, workdir: pathlib.Path, extra_env: Dict[str, str],
                          timeout_s: float, extra_args: Optional[List[str]] = None) -> Dict[str, Any]:
  """Runs `python train.py --out <fresh dir>` and stops it at its first log line."""
  out = workdir / f"run-{label}"
  cmd = [sys.executable, str(REPO / "train.py"), "--out", str(out)] + list(extra_args or [])
  env = dict(os.environ, PYTHONUNBUFFERED="1", **extra_env)
  env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
  row = {"kind": "startup", "label": label, "cmd": portable(" ".join(cmd[1:])),
         "env": {k: portable(v) for k, v in extra_env.items()}, "status": "error"}
  t0 = time.perf_counter()
  proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, bufsize=1)
  tail: List[str] = []
  try:
    deadline = t0 + timeout_s
    for line in proc.stdout:
      tail = (tail + [line.rstrip()])[-20:]
      m = FIRST_UPDATE_LINE.search(line)
      if FIRST_LOG.match(line) and "first_log_s" not in row:
        row["first_log_s"] = time.perf_counter() - t0
        row["first_log_line"] = line.strip()
        break
      if m:
        row["reported_first_update_s"] = float(m.group(1))
      if time.perf_counter() > deadline:
        row["error"] = f"no update line within {timeout_s:.0f} s"
        break
  finally:
    if proc.poll() is None:
      proc.terminate()
      try:
        proc.wait(timeout=20)
      except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
  if "first_log_s" in row:
    row["status"] = "ok"
    jsonl = out / "metrics.jsonl"
    if jsonl.exists() and jsonl.read_text().strip():
      first = json.loads(jsonl.read_text().splitlines()[0])
      # run.train's own clock starts after the imports; the first log covers updates_per_call updates.
      row["in_process_first_update_s"] = first.get("wall_s")
      row["updates_in_first_log"] = first.get("update")
  else:
    row.setdefault("error", "train.py ended without an update line")
    row["tail"] = tail
  row["target_s"] = TARGET_STARTUP_S
  row["target_met"] = row.get("first_log_s", math.inf) <= TARGET_STARTUP_S
  return row


def run_startup(args) -> List[Dict[str, Any]]:
  rows = []
  with tempfile.TemporaryDirectory(prefix="sps-startup-") as tmp:
    tmp = pathlib.Path(tmp)
    cache = tmp / "xla-cache"
    plan = []
    if args.startup_strict_cold:
      plan.append(("cold-no-cache", {"MHSA_CLPPO_NO_CACHE": "1"}))
    # An empty cache folder is a cold start too (nothing to load); it also fills the cache
    # that the warm run then reads.
    plan.append(("cold", {"MHSA_CLPPO_CACHE": str(cache)}))
    plan.append(("warm", {"MHSA_CLPPO_CACHE": str(cache)}))
    for label, extra in plan:
      r = train_py_first_update(label, tmp, extra, args.startup_timeout)
      rows.append(r)
      emit(r)
  return rows


# ---------------------------------------------------------------------------------------------
# Orchestration
# ---------------------------------------------------------------------------------------------
def emit(row: Dict[str, Any]) -> None:
  print(json.dumps(row), flush=True)


class Worker:
  """One measurement in a child process; its output goes to files (no pipe to fill up)."""

  def __init__(self, spec: Dict[str, Any], env: Dict[str, str], timeout_s: float):
    self.spec, self.timeout_s = spec, timeout_s
    self.out = tempfile.TemporaryFile("w+")
    self.err = tempfile.TemporaryFile("w+")
    cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--_worker", json.dumps(spec)]
    self.t0 = time.perf_counter()
    self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=self.out, stderr=self.err, text=True)

  def done(self) -> bool:
    if self.proc.poll() is None and time.perf_counter() - self.t0 > self.timeout_s:
      self.proc.kill()
      self.proc.wait()
      self.timed_out = True
    return self.proc.poll() is not None

  def result(self) -> Dict[str, Any]:
    self.proc.wait()
    self.out.seek(0)
    self.err.seek(0)
    stdout, stderr = self.out.read(), self.err.read()[-3000:]
    self.out.close()
    self.err.close()
    if getattr(self, "timed_out", False):
      return dict(self.spec, status="timeout", error=f"worker ran past {self.timeout_s:.0f} s")
    for line in reversed(stdout.splitlines()):
      if line.startswith(RESULT_TAG):
        return json.loads(line[len(RESULT_TAG):])
    return dict(self.spec, status="oom" if is_oom(stderr) else "error",
                error=f"worker exit {self.proc.returncode}: {stderr[-1500:]}")


def run_isolated(spec: Dict[str, Any], timeout_s: float, env: Dict[str, str]) -> Dict[str, Any]:
  w = Worker(spec, env, timeout_s)
  while not w.done():
    time.sleep(0.2)
  return w.result()


def spec_key(spec: Dict[str, Any]) -> tuple:
  return (spec["kind"], spec.get("impl"), spec.get("algo"), spec["num_envs"], spec.get("steps"),
          spec.get("updates"), spec.get("env_impl"), spec.get("mhsa_fused_grad"))


def precompile(plan: List[Dict[str, Any]], parallel: int, cache_dir: str, env: Dict[str, str],
               timeout_s: float, deadline: float = math.inf) -> Dict[tuple, Dict[str, Any]]:
  """Compiles the env and training programs `parallel` at a time into a shared XLA cache.

  Ours are compiled ahead of time from abstract shapes (no device memory); Brax's trainer cannot
  be, so it runs one untimed epoch. The measurements then load the programs from the cache and
  run one after another, alone on the device. No new compile starts after `deadline`
  (perf_counter): those programs compile in their own measurement.
  """
  env = dict(env, XLA_PYTHON_CLIENT_PREALLOCATE="false")  # several processes share the device
  # In the plan's order (what the targets need first): past the deadline, what is left to
  # compile in line is what the time budget would skip first anyway.
  todo = [dict(s, compile_only=True, cache_dir=cache_dir) for s in plan
          if s["kind"] in ("env", "train")]
  warp = [s for s in todo if s.get("env_impl") == "warp"]
  if warp:  # Warp's own kernels, first: beside the XLA compiles, not in the first measurement
    todo.insert(0, {"kind": "warp_kernels", "impl": "ours", "num_envs": 2, "env": warp[0]["env"],
                    "env_impl": "warp", "physics": "warp", "cache_dir": cache_dir})
  running: List[Worker] = []
  out: Dict[tuple, Dict[str, Any]] = {}
  while todo or running:
    if time.perf_counter() > deadline:
      todo = []
    while todo and len(running) < parallel:
      running.append(Worker(todo.pop(0), env, timeout_s))
    time.sleep(0.5)
    for w in [w for w in running if w.done()]:
      running.remove(w)
      r = w.result()
      out[spec_key(w.spec)] = r
      emit({"precompile": r.get("status"), **{k: r.get(k) for k in
            ("kind", "impl", "algo", "physics", "num_envs", "cold_compile_s", "error")}})
  return out


def precompile_share(plan: List[Dict[str, Any]], budget: float) -> List[Dict[str, Any]]:
  """The specs worth compiling ahead: with a time budget, only the leading env/train ones whose
  measurements (estimated as precompiled) fit in half of it. Compiling the whole sweep first
  can eat the budget that its first, most wanted, measurements needed (an H100 run with a 270 s
  budget spent ~170 s compiling 20 programs and then skipped Warp training)."""
  todo = [s for s in plan if s["kind"] in ("env", "train")]
  if not budget:
    return todo
  keep, total = [], 0.0
  for s in todo:
    total += estimate_s(s, [], precompiled=True)
    if keep and total > 0.5 * budget:
      break
    keep.append(s)
  return keep


def run_plan(plan: List[Dict[str, Any]], runner, budget: float, t0: float,
             pre: Dict[tuple, Dict[str, Any]], info: Dict[str, Any]) -> List[Dict[str, Any]]:
  """Runs the plan in order; after an OOM or a timeout, larger sizes of that series are skipped,
  and with a time budget, measurements that would end past it are skipped."""
  results: List[Dict[str, Any]] = []
  stopped: Dict[tuple, tuple] = {}   # (kind, impl, algo) -> (num_envs, why)
  for spec in plan:
    series = (spec["kind"], spec["impl"], spec.get("algo"), spec.get("env_impl"))
    p = pre.get(spec_key(spec))
    if p is not None and p.get("status") != "compiled":
      p = None  # the precompile failed (perhaps only beside the others): compile alone
    if series in stopped and spec["num_envs"] > stopped[series][0]:
      r = dict(spec, status="skipped", reason=f"after {stopped[series][1]} at {stopped[series][0]} envs")
    elif budget and time.perf_counter() - t0 + estimate_s(spec, results, p is not None) > budget:
      r = dict(spec, status="skipped", reason=f"time budget {budget:.0f} s")
    else:
      r = runner(spec)
      if p is not None and p.get("cold_compile_s") is not None:
        r["cold_compile_s"] = p["cold_compile_s"]
        r["compile_note"] = "cold_compile_s: parallel precompile; compile_s: with its cache"
    if r.get("status") in ("oom", "timeout"):
      stopped[series] = (spec["num_envs"], r["status"])
    r.pop("cache_dir", None)
    r.setdefault("device", info.get("device"))
    r.setdefault("backend", info.get("backend"))
    results.append(r)
    emit(r)
  return results


def run_in_process(spec: Dict[str, Any]) -> Dict[str, Any]:
  try:
    return measure(spec)
  except Exception as e:
    text = f"{type(e).__name__}: {e}"
    return dict(spec, status="oom" if is_oom(text) else "error", error=text[-2000:])


def env_steps_for(num_envs: int, target: int) -> int:
  return int(min(200, max(10, round(target / num_envs))))


def updates_for(num_envs: int, target: int) -> int:
  return max(1, round(target / (num_envs * UNROLL)))


def build_plan(args, gpu: bool, impls: Optional[List[Optional[str]]] = None) -> List[Dict[str, Any]]:
  """Ordered by what the targets need first, then the env sweep, then more train sizes.

  impls: the physics backends to measure (default: resolve_impls(args.impl, args.env)); each
  env and training row is measured once per backend, one after the other at each size, so that
  a time budget leaves whole comparisons. The SGD phase runs no physics: measured once.
  """
  if impls is None:
    impls = resolve_impls(getattr(args, "impl", None), args.env)
  env_sweep = list(args.num_envs or (GPU_ENV_SWEEP if gpu else
                                     (QUICK_ENV_SWEEP if args.quick else CPU_ENV_SWEEP)))
  train_sweep = list(args.train_num_envs or (GPU_TRAIN_SWEEP if gpu else CPU_TRAIN_SWEEP))
  if args.no_env:
    env_sweep = []
  if args.no_train:
    train_sweep = []
  env_target = args.env_steps_per_call or (500_000 if gpu else (4_000 if args.quick else 20_000))
  train_target = 250_000 if gpu else 2_048
  rep = args.repeats

  def tag(spec, impl):
    return dict(spec, env_impl=impl, physics=impl or "n/a")

  def env_spec(n, impl):
    return tag({"kind": "env", "impl": "ours", "num_envs": n,
                "steps": args.steps or env_steps_for(n, env_target), "repeats": rep,
                "actions": args.env_actions}, impl)

  def train_spec(n, trainer, algo, impl):
    return tag({"kind": "train", "impl": trainer, "algo": algo, "num_envs": n,
                "updates": args.updates or updates_for(n, train_target), "repeats": rep}, impl)

  def train_specs(n, with_env):
    """At size n: per backend env-only (with_env) and MHSA-CL-PPO, then Brax's, then our PPO."""
    specs = []
    for impl in impls:
      if with_env:
        specs.append(env_spec(n, impl))
      specs.append(train_spec(n, "ours", OURS_ALGOS[0], impl))
    if not args.skip_brax:
      specs += [train_spec(n, "brax", "brax-ppo", impl) for impl in impls]
    if not args.skip_ppo:
      specs += [train_spec(n, "ours", OURS_ALGOS[1], impl) for impl in impls]
    return specs

  plan: List[Dict[str, Any]] = []
  primary = train_sweep[0] if train_sweep else None
  if primary is not None:
    plan += train_specs(primary, primary in env_sweep)
    if not args.no_split:
      algos = OURS_ALGOS if not args.skip_ppo else OURS_ALGOS[:1]
      for a in algos:
        plan.append(tag({"kind": "sgd", "impl": "ours", "algo": a, "num_envs": primary,
                         "repeats": rep}, impls[0]))
        if a == OURS_ALGOS[0] and args.sgd_autodiff:   # beside it, so a time budget keeps both
          plan.append(dict(plan[-1], mhsa_fused_grad=False))
  plan += [env_spec(n, impl) for n in sorted(env_sweep) if n != primary for impl in impls]
  for n in train_sweep[1:]:
    with_env = n in env_sweep and all(p["num_envs"] != n or p["kind"] != "env" for p in plan)
    plan += train_specs(n, with_env)
  for spec in plan:
    spec["env"] = args.env
  return plan


def estimate_s(spec: Dict[str, Any], done: List[Dict[str, Any]], precompiled: bool = False) -> float:
  """Rough seconds for a measurement from what similar ones took."""
  same = [r for r in done if r.get("status") == "ok" and r["kind"] == spec["kind"]
          and r.get("impl") == spec.get("impl") and r.get("env_impl") == spec.get("env_impl")]
  if not same:
    if precompiled:
      return {"env": 25.0, "train": 35.0}.get(spec["kind"], 20.0)
    return {"env": 45.0, "train": 90.0, "sgd": 15.0}.get(spec["kind"], 60.0)
  last = same[-1]
  compile_s = max(r["compile_s"] for r in same)
  calls = 1 + spec.get("repeats", 3)
  if spec["kind"] == "env":
    steps = spec["num_envs"] * spec["steps"]
  elif spec["kind"] == "train":
    steps = spec["num_envs"] * UNROLL * spec["updates"]
  else:
    steps = spec["num_envs"] * UNROLL
  return compile_s + calls * steps / max(last["steps_per_s"], 1e-9) + 8.0


def row_physics(r: Dict[str, Any]) -> str:
  """A result row's physics backend; rows from before --impl existed were JAX (MJX)."""
  return r.get("physics") or r.get("env_impl") or "jax"


def _met(value: Optional[float], target: float) -> Optional[bool]:
  return None if value is None else value >= target


def cross_impl(ok: List[Dict[str, Any]]) -> Optional[Dict[str, Any]]:
  """Warp against JAX physics from rows of the same run (None unless both were measured), and
  the MuJoCo Warp targets: MHSA-CL-PPO training on Warp >= 0.7 x Warp env-only steps/s (at each
  size), and >= 2 x the JAX MHSA-CL-PPO training rate at 4,096 envs (this run's, and the fixed
  reference measured earlier)."""
  phys = {row_physics(r) for r in ok}
  if not {"jax", "warp"} <= phys:
    return None
  env = {(row_physics(r), r["num_envs"]): r["steps_per_s"] for r in ok if r["kind"] == "env"}
  train = {(row_physics(r), r["algo"], r["num_envs"]): r["steps_per_s"]
           for r in ok if r["kind"] == "train"}
  env_rows = [{"num_envs": n, "warp_env_sps": env[("warp", n)], "jax_env_sps": env[("jax", n)],
               "warp_over_jax": env[("warp", n)] / env[("jax", n)]}
              for n in sorted({n for (_, n) in env}) if ("warp", n) in env and ("jax", n) in env]
  train_rows = []
  for algo, n in sorted({(a, n) for (_, a, n) in train}, key=lambda k: (k[1], k[0])):
    w, j = train.get(("warp", algo, n)), train.get(("jax", algo, n))
    if w is not None and j is not None:
      train_rows.append({"algo": algo, "num_envs": n, "warp_train_sps": w, "jax_train_sps": j,
                         "warp_over_jax": w / j})
  algo = OURS_ALGOS[0]
  targets = []
  for n in sorted({n for (p, a, n) in train if p == "warp" and a == algo}):
    w, e = train[("warp", algo, n)], env.get(("warp", n))
    v = None if e is None else w / e
    targets.append({"target": "warp_train_over_warp_env", "algo": algo, "num_envs": n,
                    "value": v, "threshold": TARGET_WARP_TRAIN_OVER_WARP_ENV,
                    "met": _met(v, TARGET_WARP_TRAIN_OVER_WARP_ENV)})
  n = WARP_TARGET_NUM_ENVS
  w, j = train.get(("warp", algo, n)), train.get(("jax", algo, n))
  v = None if w is None or j is None else w / j
  targets.append({"target": "warp_train_over_jax_train", "algo": algo, "num_envs": n, "value": v,
                  "threshold": TARGET_WARP_OVER_JAX_TRAIN, "met": _met(v, TARGET_WARP_OVER_JAX_TRAIN)})
  v = None if w is None else w / REFERENCE_JAX_TRAIN_SPS
  targets.append({"target": "warp_train_over_reference_jax_train", "algo": algo, "num_envs": n,
                  "value": v, "threshold": TARGET_WARP_OVER_JAX_TRAIN,
                  "met": _met(v, TARGET_WARP_OVER_JAX_TRAIN),
                  "reference_sps": REFERENCE_JAX_TRAIN_SPS, "reference": REFERENCE_JAX_TRAIN_NOTE})
  # The measured comparisons decide; the fixed reference (another card, another day) is
  # shown beside them only.
  decided = [t["met"] for t in targets
             if t["target"] != "warp_train_over_reference_jax_train" and t["met"] is not None]
  return {"env": env_rows, "train": train_rows, "targets": targets,
          "targets_met": all(decided) if decided else None}


def summarize(results: List[Dict[str, Any]], startup: List[Dict[str, Any]],
              info: Dict[str, Any]) -> Dict[str, Any]:
  ok = [r for r in results if r.get("status") == "ok"]
  env = {(row_physics(r), r["num_envs"]): r["steps_per_s"] for r in ok if r["kind"] == "env"}
  train = {(row_physics(r), r["algo"], r["num_envs"]): r for r in ok if r["kind"] == "train"}
  sgd = {(r["algo"], r["num_envs"]): r for r in ok   # no physics in it; the default gradients
         if r["kind"] == "sgd" and r.get("mhsa_fused_grad", True)}
  gpu = info.get("backend") not in (None, "cpu")
  ratios = []
  for (phys, algo, n), r in sorted(train.items(), key=lambda kv: (kv[0][2], kv[0][1], kv[0][0])):
    if r["impl"] != "ours":
      continue
    row: Dict[str, Any] = {"physics": phys, "algo": algo, "num_envs": n,
                           "ours_train_sps": r["steps_per_s"]}
    e = env.get((phys, n))
    if e is not None:
      row["ours_env_sps"] = e
      row["ours_train_over_ours_env"] = r["steps_per_s"] / e
      # MHSA-CL-PPO's bar on Warp (0.7) is higher than the 0.6 of every other row.
      target = (TARGET_WARP_TRAIN_OVER_WARP_ENV if (phys, algo) == ("warp", OURS_ALGOS[0])
                else TARGET_TRAIN_OVER_ENV)
      row["target_train_over_env"] = target
      row["train_over_env_met"] = row["ours_train_over_ours_env"] >= target
    b = train.get((phys, "brax-ppo", n))
    if b is not None:
      row["brax_train_sps"] = b["steps_per_s"]
      row["ours_train_over_brax_train"] = r["steps_per_s"] / b["steps_per_s"]
      row["target_ours_over_brax"] = TARGET_OURS_OVER_BRAX
      row["ours_over_brax_met"] = row["ours_train_over_brax_train"] >= TARGET_OURS_OVER_BRAX
    s = sgd.get((algo, n))
    if s is not None:
      update_s = n * UNROLL / r["steps_per_s"]
      row["update_s"] = update_s
      row["sgd_s"] = s["sgd_s_per_update"]
      row["sgd_share"] = min(s["sgd_s_per_update"] / update_s, 1.0)
      row["rollout_share"] = 1.0 - row["sgd_share"]
      if e is not None:  # env alone would take this long for the update's env steps
        row["env_only_share"] = min(n * UNROLL / e / update_s, 1.0)
    ratios.append(row)
  checks = [v for r in ratios for k, v in r.items() if k.endswith("_met")]
  st = {r["label"]: r.get("first_log_s") for r in startup}
  summary = {"summary": True, **info, "targets_are_for": "one GPU", "gpu_run": gpu,
             "physics": sorted({row_physics(r) for r in results}),
             "ratios": ratios, "cross_impl": cross_impl(ok),
             "startup_first_update_s": st or None,
             "startup_target_s": TARGET_STARTUP_S if startup else None,
             "startup_cold_met": (st.get("cold") or math.inf) <= TARGET_STARTUP_S if startup else None,
             "throughput_targets_met": all(checks) if checks else None,
             "counts": {s: sum(r.get("status") == s for r in results)
                        for s in sorted({r.get("status") for r in results})}}
  return summary


def fmt_num(x, nd=0):
  if x is None or (isinstance(x, float) and not math.isfinite(x)):
    return "-"
  return f"{x:,.{nd}f}"


def mib(x):
  return "-" if x is None else f"{x / 2**20:,.0f}"


def markdown(results: List[Dict[str, Any]], startup: List[Dict[str, Any]],
             summary: Dict[str, Any]) -> str:
  order = {"env": 0, "train": 1, "sgd": 2}
  rows = sorted(results, key=lambda r: (order.get(r["kind"], 9), r.get("algo") or "", r["num_envs"],
                                        row_physics(r)))
  yn = lambda v: "-" if v is None else ("met" if v else "NOT met")
  lines = [f"Device: {summary.get('device')} ({summary.get('backend')}), jax {summary.get('jax')}", "",
           "| measurement | physics | num_envs | env steps/s | compile s | peak MiB | XLA MiB | status |",
           "|---|---|---:|---:|---:|---:|---:|---|"]
  for r in rows:
    name = r["kind"] if r["kind"] == "env" else f"{r['kind']} {r['impl']} {r.get('algo')}"
    if r.get("mhsa_fused_grad") is False:
      name += " (MHSA autodiff)"
    physics = row_physics(r) if r["kind"] != "sgd" else "-"
    lines.append(f"| {name} | {physics} | {r['num_envs']} | {fmt_num(r.get('steps_per_s'))} | "
                 f"{fmt_num(r.get('cold_compile_s', r.get('compile_s')), 1)} | {mib(r.get('peak_bytes'))} | "
                 f"{mib(r.get('xla_bytes'))} | {r.get('status')} |")
  if summary["ratios"]:
    lines += ["", "| physics | algo | num_envs | train/env | target | ours/brax | target >= 1.5 | "
              "SGD share | env-only share |", "|---|---|---:|---:|---|---:|---|---:|---:|"]
    for r in summary["ratios"]:
      goal = (f">= {r['target_train_over_env']}: {yn(r.get('train_over_env_met'))}"
              if "target_train_over_env" in r else yn(None))
      lines.append(f"| {r.get('physics', 'jax')} | {r['algo']} | {r['num_envs']} | "
                   f"{fmt_num(r.get('ours_train_over_ours_env'), 3)} | "
                   f"{goal} | {fmt_num(r.get('ours_train_over_brax_train'), 2)} | "
                   f"{yn(r.get('ours_over_brax_met'))} | {fmt_num(r.get('sgd_share'), 2)} | "
                   f"{fmt_num(r.get('env_only_share'), 2)} |")
  x = summary.get("cross_impl")
  if x:
    lines += ["", "| warp / jax, same run | num_envs | warp steps/s | jax steps/s | warp/jax |",
              "|---|---:|---:|---:|---:|"]
    for r in x["env"]:
      lines.append(f"| env only | {r['num_envs']} | {fmt_num(r['warp_env_sps'])} | "
                   f"{fmt_num(r['jax_env_sps'])} | {fmt_num(r['warp_over_jax'], 2)} |")
    for r in x["train"]:
      lines.append(f"| train {r['algo']} | {r['num_envs']} | {fmt_num(r['warp_train_sps'])} | "
                   f"{fmt_num(r['jax_train_sps'])} | {fmt_num(r['warp_over_jax'], 2)} |")
    names = {"warp_train_over_warp_env": "warp training / warp env-only",
             "warp_train_over_jax_train": "warp training / jax training (this run)",
             "warp_train_over_reference_jax_train":
                 f"warp training / reference {REFERENCE_JAX_TRAIN_SPS:,.0f} (jax, H200, fixed)"}
    lines += ["", "| Warp target | algo | num_envs | value | target | status |",
              "|---|---|---:|---:|---|---|"]
    for t in x["targets"]:
      lines.append(f"| {names.get(t['target'], t['target'])} | {t['algo']} | {t['num_envs']} | "
                   f"{fmt_num(t['value'], 2)} | >= {t['threshold']:g} | {yn(t['met'])} |")
  if summary["ratios"] or x:
    if summary.get("backend") == "cpu":
      lines.append("\n(The throughput targets are for one GPU; on CPU they are shown for reference.)")
  if startup:
    lines += ["", "| train.py start | first update line after (s) | run.train clock (s) | target <= 60 s | status |",
              "|---|---:|---:|---|---|"]
    for r in startup:
      lines.append(f"| {r['label']} | {fmt_num(r.get('first_log_s'), 1)} | "
                   f"{fmt_num(r.get('in_process_first_update_s'), 1)} | "
                   f"{'met' if r.get('target_met') else 'NOT met'} | {r['status']} |")
  return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--quick", action="store_true",
                 help=f"small CPU version: env sweep {QUICK_ENV_SWEEP}, train at 64 envs, 2 timed "
                      "calls, train.py startup; in-process")
  p.add_argument("--num-envs", type=int, nargs="+",
                 help=f"env-only sweep (default CPU {CPU_ENV_SWEEP}, GPU {GPU_ENV_SWEEP})")
  p.add_argument("--train-num-envs", type=int, nargs="+",
                 help=f"training sizes; the first is the primary (default CPU {CPU_TRAIN_SWEEP}, "
                      f"GPU {GPU_TRAIN_SWEEP})")
  p.add_argument("--updates", type=int, help="updates (= Brax training steps) per timed call "
                 "(default: about 250k env steps per call on GPU, 1 on CPU)")
  p.add_argument("--steps", type=int, help="env-only scan length per call (default: adaptive)")
  p.add_argument("--env-steps-per-call", type=int, help="env-only: env steps per call the "
                 "adaptive scan length (10..200) aims at (default 500k GPU, 20k CPU, 4k --quick)")
  p.add_argument("--env-actions", choices=("uniform", "gaussian"), default="uniform",
                 help="env-only actions: uniform in [-1, 1] (default) or N(0, 0.6) like the untrained policy")
  p.add_argument("--repeats", type=int, help="timed calls after the warm-up (default 3; 2 --quick)")
  p.add_argument("--env", default=ENV_NAME, help=f"registered env name (default {ENV_NAME})")
  p.add_argument("--impl", nargs="+", choices=IMPLS, default=["auto"],
                 help="physics backend(s) of the env config: every env and training row is measured "
                      "once per backend in this run (default: auto = MuJoCo Warp on a CUDA GPU when "
                      "warp-lang imports, else JAX); impls that resolve to the same backend run once")
  p.add_argument("--skip-brax", action="store_true", help="leave out Brax's PPO trainer")
  p.add_argument("--skip-ppo", action="store_true", help="leave out our plain PPO")
  p.add_argument("--no-env", action="store_true", help="no env-only sweep")
  p.add_argument("--no-train", action="store_true", help="no training measurements")
  p.add_argument("--no-split", action="store_true", help="no SGD-only timing (rollout vs SGD share)")
  p.add_argument("--sgd-autodiff", action="store_true",
                 help="time MHSA-CL-PPO's SGD phase a second time with the MHSA layer under plain "
                      "autodiff (mhsa_fused_grad=False) beside its hand-written VJP (the default)")
  p.add_argument("--mhsa-xla", action="store_true",
                 help="our trainers' MHSA layer from XLA's fusions (config mhsa_pallas=false) "
                      "instead of the default Pallas kernels, which run on one GPU; every train "
                      "and sgd row records mhsa_pallas")
  p.add_argument("--train-py-startup", action="store_true",
                 help="time `python train.py` to its first update, cold and warm cache (on with --quick)")
  p.add_argument("--no-startup", action="store_true", help="no train.py startup timing, even with --quick")
  p.add_argument("--startup-strict-cold", action="store_true",
                 help="also a cold start with MHSA_CLPPO_NO_CACHE=1 (the default cold run uses an "
                      "empty cache folder)")
  p.add_argument("--startup-timeout", type=float, default=600.0)
  p.add_argument("--isolate", dest="isolate", action="store_true", default=None,
                 help="each measurement in its own process: own peak memory, OOM-safe "
                      "(default, except with --quick)")
  p.add_argument("--no-isolate", dest="isolate", action="store_false")
  p.add_argument("--time-budget", type=float,
                 help="seconds; measurements estimated to end past it are skipped and recorded "
                      "(default 420 on GPU, none on CPU; 0 = none)")
  p.add_argument("--precompile", type=int, metavar="N",
                 help="compile the programs N at a time in worker processes before measuring one "
                      "at a time (default on GPU: min(8, cores/2); 0 = off; needs --isolate)")
  p.add_argument("--measure-timeout", type=float, default=400.0, help="seconds per isolated measurement")
  p.add_argument("--compile-cache", action="store_true",
                 help="use the project's persistent XLA cache (compile_s then shows cache hits)")
  p.add_argument("--out", help="write {meta, results, startup, summary} to this JSON file")
  p.add_argument("--_worker", help=argparse.SUPPRESS)
  return p


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  if os.environ.get("JAX_PLATFORMS", "") != "cpu":
    os.environ.setdefault("XLA_FLAGS", "--xla_gpu_triton_gemm_any=true")
  if args.compile_cache:
    from mhsa_clppo import utils
    utils.enable_compile_cache()
  if args.mhsa_xla:
    os.environ[XLA_MHSA_ENV] = "1"
  if args._worker:
    return worker_main(args._worker)
  for name in ("num_envs", "train_num_envs"):
    if any(n <= 0 for n in getattr(args, name) or []):
      print(f"error: --{name.replace('_', '-')} must be positive", file=sys.stderr)
      return 2
  if args.repeats is None:
    args.repeats = 2 if args.quick else 3
  if args.isolate is None:
    args.isolate = not args.quick
  t_begin = time.perf_counter()
  worker_env = dict(os.environ)
  worker_env["PYTHONPATH"] = str(REPO) + (os.pathsep + worker_env["PYTHONPATH"]
                                          if worker_env.get("PYTHONPATH") else "")
  # (3) first, while this process holds no accelerator memory.
  startup = run_startup(args) if ((args.quick or args.train_py_startup) and not args.no_startup) else []

  if args.isolate:  # this process only looks at the device; the workers allocate
    os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
  _quiet_imports()
  info = device_info()
  gpu = info["backend"] != "cpu"
  budget = args.time_budget if args.time_budget is not None else (420.0 if gpu else 0.0)
  impls = resolve_impls(args.impl, args.env)
  resolved = {req: (impls[0] if impls == [None] else resolve_impls([req], args.env)[0]) or "n/a"
              for req in args.impl}
  print(f"physics: {', '.join(f'{k} -> {v}' for k, v in resolved.items())} on {info['device']} "
        f"({info['backend']})" + ("" if env_has_impl(args.env) else f"; {args.env} has no impl setting"),
        file=sys.stderr, flush=True)
  plan = build_plan(args, gpu, impls)
  print(json.dumps({"physics": resolved,
                    "plan": [{k: v for k, v in s.items() if k != "repeats"} for s in plan],
                    "isolate": args.isolate, "time_budget_s": budget or None, **info}), flush=True)

  parallel = args.precompile if args.precompile is not None else (
      min(8, max(1, (os.cpu_count() or 1) // 2)) if gpu and args.isolate else 0)
  if parallel and not args.isolate:
    print("warning: --precompile needs --isolate; compiling in line", file=sys.stderr)
    parallel = 0
  t_meas = time.perf_counter()
  with tempfile.TemporaryDirectory(prefix="sps-xla-") as cache_dir:
    pre: Dict[tuple, Dict[str, Any]] = {}
    if parallel:
      plan = [dict(s, cache_dir=cache_dir) for s in plan]
      pre = precompile(precompile_share(plan, budget), parallel, cache_dir, worker_env,
                       args.measure_timeout,
                       deadline=t_meas + 0.5 * budget if budget else math.inf)
    def timeout_s():  # a hung worker must not eat the budget of the whole sweep
      if not budget:
        return args.measure_timeout
      return min(args.measure_timeout, max(60.0, budget - (time.perf_counter() - t_meas) + 60.0))

    runner = ((lambda s: run_isolated(s, timeout_s(), worker_env)) if args.isolate
              else run_in_process)
    results = run_plan(plan, runner, budget, t_meas, pre, info)

  summary = summarize(results, startup, info)
  summary.update(wall_s=time.perf_counter() - t_begin, precompile_parallel=parallel,
                 time_budget_s=budget or None)
  emit(summary)
  print()
  print(markdown(results, startup, summary))
  if args.out:
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {**info, "argv": [portable(a) for a in sys.argv[1:]], "isolate": args.isolate,
            "compile_cache": args.compile_cache,
            "physics": [i or "n/a" for i in impls], "physics_requested": resolved,
            "unroll_length": UNROLL, "num_minibatches": MINIBATCHES, "num_epochs": EPOCHS,
            "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    # The ahead-of-time compiles too: their cold times (Warp's kernels among them) are a cost a
    # fresh machine pays once, which the measurements, loading them from the cache, do not show.
    precompiled = [{k: v for k, v in r.items() if k != "cache_dir"} for r in pre.values()]
    out.write_text(json.dumps({"meta": meta, "results": results, "startup": startup,
                               "precompile": precompiled, "summary": summary}, indent=1) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
