"""Measurements: env steps/s of the env alone, of our trainer, of Brax's PPO and of one update's
SGD phase, each from one spec (a dict: kind, impl, algo, num_envs, ...) to one result row.

A measurement compiles (ahead of time where we own the function), runs one warm-up call (its
first result), then `repeats` timed calls; steps_per_s = env steps per call / median call time.
A row names what it measured (kind, impl, algo, num_envs, physics, env_set: the --env-set
overrides of its env, ...) and adds the timings, device memory and status "ok"; with compile_only
the programs are compiled into the XLA cache and not run (status "compiled").
"""

from __future__ import annotations

import copy
import functools
import math
import os
import pathlib
import statistics
import time
from typing import Any, Dict, List, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

# The folder that holds the mhsa_clppo package: in a checkout its root, beside train.py.
REPO = pathlib.Path(__file__).resolve().parents[2]
ENV_NAME = "UnderactuatedHandCubeFlip"
UNROLL, MINIBATCHES, EPOCHS = 32, 16, 8      # train.py GPU_DEFAULTS per-update settings
XLA_MHSA_ENV = "MHSA_CLPPO_BENCH_XLA_MHSA"   # "1": --mhsa-xla (read by _ours_cfg)


def repo_on_path(env: Dict[str, str]) -> Dict[str, str]:
  """`env` with REPO first on its PYTHONPATH: a child process imports this mhsa_clppo."""
  rest = env.get("PYTHONPATH")
  return dict(env, PYTHONPATH=str(REPO) + (os.pathsep + rest if rest else ""))


def num_minibatches(num_envs: int) -> int:
  """gcd(16, num_envs) minibatches per epoch, so that Brax's batch_size (num_envs / minibatches)
  stays whole."""
  return math.gcd(MINIBATCHES, num_envs)


_ENVS: Dict[tuple, Any] = {}


def env_has_physics(name: str = ENV_NAME) -> bool:
  """Whether the env's config chooses a physics backend (`physics`); test envs have none."""
  from mhsa_clppo import envs
  return "physics" in envs.get_default_config(name)


def resolve_physics(requested, name: str = ENV_NAME) -> List[Optional[str]]:
  """The distinct backends ("jax" / "warp") that the requested ones give here, in order;
  [None] for an env without a `physics` setting (every --physics is then the same env)."""
  if not env_has_physics(name):
    return [None]
  from mhsa_clppo.envs import hand_cube
  out: List[Optional[str]] = []
  for physics in requested or ("auto",):
    r = hand_cube.resolve_physics(physics)
    if r not in out:
      out.append(r)
  return out


def env_overrides(name: str = ENV_NAME, physics: Optional[str] = None,
                  env_set: Sequence[str] = ()) -> Dict[str, Any]:
  """The env config overrides of a measurement: `physics` (None, or an env without the setting:
  the config's own), then the --env-set 'KEY=VALUE' strings."""
  from mhsa_clppo import config as config_lib
  out: Dict[str, Any] = {}
  if physics is not None and env_has_physics(name):
    out["physics"] = physics
  out.update(config_lib.parse_sets(env_set, "--env-set"))
  return out


def check_env_set(name: str, env_set: Sequence[str]) -> None:
  """Refuses, with one line (ConfigError / ValueError), --env-set strings that every measurement
  would fail on: a bad KEY=VALUE, an unknown key, a value of the wrong type or one the env's
  validate_config refuses. Builds nothing, so that it can run before the first compile."""
  from mhsa_clppo import config as config_lib
  from mhsa_clppo import envs
  sets = config_lib.parse_sets(env_set, "--env-set")
  if "physics" in sets:   # it would turn every --physics backend into the same one
    raise config_lib.ConfigError("--env-set physics: choose the backends with --physics")
  cfg = config_lib.apply_overrides(envs.get_default_config(name), sets, what="env config")
  if env_has_physics(name):   # the hand's config (test envs have their own rules, or none)
    from mhsa_clppo.envs import hand_cube
    hand_cube.validate_config(cfg)


