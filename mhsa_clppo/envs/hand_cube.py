"""UnderactuatedHandCubeFlip: flip a 2 cm cube 90 degrees (face A up -> face E up) in the palm.

The paper's task (MHSA-CL-PPO, sections 2.2 and 3) on our own 6-actuator hand (xml/hand_cube.xml),
simulated with MJX and exposed through Brax's `Env` interface so that Brax's training wrappers
(VmapWrapper, EpisodeWrapper, AutoResetWrapper) apply.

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
  [6:12]   joint velocity targets, mapped onto [-vel_limit, vel_limit] rad/s

An episode ends on success (delta_align > align_target and not dropped), on a drop, on a blown-up
simulation (counted in metrics["unstable"]), or at the time limit `episode_length` control steps,
which Brax's EpisodeWrapper applies and marks as truncation (not termination).
"""

from __future__ import annotations

import pathlib
from typing import Dict

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
from brax.envs.base import Env, State
from mujoco import mjx

XML_PATH = pathlib.Path(__file__).resolve().parents[2] / "xml" / "hand_cube.xml"

ACTUATED_JOINTS = ("thumb_rot", "thumb_flex", "index_prox", "middle_prox", "ring_prox",
                   "little_prox")
# Dependent (coupled) joints and their ratio to the actuated joint; must match <equality>.
COUPLED_JOINTS = {"thumb_mid": ("thumb_flex", 1.00), "thumb_dist": ("thumb_flex", 1.13),
                  "index_dist": ("index_prox", 1.13), "middle_dist": ("middle_prox", 1.13),
                  "ring_dist": ("ring_prox", 1.08), "little_dist": ("little_prox", 1.15)}
OBS_NAMES = (["delta_align", "drop_flag"]
             + [f"q_{j}" for j in ACTUATED_JOINTS] + [f"qd_{j}" for j in ACTUATED_JOINTS]
             + [f"tau_{j}" for j in ACTUATED_JOINTS]
             + ["cube_x", "cube_y", "cube_z", "cube_qw", "cube_qx", "cube_qy", "cube_qz"])
OBS_SIZE = 27
ACTION_SIZE = 12
# Face E is the cube's local +x face (see the XML). A is +z.
FACE_E_LOCAL = (1.0, 0.0, 0.0)


def default_config() -> ml_collections.ConfigDict:
  """The env's settings; change them with dotted overrides, e.g. {"reward_config.scales.drop": -5}."""
  c = ml_collections.ConfigDict()
  c.ctrl_dt = 0.02          # control step, s (50 Hz); the paper's flips take 20-45 steps
  c.sim_dt = 0.005          # physics step, s: 4 substeps per control step
  c.episode_length = 100    # time limit in control steps (2 s), applied by EpisodeWrapper
  c.vel_limit = 2.0         # rad/s for action[6:]; RH56-class fingers close fully in ~0.8 s
  c.align_target = 0.9      # success threshold when the trainer sets none (final criterion)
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


def delta_align(xmat_cube: jax.Array) -> jax.Array:
  """0.5 * (n_E . [0,0,1] + 1) from the cube's rotation matrix [..., 3, 3]."""
  n_e = xmat_cube @ jnp.asarray(FACE_E_LOCAL)
  return 0.5 * (n_e[..., 2] + 1.0)


def delta_align_quat(quat: jax.Array) -> jax.Array:
  """The same from the cube's (w, x, y, z) quaternion [..., 4]: z-row of R times local +x."""
  w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
  n = w * w + x * x + y * y + z * z
  return 0.5 * (2.0 * (x * z - w * y) / n + 1.0)


