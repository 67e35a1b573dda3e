"""Train PPO / MHSA-PPO / CL-PPO / MHSA-CL-PPO (or the DDPG baseline) on the hand-cube flip.

Examples:
  python train.py                                   # small CPU default, a few minutes
  python train.py --env UnderactuatedHandCubeFlip   # the benchmark (RH56DFX hand; a GPU job)
  python train.py --algo ppo --num-envs 4096 --total-steps 50_000_000 --out runs/ppo
  python train.py --out runs/x --resume             # continue the latest checkpoint in runs/x
  python train.py --set lr_actor=1e-4 --env-set init.cube_yaw_noise=0.1
  python train.py --init-from checkpoints/benchmark-gpu-183m --env UnderactuatedHandCubeFlipDR
                                                    # fine-tune a policy on another env
  python -m mhsa_clppo.launch -n 2 -- --out runs/two   # 2 local processes, one run (CPU)
  python train.py ... --coordinator 10.0.0.1:1234 --num-processes 2 --process-id 0   # host 0 of 2
                                                    # (docs/distributed.md: clusters, SLURM)

Writes to --out: run.json (settings and provenance: training/manifest.py), metrics.jsonl,
TensorBoard events (tb/), learning_curve.png and orbax checkpoints (checkpoints/<update>/) of
the whole learner state.

Exit codes: 0 done; 130 stopped by Ctrl-C / SIGTERM (checkpoint saved); 2 bad input, e.g. an
--out that cannot be written (one line, nothing written); 74 a write failed during the run, e.g.
a full disk (one line; no file is left half-written, the latest complete checkpoint is kept); 3
MuJoCo Warp's contact/constraint buffers overflowed (one line naming the setting to raise; the
checkpoints before it are kept).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading

from mhsa_clppo import config as config_lib

ALGOS = ("ppo", "mhsa-ppo", "cl-ppo", "mhsa-cl-ppo", "ddpg")
EX_OVERFLOW = 3   # exit code: MuJoCo Warp dropped contacts (run.BufferOverflow)

# Defaults by device: a CPU laptop run that learns visibly in minutes, or thousands of envs.
CPU_DEFAULTS = dict(num_envs=64, total_steps=200_000, unroll_length=32, num_minibatches=64,
                    updates_per_call=1, checkpoint_every=50)
GPU_DEFAULTS = dict(num_envs=4096, total_steps=50_000_000, unroll_length=32, num_minibatches=16,
                    updates_per_call=20, checkpoint_every=100)
# The env a plain `python train.py` trains on a CPU: the benchmark needs tens of millions of env
# steps before anything shows (docs/task.md). The RH56DFX hand's Easy variant, under the held
# rule, goes from ~46% (random actions) to ~95% held success and through all three curriculum
# phases in under 100k env steps, minutes of a laptop CPU. On a GPU the default is the benchmark.
CPU_ENV = "UnderactuatedHandCubeFlipEasy"
# Flags that set a trainer config key of the same meaning.
FLAG_KEYS = dict(num_envs="num_envs", total_steps="total_steps", seed="seed",
                 unroll_length="unroll_length", num_minibatches="num_minibatches",
                 epochs="num_epochs", updates_per_call="updates_per_call",
                 checkpoint_every="checkpoint_every")


def default_out(algo: str, seed: int, resume: bool) -> str:
  """runs/<algo>-s<seed>, or the next free runs/<algo>-s<seed>-<n> for a fresh run."""
  base = os.path.join("runs", f"{algo}-s{seed}")
  if resume or not os.path.exists(base):
    return base
  n = 1
  while os.path.exists(f"{base}-{n}"):
    n += 1
  return f"{base}-{n}"


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--algo", default=None,
                 help=f"one of {', '.join(ALGOS)} (default mhsa-cl-ppo; with --resume the run's)")
  p.add_argument("--env", default=None,
                 help="registered env name (default: the benchmark UnderactuatedHandCubeFlip on a "
                      f"GPU, {CPU_ENV} on a CPU, where it learns in minutes; with --resume the run's)")
  p.add_argument("--num-envs", type=int, help="parallel envs (default: 64 on CPU, 4096 on GPU)")
  p.add_argument("--total-steps", type=int, help="env steps to train (default: 200k CPU, 50M GPU)")
  p.add_argument("--seed", type=int, default=None, help="seed (default 0; with --resume the run's)")
  p.add_argument("--num-seeds", type=int, default=1,
                 help="train seeds seed..seed+N-1 vmapped in one process (out/seed<k>/ each)")
  p.add_argument("--out", default=None, help="run folder (default runs/<algo>-s<seed>)")
  p.add_argument("--resume", action="store_true",
                 help="continue from the latest checkpoint in --out, with the settings it was "
                      "started with unless flags here override them (error if there is none)")
  p.add_argument("--resume-from-intact", action="store_true",
                 help="--resume, and if the latest checkpoint is damaged, set it aside "
                      "(<step>.damaged, not deleted) and continue from the newest intact one")
  p.add_argument("--init-from", default=None, metavar="CHECKPOINT",
                 help="start a new run from what another run learned (networks, optimisers, "
                      "observation normaliser, curriculum phase; a run folder or an export in "
                      "checkpoints/), e.g. to fine-tune on another env; counters, RNG and envs "
                      "start fresh. --algo and --env default to the checkpoint's (the env's config "
                      "as registered today; --env-set as usual)")
  p.add_argument("--unroll-length", type=int, help="rollout length T per update (default 32)")
  p.add_argument("--num-minibatches", type=int, help="minibatches per epoch (default 64 CPU, 16 GPU)")
  p.add_argument("--epochs", type=int, help="PPO epochs K per update (default 8)")
  p.add_argument("--updates-per-call", type=int, help="updates scanned on-device per log line")
  p.add_argument("--checkpoint-every", type=int, help="updates between checkpoints")
  p.add_argument("--devices", type=int, default=None,
                 help="shard the env batch over this many local devices (default: all)")
  p.add_argument("--set", action="append", metavar="KEY=VALUE",
                 help="override any trainer config key, e.g. --set lr_actor=1e-4 (repeatable)")
  p.add_argument("--env-set", action="append", metavar="KEY=VALUE",
                 help="override an env config key by dotted name, e.g. --env-set "
                      "init.cube_yaw_noise=0.1 (= --set env.init.cube_yaw_noise=0.1)")
  p.add_argument("--no-plot", action="store_true", help="skip the learning-curve PNG")
  p.add_argument("--coordinator", metavar="HOST:PORT",
                 help="one run over several processes (hosts): process 0's address; with "
                      "--num-processes and --process-id, the same flags on every process "
                      "(docs/distributed.md; JAX_COORDINATOR_ADDRESS and SLURM's srun also work)")
  p.add_argument("--num-processes", type=int, help="processes of the run (with --coordinator)")
  p.add_argument("--process-id", type=int, help="this process's index, 0..N-1 (with --coordinator)")
  return p


def device_config(algo: str, env_name, backend: str = "cpu"):
  """The algo's default trainer config for `env_name` (None: the benchmark), sized for the
  device: CPU_DEFAULTS on a CPU backend, GPU_DEFAULTS elsewhere (the keys the algo has)."""
  from mhsa_clppo import training  # pylint: disable=import-outside-toplevel
  cfg = training.default_config(algo, env_name)
  defaults = GPU_DEFAULTS if backend != "cpu" else CPU_DEFAULTS
  return config_lib.apply_overrides(cfg, {k: v for k, v in defaults.items() if k in cfg})


def with_overrides(cfg, overrides, sets=None, env_sets=None):
  """`cfg` with dotted-key `overrides` (flags), then --set and --env-set strings on top, through
  the one override path (unknown keys and wrong types are ValueErrors)."""
  overrides = dict(overrides)
  overrides.update(config_lib.parse_sets(sets, "--set"))
  overrides.update({f"env.{k}": v for k, v in config_lib.parse_sets(env_sets, "--env-set").items()})
  return config_lib.apply_overrides(cfg, overrides, what="trainer config")


def make_config(args: argparse.Namespace, backend: str = "cpu", device_count: int = 1):
  """(trainer ConfigDict, run folder) from parsed flags: the run's saved settings with --resume,
  else the algo's defaults for the env and device (`device_config`); then flags, --set and
  --env-set on top (`with_overrides`)."""
  from mhsa_clppo.training import checkpoint, loading, manifest  # pylint: disable=import-outside-toplevel
  if args.init_from is not None and not args.resume:   # the source's algo and env by default
    try:
      src, _ = manifest.read(checkpoint.run_dir(checkpoint.find_step_dir(args.init_from)))
    except (checkpoint.CheckpointError, manifest.ManifestError) as e:
      raise ValueError(f"--init-from: {e}") from None
    args.algo = args.algo or src.get("algo")
    args.env = args.env or src.get("env_name")
  out = args.out or default_out(args.algo or "mhsa-cl-ppo", args.seed or 0, args.resume)
  if os.path.exists(out) and not os.path.isdir(out):
    raise ValueError(f"--out {out} is a file, not a run folder")
  overrides = {k: getattr(args, flag) for flag, k in FLAG_KEYS.items()
               if getattr(args, flag) is not None}
  if args.resume:
    # The run's own settings, then whatever this command line overrides.
    first = out if args.num_seeds == 1 else os.path.join(out, "seed0")
    if checkpoint.latest(first) is None:
      raise ValueError(f"--resume: no checkpoint to resume in {first} (drop --resume to start "
                       f"a fresh run)")
    cfg = loading.config_from_settings(manifest.as_trained(*manifest.read(first)))
    for name, key in (("algo", "algo"), ("env", "env_name")):
      if getattr(args, name) is not None and getattr(args, name) != cfg[key]:
        raise ValueError(f"--resume: the run in {out} trains {key}={cfg[key]!r}, not "
                         f"{getattr(args, name)!r}")
  else:
    if checkpoint.latest(out) is not None:
      raise ValueError(f"{out} already holds checkpoints: pass --resume to continue that run, "
                       f"or choose another --out")
    env_name = args.env or (CPU_ENV if backend == "cpu" else None)
    cfg = device_config(args.algo or "mhsa-cl-ppo", env_name, backend)
  cfg = with_overrides(cfg, overrides, args.set, args.env_set)
  # Data parallel over all devices by default (one device: the plain single-device path).
  cfg.num_devices = args.devices if args.devices is not None else (
      1 if args.num_seeds > 1 else device_count)
  check(cfg)
  return cfg, out


def check(cfg) -> None:
  """What the trainer and the env would refuse (a value out of range, a negative range, ...),
  refused now as a ValueError, before any output: the trainer's checks, then the env built once."""
  from mhsa_clppo import envs, training  # pylint: disable=import-outside-toplevel
  training.trainer_module(cfg.algo).validate(cfg)
  envs.load(cfg.env_name, config=cfg.env)


