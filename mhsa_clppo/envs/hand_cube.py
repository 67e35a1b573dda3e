"""UnderactuatedHandCubeFlip: flip a 2 cm cube 90 degrees (face A up -> face E up) in the palm.

The paper's task (MHSA-CL-PPO, sections 2.2 and 3) on our own 6-actuator hand, simulated with MJX
and exposed through Brax's `Env` interface (and mhsa_clppo.envs.contract) so that Brax's training
wrappers apply.

This module is the one home of the task's rules: the action -> ctrl mapping (with latency), the
start distribution, delta_align, success / drop / blow-up, the final criterion and the reward
terms. They are written once, on arrays, for either numpy or jax.numpy (`xp`), so the plain
MuJoCo twin (hand_cube_mujoco.py), the renderer, evaluation and export call them instead of
restating them.

Observation, 27 floats in this order:
  [0]      delta_align = 0.5 * (n_E . z + 1)           (0.5 at the start, 1.0 with E up)
  [1]      drop flag (1.0 on the step the cube is dropped)
  [2:8]    6 actuated joint positions  (thumb_rot, thumb_flex, index, middle, ring, little), rad
  [8:14]   their 6 joint velocities, rad/s
  [14:20]  their 6 actuator torques (position + velocity servo, after the joint's torque cap), N m
  [20:23]  cube position in the palm frame, m
  [23:27]  cube orientation quaternion (w, x, y, z), world frame (= palm frame: the base is fixed)
Action, 12 floats in [-1, 1]:
  [0:6]    joint position targets, mapped linearly onto each actuated joint's range
  [6:12]   joint velocity targets, mapped onto [-vel_limit, vel_limit] rad/s per joint
The mapped command reaches the actuators `latency_steps` control steps later (a queue in the
state); with `slew` on, the position target then moves towards it at most vel_limit * ctrl_dt per
control step (the servo's speed cap).

An episode ends on success (delta_align > info["target"] and not dropped), on a drop, on a
blown-up simulation (metrics["unstable"]), or at the time limit `episode_length` control steps,
which Brax's EpisodeWrapper applies and marks as truncation (not termination).
"""

from __future__ import annotations

from typing import Any, Dict, Tuple

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from mhsa_clppo import resources
from mhsa_clppo.envs import contract

ACTUATED_JOINTS = ("thumb_rot", "thumb_flex", "index_prox", "middle_prox", "ring_prox",
                   "little_prox")
# Dependent (coupled) joints: (actuated joint, ratio); read from the XML's <equality> so that
# the start pose satisfies the coupling exactly.
COUPLED_JOINTS = ("thumb_mid", "thumb_dist", "index_dist", "middle_dist", "ring_dist",
                  "little_dist")
OBS_NAMES = (["delta_align", "drop_flag"]
             + [f"q_{j}" for j in ACTUATED_JOINTS] + [f"qd_{j}" for j in ACTUATED_JOINTS]
             + [f"tau_{j}" for j in ACTUATED_JOINTS]
             + ["cube_x", "cube_y", "cube_z", "cube_qw", "cube_qx", "cube_qy", "cube_qz"])
OBS_SIZE = 27
ACTION_SIZE = 12
# Face E is the cube's local +x face (see the XML). A is +z.
FACE_E_LOCAL = (1.0, 0.0, 0.0)
FINAL_TARGET = 0.9   # the paper's final criterion: delta_align > 0.9 (config.success_align)
# Uniform draws one start takes (start_state): cube x, y, yaw, then one per actuated joint.
NUM_START_UNIFORMS = 3 + len(ACTUATED_JOINTS)


