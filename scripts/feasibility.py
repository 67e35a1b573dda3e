#!/usr/bin/env python
"""Which starts admit a held flip at all? An open-loop planner per start, on plain MuJoCo.

  python scripts/feasibility.py --checkpoint checkpoints/benchmark-held262m --episodes 500 \
      --out results/held/checks/feasibility_policy.json          # search from the policy's actions
  python scripts/feasibility.py --episodes 200 --iterations 20 \
      --out results/held/checks/feasibility_hold.json            # from the hand held still
  python scripts/feasibility.py ... --out same.json --resume     # go on after a stop
  python scripts/feasibility.py --unsolved-in results/held/checks/feasibility_policy.json \
      --iterations 20 --out results/held/checks/feasibility_rest.json   # a second search there

For each of evaluate's starts (seed --seed, episodes 0..N-1) the cross-entropy method searches an
action sequence that makes the env's held success happen; the best plan of each iteration is
replayed through the plain-MuJoCo twin, which decides (mhsa_clppo/experiments/planner.py says
how). A solved start is proof that it can be flipped and held in this simulator; the solved
share is a lower bound on what any policy could reach on these starts. With --checkpoint the
search starts from that policy's own episode and its outcome is recorded beside. Progress on
stderr; --out is rewritten after every start, so --resume continues where a stop left it.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from mhsa_clppo import utils

SETTINGS = ("checkpoint", "env", "seed", "population", "elites", "iterations", "init_std",
            "knot_steps", "unsolved_in")


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
  p.add_argument("--checkpoint", default=None,
                 help="search from this policy's deterministic actions on each start (default: "
                      "from the hand held at its start pose); its env is the one planned")
  p.add_argument("--env", default="UnderactuatedHandCubeFlip",
                 help="the registered env without --checkpoint (default: the benchmark)")
  p.add_argument("--episodes", type=int, default=100, help="starts 0..N-1 of evaluate's seed")
  p.add_argument("--seed", type=int, default=0, help="evaluation seed (evaluate's starts)")
  p.add_argument("--population", type=int, default=64, help="CEM candidates per iteration")
  p.add_argument("--elites", type=int, default=8, help="CEM candidates the next draw is fit to")
  p.add_argument("--iterations", type=int, default=12, help="at most this many per start")
  p.add_argument("--init-std", type=float, default=0.5, help="the noise's first spread")
  p.add_argument("--knot-steps", type=int, default=5,
                 help="control steps per noise knot (the noise is piecewise constant)")
  p.add_argument("--unsolved-in", default=None, metavar="JSON",
                 help="plan only the starts this earlier result left unsolved (its seed and env; "
                      "--episodes is ignored) and print how many either search solved")
  p.add_argument("--plot", default=None, metavar="PNG",
                 help="draw the starts by what solved them (yaw against x; with --unsolved-in, "
                      "both searches)")
  p.add_argument("--threads", type=int, default=2, help="mujoco.rollout threads")
  p.add_argument("--out", default=None, help="the result JSON (rewritten after every start)")
  p.add_argument("--resume", action="store_true",
                 help="keep the starts already in --out (same settings) and plan the rest")
  args = p.parse_args(argv)
  for name in ("episodes", "population", "elites", "iterations", "knot_steps", "threads"):
    if getattr(args, name) <= 0:
      print(f"error: --{name.replace('_', '-')} must be positive", file=sys.stderr)
      return 2
  if args.elites > args.population:
    print("error: --elites must be at most --population", file=sys.stderr)
    return 2
  if args.resume and not args.out:
    print("error: --resume needs --out", file=sys.stderr)
    return 2
  for flag, path in (("--out", args.out), ("--plot", args.plot)):
    reason = utils.unwritable(pathlib.Path(path).parent) if path else None
    if reason:
      print(f"error: {flag} {path}: {reason}", file=sys.stderr)
      return 2
  first = None
  if args.unsolved_in:
    try:
      first = json.loads(pathlib.Path(args.unsolved_in).read_text())
      first["per_episode"]
    except (OSError, ValueError, KeyError, TypeError) as e:
      print(f"error: --unsolved-in {args.unsolved_in}: not a feasibility result ({e})",
            file=sys.stderr)
      return 2
    if first["seed"] != args.seed:
      print(f"error: --unsolved-in {args.unsolved_in} planned seed {first['seed']}, not "
            f"--seed {args.seed}", file=sys.stderr)
      return 2
    from mhsa_clppo.experiments import planner  # pylint: disable=import-outside-toplevel
    args.episodes = planner.chain(args.unsolved_in)[-1]["episodes"]   # the first search's
  settings = {k: getattr(args, k) for k in SETTINGS}
  done = {}
  if args.out and pathlib.Path(args.out).is_file():
    if not args.resume:
      print(f"error: --out {args.out} exists: pass --resume to continue it or another --out",
            file=sys.stderr)
      return 2
    old = json.loads(pathlib.Path(args.out).read_text())
    if old.get("settings") != settings:
      diff = sorted(k for k in SETTINGS if old.get("settings", {}).get(k) != settings[k])
      print(f"error: --resume: {args.out} was planned with other settings ({', '.join(diff)})",
            file=sys.stderr)
      return 2
    done = {int(k): v for k, v in old["per_episode"].items() if int(k) < args.episodes}

  from mhsa_clppo import envs, evaluate as ev  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.experiments import planner  # pylint: disable=import-outside-toplevel
  cem = planner.CEM(population=args.population, elites=args.elites, iterations=args.iterations,
                    init_std=args.init_std, knot_steps=args.knot_steps)
  try:
    if args.checkpoint:
      loaded = ev.loading.load(args.checkpoint)
      env, env_name = loaded.env, str(loaded.config.env_name)
    else:
      loaded, env, env_name = None, envs.load(args.env), args.env
    if first is not None and first["env"] != env_name:
      raise ValueError(f"--unsolved-in {args.unsolved_in} planned {first['env']}, not {env_name}")
  except ev.ERRORS + (ev.EvaluationError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2

  note = {} if first is None else {"starts": f"those {args.unsolved_in} left unsolved"}

  def write(res) -> None:
    utils.write_text(args.out, json.dumps(dict(res, settings=settings, **note), indent=1))

  def save(per) -> None:
    if args.out:
      write(planner.summarize(env, env_name, per, args.seed, cem, loaded))

  try:
    res = planner.run(env, env_name, args.episodes, args.seed, loaded, cem, args.threads,
                      log=lambda s: print(s, file=sys.stderr, flush=True), done=done, save=save,
                      only=None if first is None else planner.unsolved(first))
    if args.out:
      write(res)
  except utils.WriteError as e:
    print(f"error: {e}", file=sys.stderr)
    return 74
  print("\n".join(planner.table_lines(dict(res, **note))))
  searches = [res] + (planner.chain(args.unsolved_in) if first is not None else [])
  if args.plot:
    planner.plot(env, searches, args.plot)
  if first is not None:   # the first search planned every start; each later one what was left
    n, solved = searches[-1]["episodes"], sum(r["solved"] for r in searches)
    lo, hi = ev.wilson_interval(solved, n)
    print(f"\nwith the {len(searches) - 1} search(es) before it ({args.unsolved_in}, ...): "
          f"{solved} of {n} starts solved by one of them, {solved / n:.1%} ({lo:.1%}-{hi:.1%})")
    print("\n" + "\n".join(planner.unsolved_by_region(env, searches)))
  return 0


if __name__ == "__main__":
  sys.exit(main())
