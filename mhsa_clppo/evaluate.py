"""Evaluate a trained policy from its orbax checkpoint: the paper's 10,000-episode success table
(Tables 4 and 5), a video of a few episodes and the MHSA attention map.

  python -m mhsa_clppo.evaluate --checkpoint runs/mhsa-cl-ppo-s0            # 10,000 episodes
  python -m mhsa_clppo.evaluate --checkpoint runs/x --episodes 1000 --json  # + JSON last line
  python -m mhsa_clppo.evaluate --checkpoint runs/x --video flip.gif --attention attention.png
  python -m mhsa_clppo.evaluate --checkpoint runs/x --backend mujoco        # plain MuJoCo, 200 eps

--checkpoint takes a train.py --out folder (its latest step), its checkpoints/ folder or one
step folder. The agent is rebuilt from the checkpoint's saved config alone (the trainer's
default_config(algo) updated with it), the learner state restored, and the policy (the
trainer module's `make_policy`) run on N fresh episodes of the env named in the config, always
with the final success criterion delta_align > 0.9 (and not dropped). An episode ends on success,
drop, blow-up or the env's time limit (episode_length control steps). Episode i's start state and
action noise depend only on (seed, i): the same seed gives the same numbers, --num-envs changes
them at most through float rounding of batched maths, and the two backends start episode i from
the same state. On a GPU, evaluate turns on --xla_gpu_deterministic_ops (MJX's scatter-adds are
otherwise order-dependent) and uses full float32 matrix products (--matmul-precision; JAX's
default TF32 shifts the physics and the success rate by several points).

Backends: mjx (default) runs --num-envs episodes at a time batched on the device (jit(vmap) env
inside a lax.while_loop over the steps; a slot whose episode ends starts the next episode index,
8 x num_envs episodes per device call); mujoco steps the same XML with plain MuJoCo (float64)
on one CPU core, a few episodes at a time in a Python loop (mhsa_clppo/mujoco_backend.py): a
cross-check of the MJX physics that does not scale with a device, so its default is 200 episodes.

Rendering (--video, --thumbnail) is offscreen with mujoco.Renderer: MUJOCO_GL=egl on a GPU machine,
osmesa otherwise, unless MUJOCO_GL is set. mp4 needs imageio-ffmpeg; without it a GIF is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Sequence


def _setup_gl() -> None:
  """MUJOCO_GL / PYOPENGL_PLATFORM for offscreen rendering; must run before `import mujoco`.

  egl on a GPU machine, osmesa otherwise, unless MUJOCO_GL is set already. Only where the
  library is installed: `import mujoco` itself fails if MUJOCO_GL names an absent one, and
  evaluating needs no rendering (--video then says rendering failed).
  """
  import ctypes.util  # pylint: disable=import-outside-toplevel
  if "MUJOCO_GL" not in os.environ and "mujoco" not in sys.modules:
    import jax  # pylint: disable=import-outside-toplevel
    gl = "egl" if jax.default_backend() == "gpu" else "osmesa"
    if ctypes.util.find_library({"egl": "EGL", "osmesa": "OSMesa"}[gl]) is not None:
      os.environ["MUJOCO_GL"] = gl
  if os.environ.get("MUJOCO_GL") in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def _setup_xla() -> None:
  """Deterministic GPU ops: MJX's scatter-adds are otherwise atomic, so their float sums (and
  then borderline episodes) change from run to run; measured on an H100, 6,171 vs 6,202
  successes in 10,000 for the same seed. Only effective before JAX starts its backend."""
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_gpu_deterministic_ops" not in flags:
    os.environ["XLA_FLAGS"] = (flags + " --xla_gpu_deterministic_ops=true").strip()


_setup_xla()
_setup_gl()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mhsa_clppo import envs  # noqa: E402
from mhsa_clppo.envs import hand_cube  # noqa: E402
from mhsa_clppo.training import acting, checkpoint, networks, run  # noqa: E402

BACKENDS = ("mjx", "mujoco")
FINAL_TARGET = acting.FINAL_TARGET            # 0.9, the paper's final criterion
DEFAULT_EPISODES = {"mjx": 10_000, "mujoco": 200}
VIDEO_EXTS = (".gif", ".mp4")
MATMUL_PRECISIONS = ("highest", "default")
# Episode outcomes, per episode.
TIMEOUT, SUCCESS, DROPPED, UNSTABLE = 0, 1, 2, 3
OUTCOME_NAMES = {TIMEOUT: "timeout", SUCCESS: "success", DROPPED: "dropped", UNSTABLE: "unstable"}
RECORD_EPISODES = 4  # MJX: the first episodes of every chunk keep their qpos trajectory (--video)
CHUNK_ROUNDS = 8     # MJX: one device call runs 8 x num_envs episodes (slots refill)


class EvaluationError(Exception):
  """Anything that stops an evaluation, with a one-line message for the user."""


def default_num_envs(backend: str = "mjx") -> int:
  """Episodes run at once: 10,000 on an accelerator, 1,000 on a CPU (mjx); 50 with mujoco."""
  if backend == "mujoco":
    return 50
  return 1000 if jax.default_backend() == "cpu" else 10_000


def wilson_interval(k: int, n: int, z: float = 1.959964) -> List[float]:
  """95% Wilson score interval of a binomial proportion k/n."""
  if n <= 0:
    return [0.0, 1.0]
  p = k / n
  denom = 1.0 + z * z / n
  centre = (p + z * z / (2 * n)) / denom
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
  return [max(0.0, centre - half), min(1.0, centre + half)]


# --- loading -----------------------------------------------------------------------------------
@dataclasses.dataclass
class Loaded:
  """A restored checkpoint: what evaluation needs, rebuilt from the saved config alone."""
  step_dir: pathlib.Path
  config: Any                  # the trainer ConfigDict
  module: Any                  # the trainer module (ppo.py, ddpg.py)
  agent: Any
  env: Any                     # the env, unwrapped (Brax Env)
  state: Any                   # the restored learner state
  step: int                    # the checkpoint's step (updates done)
  env_steps: Optional[int]     # env steps trained
  _runners: Dict = dataclasses.field(default_factory=dict)

  @property
  def algo(self) -> str:
    return str(self.config.algo)

  @property
  def episode_length(self) -> int:
    return int(self.env.config.episode_length) if hasattr(self.env, "config") else 100

  def attention_fn(self, state=None) -> Optional[Callable]:
    """fn(obs [B, n]) -> attention [B, heads, n, n] of the policy, or None if it has none.

    A trainer module may define `make_attention(agent, state)`; otherwise a PPO-family actor
    (networks.Actor with use_mhsa) is read with networks.actor_attention.
    """
    state = self.state if state is None else state
    make = getattr(self.module, "make_attention", None)
    if make is not None:
      return make(self.agent, state)
    actor = getattr(self.agent, "actor", None)
    if (isinstance(actor, networks.Actor) and actor.use_mhsa and hasattr(state, "actor_params")
        and hasattr(state, "normalizer")):
      return lambda obs: networks.actor_attention(actor, state.actor_params,
                                                  networks.normalize(state.normalizer, obs))
    return None

  @property
  def has_attention(self) -> bool:
    return self.attention_fn() is not None


def _find_step_dir(path) -> pathlib.Path:
  p = pathlib.Path(path)
  try:
    return checkpoint.find_step_dir(p)
  except checkpoint.CheckpointError:
    seeds = sorted(d.name for d in p.glob("seed*") if d.is_dir()) if p.is_dir() else []
    if seeds:
      raise checkpoint.CheckpointError(
          f"{p} holds a multi-seed run ({', '.join(seeds[:4])}{', ...' if len(seeds) > 4 else ''}): "
          f"pass one seed's folder, e.g. {p / seeds[0]}") from None
    raise


def _check_shapes(step_dir: pathlib.Path, template) -> None:
  """One-line error naming the first array whose saved shape differs from what the config builds."""
  import orbax.checkpoint as ocp  # pylint: disable=import-outside-toplevel
  want = {k: tuple(v.shape) for k, v in checkpoint._flat(template).items()}  # pylint: disable=protected-access
  try:
    with ocp.StandardCheckpointer() as ckptr:
      meta = ckptr.metadata(step_dir.resolve() / "state")
    meta = getattr(meta, "item_metadata", meta)
    have = {k: tuple(v.shape) for k, v in meta.items()}
  except Exception as e:  # unreadable metadata: restore() reports it
    del e
    return
  order = lambda k: ("_opt" in k or "target" in k, k)   # name a network's own array first
  missing = sorted(set(want) - set(have), key=order)
  extra = sorted(set(have) - set(want), key=order)
  differ = sorted((k for k in set(want) & set(have) if want[k] != have[k]), key=order)
  if not (missing or extra or differ):
    return
  if differ:
    k = differ[0]
    detail = f"{k} is {have[k]} in the files but {want[k]} in the network the config builds"
  elif missing:
    detail = f"{missing[0]} is missing from the files"
  else:
    detail = f"the files hold {extra[0]}, which the network the config builds has not"
  n = len(missing) + len(extra) + len(differ)
  raise checkpoint.CheckpointError(
      f"{step_dir}: the saved arrays do not match the network/observation size of its config: "
      f"{detail}" + (f" ({n - 1} more arrays differ)" if n > 1 else ""))


def _check_finite(step_dir: pathlib.Path, state) -> None:
  """Damaged array files can restore without an error; non-finite or absurd weights catch that."""
  for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
    a = np.asarray(leaf)
    if a.size == 0 or not np.issubdtype(a.dtype, np.floating):
      continue
    name = jax.tree_util.keystr(path, simple=True, separator="/")
    if not np.all(np.isfinite(a)):
      raise checkpoint.CheckpointError(f"{step_dir}: corrupted checkpoint, {name} holds NaN/Inf")
    if "params" in name and np.max(np.abs(a)) > 1e6:
      raise checkpoint.CheckpointError(
          f"{step_dir}: corrupted checkpoint, {name} holds |x| = {np.max(np.abs(a)):.3g}")


def load(path) -> Loaded:
  """Finds the step folder, rebuilds the agent from its saved config and restores the state."""
  step_dir = _find_step_dir(path)
  saved = checkpoint.read_config(step_dir)
  if not isinstance(saved, dict) or "algo" not in saved:
    raise checkpoint.CheckpointError(f"{step_dir}: the saved config names no algo")
  algo = saved["algo"]
  try:
    module = run.trainer_module(algo)
  except ImportError as e:
    raise EvaluationError(f"{step_dir}: no trainer module for algo {algo!r} ({e})") from None
  try:
    cfg = module.default_config(algo)
    cfg.update(saved)
    agent = module.make_agent(cfg)
    env = envs.load(cfg.env_name, config_overrides=cfg.env_overrides.to_dict())
  except (ValueError, KeyError, TypeError) as e:
    msg = e.args[0] if isinstance(e, KeyError) and e.args else e
    raise EvaluationError(f"{step_dir}: cannot rebuild the agent from its config: {msg}") from None
  dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  template = jax.eval_shape(lambda k: module.init_state(agent, k), jax.random.PRNGKey(0))
  template = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=dev), template)
  _check_shapes(step_dir, template)
  state = checkpoint.restore(step_dir, template)
  # Zero-size leaves are not saved; restore leaves the template's abstract ones there.
  state = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype) if isinstance(x, jax.ShapeDtypeStruct)
                       else x, state)
  _check_finite(step_dir, state)
  step = int(step_dir.name) if step_dir.name.isdigit() else int(getattr(state, "update", 0))
  per_update = getattr(agent, "steps_per_update", None)
  updates = getattr(state, "update", None)
  env_steps = int(updates) * int(per_update) if per_update is not None and updates is not None else None
  # An exported (slim) checkpoint keeps one env of the batch; it records what was trained.
  env_steps = saved.get("env_steps_trained", env_steps) if isinstance(saved, dict) else env_steps
  return Loaded(step_dir, cfg, module, agent, env, state, step, env_steps)


# --- acting ------------------------------------------------------------------------------------
def _episode_keys(root: jax.Array, idx: jax.Array):
  """Per-episode reset and action keys, from (seed key, episode index) only."""
  k_reset, k_act = jax.random.split(root)
  fold = jax.vmap(jax.random.fold_in, (None, 0))
  return fold(k_reset, idx), fold(k_act, idx)


def _actions(loaded: Loaded, deterministic: bool, state, obs, act_keys, t):
  """The policy per episode, with a key from (episode key, step t of that episode [B] or [])
  each, so that actions don't depend on the batch."""
  policy = loaded.module.make_policy(loaded.agent, state, deterministic)
  t = jnp.broadcast_to(jnp.asarray(t, jnp.int32), act_keys.shape[:1])
  keys = jax.vmap(jax.random.fold_in)(act_keys, t)
  return jax.vmap(lambda o, k: policy(o[None], k)[0])(obs, keys)


