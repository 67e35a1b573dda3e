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
import os
import pathlib
import sys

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


class Sim:
  """The flip in plain MuJoCo (the env's twin) or through the MJX env, exposing an MjData for
  the renderer. Both use the env's own actuation (mapping, latency, slew)."""

  def __init__(self, args):
    import jax  # pylint: disable=import-outside-toplevel
    import mujoco  # pylint: disable=import-outside-toplevel
    import numpy as np  # pylint: disable=import-outside-toplevel
    from mhsa_clppo import envs  # pylint: disable=import-outside-toplevel
    from mhsa_clppo.envs import hand_cube, hand_cube_mujoco  # pylint: disable=import-outside-toplevel
    self.np, self.mujoco, self.jax = np, mujoco, jax
    self.env = envs.load(args.env)
    self.twin = hand_cube_mujoco.HandCubeMujoco(self.env)
    self.m = self.env.mj_model
    self.d = mujoco.MjData(self.m)
    self.use_mjx = args.mjx
    seed = 0 if (args.mjx and args.seed is None) else args.seed
    if seed is not None:         # the env's own randomised reset (one jit of reset)
      self.state0 = jax.jit(self.env.reset)(jax.random.PRNGKey(seed))
      self.qpos0 = np.asarray(self.state0.pipeline_state.qpos)
      self.ctrl0 = np.asarray(self.state0.pipeline_state.ctrl)
    else:                        # nominal start: the middle of the start distribution
      u = np.r_[np.full(3, 0.5), np.zeros(hand_cube.NUM_START_UNIFORMS - 3)]   # joints at 0
      self.qpos0, self.ctrl0 = self.env.start_state(u, xp=np)
    if self.use_mjx:
      self.step_fn = jax.jit(self.env.step)
    self.reset()

  def reset(self) -> None:
    if self.use_mjx:
      self.state = self.state0
    self.ep, _ = self.twin.start(self.qpos0, self.ctrl0)
    self.d = self.ep.data
    self.mujoco.mj_forward(self.m, self.d)

  def align(self) -> float:
    from mhsa_clppo.envs import hand_cube  # pylint: disable=import-outside-toplevel
    return float(hand_cube.delta_align_quat(self.env.cube_quat(self.d.qpos)))

  def step(self, action) -> None:
    np = self.np
    if self.use_mjx:
      self.state = self.step_fn(self.state, action)
      self.d.qpos[:] = np.asarray(self.state.pipeline_state.qpos)
      self.mujoco.mj_forward(self.m, self.d)
      return
    self.twin.step(self.ep, np.asarray(action))


def _label(img, text):
  from PIL import ImageDraw, ImageFont  # pylint: disable=import-outside-toplevel
  draw = ImageDraw.Draw(img)
  try:
    font = ImageFont.load_default(size=max(12, img.height // 16))
  except TypeError:  # Pillow < 10.1
    font = ImageFont.load_default()
  draw.rectangle([0, 0, img.width, max(12, img.height // 16) + 8], fill=(0, 0, 0))
  draw.text((6, 3), text, fill=(255, 255, 255), font=font)
  return img


def main(argv=None) -> int:
  args = parse_args(argv)
  sys.path.insert(0, str(ROOT))
  import mhsa_clppo  # noqa: F401  pylint: disable=import-outside-toplevel,unused-import  (GL backend, before mujoco)
  import mujoco  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel
  from PIL import Image  # pylint: disable=import-outside-toplevel
  from mhsa_clppo import scripted  # pylint: disable=import-outside-toplevel

  sim = Sim(args)
  if args.camera not in [sim.m.camera(i).name for i in range(sim.m.ncam)]:
    raise SystemExit(f"unknown camera {args.camera!r}; the XML has "
                     f"{[sim.m.camera(i).name for i in range(sim.m.ncam)]}")
  renderer = mujoco.Renderer(sim.m, args.height, args.width)

  def frame(text):
    renderer.update_scene(sim.d, args.camera)
    img = Image.fromarray(renderer.render())
    return img if args.no_label else _label(img, text)

  if not args.flip:
    images = [frame(f"{args.camera}   delta_align {sim.align():.2f}")]
  else:
    rate = scripted.DEFAULT_RATE if args.rate is None else (args.rate or None)
    c = sim.env.config
    release_at = None
    act = lambda t: np.asarray(scripted.flip_action(t, sim.env, rate=rate, release_at=release_at))
    # Simulate once to find the span: until the flip completes (delta_align > 0.99), then open the
    # fingers again for --release steps so that the top face is in view; then take the frames.
    n = args.steps
    if n is None:
      flipped_at = None
      for t in range(c.episode_length):
        sim.step(act(t))
        if sim.align() > 0.99:
          flipped_at = t + 1
          break
      n = flipped_at or c.episode_length
      sim.reset()
    if args.release > 0:
      release_at, n = n, n + args.release
    shots = sorted(set(np.linspace(0, n, args.frames).round().astype(int).tolist()))
    images = []
    for t in range(n + 1):
      if t in shots:
        images.append(frame(f"step {t} ({t * c.ctrl_dt:.2f} s)  align {sim.align():.2f}"))
      if t < n:
        sim.step(act(t))
    print(f"flip from cube x0 = {sim.qpos0[-7]:.4f} m: delta_align {sim.align():.3f} after {n} "
          f"control steps (fingers released at {release_at}); frames at steps {shots}")
  strip = Image.new("RGB", (sum(i.width for i in images) + 4 * (len(images) - 1), args.height),
                    (255, 255, 255))
  x = 0
  for img in images:
    strip.paste(img, (x, 0))
    x += img.width + 4
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  strip.save(out, optimize=True)
  print(f"wrote {out} ({out.stat().st_size // 1024} KB, {strip.width}x{strip.height}, "
        f"camera {args.camera})")
  try:
    renderer.close()
  except Exception:  # pylint: disable=broad-except
    pass  # osmesa's context teardown can fail harmlessly
  return 0


if __name__ == "__main__":
  sys.exit(main())