@contextlib.contextmanager
def stop_signals():
  """Yields should_stop(): SIGINT (Ctrl-C) and SIGTERM (`timeout`, SLURM, `kill`) ask training to
  stop after the update in flight, which run.train then saves; a second signal stops at once
  (KeyboardInterrupt: the last whole update is saved where it still can be).

  The first signal only sets a flag: raised as an exception it can land inside MuJoCo Warp's FFI
  callback, which then aborts the process (`free(): invalid size`) before anything is saved.
  SIGINT is caught even where it was inherited ignored (a job started with `&` from a script
  ignores it, so `timeout -s INT` would not stop it). The previous handlers come back afterwards."""
  requested = threading.Event()

  def handler(signum, frame):  # pylint: disable=unused-argument
    name = signal.Signals(signum).name
    if requested.is_set():
      raise KeyboardInterrupt(name)
    requested.set()
    print(f"{name}: stopping after the current update and saving it (again: stop now)",
          file=sys.stderr, flush=True)
  try:
    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
  except ValueError:  # not the main thread: leave signals alone
    yield requested.is_set
    return
  try:
    yield requested.is_set
  finally:
    for s, h in old.items():
      signal.signal(s, h)


def closing_line(result) -> str:
  """The run's last line: its final success (the final criterion's and, while the curriculum is
  below it, the curriculum's), its last checkpoint and how to look at its TensorBoard logs."""
  parts = []
  if "final_success_rate" in result:
    parts.append(f"final success {result['final_success_rate']:.3f}")
    if result.get("align_target") is not None and "phase" in result:
      from mhsa_clppo.training import curriculum  # pylint: disable=import-outside-toplevel
      parts.append(f"curriculum {curriculum.PHASE_NAMES[int(result['phase'])]}: "
                   f"{result['success_rate']:.3f} at target {result['align_target']:.3f}")
  if result.get("last_checkpoint"):
    parts.append(f"last checkpoint {result['checkpoint_dir']}/{result['last_checkpoint']}")
  parts.append(f"logs: tensorboard --logdir {result.get('tb_dir', 'runs')} "
               "(pip install -e \".[tb]\" brings TensorBoard)")
  return "; ".join(parts)