def _mjx_chunk_fn(loaded: Loaded, num_envs: int, deterministic: bool, with_attention: bool):
  """jit(fn(state, root_key, e0, n_total)): runs episodes e0 .. min(e0 + C, n_total) - 1 to the end.

  C = CHUNK_ROUNDS * num_envs episodes per call (static, so n_total does not recompile). The
  num_envs slots start with the first episodes; a slot whose episode ends takes the next index
  (reset with that episode's own key) until the chunk's episodes are all started, so slots idle
  only in the chunk's last episode length. Per-episode results come back in episode order [C].
  """
  env = acting.wrap_env(loaded.env, loaded.episode_length)
  B, C = num_envs, CHUNK_ROUNDS * num_envs
  R = min(RECORD_EPISODES, C)
  L = loaded.episode_length
  n_obs = loaded.env.observation_size

  def chunk_fn(state, root, e0, n_total):
    end = jnp.minimum(e0 + C, n_total)
    attn = loaded.attention_fn(state) if with_attention else None

    def fresh(idx):
      s = env.reset(_episode_keys(root, idx)[0])
      return s.replace(info={**s.info, "align_target": jnp.full((B,), FINAL_TARGET, jnp.float32)})

    idx = e0 + jnp.arange(B, dtype=jnp.int32)
    s = fresh(idx)
    heads = jax.eval_shape(attn, s.obs).shape[1] if attn is not None else 1
    nq = s.pipeline_state.qpos.shape[-1]
    local = idx - e0
    rec_q = jnp.zeros((L + 1, R, nq)).at[0, local].set(s.pipeline_state.qpos, mode="drop")
    rec_a = jnp.zeros((L + 1, R)).at[0, local].set(s.metrics["delta_align"], mode="drop")
    zeros = jnp.zeros((B,))
    slot = dict(idx=idx, active=idx < end, len=jnp.zeros((B,), jnp.int32), ret=zeros,
                max_align=s.metrics["delta_align"])
    out = dict(outcome=jnp.full((C,), -1, jnp.int32), length=jnp.zeros((C,), jnp.int32),
               ret=jnp.zeros((C,)), final_align=jnp.zeros((C,)), max_align=jnp.zeros((C,)),
               rec_qpos=rec_q, rec_align=rec_a, attn_sum=jnp.zeros((heads, n_obs, n_obs)),
               attn_n=jnp.zeros(()))

    def body(carry):
      t, s, slot, nxt_idx, out = carry
      slot, out = dict(slot), dict(out)
      active = slot["active"]
      if attn is not None:
        w = active.astype(jnp.float32)
        out["attn_sum"] = out["attn_sum"] + jnp.einsum("b,bhqk->hqk", w, attn(s.obs))
        out["attn_n"] = out["attn_n"] + w.sum()
      act_keys = _episode_keys(root, slot["idx"])[1]
      stepped = env.step(s, _actions(loaded, deterministic, state, s.obs, act_keys, slot["len"]))
      info, align = stepped.info, stepped.metrics["delta_align"]
      done = active & (stepped.done > 0)
      slot["len"] = slot["len"] + active
      slot["ret"] = slot["ret"] + jnp.where(active, stepped.reward, 0.0)
      slot["max_align"] = jnp.where(active, jnp.maximum(slot["max_align"], align), slot["max_align"])
      local = slot["idx"] - e0
      rec = jnp.where(active & (local < R), local, R)          # R: out of range, dropped
      out["rec_qpos"] = out["rec_qpos"].at[slot["len"], rec].set(stepped.pipeline_state.qpos, mode="drop")
      out["rec_align"] = out["rec_align"].at[slot["len"], rec].set(align, mode="drop")
      code = jnp.where(info["success"] > 0, SUCCESS, jnp.where(
          info["dropped"] > 0, DROPPED, jnp.where(info["unstable"] > 0, UNSTABLE, TIMEOUT)))
      at = jnp.where(done, local, C)
      for k, v in (("outcome", code), ("length", slot["len"]), ("ret", slot["ret"]),
                   ("final_align", align), ("max_align", slot["max_align"])):
        out[k] = out[k].at[at].set(v, mode="drop")
      # Refill: the slots whose episode ended take the next episode indices, in slot order.
      new_idx = nxt_idx + jnp.cumsum(done, dtype=jnp.int32) - 1
      take = done & (new_idx < end)
      new = fresh(jnp.where(take, new_idx, 0))
      s = acting.swap_in_resets(stepped, new, take)
      s = s.replace(info={**s.info, "align_target": jnp.full((B,), FINAL_TARGET, jnp.float32)})
      slot["idx"] = jnp.where(take, new_idx, slot["idx"])
      slot["active"] = (active & ~done) | take
      slot["len"] = jnp.where(take, 0, slot["len"])
      slot["ret"] = jnp.where(take, 0.0, slot["ret"])
      slot["max_align"] = jnp.where(take, new.metrics["delta_align"], slot["max_align"])
      local = jnp.where(take, new_idx - e0, R)
      out["rec_qpos"] = out["rec_qpos"].at[0, local].set(new.pipeline_state.qpos, mode="drop")
      out["rec_align"] = out["rec_align"].at[0, local].set(new.metrics["delta_align"], mode="drop")
      return t + 1, s, slot, nxt_idx + jnp.sum(done, dtype=jnp.int32), out

    def cond(carry):
      t, _, slot, _, _ = carry
      return jnp.any(slot["active"]) & (t < (CHUNK_ROUNDS + 1) * L)

    t, _, _, _, out = jax.lax.while_loop(
        cond, body, (jnp.zeros((), jnp.int32), s, slot, e0 + B, out))
    return dict(out, steps_run=t)

  return jax.jit(chunk_fn)


