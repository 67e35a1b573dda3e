"""Run an exported ONNX policy on plain MuJoCo: the sim-to-sim check before touching hardware.

  python -m mhsa_clppo.export --checkpoint checkpoints/mhsa-cl-ppo --onnx policy.onnx
  python -m mhsa_clppo.onnx_runner --onnx policy.onnx --episodes 200
  python -m mhsa_clppo.onnx_runner --onnx policy.onnx --episodes 1000 --same-starts

The policy runs in onnxruntime, the physics in MuJoCo (C, float64) and the task's rules (start
distribution, actuation with latency, termination, success) are the env's own, called with numpy
through its plain-MuJoCo twin (mhsa_clppo/envs/hand_cube_mujoco.py): no JAX computation in the
policy and physics loop. The env and its config come from the ONNX file's metadata (written by
the export), so the episodes are those the policy was trained on. The starts are drawn with
numpy, or with --same-starts exactly those of `python -m mhsa_clppo.evaluate --seed S` for
episodes 0..N-1 (the env's JAX reset, run once before the loop: the only JAX computation, via
episodes.evaluation_starts, which evaluate's mujoco backend calls too), so that its outcomes
compare episode by episode with evaluate's (`scripts/paired_check.py --against onnx`). Prints the
success rate with its 95% Wilson interval, the drop / time-out rates, the steps of successful
episodes and the policy's single-observation latency (`latency`: onnxruntime on this CPU, one
observation per call, median and p99 in microseconds).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, Dict, Optional, Sequence

import numpy as np


class RunnerError(Exception):
  """One-line message for the user."""


def load_session(path: str):
  """(onnxruntime session, its metadata dict) of an exported policy."""
  try:
    import onnxruntime as ort  # pylint: disable=import-outside-toplevel
  except ImportError:
    raise RunnerError("onnxruntime is not installed (pip install -e '.[onnx]')") from None
  try:
    opts = ort.SessionOptions()
    opts.log_severity_level = 3    # errors only: no graph-optimiser notes on the console
    sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
  except Exception as e:  # pylint: disable=broad-except  (missing or not an ONNX file)
    msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    raise RunnerError(f"cannot load {path}: {msg[:200]}") from None
  meta = dict(sess.get_modelmeta().custom_metadata_map)
  return sess, meta


def make_env(meta: Dict[str, str]):
  """The env the policy was exported from (name and config in the ONNX metadata)."""
  from mhsa_clppo import config as config_lib, envs  # pylint: disable=import-outside-toplevel
  name = meta.get("env_name")
  if not name:
    raise RunnerError("the ONNX file names no env (export it with python -m mhsa_clppo.export)")
  saved = json.loads(meta.get("env_config", "{}"))
  return envs.load(name, config_overrides=config_lib.flatten(saved))


def latency(sess, obs: np.ndarray, calls: int = 1000, warmup: int = 100) -> Dict[str, Any]:
  """Wall time of `calls` single-observation calls of `sess` on obs [n_obs] (after `warmup`
  untimed ones): {"median_us", "p99_us", "calls", "threads"}, threads being onnxruntime's
  intra-op setting (0: its default, one per core)."""
  inp, out = sess.get_inputs()[0].name, sess.get_outputs()[0].name
  feed = {inp: np.asarray(obs, np.float32)[None]}
  for _ in range(warmup):
    sess.run([out], feed)
  t = np.empty(calls)
  for i in range(calls):
    t0 = time.perf_counter()
    sess.run([out], feed)
    t[i] = time.perf_counter() - t0
  return {"median_us": float(np.median(t) * 1e6), "p99_us": float(np.percentile(t, 99) * 1e6),
          "calls": calls, "threads": sess.get_session_options().intra_op_num_threads}


def run(path: str, episodes: int = 200, seed: int = 0, log=lambda _: None,
        latency_calls: int = 1000, same_starts: bool = False,
        return_episodes: bool = False) -> Dict[str, Any]:
  """Success statistics of the ONNX policy at `path` on `episodes` plain-MuJoCo episodes, and
  its single-observation latency over `latency_calls` calls on the first start (0: not timed).
  same_starts: episode i starts (and draws its observation noise) as evaluate's episode i of
  `seed` does; else all starts come from one numpy rng of `seed`. With return_episodes, also
  "per_episode": {"index", "outcome" (names), "length"} lists [episodes]."""
  from mhsa_clppo.envs import hand_cube_mujoco  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.evaluate import wilson_interval  # pylint: disable=import-outside-toplevel
  if episodes <= 0:
    raise RunnerError(f"--episodes must be positive, got {episodes}")
  if latency_calls < 0:
    raise RunnerError(f"--latency-calls must be >= 0, got {latency_calls}")
  t0 = time.time()
  sess, meta = load_session(path)
  env = make_env(meta)
  sim = hand_cube_mujoco.HandCubeMujoco(env)
  inp, out = sess.get_inputs()[0].name, sess.get_outputs()[0].name
  if same_starts:
    from mhsa_clppo import episodes as runners  # pylint: disable=import-outside-toplevel
    eps, obs, _ = runners.evaluation_starts(sim, seed, np.arange(episodes, dtype=np.int32))
  else:
    rng = np.random.default_rng(seed)
    started = [sim.reset(rng) for _ in range(episodes)]
    eps, obs = [e for e, _ in started], np.stack([o for _, o in started])
  obs = obs.astype(np.float32)
  timed = latency(sess, obs[0], latency_calls) if latency_calls else None
  active = np.ones(episodes, bool)
  outcome = np.array(["timeout"] * episodes, dtype=object)
  length = np.zeros(episodes, int)
  for t in range(int(env.config.episode_length)):
    idx = np.flatnonzero(active)
    if idx.size == 0:
      break
    actions = sess.run([out], {inp: obs[idx]})[0]
    for i, a in zip(idx, actions):
      o, _, done, info = sim.step(eps[i], a)
      obs[i] = o
      length[i] = t + 1
      if done:
        active[i] = False
        outcome[i] = ("success" if info["success"] else "dropped" if info["dropped"]
                      else "unstable")
    if (t + 1) % 25 == 0:
      log(f"  step {t + 1}: {int((outcome == 'success').sum())}/{episodes} flipped so far")
  succ = outcome == "success"
  k = int(succ.sum())
  res = {"onnx": str(path), "env": meta.get("env_name"), "episodes": episodes, "seed": seed,
         "starts": "evaluate's" if same_starts else "numpy",
         "successes": k, "success_rate": k / episodes,
         "success_ci95": wilson_interval(k, episodes),
         "drop_rate": float(np.mean(outcome == "dropped")),
         "timeout_rate": float(np.mean(outcome == "timeout")),
         "unstable_rate": float(np.mean(outcome == "unstable")),
         "avg_steps": float(length[succ].mean()) if k else None,
         "min_steps": int(length[succ].min()) if k else None,
         "algo": meta.get("algo"), "backend": "mujoco (C) + onnxruntime",
         "latency": timed, "wall_s": time.time() - t0}
  if return_episodes:
    res["per_episode"] = {"index": list(range(episodes)), "outcome": outcome.tolist(),
                          "length": length.tolist()}
  return res


def format_result(r: Dict[str, Any]) -> str:
  lo, hi = r["success_ci95"]
  steps = ("n/a" if r["avg_steps"] is None else f"avg {r['avg_steps']:.1f}   min {r['min_steps']}")
  return "\n".join([
      f"{r['onnx']} ({r['algo']}) on {r['env']}: {r['episodes']:,} episodes, {r['backend']}, "
      f"seed {r['seed']} ({r['starts']} starts)",
      f"  success rate   {100 * r['success_rate']:6.2f} %   (95% CI {100 * lo:.2f} - {100 * hi:.2f} %)",
      f"  drop rate      {100 * r['drop_rate']:6.2f} %",
      f"  timeout rate   {100 * r['timeout_rate']:6.2f} %",
      f"  unstable rate  {100 * r['unstable_rate']:6.2f} %",
      f"  steps to success  {steps}",
      *([f"  policy latency  median {r['latency']['median_us']:.0f} us   p99 {r['latency']['p99_us']:.0f} us "
         f"(one observation per call, {r['latency']['calls']:,} calls, this CPU)"] if r.get("latency") else []),
      f"  wall {r['wall_s']:.1f} s"])


def main(argv: Optional[Sequence[str]] = None) -> int:
  p = argparse.ArgumentParser(prog="python -m mhsa_clppo.onnx_runner", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--onnx", required=True, help="policy file from python -m mhsa_clppo.export")
  p.add_argument("--episodes", type=int, default=200, help="episodes to run (default 200)")
  p.add_argument("--seed", type=int, default=0, help="seed of the start states")
  p.add_argument("--same-starts", action="store_true",
                 help="start episode i where `evaluate --seed S` starts its episode i (the env's "
                      "JAX reset, once, before the loop; the policy and physics stay JAX-free)")
  p.add_argument("--latency-calls", type=int, default=1000,
                 help="single-observation calls timed after 100 untimed ones (default 1000; 0: none)")
  p.add_argument("--json", action="store_true", help="also print the result as one JSON line")
  args = p.parse_args(argv)
  try:
    res = run(args.onnx, args.episodes, args.seed, log=lambda s: print(s, file=sys.stderr, flush=True),
              latency_calls=args.latency_calls, same_starts=args.same_starts)
  except (RunnerError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(format_result(res))
  if args.json:
    print(json.dumps(res))
  return 0


if __name__ == "__main__":
  sys.exit(main())
