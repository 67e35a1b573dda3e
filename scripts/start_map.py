#!/usr/bin/env python
"""Where does a policy succeed? Its start region coloured by outcome, and a filmstrip of a flip.

  python scripts/start_map.py --checkpoint runs/x --episodes 2000 \\
      --out docs/task_start_map.png --strip docs/task_flip_strip.png --json results/task/start_map.json

Evaluates the checkpoint (MJX, deterministic, `python -m mhsa_clppo.evaluate`'s episodes: episode
i starts from the env's reset of its own key), recovers each start's cube x, y and yaw from that
same reset, and plots them coloured by success / drop / time-out. With --strip, the successful
episode of largest start |yaw| is replayed through the MJX env and 6 frames of it are rendered
(needs an offscreen OpenGL: EGL or OSMesa, picked by the package; MUJOCO_GL overrides).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", required=True)
  p.add_argument("--episodes", type=int, default=2000)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", default=str(ROOT / "docs" / "task_start_map.png"))
  p.add_argument("--strip", default=None,
                 help="PNG filmstrip of the successful episode from the hardest start (largest |yaw|)")
  p.add_argument("--json", default=None, help="per-episode starts and outcomes (small JSON)")
  p.add_argument("--camera", default="overview", help="camera of the filmstrip (the XML's)")
  p.add_argument("--env-set", action="append", metavar="KEY=VALUE",
                 help="an env whose config differs from the checkpoint's by a dotted key, as in "
                      "train.py (repeatable)")
  args = p.parse_args(argv)
  if args.episodes <= 0:
    print("error: --episodes must be positive", file=sys.stderr)
    return 2
  sys.path.insert(0, str(ROOT))
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel
  from mhsa_clppo import episodes as runners, evaluate as ev  # pylint: disable=import-outside-toplevel
  try:
    loaded = ev.loading.load_with_env_set(args.checkpoint, args.env_set)
    res = ev.evaluate(loaded, episodes=args.episodes, seed=args.seed, return_episodes=True)
  except ev.ERRORS + (ev.EvaluationError,) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  env = loaded.env
  idx = jnp.asarray(res["per_episode"]["index"], jnp.int32)
  reset_keys, act_keys = jax.jit(runners.episode_keys)(jax.random.PRNGKey(args.seed), idx)
  starts = jax.jit(jax.vmap(env.reset))(reset_keys)
  q = np.asarray(starts.pipeline_state.qpos[:, env.cube_qadr:env.cube_qadr + 7])
  x, y = 1e3 * q[:, 0], 1e3 * q[:, 1]
  yaw = np.angle(np.exp(2j * np.arctan2(q[:, 6], q[:, 3])))   # wrapped to [-pi, pi]
  out = np.asarray(res["per_episode"]["outcome"])
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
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
  fig.savefig(args.out, dpi=100)
  plt.close(fig)
  print(f"wrote {args.out}: {res['successes']} successes of {res['episodes']}")
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(
        {"env": str(loaded.config.env_name), "algo": loaded.algo, "env_steps_trained": loaded.env_steps,
         "seed": args.seed, "x_mm": x.round(2).tolist(), "y_mm": y.round(2).tolist(),
         "yaw": yaw.round(3).tolist(), "outcome": out.tolist()}))
  if args.strip:
    ok = np.flatnonzero(out == ev.SUCCESS)
    if not ok.size:
      print("no successful episode to film", file=sys.stderr)
      return 0
    # The hardest start that was flipped: the heading farthest from 0, where a plain curl tips
    # the cube (docs/task.md: the benchmark leaves |yaw| < 0.8 out for that reason).
    i = int(ok[np.argmax(np.abs(yaw[ok]))])
    policy = jax.jit(lambda o, k: runners.actions(loaded, True, loaded.params, o[None], k[None], 0)[0])
    step = jax.jit(env.step)
    s = jax.tree.map(lambda a: a[i], starts)
    s = s.replace(info={**s.info, "target": jnp.float32(env.final_target)})
    traj = [np.asarray(s.pipeline_state.qpos)]
    for t in range(res["per_episode"]["length"][i]):
      k = jax.random.fold_in(act_keys[i], t)
      s = step(s, policy(s.obs, k))
      traj.append(np.asarray(s.pipeline_state.qpos))
    import mujoco  # pylint: disable=import-outside-toplevel
    from PIL import Image  # pylint: disable=import-outside-toplevel
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    try:
      r = mujoco.Renderer(m, 240, 320)
    except Exception as e:  # pylint: disable=broad-except
      print(f"error: offscreen rendering failed ({e.__class__.__name__}); set MUJOCO_GL", file=sys.stderr)
      return 2
    picks = np.linspace(0, len(traj) - 1, 6).round().astype(int)
    frames = []
    for t in picks:
      d.qpos[:] = traj[t]
      mujoco.mj_forward(m, d)
      r.update_scene(d, args.camera)
      frames.append(Image.fromarray(r.render()))
    from PIL import ImageDraw  # pylint: disable=import-outside-toplevel
    strip = Image.new("RGB", (6 * 320 + 20, 240), (255, 255, 255))
    for j, (f, t) in enumerate(zip(frames, picks)):
      ImageDraw.Draw(f).text((6, 4), f"step {t} ({t * env.dt:.2f} s)", fill=(0, 0, 0))
      strip.paste(f, (j * 324, 0))
    strip.save(args.strip)
    print(f"wrote {args.strip}: episode {i}, start x {x[i]:.1f} mm y {y[i]:.1f} mm yaw {yaw[i]:.2f}, "
          f"flipped at step {res['per_episode']['length'][i]}, frames at steps {picks.tolist()}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