def _run_mjx(loaded: Loaded, n: int, seed: int, deterministic: bool, num_envs: int,
             with_attention: bool, log: Callable[[str], None]) -> Dict[str, Any]:
  key = (num_envs, deterministic, with_attention, jax.config.jax_default_matmul_precision)
  if key not in loaded._runners:  # pylint: disable=protected-access
    loaded._runners[key] = [_mjx_chunk_fn(loaded, *key[:3]), None]  # pylint: disable=protected-access
  entry = loaded._runners[key]  # pylint: disable=protected-access
  root = jax.random.PRNGKey(seed)
  args = (loaded.state, root, jnp.int32(0), jnp.int32(n))
  t0 = time.time()
  if entry[1] is None:
    entry[1] = entry[0].lower(*args).compile()
  compiled = entry[1]
  compile_s = time.time() - t0
  C = CHUNK_ROUNDS * num_envs
  chunks = math.ceil(n / C)
  per = {k: [] for k in ("idx", "ret", "length", "outcome", "final_align", "max_align")}
  records, attn_sum, attn_n, steps = [], None, 0.0, 0
  t0 = time.time()
  for c in range(chunks):
    e0 = c * C
    o = jax.device_get(compiled(loaded.state, root, jnp.int32(e0), jnp.int32(n)))
    m = min(C, n - e0)
    if np.any(o["outcome"][:m] < 0):
      raise EvaluationError("internal: an episode of the chunk did not finish")
    per["idx"].append(e0 + np.arange(m))
    for k in ("ret", "length", "outcome", "final_align", "max_align"):
      per[k].append(o[k][:m])
    for j in range(min(o["rec_qpos"].shape[1], m)):
      length = int(o["length"][j])
      records.append(dict(index=e0 + j, qpos=o["rec_qpos"][:length + 1, j],
                          align=o["rec_align"][:length + 1, j], length=length,
                          outcome=int(o["outcome"][j])))
    if with_attention:
      attn_sum = o["attn_sum"] if attn_sum is None else attn_sum + o["attn_sum"]
      attn_n += float(o["attn_n"])
    steps += int(o["steps_run"])
    if chunks > 1:
      log(f"  chunk {c + 1}/{chunks}: {e0 + m:,}/{n:,} episodes, {time.time() - t0:.1f} s")
  per_ep = {k: np.concatenate(v) for k, v in per.items()}
  return dict(per_episode=per_ep, records=records, attn_sum=attn_sum, attn_n=attn_n,
              compile_s=compile_s, run_s=time.time() - t0, rounds=chunks, loop_steps=steps)


