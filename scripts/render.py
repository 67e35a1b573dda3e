#!/usr/bin/env python
"""Renders the hand-cube scene offscreen to PNG: a still, or a strip of the scripted flip.

  python scripts/render.py                                  # docs/scene.png, "overview" camera
  python scripts/render.py --camera closeup --out docs/closeup.png
  python scripts/render.py --flip                           # docs/flip_strip.png, 6 frames
  python scripts/render.py --flip --mjx                     # roll the flip out through the MJX env

Rendering needs an OpenGL backend: MUJOCO_GL=osmesa (CPU, the default here; needs libosmesa6)
or MUJOCO_GL=egl (GPU machines). Cameras are the ones in xml/hand_cube.xml: overview, closeup,
side, top. The flip is the open-loop script of mhsa_clppo/scripted.py, from the env's nominal
start (cube at config.init.cube_pos, face A up) unless --seed picks a randomised reset (--mjx
always uses the env's reset, seed 0 by default).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from mhsa_clppo import render

ROOT = pathlib.Path(__file__).resolve().parents[1]


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog=__doc__.split("\n\n", 1)[1])
  p.add_argument("--out", default=None,
                 help="output PNG (default docs/scene.png, or docs/flip_strip.png with --flip)")
  p.add_argument("--camera", default=None,
                 help="camera name from the XML (default overview, or closeup with --flip)")
  p.add_argument("--width", type=int, default=None, help="pixels per frame (default 640, 320 with --flip)")
  p.add_argument("--height", type=int, default=None, help="pixels per frame (default 480, 240 with --flip)")
  p.add_argument("--flip", action="store_true", help="render frames of the scripted flip side by side")
  p.add_argument("--frames", type=int, default=6, help="frames in the flip strip (default 6)")
  p.add_argument("--steps", type=int, default=None,
                 help="control steps of flipping (default: until delta_align > 0.99)")
  p.add_argument("--release", type=int, default=15,
                 help="control steps of re-opening the fingers after the flip (default 15; 0: none)")
  p.add_argument("--rate", type=float, default=None,
                 help="finger closing speed of the script, rad/s (default scripted.DEFAULT_RATE; "
                      "0 = full speed)")
  p.add_argument("--seed", type=int, default=None,
                 help="use the env's randomised reset with this seed instead of the nominal start")
  p.add_argument("--mjx", action="store_true",
                 help="simulate with the MJX env (jit compile, ~1 min on CPU) instead of MuJoCo")
  p.add_argument("--no-label", action="store_true", help="no step / delta_align text on frames")
  p.add_argument("--env", default="UnderactuatedHandCubeFlip", help="registered env name")
  args = p.parse_args(argv)
  args.out = args.out or str(ROOT / "docs" / ("flip_strip.png" if args.flip else "scene.png"))
  args.camera = args.camera or ("closeup" if args.flip else "overview")
  args.width = args.width or (320 if args.flip else 640)
  args.height = args.height or (240 if args.flip else 480)
  return args


def main(argv=None) -> int:
  args = parse_args(argv)
  sim = render.Sim(args.env, use_mjx=args.mjx, seed=args.seed)
  try:
    strip, said = render.render(sim, args.camera, args.width, args.height, flip=args.flip,
                                frames=args.frames, steps=args.steps, release=args.release,
                                rate=args.rate, labelled=not args.no_label)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if said:
    print(said)
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  strip.save(out, optimize=True)
  print(f"wrote {out} ({out.stat().st_size // 1024} KB, {strip.width}x{strip.height}, "
        f"camera {args.camera})")
  return 0


if __name__ == "__main__":
  sys.exit(main())