def main(argv=None) -> int:
  """train.py: parse, build the config, train; 2 (one line on stderr) for bad input."""
  args = build_parser().parse_args(argv)
  args.resume = args.resume or args.resume_from_intact
  if args.algo is not None and args.algo not in ALGOS:
    print(f"error: unknown --algo {args.algo!r}; choose from {', '.join(ALGOS)}", file=sys.stderr)
    return 2
  for name in ("num_envs", "total_steps", "unroll_length", "num_minibatches", "epochs",
               "updates_per_call", "checkpoint_every", "num_seeds", "devices"):
    v = getattr(args, name)
    if v is not None and v <= 0:
      print(f"error: --{name.replace('_', '-')} must be positive, got {v}", file=sys.stderr)
      return 2
  if args.init_from is not None and args.resume:
    print("error: --init-from starts a new run; --resume continues one from its own checkpoint",
          file=sys.stderr)
    return 2
  if os.environ.get("JAX_PLATFORMS", "") != "cpu":   # XLA reads it when its first backend starts
    os.environ.setdefault("XLA_FLAGS", "--xla_gpu_triton_gemm_any=true")

  import jax  # pylint: disable=import-outside-toplevel
  from mhsa_clppo import utils  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.training import (  # pylint: disable=import-outside-toplevel
      checkpoint, distributed, loading, run)

  try:
    # Several processes (flags, JAX_* variables or srun): one mesh over all their devices.
    distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    utils.enable_compile_cache()
    # Every process builds the config; any failure or difference stops them all.
    cfg, out = distributed.agreed(
        lambda: make_config(args, jax.default_backend(), jax.device_count()),
        lambda built: dict(vars(args), **dict.fromkeys(distributed.JOIN_FLAGS),
                           config=built[0].to_dict(), out=built[1]))
    with stop_signals() as should_stop:
      result = run.train(cfg, out, resume=args.resume, num_seeds=args.num_seeds,
                         plot=not args.no_plot, should_stop=should_stop,
                         init_from=args.init_from, from_intact=args.resume_from_intact)
  except (ValueError, KeyError, run.ConfigMismatch, checkpoint.CheckpointError,
          loading.LoadError) as e:
    msg = e.args[0] if isinstance(e, KeyError) and e.args else e
    print(f"error: {msg}", file=sys.stderr)
    return 2
  except (utils.WriteError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return utils.EX_IOERR
  except run.BufferOverflow as e:
    print(f"error: {e}", file=sys.stderr)
    return EX_OVERFLOW
  code = 130 if result["interrupted"] else 0   # 128 + SIGINT, as shells report Ctrl-C
  if not distributed.is_lead():   # process 0 reports for all: they hold the same result
    return code
  first = result["first_update_s"]
  print(f"{'stopped' if result['interrupted'] else 'done'}: {result.get('env_steps', 0):,} env steps "
        f"logged in {result['total_wall_s']:.0f} s"
        + ("" if first is None else f" (first update finished {first:.0f} s after start)")
        + f"; outputs in {out}")
  print(closing_line(result))
  return code


if __name__ == "__main__":   # python -m mhsa_clppo.training.cli: how mhsa_clppo.launch starts it
  sys.exit(main())