def _run_mujoco(loaded: Loaded, n: int, seed: int, deterministic: bool, num_envs: int,
                with_attention: bool, log: Callable[[str], None]) -> Dict[str, Any]:
  from mhsa_clppo import mujoco_backend  # pylint: disable=import-outside-toplevel
  if not isinstance(loaded.env, hand_cube.HandCubeFlip):
    raise EvaluationError(f"--backend mujoco supports the hand-cube env only, not {loaded.config.env_name}")
  sim = mujoco_backend.HandCubeMujoco(loaded.env.config)
  length = loaded.episode_length
  if "mujoco" not in loaded._runners:  # pylint: disable=protected-access  (jit compiles lazily)
    loaded._runners["mujoco"] = dict(  # pylint: disable=protected-access
        reset=jax.jit(jax.vmap(loaded.env.reset)),
        keys=jax.jit(_episode_keys),
        act={d: jax.jit(lambda st, o, k, t, d=d: _actions(loaded, d, st, o, k, t)) for d in (True, False)},
        reward=jax.jit(jax.vmap(loaded.env.reward_terms)),
        attn=jax.jit(lambda st, obs: loaded.attention_fn(st)(obs)))
  fns = loaded._runners["mujoco"]  # pylint: disable=protected-access
  root = jax.random.PRNGKey(seed)
  B = num_envs
  per = {k: [] for k in ("idx", "ret", "length", "outcome", "final_align", "max_align")}
  records, attn_sum, attn_n = [], None, 0.0
  t0 = time.time()
  rounds = math.ceil(n / B)
  for r in range(rounds):
    idx = r * B + np.arange(B, dtype=np.int32)
    reset_keys, act_keys = fns["keys"](root, jnp.asarray(idx))
    start = fns["reset"](reset_keys)
    qpos0, ctrl0 = np.asarray(start.pipeline_state.qpos), np.asarray(start.pipeline_state.ctrl)
    active = idx < n
    datas, obs = [], np.zeros((B, loaded.env.observation_size))
    for i in range(B):
      d, o = sim.start(qpos0[i], ctrl0[i])
      datas.append(d)
      obs[i] = o
    ret, steps = np.zeros(B), np.zeros(B, np.int32)
    outcome = np.full(B, -1, np.int32)
    final_align = np.asarray(obs[:, 0], np.float64).copy()
    max_align = final_align.copy()
    traj = [[datas[i].qpos.copy()] for i in range(B)]
    aligns = [[float(obs[i, 0])] for i in range(B)]
    for t in range(length):
      if not active.any():
        break
      obs_j = jnp.asarray(obs, jnp.float32)
      if with_attention:
        a_t = np.asarray(fns["attn"](loaded.state, obs_j))
        w = active.astype(np.float64)
        s_t = np.einsum("b,bhqk->hqk", w, a_t)
        attn_sum = s_t if attn_sum is None else attn_sum + s_t
        attn_n += w.sum()
      act = np.asarray(fns["act"][deterministic](loaded.state, obs_j, act_keys, jnp.int32(t)))
      flags = {k: np.zeros(B) for k in ("align", "align_prev", "success", "dropped", "unstable")}
      for i in np.flatnonzero(active):
        obs[i], f = sim.step(datas[i], act[i], FINAL_TARGET)
        for k, v in f.items():
          flags[k][i] = v
        traj[i].append(datas[i].qpos.copy())
        aligns[i].append(f["align"])
      terms = fns["reward"](*(jnp.asarray(flags[k], jnp.float32)
                              for k in ("align", "align_prev", "success", "dropped")))
      reward = np.asarray(sum(terms.values()), np.float64) * (1.0 - flags["unstable"])
      ret += np.where(active, reward, 0.0)
      steps += active
      terminated = (flags["success"] + flags["dropped"] + flags["unstable"]) > 0
      done = active & (terminated | (t + 1 >= length))
      code = np.where(flags["success"] > 0, SUCCESS, np.where(flags["dropped"] > 0, DROPPED,
                      np.where(flags["unstable"] > 0, UNSTABLE, TIMEOUT)))
      outcome = np.where(done, code, outcome)
      final_align = np.where(done, flags["align"], final_align)
      max_align = np.where(active, np.maximum(max_align, flags["align"]), max_align)
      active = active & ~done
    for i in np.flatnonzero(idx < n):
      per["idx"].append(idx[i])
      per["ret"].append(ret[i])
      per["length"].append(steps[i])
      per["outcome"].append(outcome[i])
      per["final_align"].append(final_align[i])
      per["max_align"].append(max_align[i])
      records.append(dict(index=int(idx[i]), qpos=np.array(traj[i]), align=np.array(aligns[i]),
                          length=int(steps[i]), outcome=int(outcome[i])))
    if rounds > 1:
      log(f"  batch {r + 1}/{rounds}: {min((r + 1) * B, n):,}/{n:,} episodes, {time.time() - t0:.1f} s")
  per_ep = {k: np.asarray(v) for k, v in per.items()}
  return dict(per_episode=per_ep, records=records, attn_sum=attn_sum, attn_n=attn_n,
              compile_s=0.0, run_s=time.time() - t0, rounds=rounds)