def _env(name: str = ENV_NAME, physics: Optional[str] = None, env_set: Sequence[str] = ()):
  """The env `name` on `physics` with the --env-set overrides (env_overrides), built once per
  setting."""
  key = (name, physics, tuple(env_set))
  if key not in _ENVS:
    from mhsa_clppo import envs
    _ENVS[key] = envs.load(name, config_overrides=env_overrides(name, physics, env_set))
  return _ENVS[key]


def device_info() -> Dict[str, Any]:
  d = jax.devices()[0]
  return {"backend": jax.default_backend(), "device": d.device_kind, "num_devices": jax.device_count(),
          "jax": jax.__version__}


def memory() -> Dict[str, Optional[int]]:
  """Device 0's allocator peak and limit (None on CPU, which reports no memory stats)."""
  stats = jax.devices()[0].memory_stats() or {}
  return {"peak_bytes": stats.get("peak_bytes_in_use"), "bytes_limit": stats.get("bytes_limit")}


def xla_bytes(compiled) -> Optional[int]:
  try:
    m = compiled.memory_analysis()
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
               - m.alias_size_in_bytes)
  except Exception:  # not every backend reports it
    return None


def _block(x):
  return jax.block_until_ready(x)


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
                physics: Optional[str] = None, env_set: Sequence[str] = ()) -> Dict[str, Any]:
  """(a) Env-only: `steps` env steps of `num_envs` envs per call, random actions, auto-reset.

  actions: "uniform" in [-1, 1] (the default), or "gaussian": N(0, 0.6) like our untrained
  policy (MJX's Newton solver stops early when it converges, so the step cost depends on the
  state that the actions lead to).
  physics: the env's backend ("jax" / "warp"; None: the env config's default). With Warp
  the call also counts env steps that overflowed its contact / constraint buffers
  (overflow_frac: a rate measured with dropped contacts is not the real one).
  """
  from mhsa_clppo.training import acting
  env = _env(env_name, physics, env_set)
  # The batch size matters to Warp: its contact buffers are shared by the batch's worlds.
  wrapped = acting.wrap_env(env, env.config.episode_length, num_envs)
  count_overflow = env.physics == "warp"   # the JAX program stays as it was

  def run(state, reset_state, key):
    def body(s, k):
      if actions == "gaussian":
        a = 0.6 * jax.random.normal(k, (num_envs, env.action_size))
      else:
        a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
      nxt = wrapped.step(s, a)
      out = {"dones": nxt.done.sum()}
      if count_overflow:   # the batch's contacts (one shared buffer) and each world's rows
        impl = nxt.pipeline_state._impl  # pylint: disable=protected-access
        out.update(overflow=nxt.metrics["overflow"].sum(), contacts=impl.nacon.max(),
                   efc_rows=impl.nefc.max())
      return acting.swap_in_resets(nxt, reset_state, nxt.done), out
    s, out = jax.lax.scan(body, state, jax.random.split(key, steps))
    return s, {k: (v.max() if k in ("contacts", "efc_rows") else v.sum()) for k, v in out.items()}

  row = {"kind": "env", "impl": "ours", "algo": None, "num_envs": num_envs, "steps": steps,
         "actions": actions, "physics": env.physics}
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
    out = box["out"]
    row["overflow_frac"] = float(out["overflow"]) / (num_envs * steps)
    # The buffers as used in the last call against their sizes: contacts are one buffer of
    # naconmax x num_envs shared by the batch, constraint rows njmax per world.
    c = env.config
    row.update(peak_contacts=int(out["contacts"]), contact_capacity=int(c.naconmax) * num_envs,
               peak_contacts_per_env=float(out["contacts"]) / num_envs, naconmax=int(c.naconmax),
               peak_efc_rows=int(out["efc_rows"]), njmax=int(c.njmax))
  return _finish(row, t_start, t_first, times, num_envs * steps)


def _constant_ctrl(mj_model, num_envs: int) -> np.ndarray:
  """[num_envs, nu] random commands inside the actuators' ranges, fixed for the whole call."""
  lo, hi = mj_model.actuator_ctrlrange.T
  return np.random.default_rng(0).uniform(lo, hi, (num_envs, mj_model.nu)).astype(np.float32)


