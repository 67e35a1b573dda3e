"""Can a start be flipped and held at all? An open-loop planner on plain MuJoCo.

A policy's held success says what it learned, not what the task allows. This searches, start by
start, for an action sequence [T, 12] that makes the env's held success happen, with the
cross-entropy method (CEM) on plain MuJoCo:

  * a candidate is `base + noise`, the noise piecewise constant over `knot_steps` control steps
    and clipped to [-1, 1]; `base` is the hand holding its start pose (`env.hold_action`) or, with
    a checkpoint, the policy's own deterministic actions from that start (so the search repairs
    the policy's episode);
  * the actuation chain (latency queue, slew) turns actions into ctrl with the env's `actuate`;
    `mujoco.rollout` runs the population's substeps in C threads; each control step's outcome
    (delta_align, drop, the hold counters) is the env's own `outcome`, in JAX (float32: it only
    ranks candidates);
  * a candidate scores 3 + (T - t) / T if it succeeds at step t; else the best over its steps
    before any drop of delta_align + 0.5 hold / hold_steps + 0.25 [delta_align > target]
    exp(-spin), minus 1 if it drops or blows up (a search heuristic, not the task's reward);
  * after each iteration the best plan so far is replayed through the twin's own step
    (`HandCubeMujoco.step`: actuation, every rule, MuJoCo's blow-up resets), which alone decides
    whether the start is solved; a solved start stops its search.

A solved start proves that it admits a held flip in this simulator with this actuation (and the
plan's `stays` says whether the cube still lies E up at rest 1 s later with the hand held). An
unsolved one proves nothing: the search may have missed a plan. So the solved share is a lower
bound on the best success rate any policy could reach on these starts (a policy must also find
the plan from the observation alone, without the exact start). `python scripts/feasibility.py`
is its command line.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from typing import Any, Callable, Dict, List, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

from mhsa_clppo import episodes as runners
from mhsa_clppo.evaluate import wilson_interval
from mhsa_clppo.envs import hand_cube
from mhsa_clppo.envs.hand_cube_mujoco import Episode, HandCubeMujoco
from mhsa_clppo.experiments import start_map

STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS   # time, qpos, qvel, act, ... (rollout's state)


@dataclasses.dataclass(frozen=True)
class CEM:
  """The search's settings: population, elites, iterations, the noise's first spread and floor,
  how far the mean moves to the elites' each iteration, control steps per noise knot."""
  population: int = 64
  elites: int = 8
  iterations: int = 12
  init_std: float = 0.5
  min_std: float = 0.05
  step_size: float = 0.7
  knot_steps: int = 5


def scorer(env: hand_cube.HandCubeFlip):
  """A jitted fn(qpos [P, T, nq], qvel [P, T, nv]) of each candidate's post-step states to
  (score [P], success step [P] (-1: none), failed [P] (dropped or blew up before success)), by
  the env's `outcome` and `is_unstable` at its final criterion (float32; the replay through the
  twin, float64, decides)."""
  target, H = env.final_target, max(env.hold_steps, 1)

  def one(qpos, qvel):   # [T, nq], [T, nv]
    def body(carry, x):
      hold, over, best, won, t, failed = carry
      q, v = x
      bad = env.is_unstable(q, v)
      out = env.outcome(q, v, target, bad, hold)
      spin = jnp.linalg.norm(v[env.cube_dadr + 3:env.cube_dadr + 6])
      shaped = (out["align"] + 0.5 * out["hold"][1] / H
                + 0.25 * (out["align"] > target) * jnp.exp(-spin))
      live = ~over
      best = jnp.where(live, jnp.maximum(best, shaped), best)
      won = jnp.where(live & out["final_success"] & (won < 0), t, won)
      ended = over | out["final_success"] | out["dropped"] | bad
      fail = live & (out["dropped"] | bad) & ~out["final_success"]
      return (out["hold"], ended, best, won, t + 1, failed | fail), None

    init = (jnp.zeros(2, jnp.int32), jnp.asarray(False), jnp.asarray(-jnp.inf, qpos.dtype),
            jnp.asarray(-1), jnp.asarray(0), jnp.asarray(False))
    (_, _, best, won, _, failed), _ = jax.lax.scan(body, init, (qpos, qvel))
    T = qpos.shape[0]
    score = jnp.where(won >= 0, 3.0 + (T - won) / T, best - 1.0 * failed)
    return score, won, failed

  return jax.jit(jax.vmap(one))


