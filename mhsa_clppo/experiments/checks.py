"""Checks of the simulation itself, each the logic of a command in scripts/:

  paired    MJX vs plain MuJoCo (or MJX at another batch size) on the same episodes: how often
            they end the same way (`scripts/paired_check.py`);
  paired_onnx  the exported ONNX policy on plain MuJoCo (onnx_runner --same-starts) vs the JAX
            policy there (evaluate's mujoco backend) and on MJX (`paired_check.py --against onnx`);
  rest      does the cube rest where the env starts it, and what does a cube at rest read
            (`scripts/rest_check.py`);
  contacts  where the two engines disagree: contacts and accelerations recomputed from the same
            states, with what-ifs on the palm-cube contact (`scripts/contact_check.py`).
"""

from __future__ import annotations

import collections
import copy
from typing import Callable, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mhsa_clppo import episodes as runners, evaluate as ev, resources
from mhsa_clppo.envs import hand_cube_mujoco


def paired(loaded, episodes: int, seed: int, against: str = "mujoco",
           other_num_envs: int = 250, log: Optional[Callable[[str], None]] = None) -> dict:
  """The deterministic policy of `loaded` on episodes 0..N-1 of `seed` in MJX, and again in
  plain MuJoCo (`against` "mujoco") or in MJX with `other_num_envs` episodes at once
  ("mjx-batch": the same physics, sums in another order); both success rates and the share of
  episodes with the same outcome; log (e.g. print): each run's line and progress. Raises
  evaluate.ERRORS / EvaluationError."""
  run = lambda **kw: ev.evaluate(loaded, episodes=episodes, seed=seed, return_episodes=True,
                                 stays_steps=0, log=log, **kw)   # outcomes alone
  runs = {"mjx": run(backend="mjx")}
  runs["other"] = (run(backend="mujoco") if against == "mujoco" else
                   run(backend="mjx", num_envs=other_num_envs))
  a = np.array(runs["mjx"]["per_episode"]["outcome"])
  b = np.array(runs["other"]["per_episode"]["outcome"])
  either = (a == ev.SUCCESS) | (b == ev.SUCCESS)
  other = "mujoco" if against == "mujoco" else "other"   # the JSON keys of the second run
  return {"checkpoint": str(loaded.step_dir), "env": str(loaded.config.env_name),
          "episodes": episodes, "seed": seed,
          "mjx_float": "float64" if jax.config.jax_enable_x64 else "float32",
          "physics": str(loaded.env.physics),
          "mjx_success_rate": runs["mjx"]["success_rate"],
          "against": ("plain MuJoCo" if against == "mujoco" else
                      f"MJX with {other_num_envs} episodes at once (vs {runs['mjx']['num_envs']})"),
          f"{other}_success_rate": runs["other"]["success_rate"],
          "same_outcome": float(np.mean(a == b)),
          "episodes_with_a_success": int(either.sum()),
          "same_outcome_where_either_succeeded": (float(np.mean(a[either] == b[either]))
                                                  if either.any() else None),
          "mjx_device": runs["mjx"]["device"],
          f"{other}_device": runs["other"]["device"],
          **({"start": runs["mjx"]["start"]} if "start" in runs["mjx"] else {})}


