#!/usr/bin/env python
"""Where do MJX and plain MuJoCo disagree? Contacts and accelerations from the same states.

  python scripts/contact_check.py --checkpoint runs/x --episodes 16 --steps 60 \\
      [--env-set KEY=VALUE ...] [--json results/task/contact_check.json]

`scripts/paired_check.py` counts episodes that end differently in the two engines; this script
says why. It runs the checkpoint's deterministic policy for --steps control steps on --episodes
MJX episodes (the evaluation's starts), takes every --every-th state, and recomputes each state
from scratch in both engines (`mjx.forward` and `mujoco.mj_forward` on the same qpos, qvel,
act, ctrl). Per geom pair it reports, over the states where either engine has a penetrating
contact (dist < 0) of that pair: the contacts per state in each engine, the deepest penetration,
how often only one engine has the pair in contact and how often the contact counts differ. Over
all states in contact it reports the relative difference of the cube's acceleration,
|qacc_mjx - qacc_mujoco| / |qacc_mujoco| over the cube's 6 dofs (median and 90th percentile),
at the model's solver iterations and at --more-iterations (both engines), which tells an
unconverged solver from a collision difference, split into states where the palm touches the
cube and states with finger contacts only.

What-ifs on the palm-cube contact, applied to both engines (the states still come from the
env's own physics): --margin M puts a contact margin of M metres on the palm and the cube and
counts contacts with dist < M; --palm-capsules R S replaces the palm block's collisions by
capsules along y of radius R, S apart, their tops in the palm plane.

  python scripts/contact_check.py --checkpoint runs/x --palm-capsules 0.01 0.004
"""

from __future__ import annotations

