"""Where the episodes that run out of time end: what limits held success.

Under the held rule most episodes of today's policies end at the time limit, many of them after
passing delta_align 0.9 (the paper's rule). This rolls a checkpoint's deterministic policy out in
the env's plain-MuJoCo twin (evaluate's starts: `episodes.evaluation_starts`) and sorts the last
state of every time-out by the env's own rules (`at_rest_on_hand`, the final criterion):

  E up at rest    past the final criterion and at rest on the hand: the hold was under way, or
                  about to start, when time ran out
  E up, moving    past the final criterion but not at rest (rolling, pushed, in the air)
  tilted at rest  at rest, delta_align not within FLAT of 0, 0.5 or 1: leaning on a finger or
                  in a groove, not lying flat on a face
  flat, not E up  at rest on another face (A up after a failed flip, or a side face)
  moving          neither past the criterion nor at rest

and records, per time-out, whether delta_align passed 0.9 at any step, the longest run of
held steps and the speeds at the end. `python scripts/timeouts.py` is its command line.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mhsa_clppo import episodes as runners
from mhsa_clppo.envs import hand_cube
from mhsa_clppo.envs.hand_cube_mujoco import HandCubeMujoco

KINDS = ("E up at rest", "E up, moving", "tilted at rest", "flat, not E up", "moving")
FLAT = 0.05   # |delta_align - {0, 0.5, 1}| under this: the cube lies on one face


def end_kind(env: hand_cube.HandCubeFlip, qpos: np.ndarray, qvel: np.ndarray) -> str:
  """The kind (KINDS) of a state qpos [nq], qvel [nv], by the env's rules."""
  align = float(hand_cube.delta_align_quat(env.cube_quat(qpos)))
  rest = bool(env.at_rest_on_hand(qpos, qvel, xp=np))
  if align > env.final_target:
    return KINDS[0] if rest else KINDS[1]
  if not rest:
    return KINDS[4]
  return KINDS[3] if abs(align - round(2 * align) / 2) < FLAT else KINDS[2]


def run(loaded, episodes: int, seed: int = 0, log: Optional[Callable[[str], None]] = None
        ) -> Dict[str, Any]:
  """The deterministic policy of `loaded` (training.loading.Loaded) on episodes 0..N-1 of
  `seed`, started as `evaluate --backend mujoco` starts them, for the env's episode length; the
  outcome counts and the time-outs sorted by KINDS."""
  env = loaded.env
  sim = HandCubeMujoco(env)
  t0 = time.time()
  eps, obs, keys = runners.evaluation_starts(sim, seed, np.arange(episodes, dtype=np.int32))
  obs = obs.astype(np.float32)
  act = jax.jit(lambda o, t: runners.actions(loaded, True, loaded.params, o, keys, t))
  length = int(loaded.episode_length)
  running = np.ones(episodes, bool)
  outcome = np.full(episodes, "timeout", object)
  passed = np.zeros(episodes, bool)
  longest_hold = np.zeros(episodes, np.int32)
  for t in range(length):
    if not running.any():
      break
    a = np.asarray(act(jnp.asarray(obs), t), np.float64)
    for i in np.flatnonzero(running):
      obs[i], _, done, info = sim.step(eps[i], a[i])
      passed[i] |= info["aligned"] > 0
      longest_hold[i] = max(longest_hold[i], int(eps[i].hold[0]))
      if done:
        running[i] = False
        outcome[i] = runners.OUTCOME_NAMES[int(runners.outcome_code(
            info["success"], info["dropped"], info["unstable"], xp=np))]
    if log is not None and (t + 1) % max(length // 5, 1) == 0:
      log(f"step {t + 1}/{length}: {int(running.sum())} of {episodes} episodes still running")
  timeouts = np.flatnonzero(outcome == "timeout")
  kinds = [end_kind(env, eps[i].data.qpos, eps[i].data.qvel) for i in timeouts]
  ends = {k: [int(i) for i, kk in zip(timeouts, kinds) if kk == k] for k in KINDS}
  speed = lambda i: (float(np.linalg.norm(eps[i].data.qvel[env.cube_dadr:env.cube_dadr + 3])),
                     float(np.linalg.norm(eps[i].data.qvel[env.cube_dadr + 3:env.cube_dadr + 6])))
  by_kind = {}
  for k, idx in ends.items():
    v = np.array([speed(i) for i in idx]).reshape(-1, 2)
    by_kind[k] = {"episodes": len(idx), "share_of_timeouts": len(idx) / max(len(timeouts), 1),
                  "passed_0.9_before": float(np.mean(passed[idx])) if idx else None,
                  "longest_hold_median": float(np.median(longest_hold[idx])) if idx else None,
                  "speed_median_m_s": float(np.median(v[:, 0])) if idx else None,
                  "spin_median_rad_s": float(np.median(v[:, 1])) if idx else None}
  rates = {k: float(np.mean(outcome == k)) for k in ("success", "dropped", "timeout", "unstable")}
  return {"checkpoint": str(loaded.step_dir), "env": str(loaded.config.env_name),
          "episodes": episodes, "seed": seed, "backend": "mujoco (evaluate's starts)",
          "success_rule": env.success_rule, "episode_length": length, "rates": rates,
          "timeouts": int(len(timeouts)),
          "timeouts_that_passed_0.9": float(np.mean(passed[timeouts])) if len(timeouts) else None,
          "timeouts_held_some_steps": (float(np.mean(longest_hold[timeouts] > 0))
                                       if len(timeouts) else None),
          "ends": by_kind, "flat_within": FLAT, "wall_s": time.time() - t0}


def table_lines(res: Dict[str, Any]) -> List[str]:
  """The result as a markdown table, with a heading line."""
  r = res["rates"]
  lines = [f"{res['checkpoint']} on {res['env']}: {res['episodes']:,} episodes ({res['backend']}): "
           f"success {r['success']:.1%}, drops {r['dropped']:.1%}, time-outs {r['timeout']:.1%} "
           f"({res['timeouts']:,}; {res['timeouts_that_passed_0.9'] or 0:.0%} of them passed 0.9 "
           f"at some step)", "",
           "| a time-out ends | share of time-outs | passed 0.9 before | longest hold (median steps) "
           "| speed / spin at the end (median) |", "|---|---:|---:|---:|---|"]
  for k, v in res["ends"].items():
    if not v["episodes"]:
      lines.append(f"| {k} | 0 | | | |")
      continue
    lines.append(f"| {k} | {v['share_of_timeouts']:.1%} ({v['episodes']}) | "
                 f"{v['passed_0.9_before']:.0%} | {v['longest_hold_median']:.0f} | "
                 f"{v['speed_median_m_s']:.3f} m/s / {v['spin_median_rad_s']:.2f} rad/s |")
  return lines
