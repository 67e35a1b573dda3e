"""Export a trained policy to ONNX, to run it without JAX (on a robot, in C++, in a browser).

  python -m mhsa_clppo.export --checkpoint runs/x --onnx policy.onnx
  pip install "mhsa_clppo[onnx]"                    # jax2onnx, onnx, onnxruntime

Exit codes: 0; 2 bad input, e.g. an --onnx folder that cannot be written (one line, nothing
written); 74 the file could not be written, e.g. a full disk (one line; no .onnx is left, an
older one stays as it was).

The ONNX graph is the deterministic policy: observation normaliser (the running mean / std frozen
at the checkpoint, clipped to +-10) -> actor (MHSA or plain MLP, PPO family; DDPG's mu(s) too)
-> mean action. Input `obs` float32 [N, n_obs] (any N; n_obs 27, or 27 k with the env's
obs_history k), output `action` float32 [N, 12] in [-1, 1], in the env's observation / action
layout (mhsa_clppo/envs/hand_cube.py); the model's metadata
(`metadata_props`) names every observation and action entry and records the algo, the env steps
trained and the checkpoint. With onnxruntime installed the export is checked against the JAX
policy on observations drawn around the normaliser's statistics (--no-check skips that).

In Python: `export_onnx(actor, actor_params, normalizer, "policy.onnx")` converts any
networks.Actor / ddpg.DetActor with its parameters and networks.NormalizerState.

Conversion (jax2onnx): the policy is traced to a jaxpr first and jax2onnx converts that, so it
sees only lax primitives, not flax.linen calls: its linen DenseGeneral plugin (0.17.1) builds a
mis-shaped Gemm for the MHSA's parameter-only (heads, dim) projections, and primitives are also
what keeps the export exact for any actor the trainers build. The jaxpr is per observation and
vmapped, which gives the ONNX model its dynamic batch axis.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any, Callable, Dict, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mhsa_clppo import utils
from mhsa_clppo.training import networks

DEFAULT_OPSET = 17          # onnxruntime >= 1.13 (and most robot/edge runtimes) load it
INPUT_NAME, OUTPUT_NAME = "obs", "action"


class ExportError(Exception):
  """Anything that stops an export, with a one-line message for the user."""


# --- the policy as a function of observations ---------------------------------------------------
def policy_fn(actor, actor_params, normalizer: networks.NormalizerState) -> Callable:
  """fn(obs [N, n_obs] float32) -> action [N, A]: the deterministic policy of the trainers
  (ppo.make_policy / ddpg.make_policy with deterministic=True)."""
  def fn(obs):
    out = actor.apply(actor_params, networks.normalize(normalizer, obs))
    return out[0] if isinstance(out, (tuple, list)) else out    # PPO: (mean, std); DDPG: mu
  return fn


def _primitive_fn(fn: Callable, obs_size: int) -> Callable:
  """The same function, as a vmapped per-observation jaxpr (see the module docstring)."""
  from jax.extend import core as jex_core   # pylint: disable=import-outside-toplevel
  closed = jax.make_jaxpr(lambda o: fn(o[None])[0])(jax.ShapeDtypeStruct((obs_size,), jnp.float32))
  one = jex_core.jaxpr_as_fun(closed)
  return jax.vmap(lambda o: one(o)[0])


def export_onnx(actor, actor_params, normalizer: networks.NormalizerState, path,
                metadata: Optional[Dict[str, Any]] = None, opset: int = DEFAULT_OPSET,
                check: Optional[int] = 1000) -> Dict[str, Any]:
  """Writes the deterministic policy to the ONNX file `path` (one self-contained file).

  metadata: extra string-able entries for the model's metadata_props (lists/dicts go as JSON).
  check: with onnxruntime installed, run the file on this many observations (normaliser mean
  +- 3 std) and compare with JAX; None or 0 skips. Returns a summary (path, sizes, opset,
  max_abs_diff when checked).
  """
  try:
    import jax2onnx  # pylint: disable=import-outside-toplevel
    import onnx  # pylint: disable=import-outside-toplevel
  except ImportError as e:
    raise ExportError(f"ONNX export needs jax2onnx and onnx ({e.name} is missing): "
                      f"pip install 'mhsa_clppo[onnx]'") from None
  path = pathlib.Path(path)
  obs_size = int(np.shape(normalizer.mean)[-1])
  fn = policy_fn(actor, actor_params, normalizer)
  out = jax.eval_shape(fn, jax.ShapeDtypeStruct((2, obs_size), jnp.float32))
  if not isinstance(out, jax.ShapeDtypeStruct) or out.ndim != 2:
    raise ExportError(f"the actor's output {out} is not one [batch, actions] array")
  action_size = int(out.shape[-1])
  # The clip is a no-op in JAX (tanh); onnxruntime's Tanh can overshoot 1 by an ulp.
  bounded = lambda obs: jnp.clip(fn(obs), -1.0, 1.0)
  model = jax2onnx.to_onnx(_primitive_fn(bounded, obs_size), inputs=[("N", obs_size)],
                           model_name="mhsa_clppo_policy", opset=opset,
                           input_names=[INPUT_NAME], output_names=[OUTPUT_NAME])
  model.doc_string = ("mhsa_clppo deterministic policy: obs float32 [N, %d] -> action float32 "
                      "[N, %d] in [-1, 1] (normaliser + actor mean)" % (obs_size, action_size))
  props = {"obs_size": obs_size, "action_size": action_size, "input": INPUT_NAME,
           "output": OUTPUT_NAME, **(metadata or {})}
  onnx.helper.set_model_props(model, {str(k): v if isinstance(v, str) else json.dumps(v)
                                      for k, v in props.items()})
  onnx.checker.check_model(model)
  # Written and checked under a temporary name: a failed write or check leaves no file at
  # `path` (and an older one there as it was).
  with utils.atomic_write(path) as tmp:
    onnx.save(model, str(tmp))
    summary = {"onnx": str(path), "obs_size": obs_size, "action_size": action_size,
               "opset": opset, "bytes": tmp.stat().st_size}
    diff = check_onnx(tmp, fn, normalizer, n=int(check)) if check else None
    if diff is not None:
      summary["max_abs_diff"] = diff
      if not diff <= 1e-3:   # a wrong conversion is off by O(0.1); float32 rounding by ~1e-6
        raise ExportError(f"{path}: the ONNX policy differs from the JAX one by {diff:.3g} "
                          f"(max |action difference| on {check} observations)")
  return summary


def sample_observations(normalizer: networks.NormalizerState, n: int, seed: int = 0) -> np.ndarray:
  """n observations [n, n_obs] float32, uniform within the normaliser's mean +- 3 std."""
  mean = np.asarray(normalizer.mean, np.float64)
  count = float(np.asarray(normalizer.count))
  var = np.asarray(normalizer.m2, np.float64) / max(count - 1.0, 1.0) if count > 1 else np.ones_like(mean)
  std = np.sqrt(np.maximum(var, 1e-6))
  rng = np.random.default_rng(seed)
  return (mean + std * rng.uniform(-3.0, 3.0, (n, mean.shape[-1]))).astype(np.float32)


