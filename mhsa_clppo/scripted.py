"""Open-loop scripted actions for the hand-cube flip: a baseline and a sanity check of the task.

`flip_action(t)` curls the index and middle fingers, which lie under the cube's +x half, so that
they lift the cube's +x edge and tip it 90 degrees about its -x bottom edge (face E up). The
position target ramps up at `rate` rad/s (1.62 rad, the full curl, after 0.8 s at 2 rad/s) with
the velocity target equal to the ramp's slope; the other joints are held open.

How well it does: the cube flips whenever its centre starts at x >= ~0.0445 m (the palm edge is
at 0.045 m). From further back the fingers, hinged at the palm edge, push the cube back over the
palm instead of tipping it, and no open-loop motion of this hand that we tried gets it over: the
thumb is mounted near the wrist and its sweep only ever pushes the cube towards -x / -y, and a
random search over ~800 two-phase finger + thumb scripts did no better than this one. The env's
reset distribution therefore keeps the cube centre at x in 0.049 +- 0.004 (in front of the
knuckle line), where this script flips 64/64 starts through the MJX env (tests/test_env.py,
median 30 steps); over the earlier 0.047 +- 0.005 it flipped 54/64 = 84% (MJX) and 248/300 = 83%
(plain MuJoCo). Closing at full speed (`rate=None`) flips in ~14 steps instead of ~32 but from
fewer starts (236/300 = 79% on the earlier distribution).

The functions take a Python int or a traced integer and the env (for its action mapping), and
return a [12] jnp array, so they can run eagerly or inside `jax.lax.scan`; broadcast the result
for a batch.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from mhsa_clppo.envs import hand_cube

# Indices into the 12-dim action: [0:6] position targets, [6:12] velocity targets, in the order
# of hand_cube.ACTUATED_JOINTS (thumb_rot, thumb_flex, index, middle, ring, little).
INDEX, MIDDLE = 2, 3
FLIP_FINGERS = (INDEX, MIDDLE)
DEFAULT_RATE = 2.0        # rad/s; slightly more reliable than closing at full speed


def flip_action(t, env: hand_cube.HandCubeFlip, rate: Optional[float] = DEFAULT_RATE,
                release_at=None) -> jax.Array:
  """The scripted flip's action at control step t (0-based): curl index + middle, rest open.

  env: the env whose action mapping the action is for (its joint ranges, vel_limit, ctrl_dt).
  rate: finger closing speed in rad/s (the position target ramps by rate * ctrl_dt a step and the
    velocity target is rate); None closes at full speed (target = the joints' upper limit,
    velocity +vel_limit).
  release_at: from this step on, open the fingers again at full speed (the flipped cube then lies
    on the palm, clear of the fingers, face E up); None never releases.
  """
  idx = np.array(FLIP_FINGERS)
  curl = jnp.asarray(env.jnt_hi[idx], jnp.float32)
  lo = jnp.asarray(env.jnt_lo[idx], jnp.float32)
  vmax = jnp.asarray(env.vel_limit[idx], jnp.float32)
  t = jnp.asarray(t, jnp.float32)
  if rate is None:
    q_tgt, v_tgt = curl, vmax
  else:
    q_tgt = jnp.minimum(curl, lo + rate * env.dt * (t + 1.0))
    v_tgt = jnp.where(q_tgt < curl, rate, 0.0)
  if release_at is not None:
    released = t >= release_at
    q_tgt = jnp.where(released, lo, q_tgt)
    v_tgt = jnp.where(released, -vmax, v_tgt)
  a_pos = 2.0 * (q_tgt - lo) / (curl - lo) - 1.0
  a_vel = jnp.clip(v_tgt / vmax, -1.0, 1.0)
  action = jnp.concatenate([-jnp.ones(6), jnp.zeros(6)])  # all joints at their lower limit
  return action.at[idx].set(a_pos).at[idx + 6].set(a_vel)


def hold_action(q: jax.Array, env: hand_cube.HandCubeFlip) -> jax.Array:
  """Action [..., 12] that holds the 6 actuated joints at positions q [..., 6] (velocity 0):
  the env's own rule (HandCubeFlip.hold_action)."""
  return env.hold_action(jnp.asarray(q, jnp.float32))