def measure_ceiling(num_envs: int, steps: int, repeats: int, env_name: str = ENV_NAME,
                    env_set: Sequence[str] = ()) -> Dict[str, Any]:
  """(c) The physics ceiling: MuJoCo Warp alone, no JAX and no env logic, on the env's own
  MjModel and buffers (naconmax * num_envs contacts, njmax rows per world), from the model's
  qpos0 with constant random commands. One env step (n_substeps mjw.step calls) is captured once
  in a CUDA graph and replayed `steps` times per call; steps_per_s counts env-step equivalents.
  """
  # Warp allocates its own buffers beside JAX's: JAX must not take 75% of the card first.
  os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
  import warp as wp  # pylint: disable=import-outside-toplevel
  from mujoco.mjx.third_party import mujoco_warp as mjw  # pylint: disable=import-outside-toplevel
  env = _env(env_name, "warp", env_set)   # its buffer sizes; no JAX, so no graph mode
  mjm, c = env.mj_model, env.config
  t_start = time.perf_counter()
  m = mjw.put_model(mjm)
  d = mjw.make_data(mjm, nworld=num_envs, naconmax=int(c.naconmax) * num_envs, njmax=int(c.njmax))
  wp.copy(d.ctrl, wp.array(_constant_ctrl(mjm, num_envs), dtype=wp.float32))

  def env_step():
    for _ in range(env.n_substeps):
      mjw.step(m, d)

  env_step()   # loads (or builds) the kernels, outside the capture
  wp.synchronize_device()
  with wp.ScopedCapture() as capture:
    env_step()
  graph = capture.graph

  def call():
    for _ in range(steps):
      wp.capture_launch(graph)
    wp.synchronize_device()

  call()
  t_first = time.perf_counter()
  times = _timed_calls(call, repeats)   # call() syncs Warp's device itself; nothing to block on
  row = {"kind": "ceiling", "impl": "mujoco_warp", "algo": None, "num_envs": num_envs,
         "steps": steps, "physics": env.physics, "naconmax": int(c.naconmax),
         "njmax": int(c.njmax), "n_substeps": env.n_substeps,
         "warp_bytes": _warp_bytes(d)}
  return _finish(row, t_start, t_first, times, num_envs * steps)


def _warp_bytes(d) -> int:
  """Device bytes of a mujoco_warp Data's arrays (what the batch's physics state holds)."""
  import dataclasses  # pylint: disable=import-outside-toplevel
  import warp as wp  # pylint: disable=import-outside-toplevel
  total = 0
  for f in dataclasses.fields(d):
    v = getattr(d, f.name)
    if isinstance(v, wp.array):
      total += v.capacity
    elif dataclasses.is_dataclass(v):
      total += _warp_bytes(v)
  return total


def measure_mjx_step(num_envs: int, steps: int, repeats: int, env_name: str = ENV_NAME,
                     physics: Optional[str] = None, env_set: Sequence[str] = ()) -> Dict[str, Any]:
  """(d) The env's physics call alone, in JAX: n_substeps vmapped mjx.step per env step on the
  env's own batched Data (its reset, its buffers), constant random commands, one jitted scan; no
  env logic (latency queue, slew, observation, reward, resets). Between the ceiling and env-only:
  ceiling -> this row prices the JAX/FFI path, this row -> env-only the env's JAX logic."""
  from mujoco import mjx  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.training import acting
  env = _env(env_name, physics, env_set)
  wrapped = acting.wrap_env(env, env.config.episode_length, num_envs)
  model = env.mjx_model
  t_start = time.perf_counter()
  data = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), num_envs)).pipeline_state
  data = data.replace(ctrl=jnp.asarray(_constant_ctrl(env.mj_model, num_envs)))
  substep = jax.vmap(mjx.step, in_axes=(None, 0))

  def run(d):
    def body(d, _):
      return jax.lax.fori_loop(0, env.n_substeps, lambda _, x: substep(model, x), d), None
    return jax.lax.scan(body, d, None, length=steps)[0]

  t0 = time.perf_counter()
  compiled = jax.jit(run, donate_argnums=(0,)).lower(data).compile()
  xla_compile_s = time.perf_counter() - t0
  box = {"d": _block(compiled(data))}
  t_first = time.perf_counter()

  def call():
    box["d"] = compiled(box["d"])
    return box["d"].qpos

  times = _timed_calls(call, repeats)
  row = {"kind": "mjx_step", "impl": "mjx", "algo": None, "num_envs": num_envs, "steps": steps,
         "physics": env.physics, "xla_compile_s": xla_compile_s,
         "xla_bytes": xla_bytes(compiled)}
  return _finish(row, t_start, t_first, times, num_envs * steps)


