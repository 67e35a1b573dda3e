"""The hand-cube flip stepped with plain MuJoCo (C, CPU) instead of MJX: a cross-check of the env.

`HandCubeMujoco` mirrors `mhsa_clppo.envs.hand_cube.HandCubeFlip.step` on an `mujoco.MjData`:
the same XML (`hand_cube.XML_PATH`), the same sim_dt / substeps, action mapping, observation
layout, drop / success / blow-up tests and reward terms, all read from the env's config and
module constants rather than copied. Start states come from the MJX env's own `reset` (its
qpos and ctrl), so an episode index gives the same start on both simulators and the two can
be compared episode by episode; everything after the start is MuJoCo's.

Differences that remain are the simulators' own: MJX's Newton solver, contact generation
(e.g. box-box gives MJX at most 4 contacts, MuJoCo up to 8) and float32 vs float64.
MuJoCo may also reset an MjData itself when its accelerations blow up (warning BADQACC); that
counts as a blow-up here, like a non-finite or too fast state in the MJX env.
"""

from __future__ import annotations

from typing import Dict, Tuple

import mujoco
import numpy as np

from mhsa_clppo.envs import hand_cube


def delta_align_quat(quat: np.ndarray) -> np.ndarray:
  """0.5 * (n_E . z + 1) from (w, x, y, z) quaternions [..., 4] (numpy; the env's formula)."""
  w, x, y, z = (quat[..., i] for i in range(4))
  n = w * w + x * x + y * y + z * z
  e = np.asarray(hand_cube.FACE_E_LOCAL)
  # z-row of the rotation matrix times the local face normal
  row = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1) / n[..., None]
  return 0.5 * (row @ e + 1.0)


class HandCubeMujoco:
  """One simulator for many MjData (one per episode); the env's config decides everything."""

  def __init__(self, config=None):
    c = config if config is not None else hand_cube.default_config()
    self.config = c
    self.n_substeps = round(c.ctrl_dt / c.sim_dt)
    if self.n_substeps < 1 or abs(self.n_substeps * c.sim_dt - c.ctrl_dt) > 1e-9:
      raise ValueError(f"ctrl_dt {c.ctrl_dt} must be a whole multiple of sim_dt {c.sim_dt}")
    m = mujoco.MjModel.from_xml_path(str(hand_cube.XML_PATH))
    m.opt.timestep = c.sim_dt
    self.model = m
    jid = [m.joint(j).id for j in hand_cube.ACTUATED_JOINTS]
    self.qadr = np.array([m.jnt_qposadr[j] for j in jid])
    self.dadr = np.array([m.jnt_dofadr[j] for j in jid])
    self.lo = np.array([m.jnt_range[j][0] for j in jid])
    self.hi = np.array([m.jnt_range[j][1] for j in jid])
    self.cube_qadr = int(m.jnt_qposadr[m.joint("cube").id])
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    self.palm_pos = d.site_xpos[m.site("palm_center").id].copy()
    self.palm_rot = d.site_xmat[m.site("palm_center").id].reshape(3, 3).copy()

  # --- pieces, as in the env -------------------------------------------------------------------
  def cube_quat(self, d: mujoco.MjData) -> np.ndarray:
    return d.qpos[self.cube_qadr + 3:self.cube_qadr + 7].copy()

  def cube_pos_palm(self, d: mujoco.MjData) -> np.ndarray:
    return self.palm_rot.T @ (d.qpos[self.cube_qadr:self.cube_qadr + 3] - self.palm_pos)

  def obs(self, d: mujoco.MjData, align: float, drop_flag: float) -> np.ndarray:
    """[27] observation in hand_cube's documented order (OBS_NAMES)."""
    return np.concatenate([[align, drop_flag], d.qpos[self.qadr], d.qvel[self.dadr],
                           d.qfrc_actuator[self.dadr], self.cube_pos_palm(d), self.cube_quat(d)])

  def ctrl(self, action: np.ndarray) -> np.ndarray:
    """Action [12] in [-1, 1] -> ctrl [q* (joint ranges), qdot* (+-vel_limit)]."""
    a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    q_tgt = self.lo + 0.5 * (a[:6] + 1.0) * (self.hi - self.lo)
    return np.concatenate([q_tgt, a[6:] * self.config.vel_limit])

  # --- episode -------------------------------------------------------------------------------
  def start(self, qpos: np.ndarray, ctrl: np.ndarray) -> Tuple[mujoco.MjData, np.ndarray]:
    """An MjData at rest at `qpos` with `ctrl` (from the MJX env's reset) and its observation."""
    d = mujoco.MjData(self.model)
    d.qpos[:] = qpos
    d.ctrl[:] = ctrl
    # Like the env's reset: no forward pass, so qfrc_actuator is 0 (exact at rest, ctrl = q).
    return d, self.obs(d, float(delta_align_quat(self.cube_quat(d))), 0.0)

  def step(self, d: mujoco.MjData, action: np.ndarray, align_target: float
           ) -> Tuple[np.ndarray, Dict[str, float]]:
    """One control step in place on `d`: returns the observation and the step's flags/terms.

    flags: align, align_prev, success, dropped, unstable (floats 0/1), as in the env's step.
    """
    c = self.config
    d.ctrl[:] = self.ctrl(action)
    saved = (d.qpos.copy(), d.qvel.copy(), d.qfrc_actuator.copy(), d.act.copy(), d.time)
    align_prev = float(delta_align_quat(saved[0][self.cube_qadr + 3:self.cube_qadr + 7]))
    bad0 = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
    for _ in range(self.n_substeps):
      mujoco.mj_step(self.model, d)
    unstable = (not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
                     and np.max(np.abs(d.qvel)) < c.unstable_qvel)
                or d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > bad0)
    if unstable:  # the env keeps the pre-step state of a blown-up sim
      d.qpos[:], d.qvel[:], d.qfrc_actuator[:], d.act[:], d.time = saved
    align = float(delta_align_quat(self.cube_quat(d)))
    pos = self.cube_pos_palm(d)
    dropped = bool(pos[2] < c.drop.min_z or np.linalg.norm(pos[:2]) > c.drop.max_dist) and not unstable
    success = align > align_target and not dropped and not unstable
    flags = dict(align=align, align_prev=align_prev, success=float(success),
                 dropped=float(dropped), unstable=float(unstable))
    return self.obs(d, align, float(dropped)), flags