def check_onnx(path, fn: Callable, normalizer: networks.NormalizerState, n: int = 1000,
               seed: int = 0) -> Optional[float]:
  """max |ONNX - JAX| over n sampled observations, or None without onnxruntime."""
  try:
    import onnxruntime as ort  # pylint: disable=import-outside-toplevel
  except ImportError:
    return None
  obs = sample_observations(normalizer, n, seed)
  opts = ort.SessionOptions()
  opts.log_severity_level = 3          # no notes on initialisers it folds away
  sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
  got = sess.run([OUTPUT_NAME], {INPUT_NAME: obs})[0]
  want = np.asarray(jax.jit(fn)(obs))
  return float(np.max(np.abs(got - want)))


# --- from a checkpoint ----------------------------------------------------------------------------
def load_checkpoint(path):
  """(actor, actor_params, normalizer, metadata) of a train.py checkpoint (run, checkpoints/ or
  step folder), restored through the project's one loading path."""
  from mhsa_clppo import evaluate  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.training import loading  # pylint: disable=import-outside-toplevel
  try:
    loaded = loading.load(path)
  except evaluate.ERRORS as e:
    raise ExportError(utils.first_line(e)) from None
  actor, env = loaded.agent.actor, loaded.env
  meta = {"algo": str(loaded.algo), "env_steps_trained": loaded.env_steps,
          "checkpoint_step": int(loaded.step), "checkpoint": str(loaded.step_dir),
          "env_name": str(loaded.config.env_name), "env_config": loaded.config.env.to_dict(),
          "mhsa": bool(getattr(actor, "use_mhsa", False)),
          "obs_names": env.obs_names() if hasattr(env, "obs_names") else None}
  return actor, loaded.params.actor_params, loaded.params.normalizer, meta