def paired_onnx(loaded, onnx_path: str, episodes: int, seed: int,
                log: Optional[Callable[[str], None]] = None) -> dict:
  """The ONNX export of `loaded` at onnx_path on episodes 0..N-1 of `seed` in plain MuJoCo
  (onnx_runner with evaluate's starts), against the deterministic JAX policy there (evaluate's
  mujoco backend) and in MJX: success rates with 95% CIs, the episodes ending the same way
  (outcome; outcome and length) per pair, and the ONNX / MuJoCo episodes that differ. Raises
  evaluate.ERRORS / EvaluationError / onnx_runner.RunnerError. log: the JAX runs' lines and
  progress."""
  from mhsa_clppo import onnx_runner  # pylint: disable=import-outside-toplevel
  runs = {"onnx": onnx_runner.run(onnx_path, episodes, seed, same_starts=True,
                                  return_episodes=True)}
  for backend in ("mujoco", "mjx"):
    runs[backend] = ev.evaluate(loaded, episodes=episodes, seed=seed, backend=backend,
                                return_episodes=True, stays_steps=0, log=log)   # outcomes alone
  per = {k: r.pop("per_episode") for k, r in runs.items()}
  outcome = {k: np.array([p if isinstance(p, str) else ev.OUTCOME_NAMES[p] for p in v["outcome"]])
             for k, v in per.items()}
  length = {k: np.array(v["length"]) for k, v in per.items()}
  same = lambda a, b: int(np.sum(outcome[a] == outcome[b]))
  apart = np.flatnonzero((outcome["onnx"] != outcome["mujoco"])
                         | (length["onnx"] != length["mujoco"]))
  ends = lambda k, i: [str(outcome[k][i]), int(length[k][i])]
  return {"checkpoint": str(loaded.step_dir), "onnx": str(onnx_path),
          "env": str(loaded.config.env_name), "episodes": episodes, "seed": seed,
          "success_rule": loaded.env.success_rule,
          **{f"{k}_success_rate": r["success_rate"] for k, r in runs.items()},
          **{f"{k}_success_ci95": r["success_ci95"] for k, r in runs.items()},
          "same_outcome_onnx_mujoco": same("onnx", "mujoco"),
          "same_outcome_and_length_onnx_mujoco": episodes - len(apart),
          "same_outcome_onnx_mjx": same("onnx", "mjx"),
          "same_outcome_mujoco_mjx": same("mujoco", "mjx"),
          "onnx_mujoco_differ": [dict(index=int(i), onnx=ends("onnx", i), mujoco=ends("mujoco", i))
                                 for i in apart],
          "runs": runs}


# The open hand: every position target at its joint's lower limit, no velocity target.
OPEN_HAND = np.r_[-np.ones(6), np.zeros(6)]


def rest(env, env_name: str, env_set: Sequence[str], starts: int, steps: int, max_move: float,
         max_turn: float, seed: int) -> Tuple[dict, list]:
  """(counts, printed lines): `starts` starts of `env` (plain-MuJoCo twin, `seed`) held with
  the hand open for `steps` control steps; a start "moves" if the cube's centre travels more
  than `max_move` mm in the palm plane or delta_align changes by more than `max_turn`."""
  sim = hand_cube_mujoco.HandCubeMujoco(env)
  rng = np.random.default_rng(seed)
  moved, flipped, rows = 0, 0, []
  for _ in range(starts):
    ep, _ = sim.reset(rng)
    p0 = env.cube_pos_palm(ep.data.qpos)
    q = env.cube_quat(ep.data.qpos)
    yaw = float(np.angle(np.exp(2j * np.arctan2(q[3], q[0]))))
    for _ in range(steps):
      _, _, done, info = sim.step(ep, OPEN_HAND)
      if done:
        break
    move = 1e3 * float(np.linalg.norm(env.cube_pos_palm(ep.data.qpos)[:2] - p0[:2]))
    turn = abs(info["align"] - 0.5)
    if move > max_move or turn > max_turn:
      moved += 1
      flipped += int(info["final_success"])
      rows.append(f"  x {1e3 * p0[0]:.1f} mm, y {1e3 * p0[1]:+.1f} mm, yaw {yaw:+.2f}: moved "
                  f"{move:.1f} mm, delta_align 0.50 -> {info['align']:.2f}")
  lines = [f"{env_name}: {moved} of {starts} starts moved more than {max_move:g} mm or "
           f"turned more than {max_turn:g} in delta_align within {steps} steps with the "
           f"hand open; {flipped} of them ended E-up", "\n".join(rows[:10])]
  return ({"env": env_name, "env_set": list(env_set), "starts": starts, "moved": moved,
           "flipped": flipped, "steps": steps}, lines)


