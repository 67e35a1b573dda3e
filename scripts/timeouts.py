#!/usr/bin/env python
"""Where a policy's time-outs end: E up at rest, E up moving, tilted, another face, moving.

  python scripts/timeouts.py --checkpoint checkpoints/benchmark-held262m --episodes 500 \
      [--out results/held/checks/timeouts.json]

Runs the checkpoint's deterministic policy in the env's plain-MuJoCo twin (evaluate's starts) and
sorts the last state of every episode that ran out of time by the env's own rules
(mhsa_clppo/experiments/timeouts.py says how); prints a table, writes the JSON with --out.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from mhsa_clppo import evaluate as ev, utils
from mhsa_clppo.experiments import timeouts


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--checkpoint", required=True)
  p.add_argument("--episodes", type=int, default=200)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", default=None, help="also write the result as JSON here")
  p.add_argument("--env-set", action="append", metavar="KEY=VALUE",
                 help="an env whose config differs from the checkpoint's by a dotted key")
  args = p.parse_args(argv)
  if args.episodes <= 0:
    print("error: --episodes must be positive", file=sys.stderr)
    return 2
  reason = utils.unwritable(pathlib.Path(args.out).parent) if args.out else None
  if reason:
    print(f"error: --out {args.out}: {reason}", file=sys.stderr)
    return 2
  try:
    loaded = ev.loading.load_with_env_set(args.checkpoint, args.env_set)
    res = timeouts.run(loaded, args.episodes, args.seed,
                       log=lambda s: print(s, file=sys.stderr, flush=True))
  except ev.ERRORS + (ev.EvaluationError,) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print("\n".join(timeouts.table_lines(res)))
  if args.out:
    try:
      utils.write_text(args.out, json.dumps(res, indent=1))
    except utils.WriteError as e:
      print(f"error: {e}", file=sys.stderr)
      return 74
  return 0


if __name__ == "__main__":
  sys.exit(main())