class HandCubeFlip(Env):
  """MJX hand-cube flip in Brax's `Env` interface. One instance; vmap it for batches."""

  def __init__(self, config: ml_collections.ConfigDict | None = None):
    self._config = config if config is not None else default_config()
    c = self._config
    n_sub = round(c.ctrl_dt / c.sim_dt)
    if n_sub < 1 or abs(n_sub * c.sim_dt - c.ctrl_dt) > 1e-9:
      raise ValueError(f"ctrl_dt {c.ctrl_dt} must be a whole multiple of sim_dt {c.sim_dt}")
    self._n_substeps = n_sub
    self.mj_model = mujoco.MjModel.from_xml_path(str(XML_PATH))
    self.mj_model.opt.timestep = c.sim_dt
    self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
    m = self.mj_model
    jid = [m.joint(j).id for j in ACTUATED_JOINTS]
    self._qadr = jnp.array([m.jnt_qposadr[j] for j in jid])
    self._dadr = jnp.array([m.jnt_dofadr[j] for j in jid])
    self._jnt_lo = jnp.array([m.jnt_range[j][0] for j in jid])
    self._jnt_hi = jnp.array([m.jnt_range[j][1] for j in jid])
    self._coupled_q = jnp.array([m.jnt_qposadr[m.joint(k).id] for k in COUPLED_JOINTS])
    self._coupled_src = jnp.array([ACTUATED_JOINTS.index(v[0]) for v in COUPLED_JOINTS.values()])
    self._coupled_ratio = jnp.array([v[1] for v in COUPLED_JOINTS.values()])
    self._cube_body = m.body("cube").id
    self._cube_qadr = m.jnt_qposadr[m.joint("cube").id]
    # The palm is fixed to the world: its frame is a constant, read once on the host.
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    self._palm_pos = jnp.array(d.site_xpos[m.site("palm_center").id])
    self._palm_rot = jnp.array(d.site_xmat[m.site("palm_center").id].reshape(3, 3))
    self._init_q = jnp.array(m.qpos0)

  # --- Brax Env interface -------------------------------------------------------------------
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

  def reset(self, rng: jax.Array) -> State:
    """Cube face A up at a slightly random pose in the palm, fingers slightly random."""
    c = self._config
    rng, k_xy, k_yaw, k_f = jax.random.split(rng, 4)
    xy_noise = jnp.asarray(c.init.cube_xy_noise)
    xy = jnp.asarray(c.init.cube_pos[:2]) + jax.random.uniform(k_xy, (2,), minval=-1, maxval=1) * xy_noise
    yaw = jax.random.uniform(k_yaw, (), minval=-1, maxval=1) * c.init.cube_yaw_noise
    quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
    q_act = jax.random.uniform(k_f, (6,), minval=0.0, maxval=c.init.finger_noise)
    qpos = self._init_q.at[self._qadr].set(q_act)
    qpos = qpos.at[self._coupled_q].set(q_act[self._coupled_src] * self._coupled_ratio)
    # 0.3 mm above the resting height so that the first contact is gentle, not penetrating.
    cube_pos = jnp.concatenate([xy, jnp.array([c.init.cube_pos[2] + 3e-4])])
    qpos = qpos.at[self._cube_qadr:self._cube_qadr + 3].set(cube_pos)
    qpos = qpos.at[self._cube_qadr + 3:self._cube_qadr + 7].set(quat)
    ctrl = jnp.concatenate([q_act, jnp.zeros(6)])
    # No mjx.forward here: mjx.step recomputes kinematics, contacts and forces from qpos/qvel,
    # and the observation below needs only qpos (actuator torques are exactly 0 at rest with
    # targets = positions). Skipping it halves the MJX compile of a training update. Run
    # mjx.forward on state.pipeline_state before reading derived fields such as xpos.
    data = mjx.make_data(self.mjx_model, impl="jax").replace(qpos=qpos, ctrl=ctrl)

    align = delta_align_quat(quat)
    info = {"rng": rng, "align_target": jnp.asarray(c.align_target, jnp.float32),
            "success": jnp.zeros(()), "dropped": jnp.zeros(()), "unstable": jnp.zeros(())}
    metrics = {f"reward/{k}": jnp.zeros(()) for k in c.reward_config.scales}
    metrics.update(delta_align=align, success=jnp.zeros(()), dropped=jnp.zeros(()),
                   unstable=jnp.zeros(()))
    obs = self._obs(data, align, jnp.zeros(()))
    return State(data, obs, jnp.zeros(()), jnp.zeros(()), metrics, info)

  def step(self, state: State, action: jax.Array) -> State:
    """One control step: map the action to [q*, qdot*], run the substeps, score, terminate."""
    c = self._config
    a = jnp.clip(action, -1.0, 1.0)
    q_tgt = self._jnt_lo + 0.5 * (a[:6] + 1.0) * (self._jnt_hi - self._jnt_lo)
    ctrl = jnp.concatenate([q_tgt, a[6:] * c.vel_limit])
    data0 = state.pipeline_state.replace(ctrl=ctrl)
    data = jax.lax.fori_loop(0, self._n_substeps, lambda _, d: mjx.step(self.mjx_model, d), data0)

    # A blown-up env keeps its previous (finite) state and ends its episode; the batch is safe.
    unstable = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
                 & (jnp.max(jnp.abs(data.qvel)) < c.unstable_qvel))
    data = jax.tree.map(lambda new, old: jnp.where(unstable, old, new), data, data0)

    # From qpos, not xmat: after mjx.step, xmat still holds the last substep's start pose.
    align = delta_align_quat(self._cube_quat(data))
    cube_pos = self._cube_pos_palm(data)
    dropped = ((cube_pos[2] < c.drop.min_z) | (jnp.linalg.norm(cube_pos[:2]) > c.drop.max_dist)) & ~unstable
    success = (align > state.info["align_target"]) & ~dropped & ~unstable

    # align_prev comes from the pre-step physics state rather than from info, so that it is right
    # after any auto-reset wrapper (Brax's swaps pipeline_state but keeps the old info).
    align_prev = delta_align_quat(self._cube_quat(data0))
    scaled = self.reward_terms(align, align_prev, success, dropped)
    scaled = jax.tree.map(lambda t: jnp.where(unstable, 0.0, t), scaled)
    reward = sum(scaled.values())
    done = (success | dropped | unstable).astype(jnp.float32)

    obs = self._obs(data, align, dropped.astype(jnp.float32))
    info = dict(state.info, success=success.astype(jnp.float32),
                dropped=dropped.astype(jnp.float32), unstable=unstable.astype(jnp.float32))
    metrics = dict(state.metrics, delta_align=align, success=info["success"],
                   dropped=info["dropped"], unstable=info["unstable"])
    metrics.update({f"reward/{k}": v for k, v in scaled.items()})
    return state.replace(pipeline_state=data, obs=obs, reward=reward, done=done,
                         metrics=metrics, info=info)

  # --- pieces -------------------------------------------------------------------------------
  def reward_terms(self, align, align_prev, success, dropped) -> Dict[str, jax.Array]:
    """The paper's reward terms (section 2.2), each times its scale from config; sum = reward."""
    terms = {
        "align": jnp.where(align > self._config.align_min, align, 0.0),
        "potential": align - align_prev,
        "success": jnp.asarray(success, jnp.float32),
        "drop": jnp.asarray(dropped, jnp.float32),
    }
    return {k: v * self._config.reward_config.scales[k] for k, v in terms.items()}

  def _cube_pos_palm(self, data: mjx.Data) -> jax.Array:
    return self._palm_rot.T @ (data.qpos[self._cube_qadr:self._cube_qadr + 3] - self._palm_pos)

  def _cube_quat(self, data: mjx.Data) -> jax.Array:
    return data.qpos[self._cube_qadr + 3:self._cube_qadr + 7]

  def _obs(self, data: mjx.Data, align: jax.Array, drop_flag: jax.Array) -> jax.Array:
    """[27] observation in the documented order."""
    q = data.qpos[self._qadr]
    qd = data.qvel[self._dadr]
    tau = data.qfrc_actuator[self._dadr]
    return jnp.concatenate([align[None], drop_flag[None], q, qd, tau,
                            self._cube_pos_palm(data), self._cube_quat(data)])