def _ours_cfg(algo: str, num_envs: int, env_name: str, physics: Optional[str] = None,
              env_set: Sequence[str] = ()):
  from mhsa_clppo import config as config_lib
  from mhsa_clppo.training import ppo
  cfg = ppo.default_config(algo, env_name)
  # The trainer config holds the env's config: the same overrides as the env it is given.
  cfg = config_lib.apply_overrides(
      cfg, {f"env.{k}": v for k, v in env_overrides(env_name, physics, env_set).items()},
      what="trainer config")
  cfg.num_envs = num_envs
  cfg.unroll_length = UNROLL
  cfg.num_minibatches = num_minibatches(num_envs)
  cfg.num_epochs = EPOCHS
  # --mhsa-xla (carried to isolated workers by the environment): the MHSA layer from XLA's
  # fusions instead of the config's default Pallas kernels (which run on one GPU only).
  if os.environ.get(XLA_MHSA_ENV) == "1":
    cfg.mhsa_pallas = False
  return cfg


def _pallas_fields(agent) -> Dict[str, Any]:
  """{"mhsa_pallas": whether the agent's MHSA core ran as Pallas kernels (ppo.uses_pallas
  decided), and if so their shape, e.g. "pallas_config": "32x2x4"}."""
  if not (agent.actor.use_mhsa and agent.actor.mhsa_pallas):
    return {"mhsa_pallas": False}
  from mhsa_clppo.training import pallas_attention as pa
  return {"mhsa_pallas": True, "pallas_config": f"{pa.BLOCK}x{pa.NUM_WARPS}x{pa.ROWS}"}


def measure_train_ours(algo: str, num_envs: int, updates: int, repeats: int,
                       env_name: str = ENV_NAME, compile_only: bool = False,
                       physics: Optional[str] = None, env_set: Sequence[str] = ()) -> Dict[str, Any]:
  """(b) Our trainer: `updates` whole updates per ppo.train_chunk call."""
  from mhsa_clppo.training import ppo
  cfg = _ours_cfg(algo, num_envs, env_name, physics, env_set)
  env = _env(env_name, physics, env_set)
  agent = ppo.make_agent(cfg, env=env)   # wraps the env for cfg.num_envs (Warp's batch size)
  count = np.int32(updates)   # traced, as run.train passes it: the program train.py runs
  if compile_only:
    t0 = time.perf_counter()
    state = jax.eval_shape(lambda k: ppo.init_state(agent, k), jax.random.PRNGKey(0))
    ppo.train_chunk.lower(agent, state, updates, count).compile()
    return {"kind": "train", "impl": "ours", "algo": algo, "num_envs": num_envs, "updates": updates,
            "physics": env.physics, "status": "compiled", "cold_compile_s": time.perf_counter() - t0}
  t_start = time.perf_counter()
  state = _block(ppo.init_state(agent, jax.random.PRNGKey(0)))
  t0 = time.perf_counter()
  compiled = ppo.train_chunk.lower(agent, state, updates, count).compile()
  xla_compile_s = time.perf_counter() - t0
  state, _ = _block(compiled(state, count))
  t_first = time.perf_counter()
  box = {"s": state}

  def call():
    box["s"], m = compiled(box["s"], count)
    return m

  times = _timed_calls(call, repeats)
  row = {"kind": "train", "impl": "ours", "algo": algo, "num_envs": num_envs, "updates": updates,
         "physics": env.physics, **_pallas_fields(agent),
         "unroll_length": UNROLL, "num_minibatches": cfg.num_minibatches, "num_epochs": EPOCHS,
         "xla_compile_s": xla_compile_s, "xla_bytes": xla_bytes(compiled)}
  return _finish(row, t_start, t_first, times, updates * agent.steps_per_update)