import argparse
import collections
import copy
import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
def variant_model(env, margin: float = 0.0, palm_capsules=None):
  """The env's model (its XML and physics step) with the palm-cube contact changed: a margin (m)
  on the palm and the cube, and/or the collisions of the box geom "palm" replaced by capsules
  along world y (radius, spacing in m) spanning its world-aligned extent, their tops at its top
  face, overlapping into a ridged surface (the hand is fixed: world geoms stand in for it)."""
  import mujoco  # pylint: disable=import-outside-toplevel
  from mhsa_clppo import resources  # pylint: disable=import-outside-toplevel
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


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", required=True)
  p.add_argument("--episodes", type=int, default=16)
  p.add_argument("--steps", type=int, default=60, help="control steps per episode")
  p.add_argument("--every", type=int, default=3, help="compare every k-th control step's state")
  p.add_argument("--more-iterations", type=int, default=50,
                 help="the solver iterations of the second comparison (0: skip it)")
  p.add_argument("--margin", type=float, default=0.0,
                 help="what-if: contact margin (m) on the palm and the cube, both engines")
  p.add_argument("--palm-capsules", type=float, nargs=2, metavar=("RADIUS", "SPACING"),
                 help="what-if: the palm block's collisions as capsules along y (m), both engines")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--json", default=None, help="write the rows here")
  p.add_argument("--env-set", action="append", metavar="KEY=VALUE",
                 help="an env whose config differs from the checkpoint's by a dotted key, as in "
                      "train.py (repeatable)")
  args = p.parse_args(argv)
  if (min(args.episodes, args.steps, args.every) <= 0 or args.more_iterations < 0
      or args.margin < 0 or (args.palm_capsules and min(args.palm_capsules) <= 0)):
    print("error: --episodes, --steps, --every and --palm-capsules must be positive, "
          "--more-iterations and --margin >= 0", file=sys.stderr)
    return 2
  sys.path.insert(0, str(ROOT))
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  import mujoco  # pylint: disable=import-outside-toplevel
  from mujoco import mjx  # pylint: disable=import-outside-toplevel
  from mhsa_clppo import episodes as runners, evaluate as ev  # pylint: disable=import-outside-toplevel
  try:
    loaded = ev.loading.load_with_env_set(args.checkpoint, args.env_set)
  except ev.ERRORS as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  env = loaded.env
  n = args.episodes
  reset_keys, act_keys = jax.jit(runners.episode_keys)(jax.random.PRNGKey(args.seed),
                                                       jnp.arange(n))
  s = jax.jit(jax.vmap(env.reset))(reset_keys)
  policy = jax.jit(lambda o, k: runners.actions(loaded, True, loaded.params, o, k, 0))
  step = jax.jit(jax.vmap(env.step))
  states = []
  for t in range(args.steps):
    s = step(s, policy(s.obs, jax.vmap(lambda k, t=t: jax.random.fold_in(k, t))(act_keys)))
    if t % args.every == 0:
      ps = s.pipeline_state
      states.append(tuple(np.asarray(x) for x in (ps.qpos, ps.qvel, ps.act, ps.ctrl)))

  m0 = env.mj_model
  if args.margin or args.palm_capsules:
    if args.palm_capsules and mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_GEOM, "palm") < 0:
      print(f"error: {loaded.config.env_name} has no palm geom to replace", file=sys.stderr)
      return 2
    m0 = variant_model(env, args.margin, args.palm_capsules)
  dof = int(m0.jnt_dofadr[m0.joint("cube").id])
  cube_dofs = slice(dof, dof + 6)
  def label(g1, g2):   # "palm-cube (box-box)"; the what-if's palm capsules count as one pair
    g1, g2 = sorted((int(g1), int(g2)))
    names = ["palm_caps" if n_.startswith("palm_cap") else n_
             for n_ in (mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_GEOM, g) for g in (g1, g2))]
    types = [mujoco.mjtGeom(int(m0.geom_type[g])).name.removeprefix("mjGEOM_").lower()
             for g in (g1, g2)]
    return f"{names[0]}-{names[1]} ({types[0]}-{types[1]})"
  iterations = [int(m0.opt.iterations)] + ([args.more_iterations] if args.more_iterations else [])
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
          if d.contact.dist[k] < args.margin:
            per[label(*d.contact.geom[k])][0].append(-float(d.contact.dist[k]))
        for k in np.flatnonzero(dist[i] < args.margin):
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
  print("| geom pair | states in contact | contacts/state MuJoCo | MJX | deepest mm MuJoCo | MJX "
        "| only MuJoCo | only MJX | counts differ |")
  print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
  for r in rows:
    print(f"| {r['pair']} | {r['states']} | {r['contacts_per_state_mujoco']:.2f} | "
          f"{r['contacts_per_state_mjx']:.2f} | {r['deepest_mm_mujoco']:.3f} | "
          f"{r['deepest_mm_mjx']:.3f} | {r['only_mujoco']} | {r['only_mjx']} | "
          f"{r['count_differs']} |")
  for a in accel.values():
    if not a["states_in_contact"]:
      print("no state in contact")
      continue
    line = (f"cube acceleration, {a['solver_iterations']} solver iterations, relative difference "
            f"median / 90th percentile: {a['states_in_contact']} states in contact "
            f"{a['cube_qacc_rel_diff_median']:.4f} / {a['cube_qacc_rel_diff_p90']:.4f}")
    for part, label in (("palm", "palm touching"), ("fingers_only", "fingers only")):
      if a[f"states_{part}"]:
        key = "palm_" if part == "palm" else "fingers_"
        line += (f"; {label} ({a[f'states_{part}']}) {a[f'{key}cube_qacc_rel_diff_median']:.4f} / "
                 f"{a[f'{key}cube_qacc_rel_diff_p90']:.4f}")
    print(line)
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(
        {"checkpoint_env": str(loaded.config.env_name), "env_set": args.env_set or [],
         "env_steps_trained": loaded.env_steps, "episodes": n, "steps": args.steps,
         "every": args.every, "seed": args.seed, "margin": args.margin,
         "palm_capsules": args.palm_capsules, "pairs": rows,
         "acceleration": list(accel.values())}, indent=1))
  return 0


def _spread(prefix: str, x) -> dict:
  """Median and 90th percentile of relative differences (None for no states)."""
  return {f"{prefix}cube_qacc_rel_diff_median": float(np.median(x)) if x else None,
          f"{prefix}cube_qacc_rel_diff_p90": float(np.percentile(x, 90)) if x else None}


if __name__ == "__main__":
  sys.exit(main())
