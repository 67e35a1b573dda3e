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
  p.add_argument("--place-e-up", action="store_true",
                 help="drop cubes face E up onto the open hand and report their resting speeds")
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
  if args.place_e_up:
    return _place_e_up(env, sim, rng, hold, args)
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


def _place_e_up(env, sim, rng, hold, args) -> int:
  import numpy as np  # pylint: disable=import-outside-toplevel
  e_up = np.array([np.cos(-np.pi / 4), 0.0, np.sin(-np.pi / 4), 0.0])   # -90 deg about y
  lin, ang, z, dropped = [], [], [], 0
  tail = max(1, args.steps // 4)
  for _ in range(args.starts):
    ep, _ = sim.reset(rng)
    q, yaw = ep.data.qpos, rng.uniform(-np.pi, np.pi)
    w, s = np.cos(yaw / 2), np.sin(yaw / 2)     # yaw about z, then E up: q_yaw * q_E
    q[env.cube_qadr + 3:env.cube_qadr + 7] = [w * e_up[0], -s * e_up[2], w * e_up[2], s * e_up[0]]
    q[env.cube_qadr:env.cube_qadr + 3] = env.palm_pos + [rng.uniform(-0.02, 0.06),
                                                          rng.uniform(-0.035, 0.035), 0.025]
    v, om = [], []
    for _ in range(args.steps):
      _, _, _, info = sim.step(ep, hold)
      if info["dropped"]:
        break
      qv = ep.data.qvel
      v.append(np.linalg.norm(qv[env.cube_dadr:env.cube_dadr + 3]))
      om.append(np.linalg.norm(qv[env.cube_dadr + 3:env.cube_dadr + 6]))
    if info["dropped"]:
      dropped += 1
      continue
    lin.append(max(v[-tail:]))
    ang.append(max(om[-tail:]))
    z.append(1e3 * env.cube_pos_palm(ep.data.qpos)[2])
  lin, ang, z = np.array(lin), np.array(ang), np.array(z)
  rest = ang < 0.1
  r = env.config.rest
  over = int(np.sum(~rest & ((lin > r.max_lin_speed) | (ang > r.max_ang_speed))))
  out = {"env": args.env, "starts": args.starts, "steps": args.steps, "dropped": dropped,
         "at_rest": int(rest.sum()), "rolling": int((~rest).sum()), "rolling_over_threshold": over,
         "rest_max_lin_speed": float(lin[rest].max()) if rest.any() else None,
         "rest_max_ang_speed": float(ang[rest].max()) if rest.any() else None,
         "rest_median_lin_speed": float(np.median(lin[rest])) if rest.any() else None,
         "rest_median_ang_speed": float(np.median(ang[rest])) if rest.any() else None,
         "rest_z_mm": [float(z[rest].min()), float(z[rest].max())] if rest.any() else None,
         "rolling_max_lin_speed": float(lin[~rest].max()) if (~rest).any() else None,
         "rolling_max_ang_speed": float(ang[~rest].max()) if (~rest).any() else None,
         "thresholds": {"max_lin_speed": r.max_lin_speed, "max_ang_speed": r.max_ang_speed}}
  print(f"{args.env}: {args.starts} cubes dropped E up onto the open hand, {args.steps} steps: "
        f"{dropped} fell off, {out['at_rest']} came to rest, {out['rolling']} still rolling "
        f"({over} of them over a threshold)")
  if rest.any():
    print(f"  at rest (last {tail} steps): speed <= {out['rest_max_lin_speed']:.1e} m/s, spin <= "
          f"{out['rest_max_ang_speed']:.1e} rad/s, centre z {z[rest].min():.1f}..{z[rest].max():.1f} mm")
  if (~rest).any():
    print(f"  rolling: speed up to {out['rolling_max_lin_speed']:.3f} m/s, spin up to "
          f"{out['rolling_max_ang_speed']:.2f} rad/s")
  print(f"  held-success thresholds: speed < {r.max_lin_speed:g} m/s, spin < {r.max_ang_speed:g} rad/s")
  if args.json:
    print(json.dumps(out))
  return 0


if __name__ == "__main__":
  sys.exit(main())