def default_config() -> ml_collections.ConfigDict:
  """The env's settings; change them with dotted overrides, e.g. {"reward_config.scales.drop": -5}."""
  c = ml_collections.ConfigDict()
  c.model_xml = "hand_cube.xml"   # in the package's xml/ folder (mhsa_clppo.resources)
  c.ctrl_dt = 0.02          # control step, s (50 Hz); the paper's flips take 20-45 steps
  c.sim_dt = 0.005          # physics step, s: 4 substeps per control step
  c.episode_length = 100    # time limit in control steps (2 s), applied by EpisodeWrapper
  # rad/s per actuated joint for action[6:]; RH56-class fingers close fully in ~0.8 s.
  c.vel_limit = (2.0,) * 6
  c.slew = False            # position target moves at most vel_limit * ctrl_dt per step
  c.latency_steps = 0       # control steps between an action and the actuators seeing it
  c.success_align = FINAL_TARGET  # success: delta_align above this and not dropped
  c.align_min = 0.5         # r_align is paid only above this alignment
  c.init = ml_collections.ConfigDict()
  c.init.cube_pos = (0.049, 0.018, 0.01)  # nominal cube centre: across palm edge and 2 fingers
  # uniform +- m; x stays >= 0.045 (the knuckle line): starts behind it cannot be tipped by
  # the fingers (they slide the cube back instead), so they would make the task unfair.
  c.init.cube_xy_noise = (0.004, 0.003)
  c.init.cube_yaw_noise = 0.25            # uniform +- rad about z (face A stays up)
  c.init.finger_noise = 0.05              # uniform [0, x] rad on each actuated joint
  c.drop = ml_collections.ConfigDict()
  c.drop.min_z = -0.01      # cube centre below palm plane - half edge: fell off the palm
  c.drop.max_dist = 0.07    # or farther than this (m) from the palm centre
  c.unstable_qvel = 100.0   # |qvel| above this (or NaN) is a blown-up simulation
  c.reward_config = ml_collections.ConfigDict()
  c.reward_config.scales = ml_collections.ConfigDict()
  c.reward_config.scales.align = 0.05     # r_align = 0.05 * delta_align if delta_align > 0.5
  c.reward_config.scales.potential = 8.0  # lambda_P * (delta_align - delta_align_prev)
  c.reward_config.scales.success = 70.0   # terminal, on success
  c.reward_config.scales.drop = -10.0     # terminal, on a drop
  return c


def validate_config(c: ml_collections.ConfigDict) -> None:
  """Raises ValueError (one line) for settings that make no sense."""
  n_sub = round(c.ctrl_dt / c.sim_dt)
  if c.sim_dt <= 0 or n_sub < 1 or abs(n_sub * c.sim_dt - c.ctrl_dt) > 1e-9:
    raise ValueError(f"ctrl_dt {c.ctrl_dt} must be a positive whole multiple of sim_dt {c.sim_dt}")
  if int(c.episode_length) <= 0:
    raise ValueError(f"episode_length must be positive, got {c.episode_length}")
  if len(c.vel_limit) != len(ACTUATED_JOINTS) or min(c.vel_limit) <= 0:
    raise ValueError(f"vel_limit needs {len(ACTUATED_JOINTS)} positive rad/s, got {c.vel_limit}")
  if int(c.latency_steps) < 0:
    raise ValueError(f"latency_steps must be >= 0, got {c.latency_steps}")
  if not 0.5 < c.success_align < 1.0:
    raise ValueError(f"success_align must lie in (0.5, 1), got {c.success_align}")
  for name in ("cube_xy_noise",):
    if min(c.init[name]) < 0:
      raise ValueError(f"init.{name} must be >= 0, got {c.init[name]}")
  for name in ("cube_yaw_noise", "finger_noise"):
    if c.init[name] < 0:
      raise ValueError(f"init.{name} must be >= 0, got {c.init[name]}")
  if c.drop.max_dist <= 0:
    raise ValueError(f"drop.max_dist must be positive, got {c.drop.max_dist}")
  if c.unstable_qvel <= 0:
    raise ValueError(f"unstable_qvel must be positive, got {c.unstable_qvel}")


def delta_align_quat(quat):
  """0.5 * (n_E . [0,0,1] + 1) from (w, x, y, z) quaternions [..., 4], numpy or jax.

  The z-row of the rotation matrix times face E's local normal (+x).
  """
  w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
  n = w * w + x * x + y * y + z * z
  return 0.5 * (2.0 * (x * z - w * y) / n + 1.0)


