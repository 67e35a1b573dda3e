#!/usr/bin/env python
"""Does the cube rest where an env starts it? Starts held still with the hand open for a second.

Each of --starts starts (the env's own start distribution, plain-MuJoCo twin) is stepped for
--steps control steps with every position target at its joint's lower limit (the open hand)
and no velocity target. A start "moves" if the cube's centre travels more than --max-move mm in
the palm plane or delta_align changes by more than --max-turn; the script prints how many did,
how many of those turned face E up (a success without acting), and the first few, e.g.

  python scripts/rest_check.py                                   # the benchmark, 200 starts
  python scripts/rest_check.py --place-e-up --starts 200 --steps 100   # what a resting cube reads

--place-e-up measures what the held-success rule's thresholds (docs/task.md, "Success") are set
against: each cube is dropped face E up from 2.5 cm at a random place over the palm and fingers
(x -0.02..0.06, y +-0.035 m, any heading), the hand held open for --steps control steps, and the
cube's largest speed and spin over the last quarter are reported for the cubes that came to rest
(spin < 0.1 rad/s) and for those still rolling.
  python scripts/rest_check.py --starts 100 --env-set "init.cube_y_slots=()" \\
      --env-set init.cube_xy_noise=0.007,0.015                   # y uniform over +-15 mm
"""

from __future__ import annotations

import argparse
import json
import sys

from mhsa_clppo import config as config_lib, envs
from mhsa_clppo.experiments import checks


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog=__doc__.split("\n\n", 1)[1])
  p.add_argument("--env", default="UnderactuatedHandCubeFlip")
  p.add_argument("--env-set", action="append", metavar="KEY=VALUE", help="as in train.py (repeatable)")
  p.add_argument("--starts", type=int, default=200)
  p.add_argument("--steps", type=int, default=50, help="control steps held (default 50 = 1 s)")
  p.add_argument("--max-move", type=float, default=2.0, help="mm in the palm plane")
  p.add_argument("--max-turn", type=float, default=0.03, help="change of delta_align")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--json", action="store_true", help="print the counts as one JSON line, last")
  p.add_argument("--place-e-up", action="store_true",
                 help="drop cubes face E up onto the open hand and report their resting speeds")
  args = p.parse_args(argv)
  if args.starts <= 0 or args.steps <= 0:
    print("error: --starts and --steps must be positive", file=sys.stderr)
    return 2
  try:
    env = envs.load(args.env, config_overrides=config_lib.parse_sets(args.env_set, "--env-set"))
  except (ValueError, KeyError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if args.place_e_up:
    res, lines = checks.place_e_up(env, args.env, args.starts, args.steps, args.seed)
  else:
    res, lines = checks.rest(env, args.env, args.env_set or [], args.starts, args.steps,
                             args.max_move, args.max_turn, args.seed)
  print("\n".join(lines))
  if args.json:
    print(json.dumps(res))
  return 0


if __name__ == "__main__":
  sys.exit(main())