class Planner:
  """CEM plans on one simulator (`sim`, a HandCubeMujoco) for episodes of `length` steps."""

  def __init__(self, sim: HandCubeMujoco, length: int, cem: CEM = CEM(), threads: int = 2):
    self.sim, self.env, self.length, self.cem = sim, sim.env, int(length), cem
    self.threads = threads
    self.score = scorer(self.env)

  def ctrl(self, ep: Episode, actions: np.ndarray) -> np.ndarray:
    """The ctrl [P, T, nu] that the env's actuation chain makes of actions [P, T, 12] from ep."""
    P, T = actions.shape[:2]
    q = np.repeat(ep.queue[:, None], P, axis=1)            # [L, P, 12]: the whole population
    c = np.repeat(ep.data.ctrl[None], P, axis=0)
    out = np.empty((P, T, c.shape[-1]))
    for t in range(T):
      q, c = self.env.actuate(q, c, actions[:, t], int(ep.dr["latency"]), xp=np)
      out[:, t] = c
    return out

  def rollouts(self, ep: Episode, actions: np.ndarray):
    """(qpos [P, T, nq], qvel [P, T, nv]) after each control step of actions [P, T, 12] from
    ep, stepped by mujoco.rollout (each control step's ctrl held for env.n_substeps)."""
    m, n = ep.model, self.env.n_substeps
    s0 = np.zeros(mujoco.mj_stateSize(m, STATE_SPEC))
    mujoco.mj_getState(m, ep.data, s0, STATE_SPEC)
    ctrl = np.repeat(self.ctrl(ep, actions), n, axis=1)
    datas = [mujoco.MjData(m) for _ in range(self.threads)]
    state, _ = rollout.rollout(m, datas, np.repeat(s0[None], len(actions), 0), ctrl)
    state = state[:, n - 1::n]
    return state[..., 1:1 + m.nq], state[..., 1 + m.nq:1 + m.nq + m.nv]

  def replay(self, ep: Episode, plan: np.ndarray,
             stays_steps: int = runners.STAYS_STEPS) -> Dict[str, Any]:
    """The plan [T, 12] through the twin's own step from a copy of ep: outcome ("success",
    "dropped", "unstable", "timeout"), steps, and for a success whether the cube still lies E
    up at rest after stays_steps more steps with the hand held (`stays`)."""
    e = ep.copy()
    for t in range(len(plan)):
      _, _, done, info = self.sim.step(e, plan[t])
      if done:
        code = int(runners.outcome_code(info["success"], info["dropped"], info["unstable"], xp=np))
        res = {"outcome": runners.OUTCOME_NAMES[code], "steps": t + 1}
        if code == runners.SUCCESS:
          res["stays"] = bool(runners.hold_still(self.sim, [e], stays_steps)[0])
        return res
    return {"outcome": "timeout", "steps": len(plan)}

  def plan(self, ep: Episode, base: Optional[np.ndarray] = None,
           rng: Optional[np.random.Generator] = None) -> Dict[str, Any]:
    """Searches a plan for ep with the noise of rng; base [T, 12] (default: the hand held at its
    start pose). Returns the replayed result of the best plan, its score, the iterations and
    rollouts run."""
    rng = np.random.default_rng(0) if rng is None else rng
    c, env, T = self.cem, self.env, self.length
    if base is None:
      base = np.broadcast_to(env.hold_action(ep.data.qpos[env.qadr], xp=np), (T, 12))
    knots = -(-T // c.knot_steps)
    mean = np.zeros((knots, 12))
    std = np.full((knots, 12), c.init_std)
    expand = lambda z: np.repeat(z, c.knot_steps, axis=-2)[..., :T, :]
    best_noise, best_score = np.zeros((knots, 12)), -np.inf
    best = np.clip(base, -1.0, 1.0)
    res = self.replay(ep, best)
    it = 0
    while res["outcome"] != "success" and it < c.iterations:
      noise = mean + std * rng.standard_normal((c.population, knots, 12))
      noise[0], noise[1] = mean, best_noise   # the mean and the best so far are candidates
      cand = np.clip(base + expand(noise), -1.0, 1.0)
      score, _, _ = jax.device_get(self.score(*self.rollouts(ep, cand)))
      order = np.argsort(-score)
      if score[order[0]] > best_score:
        best_noise, best_score = noise[order[0]].copy(), float(score[order[0]])
        best = cand[order[0]].copy()
      elite = noise[order[:c.elites]]
      mean = (1 - c.step_size) * mean + c.step_size * elite.mean(0)
      std = np.maximum((1 - c.step_size) * std + c.step_size * elite.std(0), c.min_std)
      it += 1
      res = self.replay(ep, best)
    return dict(res, score=best_score, iterations=it, rollouts=it * c.population)


# The policy runs on this many episodes per call (padded): XLA's float rounding, and with it a
# chaotic episode, then does not depend on how many starts a run plans or where it resumed.
POLICY_BATCH = 100


def policy_actions(loaded, sim: HandCubeMujoco, eps: List[Episode], obs: np.ndarray, keys,
                   length: int) -> np.ndarray:
  """The deterministic policy's actions [B, T, 12] on copies of eps (its own episodes in the
  twin, POLICY_BATCH at a time; after an episode ends its last action repeats)."""
  act = jax.jit(lambda o, k, t: runners.actions(loaded, True, loaded.params, o, k, t))
  keys = np.asarray(keys)
  out = np.zeros((len(eps), length, 12))
  for lo in range(0, len(eps), POLICY_BATCH):
    part = [e.copy() for e in eps[lo:lo + POLICY_BATCH]]
    n = len(part)
    pad = lambda x: np.concatenate([x, np.repeat(x[:1], POLICY_BATCH - n, 0)])
    o = pad(np.asarray(obs[lo:lo + n], np.float32))
    k = jnp.asarray(pad(keys[lo:lo + n]))
    running = np.ones(n, bool)
    for t in range(length):
      a = np.asarray(act(jnp.asarray(o), k, t), np.float64)[:n]
      out[lo:lo + n, t] = np.where(running[:, None], a, out[lo:lo + n, max(t - 1, 0)])
      for i in np.flatnonzero(running):
        o[i], _, done, _ = sim.step(part[i], a[i])
        running[i] = not done
  return out


def run(env: hand_cube.HandCubeFlip, env_name: str, episodes: int, seed: int = 0, loaded=None,
        cem: CEM = CEM(), threads: int = 2, log: Optional[Callable[[str], None]] = None,
        done: Optional[Dict[int, Dict[str, Any]]] = None,
        save: Optional[Callable[[Dict[int, Dict[str, Any]]], None]] = None,
        only: Optional[List[int]] = None) -> Dict[str, Any]:
  """Plans episodes 0..N-1 of evaluation `seed` (evaluate's starts, `episodes.evaluation_starts`)
  one by one, or only those in `only`; with `loaded` (a checkpoint) each search starts from its
  policy's actions and the policy's own outcome is recorded beside. done: per-episode results
  already found (skipped); save(per_episode) is called after each episode. Returns the summary
  and every episode's row."""
  sim = HandCubeMujoco(env)
  length = int(env.config.episode_length)
  per = dict(done or {})
  idx = np.array(sorted(only) if only is not None else range(episodes), np.int32)
  todo = [k for k, i in enumerate(idx) if int(i) not in per]
  eps, obs, keys = (runners.evaluation_starts(sim, seed, idx[todo]) if todo else ([], None, None))
  base = None
  if loaded is not None and todo:
    base = policy_actions(loaded, sim, eps, obs, keys, length)
  planner = Planner(sim, length, cem, threads)
  for j, k in enumerate(todo):
    i = int(idx[k])
    t1 = time.time()
    # Each start's search draws from its own (seed, index) stream: a start's result does not
    # depend on which starts ran before it (or on a resume).
    row = planner.plan(eps[j], None if base is None else base[j],
                       np.random.default_rng([seed, i, 1]))
    if base is not None:
      row["policy_outcome"] = planner.replay(eps[j], base[j])["outcome"]
    row["wall_s"] = time.time() - t1
    per[i] = row
    if save is not None:
      save(per)
    if log is not None:
      solved = sum(r["outcome"] == "success" for r in per.values())
      log(f"start {i} ({len(per)}/{len(idx)}): {row['outcome']} after {row['iterations']} "
          f"iterations ({row['wall_s']:.0f} s); solved {solved} of {len(per)}")
  return summarize(env, env_name, per, seed, cem, loaded)


def chain(path) -> List[Dict[str, Any]]:
  """The result JSON at path and those it searched the unsolved starts of (its settings'
  "unsolved_in", recursively), latest first: the last one planned every start."""
  out, seen = [], set()
  while path and str(path) not in seen:
    seen.add(str(path))
    out.append(json.loads(pathlib.Path(path).read_text()))
    path = out[-1].get("settings", {}).get("unsolved_in")
  return out


def unsolved(res: Dict[str, Any]) -> List[int]:
  """The starts a result (run's or its JSON) left unsolved."""
  return sorted(int(k) for k, r in res["per_episode"].items() if r["outcome"] != "success")


def summarize(env, env_name: str, per: Dict[int, Dict[str, Any]], seed: int, cem: CEM,
              loaded) -> Dict[str, Any]:
  """The solved share (Wilson 95% interval), how many stay flipped, and the policy's own rate on
  the same starts; wall_s sums the starts' searches (across resumes)."""
  rows = [per[k] for k in sorted(per)]
  n = len(rows)
  won = [r for r in rows if r["outcome"] == "success"]
  out = {"env": env_name, "success_rule": env.success_rule,
         "episodes": n, "seed": seed, "backend": "mujoco (evaluate's starts)",
         "planner": dataclasses.asdict(cem), "search_from": "policy" if loaded is not None else "hold",
         "checkpoint": None if loaded is None else str(loaded.step_dir),
         "solved": len(won), "solved_rate": len(won) / max(n, 1),
         "solved_ci95": list(wilson_interval(len(won), n)) if n else None,
         "solved_stays_rate": (sum(bool(r.get("stays")) for r in won) / len(won)) if won else None,
         "solved_steps_median": float(np.median([r["steps"] for r in won])) if won else None,
         "solved_iterations": {str(k): sum(r["iterations"] == k for r in won)
                               for k in sorted({r["iterations"] for r in won})},
         "outcomes": {k: sum(r["outcome"] == k for r in rows)
                      for k in ("success", "dropped", "unstable", "timeout")},
         "rollouts": int(sum(r["rollouts"] for r in rows)),
         "wall_s": float(sum(r["wall_s"] for r in rows)),
         "per_episode": {str(k): per[k] for k in sorted(per)}}
  if loaded is not None:
    pol = sum(r.get("policy_outcome") == "success" for r in rows)
    out["policy_success_rate"] = pol / max(n, 1)
    out["policy_success_ci95"] = list(wilson_interval(pol, n)) if n else None
    out["solved_where_policy_failed"] = sum(r["outcome"] == "success" and
                                            r.get("policy_outcome") != "success" for r in rows)
  return out


def table_lines(res: Dict[str, Any]) -> List[str]:
  """The result as a few markdown lines."""
  lo, hi = res["solved_ci95"] or (0.0, 0.0)
  which = f" ({res['starts']})" if res.get("starts") else ""
  lines = [f"{res['env']}, {res['episodes']:,} of evaluate's starts{which} (seed {res['seed']}), plain "
           f"MuJoCo, CEM from {res['search_from']} ({res['planner']['population']} x at most "
           f"{res['planner']['iterations']} iterations): {res['rollouts']:,} rollouts, "
           f"{res['wall_s']:.0f} s", "",
           "| | starts | share (95% CI) |", "|---|---:|---:|",
           f"| solved by a plan (held success) | {res['solved']} | {res['solved_rate']:.1%} "
           f"({lo:.1%}-{hi:.1%}) |"]
  if res["solved"]:
    lines.append(f"| of those, E up at rest 1 s later, hand held | "
                 f"{round(res['solved_stays_rate'] * res['solved'])} | {res['solved_stays_rate']:.1%} |")
  if "policy_success_rate" in res:
    plo, phi = res["policy_success_ci95"]
    lines += [f"| the policy itself (held success) | {round(res['policy_success_rate'] * res['episodes'])} "
              f"| {res['policy_success_rate']:.1%} ({plo:.1%}-{phi:.1%}) |",
              f"| solved where the policy failed | {res['solved_where_policy_failed']} | "
              f"{res['solved_where_policy_failed'] / max(res['episodes'], 1):.1%} |"]
  return lines


def _merged(env, results: List[Dict[str, Any]]):
  """The starts of searches `results` of the same starts (evaluate's, recovered from their seed),
  each start's best row: (index [N], x_mm, y_mm, yaw [N], rows {index: row})."""
  rows: Dict[int, Dict[str, Any]] = {}
  for res in results:
    for k, r in res["per_episode"].items():
      old = rows.get(int(k))
      if old is None or (old["outcome"] != "success" and r["outcome"] == "success"):
        rows[int(k)] = dict(r, policy_outcome=r.get("policy_outcome", (old or {}).get("policy_outcome")))
  idx = np.array(sorted(rows), np.int32)
  keys, reset = runners.start_fns(env)
  s = reset(keys(jax.random.PRNGKey(int(results[0]["seed"])), jnp.asarray(idx))[0])
  x, y, yaw = start_map.start_coords(env, np.asarray(s.pipeline_state.qpos))
  return idx, x, y, yaw, rows


def unsolved_by_region(env, results: List[Dict[str, Any]]) -> List[str]:
  """Markdown lines: the share of starts no search of `results` solved, by |yaw| and by x."""
  idx, x, _, yaw, rows = _merged(env, results)
  left = np.array([rows[i]["outcome"] != "success" for i in idx])
  lines = ["| starts | count | unsolved by every search |", "|---|---:|---:|"]
  for name, v, edges in (("\\|yaw\\| (rad)", np.abs(yaw), (0.8, 1.2, 1.6, 2.0, 2.4)),
                         ("x (mm)", x, (36.0, 40.0, 44.0, 48.0, 52.0))):
    for lo, hi in zip(edges[:-1], edges[1:]):
      m = (v >= lo) & (v < hi)
      if m.any():
        lines.append(f"| {name} {lo:g}-{hi:g} | {m.sum()} | {left[m].mean():.1%} |")
  for name, m in (("yaw < 0", yaw < 0), ("yaw > 0", yaw > 0)):
    lines.append(f"| {name} | {m.sum()} | {left[m].mean():.1%} |")
  return lines


def plot(env, results: List[Dict[str, Any]], path) -> None:
  """The planned starts (evaluate's, recovered from their seed) by what solved them, yaw against
  x: the policy itself, a plan (any of `results`, searches of the same starts), or nothing."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  idx, x, _, yaw, rows = _merged(env, results)
  kind = np.array([0 if rows[i].get("policy_outcome") == "success" else
                   1 if rows[i]["outcome"] == "success" else 2 for i in idx])
  fig, ax = plt.subplots(figsize=(7.5, 4.8))
  for k, name, colour, size in ((2, "unsolved", "lightgray", 14), (1, "solved by a plan", "tab:blue", 14),
                                (0, "the policy's own held success", "tab:green", 22)):
    m = kind == k
    if m.any():
      ax.scatter(yaw[m], x[m], s=size, c=colour, label=f"{name} ({m.sum()})")
  ax.set_xlabel("start yaw (rad)")
  ax.set_ylabel("cube centre x (mm; palm edge at 20, knuckles at 28.5)")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8, loc="center")   # the benchmark leaves headings near 0 out: room there
  solved = int((kind < 2).sum())
  ax.set_title(f"{results[0]['env']}: {solved} of {len(idx)} starts flipped and held "
               f"by the policy or a plan", fontsize=10)
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)

