"""Stills of the hand-cube scene, and a strip of frames of the scripted flip (`scripts/render.py`).

Rendering is offscreen with mujoco.Renderer, through the GL backend the package picked when it
first imported mujoco (`mhsa_clppo._setup_gl`).
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import jax
import mujoco
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from mhsa_clppo import envs, scripted
from mhsa_clppo.envs import hand_cube, hand_cube_mujoco


class Sim:
  """The flip in plain MuJoCo (the env's twin) or through the MJX env (`use_mjx`), exposing an
  MjData for the renderer. Both use the env's own actuation (mapping, latency, slew). The start
  is the env's nominal one (the middle of its start distribution) unless `seed` picks its
  randomised reset (the MJX env always starts from its reset, seed 0 by default)."""

  def __init__(self, env_name: str, use_mjx: bool = False, seed: Optional[int] = None):
    self.env = envs.load(env_name)
    self.twin = hand_cube_mujoco.HandCubeMujoco(self.env)
    self.m = self.env.mj_model
    self.d = mujoco.MjData(self.m)
    self.use_mjx = use_mjx
    seed = 0 if (use_mjx and seed is None) else seed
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

  @property
  def cameras(self) -> List[str]:
    """The model's camera names."""
    return [self.m.camera(i).name for i in range(self.m.ncam)]

  def reset(self) -> None:
    if self.use_mjx:
      self.state = self.state0
    self.ep, _ = self.twin.start(self.qpos0, self.ctrl0)
    self.d = self.ep.data
    mujoco.mj_forward(self.m, self.d)

  def align(self) -> float:
    return float(hand_cube.delta_align_quat(self.env.cube_quat(self.d.qpos)))

  def step(self, action) -> None:
    if self.use_mjx:
      self.state = self.step_fn(self.state, action)
      self.d.qpos[:] = np.asarray(self.state.pipeline_state.qpos)
      mujoco.mj_forward(self.m, self.d)
      return
    self.twin.step(self.ep, np.asarray(action))


def label(img: Image.Image, text: str) -> Image.Image:
  """`img` with `text` in white on a black band along its top."""
  draw = ImageDraw.Draw(img)
  try:
    font = ImageFont.load_default(size=max(12, img.height // 16))
  except TypeError:  # Pillow < 10.1
    font = ImageFont.load_default()
  draw.rectangle([0, 0, img.width, max(12, img.height // 16) + 8], fill=(0, 0, 0))
  draw.text((6, 3), text, fill=(255, 255, 255), font=font)
  return img


def hstack(images: Sequence[Image.Image], gap: int = 4) -> Image.Image:
  """The images side by side, `gap` white pixels apart, as tall as the first."""
  strip = Image.new("RGB", (sum(i.width for i in images) + gap * (len(images) - 1),
                            images[0].height), (255, 255, 255))
  x = 0
  for img in images:
    strip.paste(img, (x, 0))
    x += img.width + gap
  return strip


def render(sim: Sim, camera: str, width: int, height: int, flip: bool = False, frames: int = 6,
           steps: Optional[int] = None, release: int = 15, rate: Optional[float] = None,
           labelled: bool = True) -> Tuple[Image.Image, Optional[str]]:
  """(image, what the flip did or None): a still of `sim`'s start from `camera`, or with `flip`
  `frames` frames of the scripted flip side by side. The flip runs `steps` control steps
  (None: until delta_align > 0.99), then `release` steps of re-opening the fingers so that the
  top face is in view; `rate` is the script's finger speed in rad/s (None: scripted.DEFAULT_RATE,
  0: full speed). ValueError for a camera the model lacks."""
  if camera not in sim.cameras:
    raise ValueError(f"unknown camera {camera!r}; the XML has {sim.cameras}")
  renderer = mujoco.Renderer(sim.m, height, width)

  def frame(text):
    renderer.update_scene(sim.d, camera)
    img = Image.fromarray(renderer.render())
    return label(img, text) if labelled else img

  said = None
  if not flip:
    images = [frame(f"{camera}   delta_align {sim.align():.2f}")]
  else:
    rate = scripted.DEFAULT_RATE if rate is None else (rate or None)
    c = sim.env.config
    release_at = None
    act = lambda t: np.asarray(scripted.flip_action(t, sim.env, rate=rate, release_at=release_at))
    # Simulate once to find the span: until the flip completes (delta_align > 0.99), then open the
    # fingers again for `release` steps; then take the frames.
    n = steps
    if n is None:
      flipped_at = None
      for t in range(c.episode_length):
        sim.step(act(t))
        if sim.align() > 0.99:
          flipped_at = t + 1
          break
      n = flipped_at or c.episode_length
      sim.reset()
    if release > 0:
      release_at, n = n, n + release
    shots = sorted(set(np.linspace(0, n, frames).round().astype(int).tolist()))
    images = []
    for t in range(n + 1):
      if t in shots:
        images.append(frame(f"step {t} ({t * c.ctrl_dt:.2f} s)  align {sim.align():.2f}"))
      if t < n:
        sim.step(act(t))
    said = (f"flip from cube x0 = {sim.qpos0[-7]:.4f} m: delta_align {sim.align():.3f} after {n} "
            f"control steps (fingers released at {release_at}); frames at steps {shots}")
  try:
    renderer.close()
  except Exception:  # pylint: disable=broad-except
    pass  # osmesa's context teardown can fail harmlessly
  return hstack(images), said
