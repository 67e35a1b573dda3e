"""Where does a policy succeed? Its start region coloured by outcome, and a filmstrip of a flip
(`scripts/start_map.py`).

Episode i of an evaluation starts from the env's reset of its own key (episodes.episode_keys),
so each start's cube x, y and yaw are recovered from that same reset.
"""

from __future__ import annotations

from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from PIL import Image, ImageDraw

from mhsa_clppo import episodes as runners, evaluate as ev, media, render


def measure(loaded, episodes: int, seed: int) -> dict:
  """The MJX evaluation of `loaded` (deterministic, `episodes` episodes of `seed`) with each
  episode's start: {"eval": the evaluation with per_episode, "x_mm", "y_mm", "yaw" [N] (palm
  frame, yaw wrapped to [-pi, pi]), "outcome" [N] (evaluate's codes), "starts" (the env states
  [N]), "act_keys" [N, 2]}. Raises evaluate.ERRORS / EvaluationError."""
  res = ev.evaluate(loaded, episodes=episodes, seed=seed, return_episodes=True)
  env = loaded.env
  idx = jnp.asarray(res["per_episode"]["index"], jnp.int32)
  reset_keys, act_keys = jax.jit(runners.episode_keys)(jax.random.PRNGKey(seed), idx)
  starts = jax.jit(jax.vmap(env.reset))(reset_keys)
  x_mm, y_mm, yaw = start_coords(env, np.asarray(starts.pipeline_state.qpos))
  return {"eval": res, "x_mm": x_mm, "y_mm": y_mm, "yaw": yaw,
          "outcome": np.asarray(res["per_episode"]["outcome"]), "starts": starts,
          "act_keys": act_keys}


def start_coords(env, qpos: np.ndarray):
  """(x_mm, y_mm, yaw) [N] of start states qpos [N, nq]: the cube centre in the palm frame and
  its heading, wrapped to [-pi, pi]."""
  q = np.asarray(qpos)[:, env.cube_qadr:env.cube_qadr + 7]
  return 1e3 * q[:, 0], 1e3 * q[:, 1], np.angle(np.exp(2j * np.arctan2(q[:, 6], q[:, 3])))


def record(loaded, smap: dict, seed: int) -> dict:
  """The small JSON of a `measure` result: each start and its outcome."""
  return {"env": str(loaded.config.env_name), "algo": loaded.algo,
          "env_steps_trained": loaded.env_steps, "seed": seed,
          "x_mm": smap["x_mm"].round(2).tolist(), "y_mm": smap["y_mm"].round(2).tolist(),
          "yaw": smap["yaw"].round(3).tolist(), "outcome": smap["outcome"].tolist()}


def plot(loaded, smap: dict, path) -> None:
  """The starts of a `measure` result by outcome: y against x, and yaw against x."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  x, y, yaw, out, res = smap["x_mm"], smap["y_mm"], smap["yaw"], smap["outcome"], smap["eval"]
  fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
  styles = [(ev.TIMEOUT, "time-out", "lightgray", 6), (ev.DROPPED, "dropped", "tab:orange", 10),
            (ev.UNSTABLE, "blow-up", "k", 10), (ev.SUCCESS, "flipped", "tab:green", 28)]
  for code, name, colour, size in styles:
    m = out == code
    if m.any():
      axes[0].scatter(y[m], x[m], s=size, c=colour, label=f"{name} ({m.sum()})")
      axes[1].scatter(yaw[m], x[m], s=size, c=colour, label=f"{name} ({m.sum()})")
  axes[0].set_xlabel("cube centre y (mm, palm frame)")
  axes[1].set_xlabel("start yaw (rad)")
  for ax in axes:
    ax.set_ylabel("cube centre x (mm; palm edge at 20, knuckles at 28.5)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
  fig.suptitle(f"{loaded.algo} on {loaded.config.env_name}, {loaded.env_steps:,} env steps: "
               f"{100 * res['success_rate']:.2f}% of {res['episodes']:,} starts flipped")
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


def film(loaded, smap: dict, camera: str) -> Optional[Tuple[Image.Image, str]]:
  """(6 frames side by side, a line naming the episode) of the successful episode of largest
  start |yaw| in a `measure` result, replayed through the MJX env; None without a success.
  Raises media.RenderError where offscreen rendering fails."""
  env, out, yaw, res = loaded.env, smap["outcome"], smap["yaw"], smap["eval"]
  ok = np.flatnonzero(out == ev.SUCCESS)
  if not ok.size:
    return None
  # The hardest start that was flipped: the heading farthest from 0, where a plain curl tips
  # the cube (docs/task.md: the benchmark leaves |yaw| < 0.8 out for that reason).
  i = int(ok[np.argmax(np.abs(yaw[ok]))])
  policy = jax.jit(lambda o, k: runners.actions(loaded, True, loaded.params, o[None], k[None], 0)[0])
  step = jax.jit(env.step)
  s = jax.tree.map(lambda a: a[i], smap["starts"])
  s = s.replace(info={**s.info, "target": jnp.float32(env.final_target)})
  traj = [np.asarray(s.pipeline_state.qpos)]
  for t in range(res["per_episode"]["length"][i]):
    k = jax.random.fold_in(smap["act_keys"][i], t)
    s = step(s, policy(s.obs, k))
    traj.append(np.asarray(s.pipeline_state.qpos))
  m, d = env.mj_model, mujoco.MjData(env.mj_model)
  try:
    r = mujoco.Renderer(m, 240, 320)
  except Exception as e:  # pylint: disable=broad-except
    raise media.RenderError(f"offscreen rendering failed ({e.__class__.__name__}); set MUJOCO_GL") from None
  picks = np.linspace(0, len(traj) - 1, 6).round().astype(int)
  frames = []
  for t in picks:
    d.qpos[:] = traj[t]
    mujoco.mj_forward(m, d)
    r.update_scene(d, camera)
    frames.append(Image.fromarray(r.render()))
  for f, t in zip(frames, picks):
    ImageDraw.Draw(f).text((6, 4), f"step {t} ({t * env.dt:.2f} s)", fill=(0, 0, 0))
  x, y = smap["x_mm"], smap["y_mm"]
  return render.hstack(frames), (
      f"episode {i}, start x {x[i]:.1f} mm y {y[i]:.1f} mm yaw {yaw[i]:.2f}, flipped at step "
      f"{res['per_episode']['length'][i]}, frames at steps {picks.tolist()}")

