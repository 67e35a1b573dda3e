#!/usr/bin/env python
"""Does the cube rest where an env starts it? Starts held still with the hand open for a second.

Each of --starts starts (the env's own start distribution, plain-MuJoCo twin) is stepped for
--steps control steps with every position target at its joint's lower limit (the open hand)
and no velocity target. A start "moves" if the cube's centre travels more than --max-move mm in
the palm plane or delta_align changes by more than --max-turn; the script prints how many did,
how many of those turned face E up (a success without acting), and the first few, e.g.

  python scripts/rest_check.py                                   # the benchmark, 200 starts
  python scripts/rest_check.py --starts 100 --env-set "init.cube_y_slots=()" \\
      --env-set init.cube_xy_noise=0.007,0.015                   # y uniform over +-15 mm
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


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
  args = p.parse_args(argv)
  if args.starts <= 0 or args.steps <= 0:
    print("error: --starts and --steps must be positive", file=sys.stderr)
    return 2
  sys.path.insert(0, str(ROOT))
  import numpy as np  # pylint: disable=import-outside-toplevel
  from mhsa_clppo import config as config_lib, envs  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.envs import hand_cube_mujoco  # pylint: disable=import-outside-toplevel
  try:
    env = envs.load(args.env, config_overrides=config_lib.parse_sets(args.env_set, "--env-set"))
  except (ValueError, KeyError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  sim = hand_cube_mujoco.HandCubeMujoco(env)
  rng = np.random.default_rng(args.seed)
  hold = np.r_[-np.ones(6), np.zeros(6)]
  moved, flipped, rows = 0, 0, []
  for _ in range(args.starts):
    ep, _ = sim.reset(rng)
    p0 = env.cube_pos_palm(ep.data.qpos)
    q = env.cube_quat(ep.data.qpos)
    yaw = float(np.angle(np.exp(2j * np.arctan2(q[3], q[0]))))
    for _ in range(args.steps):
      _, _, done, info = sim.step(ep, hold)
      if done:
        break
    move = 1e3 * float(np.linalg.norm(env.cube_pos_palm(ep.data.qpos)[:2] - p0[:2]))
    turn = abs(info["align"] - 0.5)
    if move > args.max_move or turn > args.max_turn:
      moved += 1
      flipped += int(info["final_success"])
      rows.append(f"  x {1e3 * p0[0]:.1f} mm, y {1e3 * p0[1]:+.1f} mm, yaw {yaw:+.2f}: moved "
                  f"{move:.1f} mm, delta_align 0.50 -> {info['align']:.2f}")
  print(f"{args.env}: {moved} of {args.starts} starts moved more than {args.max_move:g} mm or "
        f"turned more than {args.max_turn:g} in delta_align within {args.steps} steps with the "
        f"hand open; {flipped} of them ended E-up")
  print("\n".join(rows[:10]))
  if args.json:
    print(json.dumps({"env": args.env, "env_set": list(args.env_set or []), "starts": args.starts,
                      "moved": moved, "flipped": flipped, "steps": args.steps}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
