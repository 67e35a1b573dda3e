"""What evaluation shows rather than counts: episode videos, their thumbnail and the MHSA map.

Rendering is offscreen with mujoco.Renderer, through the GL backend the package picked when it
first imported mujoco (`mhsa_clppo._setup_gl`). mp4 needs imageio-ffmpeg (the
`video` extra); without it a GIF is written and the log says so.
"""

from __future__ import annotations

import os
import pathlib
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from mhsa_clppo import utils


class RenderError(Exception):
  """Offscreen rendering is not available here (one-line message)."""


def obs_names(env) -> List[str]:
  """The env's observation names (the hand's `obs_names`), or s0, s1, ... for an env without."""
  if hasattr(env, "obs_names"):
    return env.obs_names()
  return [f"s{i}" for i in range(env.observation_size)]


def plot_attention(mean_attn: np.ndarray, names: Sequence[str], out, title: str) -> None:
  """n x n query->key heatmap plus a bar chart of the attention each key receives."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  n = len(names)
  received = mean_attn.mean(axis=0)
  fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(16, 7.5), gridspec_kw=dict(width_ratios=[1.15, 1]))
  im = ax1.imshow(mean_attn, cmap="viridis", aspect="equal")
  ax1.set_xticks(range(n), names, rotation=90, fontsize=7)
  ax1.set_yticks(range(n), names, fontsize=7)
  ax1.set_xlabel("key (attended state dimension)")
  ax1.set_ylabel("query")
  ax1.set_title("mean attention weight, query -> key")
  fig.colorbar(im, ax=ax1, fraction=0.046, pad=0.04)
  ax2.bar(range(n), received, color="tab:blue")
  ax2.axhline(1.0 / n, color="k", ls="--", lw=0.8, label=f"uniform 1/{n}")
  ax2.set_xticks(range(n), names, rotation=90, fontsize=7)
  ax2.set_ylabel("mean attention received (mean over queries)")
  ax2.set_title("attention received per state dimension")
  ax2.legend(fontsize=8)
  ax2.grid(axis="y", alpha=0.3)
  fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(out, dpi=110)
  plt.close(fig)


def pick_episodes(records: List[Dict], k: int, success_code: int) -> List[Dict]:
  """Up to k recorded episodes: the first success and the first failure, then in index order."""
  records = sorted(records, key=lambda r: r["index"])
  picked = []
  for want in (lambda r: r["outcome"] == success_code, lambda r: r["outcome"] != success_code):
    found = next((r for r in records if want(r)), None)
    if found is not None and len(picked) < k:
      picked.append(found)
  for r in records:
    if len(picked) >= k:
      break
    if r not in picked:
      picked.append(r)
  return sorted(picked, key=lambda r: r["index"])


def _render_frames(model, episodes: List[Dict], size, stride: int, hold: int, ctrl_dt: float,
                   outcome_names: Dict[int, str]):
  """RGB frames (PIL images) of each episode from the "overview" camera, labelled."""
  import mujoco  # pylint: disable=import-outside-toplevel
  from PIL import Image, ImageDraw  # pylint: disable=import-outside-toplevel
  data = mujoco.MjData(model)
  w, h = size
  model.vis.global_.offwidth = max(model.vis.global_.offwidth, w)
  model.vis.global_.offheight = max(model.vis.global_.offheight, h)
  try:
    renderer = mujoco.Renderer(model, height=h, width=w)
  except Exception as e:  # no OpenGL context
    raise RenderError(f"offscreen rendering failed (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): "
                      f"{utils.first_line(e)}") from None
  per_episode = []
  try:
    for ep in episodes:
      frames = []
      steps = list(range(0, ep["length"] + 1, stride))
      if steps[-1] != ep["length"]:
        steps.append(ep["length"])
      for t in steps:
        data.qpos[:] = ep["qpos"][t]
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera="overview")
        img = Image.fromarray(renderer.render())
        draw = ImageDraw.Draw(img)
        text = f"episode {ep['index']}  step {t}  t={t * ctrl_dt:.2f}s  delta_align {ep['align'][t]:.3f}"
        if t == ep["length"]:
          text += f"  {outcome_names[ep['outcome']].upper()}"
        draw.rectangle([0, 0, w, 16], fill=(0, 0, 0))
        draw.text((4, 2), text, fill=(255, 255, 255))
        frames.append(img)
      frames.extend([frames[-1]] * hold)
      per_episode.append(frames)
  finally:
    renderer.close()
  return per_episode


def _ffmpeg_available() -> bool:
  try:
    import imageio_ffmpeg  # pylint: disable=import-outside-toplevel,unused-import
    return True
  except ImportError:
    return False


def check_video_format(out: pathlib.Path) -> None:
  """Raises RenderError (one line) for an mp4 without imageio-ffmpeg: checked before any episode
  runs, so that nothing is written in another format than the one asked for."""
  if out.suffix.lower() == ".mp4" and not _ffmpeg_available():
    raise RenderError(f"--video {out}: mp4 needs imageio-ffmpeg, not installed (pip install -e "
                      f"'.[video]'); or ask for {out.with_suffix('.gif').name}")


def video_path(out: pathlib.Path, log: Callable[[str], None] = print) -> pathlib.Path:
  """`out` (its format checked by check_video_format), said in log."""
  check_video_format(out)
  log(f"video: writing {out} ({'mp4 with imageio-ffmpeg' if out.suffix.lower() == '.mp4' else 'GIF'})")
  return out


def render_video(model, episodes: List[Dict], out: pathlib.Path, ctrl_dt: float,
                 outcome_names: Dict[int, str], success_code: int, size=(480, 360)):
  """Renders the episodes (qpos trajectories of `model`) for `out` (GIF at 25 fps, mp4 at the
  control rate); returns a writer fn(thumbnail path or None) -> None that saves them, so nothing
  is written if rendering fails, and each file whole or not at all (utils.atomic_write)."""
  gif = out.suffix.lower() == ".gif"
  stride = 2 if gif else 1
  fps = 1.0 / (ctrl_dt * stride)
  frames = _render_frames(model, episodes, size, stride, hold=int(0.6 * fps), ctrl_dt=ctrl_dt,
                          outcome_names=outcome_names)
  flat = [f for ep in frames for f in ep]

  def save(thumbnail: Optional[pathlib.Path] = None) -> None:
    with utils.atomic_write(out) as tmp:
      if gif:
        flat[0].save(tmp, save_all=True, append_images=flat[1:], duration=int(round(1000 / fps)),
                     loop=0)
      else:
        import imageio.v2 as imageio  # pylint: disable=import-outside-toplevel
        with imageio.get_writer(tmp, fps=fps, codec="libx264", quality=7) as wr:
          for f in flat:
            wr.append_data(np.asarray(f))
    if thumbnail is not None:  # the first successful episode shown, else the first one
      first = next((i for i, ep in enumerate(episodes) if ep["outcome"] == success_code), 0)
      _thumbnail(frames[first], thumbnail)
  return save


def _thumbnail(frames, path: pathlib.Path) -> None:
  """Start, middle and end of one rendered episode side by side (PNG)."""
  from PIL import Image  # pylint: disable=import-outside-toplevel
  last = len(frames) - 1
  while last > 0 and frames[last] is frames[last - 1]:  # skip the held end frames
    last -= 1
  picks = [frames[0], frames[last // 2], frames[last]]
  w, h = picks[0].size
  strip = Image.new("RGB", (3 * w, h))
  for i, f in enumerate(picks):
    strip.paste(f, (i * w, 0))
  with utils.atomic_write(path) as tmp:
    strip.save(tmp)