def sgd_phase(algo: str, num_envs: int, env_name: str = ENV_NAME, physics: Optional[str] = None,
              fused_grad: bool = True, pallas: Optional[bool] = None,
              env_set: Sequence[str] = ()) -> Dict[str, Any]:
  """ppo.update's SGD phase (K epochs x M minibatches) compiled ahead of time on a random batch of
  one update's size [num_envs * 32, ...], warmed up once. Returns {"call": a no-argument function
  running it once more (carry donated and kept), "cfg", "agent", "steps" (env steps of one update),
  "physics", "xla_compile_s", "xla_bytes", "t_start", "t_first"}. No physics runs here."""
  from mhsa_clppo.training import ppo
  cfg = _ours_cfg(algo, num_envs, env_name, physics, env_set)
  cfg.mhsa_fused_grad = fused_grad
  if pallas is not None:
    cfg.mhsa_pallas = pallas
  env = _env(env_name, physics, env_set)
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

  return {"call": call, "cfg": cfg, "agent": agent, "steps": n, "physics": env.physics,
          "xla_compile_s": xla_compile_s, "xla_bytes": xla_bytes(compiled), "t_start": t_start,
          "t_first": t_first}


def measure_sgd(algo: str, num_envs: int, repeats: int, env_name: str = ENV_NAME,
                physics: Optional[str] = None, fused_grad: bool = True,
                env_set: Sequence[str] = ()) -> Dict[str, Any]:
  """The SGD phase of one update (as in ppo.update) on a random batch of the same size.

  No physics runs here: one measurement serves every backend of the same (algo, num_envs).
  fused_grad: the config's mhsa_fused_grad (False: the MHSA layer under plain autodiff).
  """
  # Plain autodiff is an XLA layer: the Pallas core (which takes precedence) is off for it.
  ph = sgd_phase(algo, num_envs, env_name, physics, fused_grad,
                 pallas=None if fused_grad else False, env_set=env_set)
  cfg, n = ph["cfg"], ph["steps"]
  m = cfg.num_minibatches
  times = _timed_calls(ph["call"], repeats)
  row = {"kind": "sgd", "impl": "ours", "algo": algo, "num_envs": num_envs,
         "physics": ph["physics"], "num_minibatches": m,
         "num_epochs": cfg.num_epochs, "minibatch_size": n // m, "mhsa_fused_grad": fused_grad,
         **_pallas_fields(ph["agent"]), "sgd_s_per_update": statistics.median(times),
         "xla_compile_s": ph["xla_compile_s"], "xla_bytes": ph["xla_bytes"]}
  # steps_per_s here = env steps of one update / SGD seconds (what SGD alone would allow).
  return _finish(row, ph["t_start"], ph["t_first"], times, n)


def install_brax_shims() -> List[str]:
  """Brax 0.14.2's PPO calls jax.device_put_replicated, which JAX >= 0.10 removed.

  The replacement stacks each leaf once per device and places it with the sharding that
  Brax's jax.pmap gives its own outputs (a 1-d mesh named like the pmap axis, 'i'): with any
  other sharding the second training epoch compiles the whole program again.
  """
  if hasattr(jax, "device_put_replicated"):
    return []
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
  from brax.envs.wrappers import training as brax_training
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
                       physics: Optional[str] = None, env_set: Sequence[str] = ()) -> Dict[str, Any]:
  """(c) Brax's PPO trainer on our env; one epoch = `updates` training steps = our updates.

  On MuJoCo Warp physics Brax gets brax_batch_axis_wrap_fn as its wrap_env_fn; on JAX physics
  its own wrappers, as before.
  """
  shims = install_brax_shims()
  from brax.training.agents.ppo import networks as brax_networks
  from brax.training.agents.ppo import train as brax_ppo_train
  env = _env(env_name, physics, env_set)
  extra = {"wrap_env_fn": brax_batch_axis_wrap_fn(num_envs)} if env.physics == "warp" else {}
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
            "updates": updates, "physics": env.physics, "status": "compiled",
            "cold_compile_s": marks[0]["t"] - t_start}
  epoch_s = [marks[0]["walltime"]] + [b["walltime"] - a["walltime"] for a, b in zip(marks, marks[1:])]
  times = epoch_s[1:]
  row = {"kind": "train", "impl": "brax", "algo": "brax-ppo", "num_envs": num_envs,
         "updates": updates, "physics": env.physics,
         "brax_wrap_env_fn": "brax_batch_axis_wrap_fn" if extra else None,
         "unroll_length": UNROLL, "num_minibatches": m,
         "batch_size": num_envs // m, "num_updates_per_batch": EPOCHS,
         "brax_sps_reported": [round(x["sps"], 1) for x in marks], "shims": shims,
         "train_call_s": t_end - t_start}
  out = _finish(row, t_start, marks[0]["t"], times, updates * per_step)
  out["first_epoch_s"] = epoch_s[0]
  return out


