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
  ceiling  (Warp physics only) the physics ceiling: raw MuJoCo Warp on the env's own MjModel and
         buffers, one env step (its substeps) captured once in a CUDA graph and replayed, constant
         random commands, no JAX and no env logic; measured beside every Warp env-only row
  mjx_step (Warp physics only) the env's physics call alone in JAX: vmapped mjx.step substeps on
         the env's own batched Data in one jitted scan, no env logic; ceiling -> mjx_step prices
         the JAX/FFI path, mjx_step -> env the env's JAX logic (queue, slew, reward, resets)
  startup  `python train.py` (default args, --env-set, fresh --out) to its first log line,
         cold (empty XLA, Warp kernel and CUDA driver caches) and warm (the caches the cold run
         wrote); every row records warp_cuda_output and warp_build_workers

Physics (--physics jax warp auto, default auto): the env config's `physics`; every env and
training row is measured once per backend, one after the other at each size, in the same run on
the same card, and records "physics" (the env's resolved backend; "n/a" for an env without that
setting). The env is built with envs.load(name, config_overrides={"physics": ...}) and batched
for its num_envs (MuJoCo Warp allocates the contacts of all worlds at once: naconmax *
num_envs); our trainer gets cfg.env.physics; Brax's PPO on Warp gets a wrap_env_fn whose auto-reset leaves alone
the leaves shared by all worlds (brax_batch_axis_wrap_fn). Warp env rows also record
overflow_frac (env steps in episodes that overflowed Warp's contact/constraint buffers). The
summary adds, with both backends, warp/jax ratios (env only, training) at each num_envs and
the MuJoCo Warp targets: MHSA-CL-PPO training on Warp >= 0.8 x Warp env-only (0.85 at 32,768), and >= 2 x JAX
MHSA-CL-PPO training at 4,096 envs (this run's, and beside it a fixed reference of 255,000 env
steps/s measured earlier on an H200). On Warp the summary's "ceiling" block gives, per num_envs,
env-only / ceiling (target >= 0.9) and the step loop's share; the targets live in
mhsa_clppo/bench/targets.py.

Env config (--env-set KEY=VALUE, repeatable): dotted overrides of the env config, applied to every
env the run builds (env-only, the physics ceiling's buffer sizes, the MJX step loop, our trainers'
cfg.env, Brax's env and train.py's start-up) and recorded in every row as env_set; e.g.
`--env-set warp_graph_mode=jax` times MJX's Warp calls captured into XLA's command buffer instead
of Warp's own CUDA graphs (the ceiling, no JAX, has no graph mode). A bad key or value stops the
run with one line before anything compiles.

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
  python benchmarks/steps_per_second.py --physics jax warp --num-envs 4096 16384 32768 \
      --train-num-envs 4096 16384 32768 --out benchmarks/results/gpu_physics.json  # Warp targets
  python benchmarks/steps_per_second.py --physics warp --num-envs 4096 --train-num-envs 4096 \
      --skip-brax --skip-ppo --env-set warp_graph_mode=jax   # against the default (warp) on a GPU
"""

from __future__ import annotations

import argparse
import sys

from mhsa_clppo.bench import measure, plan
from mhsa_clppo.config import ConfigError

PHYSICS = ("jax", "warp", "auto")   # the env config's physics backend (--physics)


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--quick", action="store_true",
                 help=f"small CPU version: env sweep {plan.QUICK_ENV_SWEEP}, train at 64 envs, 2 timed "
                      "calls, train.py startup; in-process")
  p.add_argument("--num-envs", type=int, nargs="+",
                 help=f"env-only sweep (default CPU {plan.CPU_ENV_SWEEP}, GPU {plan.GPU_ENV_SWEEP})")
  p.add_argument("--train-num-envs", type=int, nargs="+",
                 help=f"training sizes; the first is the primary (default CPU {plan.CPU_TRAIN_SWEEP}, "
                      f"GPU {plan.GPU_TRAIN_SWEEP})")
  p.add_argument("--updates", type=int, help="updates (= Brax training steps) per timed call "
                 "(default: about 250k env steps per call on GPU, 1 on CPU)")
  p.add_argument("--steps", type=int, help="env-only scan length per call (default: adaptive)")
  p.add_argument("--env-steps-per-call", type=int, help="env-only: env steps per call the "
                 "adaptive scan length (10..200) aims at (default 500k GPU, 20k CPU, 4k --quick)")
  p.add_argument("--env-actions", choices=("uniform", "gaussian"), default="uniform",
                 help="env-only actions: uniform in [-1, 1] (default) or N(0, 0.6) like the untrained policy")
  p.add_argument("--repeats", type=int, help="timed calls after the warm-up (default 3; 2 --quick)")
  p.add_argument("--env", default=measure.ENV_NAME,
                 help=f"registered env name (default {measure.ENV_NAME})")
  p.add_argument("--physics", nargs="+", choices=PHYSICS, default=["auto"],
                 help="physics backend(s) of the env config: every env and training row is measured "
                      "once per backend in this run (default: auto = MuJoCo Warp on a CUDA GPU when "
                      "warp-lang imports, else JAX); choices that resolve to the same backend run "
                      "once")
  p.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE",
                 help="override an env config key by dotted name for every env of the run, e.g. "
                      "--env-set warp_graph_mode=jax (repeatable; rows record env_set)")
  p.add_argument("--skip-brax", action="store_true", help="leave out Brax's PPO trainer")
  p.add_argument("--skip-ppo", action="store_true", help="leave out our plain PPO")
  p.add_argument("--no-env", action="store_true", help="no env-only sweep")
  p.add_argument("--no-train", action="store_true", help="no training measurements")
  p.add_argument("--no-ceiling", action="store_true",
                 help="on Warp, no physics-ceiling and MJX step-loop rows beside env-only")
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
  p.add_argument("--startup-ab", action="store_true",
                 help="also two cold starts against the default: MuJoCo Warp's kernels built "
                      "inside the jitted step (MHSA_CLPPO_WARP_PREBUILD=0) instead of the thread "
                      "that builds them beside JAX's compiling, and that thread building one "
                      "module at a time (MHSA_CLPPO_WARP_BUILD_WORKERS=1) instead of several at "
                      "once")
  p.add_argument("--startup-timeout", type=float, default=600.0)
  p.add_argument("--isolate", dest="isolate", action="store_true", default=None,
                 help="each measurement in its own process: own peak memory, OOM-safe "
                      "(default, except with --quick)")
  p.add_argument("--no-isolate", dest="isolate", action="store_false")
  p.add_argument("--time-budget", type=float,
                 help="seconds; measurements estimated to end past it are skipped and recorded "
                      f"(default {plan.GPU_TIME_BUDGET_S:g} on GPU, none on CPU; 0 = none)")
  p.add_argument("--precompile", type=int, metavar="N",
                 help="compile the programs N at a time in worker processes before measuring one "
                      "at a time (default on GPU: min(8, cores/2); 0 = off; needs --isolate)")
  p.add_argument("--measure-timeout", type=float, default=400.0, help="seconds per isolated measurement")
  p.add_argument("--compile-cache", action="store_true",
                 help="use the project's persistent XLA cache (compile_s then shows cache hits)")
  p.add_argument("--out", help="write {meta, results, startup, summary} to this JSON file")
  return p


def main(argv=None) -> int:
  args = build_parser().parse_args(argv)
  for name in ("num_envs", "train_num_envs"):
    if any(n <= 0 for n in getattr(args, name) or []):
      print(f"error: --{name.replace('_', '-')} must be positive", file=sys.stderr)
      return 2
  try:
    measure.check_env_set(args.env, args.env_set)
  except (ConfigError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return plan.run(args)


if __name__ == "__main__":
  sys.exit(main())