def place_e_up(env, env_name: str, starts: int, steps: int, seed: int) -> Tuple[dict, list]:
  """(speeds, printed lines): what the held-success thresholds are set against. `starts` cubes
  dropped face E up from 2.5 cm at random places over the palm and fingers (x -0.02..0.06, y
  +-0.035 m, any heading), the hand held open for `steps` control steps; the cube's largest
  speed and spin over the last quarter, for cubes that came to rest (spin < 0.1 rad/s) and for
  those still rolling."""
  sim = hand_cube_mujoco.HandCubeMujoco(env)
  rng = np.random.default_rng(seed)
  e_up = np.array([np.cos(-np.pi / 4), 0.0, np.sin(-np.pi / 4), 0.0])   # -90 deg about y
  lin, ang, z, dropped = [], [], [], 0
  tail = max(1, steps // 4)
  for _ in range(starts):
    ep, _ = sim.reset(rng)
    q, yaw = ep.data.qpos, rng.uniform(-np.pi, np.pi)
    w, s = np.cos(yaw / 2), np.sin(yaw / 2)     # yaw about z, then E up: q_yaw * q_E
    q[env.cube_qadr + 3:env.cube_qadr + 7] = [w * e_up[0], -s * e_up[2], w * e_up[2], s * e_up[0]]
    q[env.cube_qadr:env.cube_qadr + 3] = env.palm_pos + [rng.uniform(-0.02, 0.06),
                                                          rng.uniform(-0.035, 0.035), 0.025]
    v, om = [], []
    for _ in range(steps):
      _, _, _, info = sim.step(ep, OPEN_HAND)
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
  at_rest = ang < 0.1
  r = env.config.rest
  over = int(np.sum(~at_rest & ((lin > r.max_lin_speed) | (ang > r.max_ang_speed))))
  out = {"env": env_name, "starts": starts, "steps": steps, "dropped": dropped,
         "at_rest": int(at_rest.sum()), "rolling": int((~at_rest).sum()),
         "rolling_over_threshold": over,
         "rest_max_lin_speed": float(lin[at_rest].max()) if at_rest.any() else None,
         "rest_max_ang_speed": float(ang[at_rest].max()) if at_rest.any() else None,
         "rest_median_lin_speed": float(np.median(lin[at_rest])) if at_rest.any() else None,
         "rest_median_ang_speed": float(np.median(ang[at_rest])) if at_rest.any() else None,
         "rest_z_mm": [float(z[at_rest].min()), float(z[at_rest].max())] if at_rest.any() else None,
         "rolling_max_lin_speed": float(lin[~at_rest].max()) if (~at_rest).any() else None,
         "rolling_max_ang_speed": float(ang[~at_rest].max()) if (~at_rest).any() else None,
         "thresholds": {"max_lin_speed": r.max_lin_speed, "max_ang_speed": r.max_ang_speed}}
  lines = [f"{env_name}: {starts} cubes dropped E up onto the open hand, {steps} steps: "
           f"{dropped} fell off, {out['at_rest']} came to rest, {out['rolling']} still rolling "
           f"({over} of them over a threshold)"]
  if at_rest.any():
    lines.append(f"  at rest (last {tail} steps): speed <= {out['rest_max_lin_speed']:.1e} m/s, "
                 f"spin <= {out['rest_max_ang_speed']:.1e} rad/s, centre z "
                 f"{z[at_rest].min():.1f}..{z[at_rest].max():.1f} mm")
  if (~at_rest).any():
    lines.append(f"  rolling: speed up to {out['rolling_max_lin_speed']:.3f} m/s, spin up to "
                 f"{out['rolling_max_ang_speed']:.2f} rad/s")
  lines.append(f"  held-success thresholds: speed < {r.max_lin_speed:g} m/s, spin < "
               f"{r.max_ang_speed:g} rad/s")
  return out, lines


def variant_model(env, margin: float = 0.0, palm_capsules=None):
  """The env's model (its XML and physics step) with the palm-cube contact changed: a margin (m)
  on the palm and the cube, and/or the collisions of the box geom "palm" replaced by capsules
  along world y (radius, spacing in m) spanning its world-aligned extent, their tops at its top
  face, overlapping into a ridged surface (the hand is fixed: world geoms stand in for it)."""
  spec = mujoco.MjSpec.from_file(str(resources.xml_path(env.config.model_xml)))
  if palm_capsules:
    radius, spacing = palm_capsules
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    mujoco.mj_kinematics(m, d)
    gid = m.geom("palm").id
    half = np.abs(d.geom_xmat[gid].reshape(3, 3)) @ m.geom_size[gid]
    lo, hi = d.geom_xpos[gid] - half, d.geom_xpos[gid] + half
    palm = spec.geom("palm")
    for x in np.arange(lo[0] + 0.4 * radius, hi[0] - 0.4 * radius + 1e-9, spacing):
      g = spec.worldbody.add_geom()
      g.name = f"palm_cap{len(spec.geoms)}"
      g.type = mujoco.mjtGeom.mjGEOM_CAPSULE
      g.fromto = [x, lo[1], hi[2] - radius, x, hi[1], hi[2] - radius]
      g.size = [radius, 0, 0]
      g.contype, g.conaffinity, g.condim = palm.contype, palm.conaffinity, palm.condim
      g.friction, g.solref, g.solimp = palm.friction, palm.solref, palm.solimp
    palm.contype, palm.conaffinity = 0, 0
  m = spec.compile()
  m.opt.timestep = env.mj_model.opt.timestep
  for name in ("palm", "cube"):
    m.geom_margin[m.geom(name).id] = margin
  return m


def contacts(loaded, episodes: int, steps: int, every: int, more_iterations: int, margin: float,
             palm_capsules: Optional[Sequence[float]], seed: int) -> dict:
  """Runs the deterministic policy of `loaded` for `steps` control steps on `episodes` MJX
  episodes (the evaluation's starts of `seed`) and recomputes every `every`-th state from
  scratch in both engines (`mjx.forward`, `mujoco.mj_forward`), at the model's solver
  iterations and at `more_iterations` (0: not), with the what-ifs `margin` (m, on the palm and
  the cube) and `palm_capsules` (radius, spacing in m: the palm box's collisions as capsules).
  The record `scripts/contact_check.py` writes: per geom pair in penetrating contact, the
  contacts per state and deepest penetration in each engine and how often they disagree; the
  cube's relative acceleration difference per solver setting. ValueError where the env has no
  palm geom for `palm_capsules`."""
  env = loaded.env
  n = episodes
  reset_keys, act_keys = jax.jit(runners.episode_keys)(jax.random.PRNGKey(seed), jnp.arange(n))
  s = jax.jit(jax.vmap(env.reset))(reset_keys)
  policy = jax.jit(lambda o, k: runners.actions(loaded, True, loaded.params, o, k, 0))
  step = jax.jit(jax.vmap(env.step))
  states = []
  for t in range(steps):
    s = step(s, policy(s.obs, jax.vmap(lambda k, t=t: jax.random.fold_in(k, t))(act_keys)))
    if t % every == 0:
      ps = s.pipeline_state
      states.append(tuple(np.asarray(x) for x in (ps.qpos, ps.qvel, ps.act, ps.ctrl)))

  m0 = env.mj_model
  if margin or palm_capsules:
    if palm_capsules and mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_GEOM, "palm") < 0:
      raise ValueError(f"{loaded.config.env_name} has no palm geom to replace")
    m0 = variant_model(env, margin, palm_capsules)
  dof = int(m0.jnt_dofadr[m0.joint("cube").id])
  cube_dofs = slice(dof, dof + 6)
  def label(g1, g2):   # "palm-cube (box-box)"; the what-if's palm capsules count as one pair
    g1, g2 = sorted((int(g1), int(g2)))
    names = ["palm_caps" if n_.startswith("palm_cap") else n_
             for n_ in (mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_GEOM, g) for g in (g1, g2))]
    types = [mujoco.mjtGeom(int(m0.geom_type[g])).name.removeprefix("mjGEOM_").lower()
             for g in (g1, g2)]
    return f"{names[0]}-{names[1]} ({types[0]}-{types[1]})"
  iterations = [int(m0.opt.iterations)] + ([more_iterations] if more_iterations else [])
  pairs = collections.defaultdict(lambda: dict(states=0, n_mujoco=0, n_mjx=0, deepest_mujoco=0.0,
                                               deepest_mjx=0.0, only_mujoco=0, only_mjx=0,
                                               count_differs=0))
  accel = {}
  for iters in iterations:
    m = copy.deepcopy(m0)       # its solver options change per comparison
    m.opt.iterations = iters
    m.opt.ls_iterations = max(int(m0.opt.ls_iterations), iters)
    mx = mjx.put_model(m)
    fwd = jax.jit(jax.vmap(lambda q, v, a, c: mjx.forward(
        mx, mjx.make_data(mx).replace(qpos=q, qvel=v, act=a, ctrl=c))))
    d = mujoco.MjData(m)
    rel, rel_palm, rel_fingers = [], [], []
    for q, v, a, c in states:
      out = fwd(q, v, a, c)
      con = out._impl.contact  # pylint: disable=protected-access
      dist, geom, qacc = np.asarray(con.dist), np.asarray(con.geom), np.asarray(out.qacc)
      for i in range(n):
        d.qpos[:], d.qvel[:], d.ctrl[:] = q[i], v[i], c[i]
        if m.na:
          d.act[:] = a[i]
        mujoco.mj_forward(m, d)
        per = collections.defaultdict(lambda: ([], []))
        for k in range(d.ncon):
          if d.contact.dist[k] < margin:
            per[label(*d.contact.geom[k])][0].append(-float(d.contact.dist[k]))
        for k in np.flatnonzero(dist[i] < margin):
          per[label(*geom[i, k])][1].append(-float(dist[i, k]))
        if not per:
          continue
        ref = d.qacc[cube_dofs]
        rel.append(float(np.linalg.norm(qacc[i, cube_dofs] - ref) / (np.linalg.norm(ref) + 1e-9)))
        palm_touch = any(key.startswith("palm") for key in per)
        (rel_palm if palm_touch else rel_fingers).append(rel[-1])
        if iters != iterations[0]:
          continue   # contacts do not depend on the solver: counted once
        for key, (mj, mjx_) in per.items():
          st = pairs[key]
          st["states"] += 1
          st["n_mujoco"] += len(mj)
          st["n_mjx"] += len(mjx_)
          st["deepest_mujoco"] += max(mj, default=0.0)
          st["deepest_mjx"] += max(mjx_, default=0.0)
          st["only_mujoco"] += int(bool(mj) and not mjx_)
          st["only_mjx"] += int(bool(mjx_) and not mj)
          st["count_differs"] += int(len(mj) != len(mjx_))
    accel[iters] = {"solver_iterations": iters, "states_in_contact": len(rel),
                    **_spread("", rel), "states_palm": len(rel_palm), **_spread("palm_", rel_palm),
                    "states_fingers_only": len(rel_fingers), **_spread("fingers_", rel_fingers)}

  rows = []
  for key, st in sorted(pairs.items(), key=lambda kv: -kv[1]["states"]):
    k = st["states"]
    rows.append({"pair": key, "states": k, "contacts_per_state_mujoco": st["n_mujoco"] / k,
                 "contacts_per_state_mjx": st["n_mjx"] / k,
                 "deepest_mm_mujoco": 1e3 * st["deepest_mujoco"] / k,
                 "deepest_mm_mjx": 1e3 * st["deepest_mjx"] / k, "only_mujoco": st["only_mujoco"],
                 "only_mjx": st["only_mjx"], "count_differs": st["count_differs"]})
  return {"checkpoint_env": str(loaded.config.env_name), "env_set": list(loaded.env_set),
          "env_steps_trained": loaded.env_steps, "episodes": n, "steps": steps,
          "every": every, "seed": seed, "margin": margin,
          "palm_capsules": None if palm_capsules is None else list(palm_capsules), "pairs": rows,
          "acceleration": list(accel.values())}