def warm_warp_kernels(env_name: str = ENV_NAME, num_envs: int = 2,
                      env_set: Sequence[str] = ()) -> Dict[str, Any]:
  """Runs one reset and one step on Warp physics (2 envs), so that Warp builds its kernels into
  its disk cache (~/.cache/warp): an XLA compile alone does not build them, and they do not
  depend on the batch size. In the precompile phase, beside the XLA compiles."""
  from mhsa_clppo.training import acting
  t0 = time.perf_counter()
  env = _env(env_name, "warp", env_set)
  wrapped = acting.wrap_env(env, env.config.episode_length, num_envs)
  state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), num_envs))
  _block(jax.jit(wrapped.step)(state, jnp.zeros((num_envs, env.action_size))))
  return {"kind": "warp_kernels", "num_envs": num_envs, "physics": env.physics,
          "status": "compiled", "cold_compile_s": time.perf_counter() - t0}


def set_compile_cache(path: str) -> None:
  """Persistent XLA cache for every compile (the precompile workers fill it)."""
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def run(spec: Dict[str, Any]) -> Dict[str, Any]:
  """The result row of one spec, in this process (exceptions propagate)."""
  kind, name = spec["kind"], spec.get("env", ENV_NAME)
  if spec.get("cache_dir"):
    set_compile_cache(spec["cache_dir"])
  only = bool(spec.get("compile_only"))
  physics = spec.get("physics")   # the backend asked for; "n/a": an env without the setting
  # --env-set 'KEY=VALUE' strings, applied to every env this spec builds, and recorded in its row.
  env_set = list(spec.get("env_set") or [])
  if kind == "env":
    r = measure_env(spec["num_envs"], spec["steps"], spec["repeats"], spec.get("actions", "uniform"),
                    name, compile_only=only, physics=physics, env_set=env_set)
  elif kind == "train" and spec["impl"] == "ours":
    r = measure_train_ours(spec["algo"], spec["num_envs"], spec["updates"], spec["repeats"], name,
                           compile_only=only, physics=physics, env_set=env_set)
  elif kind == "train" and spec["impl"] == "brax":
    r = measure_train_brax(spec["num_envs"], spec["updates"], spec["repeats"], name,
                           compile_only=only, physics=physics, env_set=env_set)
  elif kind == "sgd":
    r = measure_sgd(spec["algo"], spec["num_envs"], spec["repeats"], name, physics=physics,
                    fused_grad=spec.get("mhsa_fused_grad", True), env_set=env_set)
  elif kind == "ceiling":
    r = measure_ceiling(spec["num_envs"], spec["steps"], spec["repeats"], name, env_set)
  elif kind == "mjx_step":
    r = measure_mjx_step(spec["num_envs"], spec["steps"], spec["repeats"], name, physics=physics,
                         env_set=env_set)
  elif kind == "warp_kernels":
    r = warm_warp_kernels(name, spec.get("num_envs", 2), env_set)
  elif kind == "probe":
    r = {"kind": "probe", "status": "ok"}
  else:
    raise ValueError(f"unknown measurement {spec}")
  if kind != "probe":
    r["env_set"] = env_set
  r.update(device_info(), env=name)
  return r