def layout_metadata(action_size: int) -> Dict[str, Any]:
  """Names of the action entries of UnderactuatedHandCubeFlip (if they fit); the observation's
  come from the env (`load_checkpoint`)."""
  from mhsa_clppo.envs import hand_cube  # pylint: disable=import-outside-toplevel
  meta: Dict[str, Any] = {}
  joints = list(getattr(hand_cube, "ACTUATED_JOINTS", []))
  if 2 * len(joints) == action_size:
    meta["action_names"] = [f"pos_target/{j}" for j in joints] + [f"vel_target/{j}" for j in joints]
    meta["action_layout"] = (f"[0:{len(joints)}] joint position targets, -1..1 mapped linearly onto "
                             f"each actuated joint's range; [{len(joints)}:{action_size}] joint "
                             f"velocity targets, -1..1 mapped onto [-vel_limit, vel_limit] rad/s "
                             f"(see mhsa_clppo/envs/hand_cube.py)")
  return meta


def export_checkpoint(checkpoint_path, onnx_path, opset: int = DEFAULT_OPSET,
                      check: Optional[int] = 1000) -> Dict[str, Any]:
  onnx_path = check_out_path(onnx_path)
  if not pathlib.Path(checkpoint_path).exists():
    raise ExportError(f"checkpoint {checkpoint_path}: no such file or folder")
  actor, params, normalizer, meta = load_checkpoint(checkpoint_path)
  obs_size = int(np.shape(normalizer.mean)[-1])
  action_size = int(jax.eval_shape(policy_fn(actor, params, normalizer),
                                   jax.ShapeDtypeStruct((1, obs_size), jnp.float32)).shape[-1])
  meta = {**meta, **layout_metadata(action_size)}
  meta = {k: v for k, v in meta.items() if v is not None}
  return {**export_onnx(actor, params, normalizer, onnx_path, metadata=meta, opset=opset,
                        check=check), "algo": meta.get("algo"),
          "env_steps_trained": meta.get("env_steps_trained")}


def check_out_path(path) -> pathlib.Path:
  p = pathlib.Path(path)
  if p.suffix.lower() != ".onnx":
    raise ExportError(f"--onnx {p}: the file name must end in .onnx")
  if p.is_dir():
    raise ExportError(f"--onnx {p} is a folder")
  if not p.parent.is_dir():
    raise ExportError(f"--onnx {p}: no such folder {p.parent}")
  reason = utils.unwritable(p.parent)
  if reason is not None:
    raise ExportError(f"--onnx {p}: {reason}")
  return p


# --- command line -----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
  p = utils.checkpoint_parser("python -m mhsa_clppo.export", __doc__)
  p.add_argument("--onnx", required=True, metavar="OUT.onnx", help="the ONNX file to write")
  p.add_argument("--opset", type=int, default=DEFAULT_OPSET,
                 help=f"ONNX opset (default {DEFAULT_OPSET})")
  p.add_argument("--no-check", action="store_true",
                 help="skip running the file with onnxruntime against the JAX policy")
  p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
  return p


def main(argv: Optional[Sequence[str]] = None) -> int:
  try:
    args = build_parser().parse_args(argv)
  except utils.ArgError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  try:
    if args.opset < 13:
      raise ExportError(f"--opset must be 13 or more, got {args.opset}")
    check_out_path(args.onnx)
    if not pathlib.Path(args.checkpoint).exists():
      raise ExportError(f"checkpoint {args.checkpoint}: no such file or folder")
    utils.quiet_logs()
    res = export_checkpoint(args.checkpoint, args.onnx, opset=args.opset,
                            check=None if args.no_check else 1000)
  except ExportError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  except utils.WriteError as e:
    print(f"error: {e}", file=sys.stderr)
    return utils.EX_IOERR
  if args.json:
    print(json.dumps(res))
  else:
    diff = f", max |onnx - jax| = {res['max_abs_diff']:.2g}" if "max_abs_diff" in res else ""
    print(f"wrote {res['onnx']}: {res['algo']} policy, obs [N, {res['obs_size']}] -> action "
          f"[N, {res['action_size']}], opset {res['opset']}, {res['bytes']} bytes{diff}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