def _spread(prefix: str, x) -> dict:
  """Median and 90th percentile of relative differences (None for no states)."""
  return {f"{prefix}cube_qacc_rel_diff_median": float(np.median(x)) if x else None,
          f"{prefix}cube_qacc_rel_diff_p90": float(np.percentile(x, 90)) if x else None}


def contact_lines(record: dict) -> list:
  """The printed tables of a `contacts` record: one row per geom pair, one line per solver
  setting."""
  lines = ["| geom pair | states in contact | contacts/state MuJoCo | MJX | deepest mm MuJoCo | MJX "
           "| only MuJoCo | only MJX | counts differ |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
  for r in record["pairs"]:
    lines.append(f"| {r['pair']} | {r['states']} | {r['contacts_per_state_mujoco']:.2f} | "
                 f"{r['contacts_per_state_mjx']:.2f} | {r['deepest_mm_mujoco']:.3f} | "
                 f"{r['deepest_mm_mjx']:.3f} | {r['only_mujoco']} | {r['only_mjx']} | "
                 f"{r['count_differs']} |")
  for a in record["acceleration"]:
    if not a["states_in_contact"]:
      lines.append("no state in contact")
      continue
    line = (f"cube acceleration, {a['solver_iterations']} solver iterations, relative difference "
            f"median / 90th percentile: {a['states_in_contact']} states in contact "
            f"{a['cube_qacc_rel_diff_median']:.4f} / {a['cube_qacc_rel_diff_p90']:.4f}")
    for part, name in (("palm", "palm touching"), ("fingers_only", "fingers only")):
      if a[f"states_{part}"]:
        key = "palm_" if part == "palm" else "fingers_"
        line += (f"; {name} ({a[f'states_{part}']}) {a[f'{key}cube_qacc_rel_diff_median']:.4f} / "
                 f"{a[f'{key}cube_qacc_rel_diff_p90']:.4f}")
    lines.append(line)
  return lines