class HandCubeFlip(Env):
  """MJX hand-cube flip in Brax's `Env` interface. One instance; vmap it for batches."""

  def __init__(self, config: ml_collections.ConfigDict | None = None):
    self._config = config if config is not None else default_config()
    c = self._config
    validate_config(c)
    self._n_substeps = round(c.ctrl_dt / c.sim_dt)
    self.mj_model = mujoco.MjModel.from_xml_path(str(resources.xml_path(c.model_xml)))
    self.mj_model.opt.timestep = c.sim_dt
    self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
    m = self.mj_model
    # Constants as numpy arrays: the rules below use them with numpy and with jax alike.
    jid = [m.joint(j).id for j in ACTUATED_JOINTS]
    self.qadr = np.array([m.jnt_qposadr[j] for j in jid])
    self.dadr = np.array([m.jnt_dofadr[j] for j in jid])
    self.jnt_lo = np.array([m.jnt_range[j][0] for j in jid])
    self.jnt_hi = np.array([m.jnt_range[j][1] for j in jid])
    self.vel_limit = np.asarray(c.vel_limit, np.float64)
    self._coupled_q, self._coupled_src, self._coupled_ratio = self._coupling(m)
    self.cube_qadr = int(m.jnt_qposadr[m.joint("cube").id])
    # The palm is fixed to the world: its frame is a constant, read once on the host.
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    self.palm_pos = d.site_xpos[m.site("palm_center").id].copy()
    self.palm_rot = d.site_xmat[m.site("palm_center").id].reshape(3, 3).copy()
    self.qpos0 = m.qpos0.copy()

  @staticmethod
  def _coupling(m: mujoco.MjModel):
    """(dependent qpos addresses, index of their actuated joint, ratio) from <equality><joint>."""
    q, src, ratio = [], [], []
    for name in COUPLED_JOINTS:
      j1 = m.joint(name).id
      eq = [e for e in range(m.neq) if m.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT and m.eq_obj1id[e] == j1]
      if not eq:
        raise ValueError(f"{name} has no <equality><joint> coupling in the XML")
      j2 = m.eq_obj2id[eq[0]]
      q.append(m.jnt_qposadr[j1])
      src.append(ACTUATED_JOINTS.index(m.joint(j2).name))
      ratio.append(m.eq_data[eq[0]][1])
    return np.array(q), np.array(src), np.array(ratio)

  # --- Brax Env interface / contract -----------------------------------------------------------
  @property
  def observation_size(self) -> int:
    return OBS_SIZE

  @property
  def action_size(self) -> int:
    return ACTION_SIZE

  @property
  def backend(self) -> str:
    return "mjx"

  @property
  def config(self) -> ml_collections.ConfigDict:
    return self._config

  @property
  def dt(self) -> float:
    return self._config.ctrl_dt

  @property
  def final_target(self) -> float:
    return float(self._config.success_align)

  @property
  def failure_modes(self) -> Tuple[str, ...]:
    return ("dropped", "unstable")

  @property
  def n_substeps(self) -> int:
    return self._n_substeps

  @property
  def queue_length(self) -> int:
    """Commands held in the latency queue (the newest one included)."""
    return int(self._config.latency_steps) + 1

  # --- the rules, for numpy or jax.numpy (xp) ------------------------------------------------
  def start_state(self, u, xp=jnp) -> Tuple[Any, Any]:
    """(qpos [nq], ctrl [12]) of a start from NUM_START_UNIFORMS uniforms u in [0, 1).

    Cube face A up at config.init.cube_pos +- cube_xy_noise, yaw +- cube_yaw_noise, actuated
    joints in [0, finger_noise] with their coupled joints following, at rest (ctrl = q, 0).
    """
    c = self._config.init
    sym = 2.0 * u - 1.0
    xy = xp.asarray(c.cube_pos[:2]) + sym[:2] * xp.asarray(c.cube_xy_noise)
    yaw = sym[2] * c.cube_yaw_noise
    q_act = u[3:3 + len(ACTUATED_JOINTS)] * c.finger_noise
    zero = 0.0 * yaw
    # 0.3 mm above the resting height so that the first contact is gentle, not penetrating.
    cube = xp.stack([xy[0], xy[1], zero + (c.cube_pos[2] + 3e-4),
                     xp.cos(yaw / 2), zero, zero, xp.sin(yaw / 2)])
    qpos = xp.array(self.qpos0)
    if xp is np:
      qpos[self.qadr] = q_act
      qpos[self._coupled_q] = q_act[self._coupled_src] * self._coupled_ratio
      qpos[self.cube_qadr:self.cube_qadr + 7] = cube
    else:
      qpos = qpos.at[self.qadr].set(q_act)
      qpos = qpos.at[self._coupled_q].set(q_act[self._coupled_src] * self._coupled_ratio)
      qpos = qpos.at[self.cube_qadr:self.cube_qadr + 7].set(cube)
    return qpos, xp.concatenate([q_act, 0.0 * q_act])

  def command(self, action, xp=jnp):
    """Action [..., 12] in [-1, 1] -> actuator command [..., 12] = [q* (joint ranges), qdot*]."""
    a = xp.clip(action, -1.0, 1.0)
    q_tgt = self.jnt_lo + 0.5 * (a[..., :6] + 1.0) * (self.jnt_hi - self.jnt_lo)
    return xp.concatenate([q_tgt, a[..., 6:] * self.vel_limit], axis=-1)

  def actuate(self, queue, ctrl_prev, action, xp=jnp):
    """One control step of the actuation chain: (queue [L, 12], ctrl [12]) after `action`.

    The new command enters the back of the latency queue; the actuators get the front one
    (latency_steps steps old); with `slew`, their position target moves towards it by at most
    vel_limit * ctrl_dt from the previous ctrl.
    """
    queue = xp.concatenate([queue[1:], self.command(action, xp)[None]], axis=0)
    cmd = queue[0]
    q_tgt = cmd[:6]
    if self._config.slew:
      step = self.vel_limit * self._config.ctrl_dt
      q_tgt = ctrl_prev[:6] + xp.clip(q_tgt - ctrl_prev[:6], -step, step)
    return queue, xp.concatenate([q_tgt, cmd[6:]])

  def cube_quat(self, qpos):
    return qpos[..., self.cube_qadr + 3:self.cube_qadr + 7]

  def cube_pos_palm(self, qpos):
    """Cube centre [..., 3] in the palm frame."""
    return (qpos[..., self.cube_qadr:self.cube_qadr + 3] - self.palm_pos) @ self.palm_rot

  def is_unstable(self, qpos, qvel, xp=jnp):
    """A blown-up simulation: non-finite state or |qvel| above config.unstable_qvel."""
    finite = xp.all(xp.isfinite(qpos)) & xp.all(xp.isfinite(qvel))
    return ~(finite & (xp.max(xp.abs(qvel)) < self._config.unstable_qvel))

  def outcome(self, qpos, target, unstable, xp=jnp) -> Dict[str, Any]:
    """delta_align and the terminal flags (bools) of a post-step state.

    dropped: cube centre below drop.min_z or farther than drop.max_dist from the palm centre;
    success: delta_align > target and not dropped; final_success: the same at success_align.
    """
    c = self._config
    align = delta_align_quat(self.cube_quat(qpos))
    pos = self.cube_pos_palm(qpos)
    dropped = ((pos[2] < c.drop.min_z) | (xp.sqrt(pos[0] ** 2 + pos[1] ** 2) > c.drop.max_dist)) & ~unstable
    ok = ~dropped & ~unstable
    return dict(align=align, dropped=dropped, success=(align > target) & ok,
                final_success=(align > c.success_align) & ok)

  def reward_terms(self, align, align_prev, success, dropped, xp=jnp) -> Dict[str, Any]:
    """The paper's reward terms (section 2.2), each times its scale from config; sum = reward."""
    terms = {
        "align": xp.where(align > self._config.align_min, align, 0.0),
        "potential": align - align_prev,
        "success": success * 1.0,
        "drop": dropped * 1.0,
    }
    return {k: v * self._config.reward_config.scales[k] for k, v in terms.items()}

  def observation(self, qpos, qvel, qfrc_actuator, align, drop_flag, xp=jnp):
    """[27] observation in the documented order (OBS_NAMES)."""
    return xp.concatenate([xp.stack([align, drop_flag * 1.0]), qpos[self.qadr], qvel[self.dadr],
                           qfrc_actuator[self.dadr], self.cube_pos_palm(qpos), self.cube_quat(qpos)])

  # --- Brax Env interface ------------------------------------------------------------------
  def reset(self, rng: jax.Array) -> State:
    """A start from `start_state`, drawn with jax.random."""
    rng, k_xy, k_yaw, k_joints = jax.random.split(rng, 4)
    u = jnp.concatenate([jax.random.uniform(k_xy, (2,)), jax.random.uniform(k_yaw, (1,)),
                         jax.random.uniform(k_joints, (len(ACTUATED_JOINTS),))])
    qpos, ctrl = self.start_state(u)
    # No mjx.forward here: mjx.step recomputes kinematics, contacts and forces from qpos/qvel,
    # and the observation below needs only qpos (actuator torques are exactly 0 at rest with
    # targets = positions). Skipping it halves the MJX compile of a training update. Run
    # mjx.forward on state.pipeline_state before reading derived fields such as xpos.
    data = mjx.make_data(self.mjx_model, impl="jax").replace(qpos=qpos, ctrl=ctrl)
    align = delta_align_quat(self.cube_quat(qpos))
    z = jnp.zeros(())
    info = {"rng": rng, contract.TARGET: jnp.asarray(self.final_target, jnp.float32),
            "ctrl_queue": jnp.broadcast_to(ctrl, (self.queue_length, ACTION_SIZE))}
    metrics = {f"reward/{k}": z for k in self._config.reward_config.scales}
    metrics.update({k: z for k in (contract.SUCCESS, contract.FINAL_SUCCESS) + self.failure_modes},
                   delta_align=align)
    obs = self.observation(qpos, data.qvel, data.qfrc_actuator, align, z)
    return State(data, obs, z, z, metrics, info)

  def step(self, state: State, action: jax.Array) -> State:
    """One control step: actuate (latency, slew), run the substeps, score, terminate."""
    data0 = state.pipeline_state
    queue, ctrl = self.actuate(state.info["ctrl_queue"], data0.ctrl, action)
    data0 = data0.replace(ctrl=ctrl)
    data = jax.lax.fori_loop(0, self._n_substeps, lambda _, d: mjx.step(self.mjx_model, d), data0)

    # A blown-up env keeps its previous (finite) state and ends its episode; the batch is safe.
    # Only the fields the next step and the observation read are selected (not the whole Data).
    unstable = self.is_unstable(data.qpos, data.qvel)
    keep = {f: jnp.where(unstable, getattr(data0, f), getattr(data, f))
            for f in ("qpos", "qvel", "act", "qacc_warmstart", "qfrc_actuator", "time")}
    data = data.replace(**keep)

    out = self.outcome(data.qpos, state.info[contract.TARGET], unstable)
    # align_prev from the pre-step physics state rather than from info, so that it is right
    # after any auto-reset wrapper (Brax's swaps pipeline_state but keeps the old info).
    align_prev = delta_align_quat(self.cube_quat(data0.qpos))
    scaled = self.reward_terms(out["align"], align_prev, out["success"], out["dropped"])
    scaled = {k: jnp.where(unstable, 0.0, v) for k, v in scaled.items()}
    reward = sum(scaled.values())
    done = (out["success"] | out["dropped"] | unstable).astype(jnp.float32)

    obs = self.observation(data.qpos, data.qvel, data.qfrc_actuator, out["align"], out["dropped"])
    flags = {contract.SUCCESS: out["success"], contract.FINAL_SUCCESS: out["final_success"],
             "dropped": out["dropped"], "unstable": unstable}
    flags = {k: v.astype(jnp.float32) for k, v in flags.items()}
    metrics = dict(state.metrics, delta_align=out["align"], **flags)
    metrics.update({f"reward/{k}": v for k, v in scaled.items()})
    info = dict(state.info, ctrl_queue=queue)
    return state.replace(pipeline_state=data, obs=obs, reward=reward, done=done,
                         metrics=metrics, info=info)