# --- metrics -----------------------------------------------------------------------------------
def summarize(per_episode: Dict[str, np.ndarray]) -> Dict[str, Any]:
  """The table from per-episode arrays (outcome, length, ret, final_align)."""
  outcome = np.asarray(per_episode["outcome"])
  n = int(outcome.size)
  succ = outcome == SUCCESS
  k = int(succ.sum())
  lengths = np.asarray(per_episode["length"])
  rate = lambda code: float(np.mean(outcome == code)) if n else 0.0
  return {
      "episodes": n,
      "successes": k,
      "success_rate": k / n if n else 0.0,
      "success_ci95": wilson_interval(k, n),
      "drop_rate": rate(DROPPED),
      "timeout_rate": rate(TIMEOUT),
      "unstable_rate": rate(UNSTABLE),
      "avg_steps": float(lengths[succ].mean()) if k else None,
      "min_steps": int(lengths[succ].min()) if k else None,
      "max_steps": int(lengths[succ].max()) if k else None,
      "mean_return": float(np.mean(per_episode["ret"])) if n else 0.0,
      "mean_episode_length": float(lengths.mean()) if n else 0.0,
      "mean_final_align": float(np.mean(per_episode["final_align"])) if n else 0.0,
      "mean_max_align": float(np.mean(per_episode["max_align"])) if n else 0.0,
  }


def format_table(res: Dict[str, Any]) -> str:
  """A readable table of one evaluation's result."""
  pct = lambda x: f"{100 * x:6.2f} %"
  lo, hi = res["success_ci95"]
  steps = ("n/a (no successes)" if res["avg_steps"] is None else
           f"avg {res['avg_steps']:.1f}   min {res['min_steps']}   max {res['max_steps']}")
  trained = f"{res['env_steps_trained']:,}" if res.get("env_steps_trained") is not None else "?"
  lines = [
      f"{res['algo']} checkpoint {res['checkpoint']} (step {res['checkpoint_step']}, "
      f"{trained} env steps trained)",
      f"{res['episodes']:,} episodes, {res['policy']} policy, seed {res['seed']}, success = "
      f"delta_align > {res['align_target']} and not dropped, time limit {res['episode_length']} steps",
      f"backend {res['backend']} on {res['device']}",
      "",
      f"  success rate        {pct(res['success_rate'])}   (95% CI {100 * lo:.2f} - {100 * hi:.2f} %, "
      f"{res['successes']:,}/{res['episodes']:,})",
      f"  drop rate           {pct(res['drop_rate'])}",
      f"  timeout rate        {pct(res['timeout_rate'])}",
      f"  unstable rate       {pct(res['unstable_rate'])}",
      f"  steps to success    {steps}",
      f"  mean return         {res['mean_return']:8.2f}",
      f"  mean episode length {res['mean_episode_length']:8.1f} steps",
      f"  mean final / max delta_align  {res['mean_final_align']:.3f} / {res['mean_max_align']:.3f}",
      "",
      f"  wall {res['wall_s']:.1f} s (compile {res['compile_s']:.1f} s, rollout {res['rollout_s']:.1f} s, "
      f"{res['rounds']} {'device call(s)' if res['backend'] == 'mjx' else 'batch(es)'} of "
      f"{res['num_envs']:,} envs)",
  ]
  if res.get("attention"):
    top = ", ".join(f"{k} {v:.3f}" for k, v in res["attention"]["top_keys"])
    lines.append(f"  attention: most attended dims {top}  -> {res['attention']['png']}")
  for k in ("video", "thumbnail"):
    if res.get(k):
      lines.append(f"  {k}: {res[k]}")
  return "\n".join(lines)


# --- outputs -----------------------------------------------------------------------------------
def obs_names(size: int) -> List[str]:
  return list(hand_cube.OBS_NAMES) if size == len(hand_cube.OBS_NAMES) else [f"s{i}" for i in range(size)]


