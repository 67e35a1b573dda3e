#!/usr/bin/env python
"""Where do MJX and plain MuJoCo disagree? Contacts and accelerations from the same states.

  python scripts/contact_check.py --checkpoint runs/x --episodes 16 --steps 60 \\
      [--env-set KEY=VALUE ...] [--json results/task/contact_check.json]

`scripts/paired_check.py` counts episodes that end differently in the two engines; this script
says why. It runs the checkpoint's deterministic policy for --steps control steps on --episodes
MJX episodes (the evaluation's starts), takes every --every-th state, and recomputes each state
from scratch in both engines (`mjx.forward` and `mujoco.mj_forward` on the same qpos, qvel,
act, ctrl). Per geom pair it reports, over the states where either engine has a penetrating
contact (dist < 0) of that pair: the contacts per state in each engine, the deepest penetration,
how often only one engine has the pair in contact and how often the contact counts differ. Over
all states in contact it reports the relative difference of the cube's acceleration,
|qacc_mjx - qacc_mujoco| / |qacc_mujoco| over the cube's 6 dofs (median and 90th percentile),
at the model's solver iterations and at --more-iterations (both engines), which tells an
unconverged solver from a collision difference, split into states where the palm touches the
cube and states with finger contacts only.

What-ifs on the palm-cube contact, applied to both engines (the states still come from the
env's own physics): --margin M puts a contact margin of M metres on the palm and the cube and
counts contacts with dist < M; --palm-capsules R S replaces the palm block's collisions by
capsules along y of radius R, S apart, their tops in the palm plane.

  python scripts/contact_check.py --checkpoint runs/x --palm-capsules 0.01 0.004
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from mhsa_clppo import evaluate as ev
from mhsa_clppo.experiments import checks


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", required=True)
  p.add_argument("--episodes", type=int, default=16)
  p.add_argument("--steps", type=int, default=60, help="control steps per episode")
  p.add_argument("--every", type=int, default=3, help="compare every k-th control step's state")
  p.add_argument("--more-iterations", type=int, default=50,
                 help="the solver iterations of the second comparison (0: skip it)")
  p.add_argument("--margin", type=float, default=0.0,
                 help="what-if: contact margin (m) on the palm and the cube, both engines")
  p.add_argument("--palm-capsules", type=float, nargs=2, metavar=("RADIUS", "SPACING"),
                 help="what-if: the palm block's collisions as capsules along y (m), both engines")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--json", default=None, help="write the rows here")
  p.add_argument("--env-set", action="append", metavar="KEY=VALUE",
                 help="an env whose config differs from the checkpoint's by a dotted key, as in "
                      "train.py (repeatable)")
  args = p.parse_args(argv)
  if (min(args.episodes, args.steps, args.every) <= 0 or args.more_iterations < 0
      or args.margin < 0 or (args.palm_capsules and min(args.palm_capsules) <= 0)):
    print("error: --episodes, --steps, --every and --palm-capsules must be positive, "
          "--more-iterations and --margin >= 0", file=sys.stderr)
    return 2
  try:
    loaded = ev.loading.load_with_env_set(args.checkpoint, args.env_set)
    record = checks.contacts(loaded, args.episodes, args.steps, args.every, args.more_iterations,
                             args.margin, args.palm_capsules, args.seed)
  except ev.ERRORS as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print("\n".join(checks.contact_lines(record)))
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(record, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