def plot_attention(mean_attn: np.ndarray, names: Sequence[str], out, title: str) -> None:
  """27x27 query->key heatmap plus a bar chart of the attention each key receives."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  n = len(names)
  received = mean_attn.mean(axis=0)
  fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(16, 7.5), gridspec_kw=dict(width_ratios=[1.15, 1]))
  im = ax1.imshow(mean_attn, cmap="viridis", aspect="equal")
  ax1.set_xticks(range(n), names, rotation=90, fontsize=7)
  ax1.set_yticks(range(n), names, fontsize=7)
  ax1.set_xlabel("key (attended state dimension)")
  ax1.set_ylabel("query")
  ax1.set_title("mean attention weight, query -> key")
  fig.colorbar(im, ax=ax1, fraction=0.046, pad=0.04)
  ax2.bar(range(n), received, color="tab:blue")
  ax2.axhline(1.0 / n, color="k", ls="--", lw=0.8, label=f"uniform 1/{n}")
  ax2.set_xticks(range(n), names, rotation=90, fontsize=7)
  ax2.set_ylabel("mean attention received (mean over queries)")
  ax2.set_title("attention received per state dimension")
  ax2.legend(fontsize=8)
  ax2.grid(axis="y", alpha=0.3)
  fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(out, dpi=110)
  plt.close(fig)


def _pick_episodes(records: List[Dict], k: int) -> List[Dict]:
  """Up to k recorded episodes: the first success and the first failure, then in index order."""
  records = sorted(records, key=lambda r: r["index"])
  picked = []
  for want in (lambda r: r["outcome"] == SUCCESS, lambda r: r["outcome"] != SUCCESS):
    found = next((r for r in records if want(r)), None)
    if found is not None and len(picked) < k:
      picked.append(found)
  for r in records:
    if len(picked) >= k:
      break
    if r not in picked:
      picked.append(r)
  return sorted(picked, key=lambda r: r["index"])


def _render_frames(episodes: List[Dict], size, stride: int, hold: int, ctrl_dt: float):
  """RGB frames (PIL images) of each episode from the "overview" camera, labelled."""
  import mujoco  # pylint: disable=import-outside-toplevel
  from PIL import Image, ImageDraw  # pylint: disable=import-outside-toplevel
  model = mujoco.MjModel.from_xml_path(str(hand_cube.XML_PATH))
  data = mujoco.MjData(model)
  w, h = size
  model.vis.global_.offwidth = max(model.vis.global_.offwidth, w)
  model.vis.global_.offheight = max(model.vis.global_.offheight, h)
  try:
    renderer = mujoco.Renderer(model, height=h, width=w)
  except Exception as e:  # no OpenGL context
    raise EvaluationError(f"offscreen rendering failed (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): "
                          f"{str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}") from None
  per_episode = []
  try:
    for ep in episodes:
      frames = []
      steps = list(range(0, ep["length"] + 1, stride))
      if steps[-1] != ep["length"]:
        steps.append(ep["length"])
      for t in steps:
        data.qpos[:] = ep["qpos"][t]
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera="overview")
        img = Image.fromarray(renderer.render())
        draw = ImageDraw.Draw(img)
        text = f"episode {ep['index']}  step {t}  t={t * ctrl_dt:.2f}s  delta_align {ep['align'][t]:.3f}"
        if t == ep["length"]:
          text += f"  {OUTCOME_NAMES[ep['outcome']].upper()}"
        draw.rectangle([0, 0, w, 16], fill=(0, 0, 0))
        draw.text((4, 2), text, fill=(255, 255, 255))
        frames.append(img)
      frames.extend([frames[-1]] * hold)
      per_episode.append(frames)
  finally:
    renderer.close()
  return per_episode


def _ffmpeg_available() -> bool:
  try:
    import imageio_ffmpeg  # pylint: disable=import-outside-toplevel,unused-import
    return True
  except ImportError:
    return False


def video_path(out: pathlib.Path, log: Callable[[str], None] = print) -> pathlib.Path:
  """`out`, or its .gif twin when an mp4 is asked for and imageio-ffmpeg is missing (said in log)."""
  if out.suffix.lower() == ".mp4" and not _ffmpeg_available():
    gif = out.with_suffix(".gif")
    log(f"note: mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg), not installed: writing {gif}")
    return gif
  return out


def render_video(episodes: List[Dict], out: pathlib.Path, ctrl_dt: float, size=(480, 360)):
  """Renders the episodes for `out` (GIF at 25 fps, mp4 at the control rate); returns a writer
  fn(thumbnail path or None) -> None that saves them, so nothing is written if rendering fails."""
  gif = out.suffix.lower() == ".gif"
  stride = 2 if gif else 1
  fps = 1.0 / (ctrl_dt * stride)
  frames = _render_frames(episodes, size, stride, hold=int(0.6 * fps), ctrl_dt=ctrl_dt)
  flat = [f for ep in frames for f in ep]

  def save(thumbnail: Optional[pathlib.Path] = None) -> None:
    if gif:
      flat[0].save(out, save_all=True, append_images=flat[1:], duration=int(round(1000 / fps)),
                   loop=0)
    else:
      import imageio.v2 as imageio  # pylint: disable=import-outside-toplevel
      with imageio.get_writer(out, fps=fps, codec="libx264", quality=7) as wr:
        for f in flat:
          wr.append_data(np.asarray(f))
    if thumbnail is not None:  # the first successful episode shown, else the first one
      first = next((i for i, ep in enumerate(episodes) if ep["outcome"] == SUCCESS), 0)
      _thumbnail(frames[first], thumbnail)
  return save


def _thumbnail(frames, path: pathlib.Path) -> None:
  """Start, middle and end of one rendered episode side by side (PNG)."""
  from PIL import Image  # pylint: disable=import-outside-toplevel
  last = len(frames) - 1
  while last > 0 and frames[last] is frames[last - 1]:  # skip the held end frames
    last -= 1
  picks = [frames[0], frames[last // 2], frames[last]]
  w, h = picks[0].size
  strip = Image.new("RGB", (3 * w, h))
  for i, f in enumerate(picks):
    strip.paste(f, (i * w, 0))
  strip.save(path)


# --- the whole evaluation ----------------------------------------------------------------------
def _check_out_path(path, exts, what) -> Optional[pathlib.Path]:
  if path is None:
    return None
  p = pathlib.Path(path)
  if p.suffix.lower() not in exts:
    raise EvaluationError(f"{what} {p}: the file name must end in {' or '.join(exts)}")
  if p.exists() and p.is_dir():
    raise EvaluationError(f"{what} {p} is a folder")
  if not p.parent.exists():
    raise EvaluationError(f"{what} {p}: no such folder {p.parent}")
  return p


def evaluate(checkpoint_path, episodes: Optional[int] = None, seed: int = 0,
             deterministic: bool = True, num_envs: Optional[int] = None, backend: str = "mjx",
             video=None, video_episodes: int = 2, video_size=(480, 360), thumbnail=None,
             attention=None, matmul_precision: str = "highest", return_episodes: bool = False,
             log: Callable[[str], None] = lambda _: None) -> Dict[str, Any]:
  """Evaluates a checkpoint (a path, or a `Loaded` from `load` to reuse its compiled rollouts).

  Returns a JSON-able dict: success_rate, success_ci95 (Wilson), drop/timeout/unstable rates,
  avg/min steps of successful episodes, mean_return, episodes, algo, checkpoint step, env steps
  trained, backend, device, wall_s, ... With return_episodes, also "per_episode" lists
  (index, outcome, length, return, final_align) in episode order.
  matmul_precision: "highest" (default) runs the physics and the policy with full float32
  matrix products on every device; "default" leaves JAX's default, which on a GPU is TF32 and
  changes MJX's contact solutions enough to move success rates by many points (measured here:
  61.8% vs 50.4% on an H200 for one checkpoint, whose CPU figure is 50.4%).
  Raises EvaluationError / checkpoint.CheckpointError / ValueError with one-line messages.
  """
  t_start = time.time()
  if backend not in BACKENDS:
    raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")
  if matmul_precision not in MATMUL_PRECISIONS:
    raise ValueError(f"unknown matmul precision {matmul_precision!r}; choose from "
                     f"{', '.join(MATMUL_PRECISIONS)}")
  n = DEFAULT_EPISODES[backend] if episodes is None else int(episodes)
  if n <= 0:
    raise ValueError(f"episodes must be positive, got {episodes}")
  if num_envs is not None and int(num_envs) <= 0:
    raise ValueError(f"num_envs must be positive, got {num_envs}")
  if int(video_episodes) <= 0:
    raise ValueError(f"video_episodes must be positive, got {video_episodes}")
  video = _check_out_path(video, VIDEO_EXTS, "video")
  thumbnail = _check_out_path(thumbnail, (".png",), "thumbnail")
  attention = _check_out_path(attention, (".png", ".pdf", ".svg"), "attention")
  if thumbnail is not None and video is None:
    raise ValueError("a thumbnail is a frame strip of the video: pass video too")
  loaded = checkpoint_path if isinstance(checkpoint_path, Loaded) else load(checkpoint_path)
  if attention is not None and not loaded.has_attention:
    raise EvaluationError(f"the {loaded.algo} policy has no attention (no MHSA layer): --attention "
                          f"needs an MHSA checkpoint (mhsa-ppo, mhsa-cl-ppo)")
  B = int(num_envs) if num_envs is not None else min(default_num_envs(backend), n)
  runner = _run_mjx if backend == "mjx" else _run_mujoco
  precision = None if matmul_precision == "default" else matmul_precision
  with jax.default_matmul_precision(precision):   # traced (and cached) per precision
    out = runner(loaded, n, int(seed), bool(deterministic), B, attention is not None, log)
  if len(out["per_episode"]["outcome"]) != n:
    raise EvaluationError(f"internal: counted {len(out['per_episode']['outcome'])} episodes, not {n}")

  dev = jax.devices()[0]
  device = f"{dev.platform} ({dev.device_kind})"
  if backend == "mujoco":
    import mujoco  # pylint: disable=import-outside-toplevel
    device = f"cpu (MuJoCo {mujoco.__version__}; policy on {device})"
  res = summarize(out["per_episode"])
  if jax.default_backend() == "gpu" and "xla_gpu_deterministic_ops=true" not in os.environ.get("XLA_FLAGS", ""):
    log("note: XLA_FLAGS lacks --xla_gpu_deterministic_ops=true (JAX started before evaluate was "
        "imported?): GPU results may differ slightly between runs of the same seed")
  res.update(algo=loaded.algo, checkpoint=str(loaded.step_dir), checkpoint_step=loaded.step,
             env_steps_trained=loaded.env_steps, env=str(loaded.config.env_name),
             episode_length=loaded.episode_length, align_target=FINAL_TARGET, seed=int(seed),
             policy="deterministic" if deterministic else "stochastic", backend=backend,
             device=device, matmul_precision=matmul_precision, num_envs=B, rounds=out["rounds"], compile_s=out["compile_s"],
             rollout_s=out["run_s"])
  # Render first (the step that can fail), then write every output.
  save_video = None
  if video is not None:
    picked = _pick_episodes(out["records"], int(video_episodes))
    video = video_path(video, log)
    save_video = render_video(picked, video, loaded.env.dt, size=tuple(video_size))
    res["video"] = str(video)
    res["video_episodes"] = [dict(index=r["index"], outcome=OUTCOME_NAMES[r["outcome"]],
                                  steps=r["length"]) for r in picked]
    if thumbnail is not None:
      res["thumbnail"] = str(thumbnail)
  if attention is not None:
    mean_heads = out["attn_sum"] / max(out["attn_n"], 1.0)         # [heads, n, n]
    mean = mean_heads.mean(axis=0)
    names = obs_names(mean.shape[-1])
    received = mean.mean(axis=0)
    order = np.argsort(-received)
    title = (f"{loaded.algo} (step {loaded.step}): MHSA attention over {int(out['attn_n']):,} states "
             f"x {mean_heads.shape[0]} heads, {backend}, {res['policy']} policy")
    plot_attention(mean, names, attention, title)
    res["attention"] = dict(png=str(attention), states=int(out["attn_n"]), heads=int(mean_heads.shape[0]),
                            top_keys=[[names[i], float(received[i])] for i in order[:5]],
                            received={names[i]: float(received[i]) for i in range(len(names))})
  if save_video is not None:
    save_video(thumbnail)
  res["wall_s"] = time.time() - t_start
  if return_episodes:
    pe = out["per_episode"]
    res["per_episode"] = dict(index=pe["idx"].tolist(), outcome=pe["outcome"].tolist(),
                              length=pe["length"].astype(int).tolist(), ret=pe["ret"].tolist(),
                              final_align=pe["final_align"].tolist())
  return res


# --- command line ------------------------------------------------------------------------------
class _ArgError(Exception):
  pass


class _Parser(argparse.ArgumentParser):
  def error(self, message):  # one line on stderr (main prints it), like every other error here
    raise _ArgError(message)


def build_parser() -> argparse.ArgumentParser:
  p = _Parser(prog="python -m mhsa_clppo.evaluate", description=__doc__,
              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", required=True,
                 help="train.py --out folder (latest step), its checkpoints/ folder or a step folder")
  p.add_argument("--episodes", type=int, default=None,
                 help="episodes to run (default 10,000 with mjx, 200 with mujoco)")
  p.add_argument("--seed", type=int, default=0, help="evaluation seed (start states, action noise)")
  p.add_argument("--json", action="store_true", help="print the result as one JSON object, last line")
  p.add_argument("--stochastic", action="store_true",
                 help="sample actions from the Gaussian policy (default: its mean)")
  p.add_argument("--num-envs", type=int, default=None,
                 help="episodes at once (default: 1,000 on CPU / 10,000 on GPU with mjx; 50 with mujoco)")
  p.add_argument("--backend", default="mjx", help="mjx (default: batched on the device) or mujoco "
                 "(plain MuJoCo on the CPU, a cross-check; slow)")
  p.add_argument("--video", default=None, metavar="OUT.gif|OUT.mp4",
                 help="render a few episodes (overview camera) to a GIF or mp4")
  p.add_argument("--video-episodes", type=int, default=2,
                 help="episodes in the video (default 2: the first success and the first failure)")
  p.add_argument("--video-size", type=int, nargs=2, default=(480, 360), metavar=("W", "H"))
  p.add_argument("--thumbnail", default=None, metavar="OUT.png",
                 help="with --video: start/middle/end frames of the first successful video "
                      "episode, e.g. docs/eval_thumbnail.png")
  p.add_argument("--matmul-precision", default="highest",
                 help="highest (default: full float32 products, as on a CPU) or default (JAX's own: "
                      "TF32 on GPUs, which shifts MJX's physics and the success rate)")
  p.add_argument("--attention", default=None, metavar="OUT.png",
                 help="mean MHSA attention over the evaluated states (MHSA policies only)")
  return p


def main(argv=None) -> int:
  try:
    args = build_parser().parse_args(argv)
  except _ArgError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  try:
    if args.backend not in BACKENDS:
      raise ValueError(f"unknown --backend {args.backend!r}; choose from {', '.join(BACKENDS)}")
    if args.matmul_precision not in MATMUL_PRECISIONS:
      raise ValueError(f"unknown --matmul-precision {args.matmul_precision!r}; choose from "
                       f"{', '.join(MATMUL_PRECISIONS)}")
    for name in ("episodes", "num_envs", "video_episodes"):
      v = getattr(args, name)
      if v is not None and v <= 0:
        raise ValueError(f"--{name.replace('_', '-')} must be positive, got {v}")
    if min(args.video_size) <= 0:
      raise ValueError(f"--video-size must be positive, got {args.video_size}")
    _quiet_logs()
    from mhsa_clppo import utils  # pylint: disable=import-outside-toplevel
    utils.enable_compile_cache()
    if args.backend == "mujoco" and args.episodes is None:
      print(f"note: --backend mujoco steps plain MuJoCo in a Python loop; running "
            f"{DEFAULT_EPISODES['mujoco']} episodes (pass --episodes for more)", file=sys.stderr)
    log = lambda s: print(s, file=sys.stderr, flush=True)
    res = evaluate(args.checkpoint, episodes=args.episodes, seed=args.seed,
                   deterministic=not args.stochastic, num_envs=args.num_envs, backend=args.backend,
                   video=args.video, video_episodes=args.video_episodes,
                   video_size=tuple(args.video_size), thumbnail=args.thumbnail,
                   attention=args.attention, matmul_precision=args.matmul_precision, log=log)
  except (EvaluationError, checkpoint.CheckpointError, ValueError) as e:
    print(f"error: {str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}",
          file=sys.stderr)
    return 2
  print(format_table(res))
  if args.json:
    print(json.dumps(res))
  return 0


def _drop_event_loop_noise() -> None:
  """After a failed restore orbax's background tasks print "Event loop is closed" tracebacks
  (as unraisable exceptions), which would break the one-line error on stderr; the command line
  drops exactly those."""
  default_hook = sys.unraisablehook

  def hook(unraisable):
    if isinstance(unraisable.exc_value, RuntimeError) and "Event loop is closed" in str(unraisable.exc_value):
      return
    default_hook(unraisable)
  sys.unraisablehook = hook


def _quiet_logs() -> None:
  """absl/orbax warnings would break the one-line error contract on stderr."""
  try:
    from absl import logging as absl_logging  # pylint: disable=import-outside-toplevel
    absl_logging.set_verbosity(absl_logging.ERROR)
  except ImportError:
    pass
  import logging  # pylint: disable=import-outside-toplevel
  logging.getLogger("absl").setLevel(logging.ERROR)


if __name__ == "__main__":
  _drop_event_loop_noise()
  sys.exit(main())
