"""The hand-cube flip stepped with plain MuJoCo (C, CPU, float64) instead of MJX.

`HandCubeMujoco` runs the same task on `mujoco.MjData`: the model, sim_dt / substeps, the start
distribution, actuation (latency, slew), observation, termination and reward all come from the
MJX env's own rule methods (`HandCubeFlip.start_state`, `.actuate`, `.outcome`, ...) called with
numpy; nothing is restated here. Uses: evaluation's `--backend mujoco` cross-check, the renderer,
the constant-action / scripted baselines and the ONNX runner (no JAX computation involved).

Start states either come from numpy uniforms (`reset`) or from given qpos/ctrl (`start`), e.g. an
MJX reset's, so that the two simulators can be compared episode by episode.

Differences that remain are the simulators' own: MJX's contact generation (e.g. box-box gives MJX
at most 4 contacts, MuJoCo up to 8), solver details and float32 vs float64. MuJoCo may also reset
an MjData itself when its accelerations blow up (warning BADQACC); that counts as a blow-up
here, like a non-finite or too fast state in the MJX env.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Optional, Tuple

import mujoco
import numpy as np

from mhsa_clppo.envs import hand_cube


@dataclasses.dataclass
class Episode:
  """One episode's simulator state: the MjData and the actuation queue [L, 12]."""
  data: mujoco.MjData
  queue: np.ndarray


class HandCubeMujoco:
  """One plain-MuJoCo simulator for many episodes; `env` (HandCubeFlip) decides every rule."""

  def __init__(self, env: Optional[hand_cube.HandCubeFlip] = None, config=None):
    self.env = env if env is not None else hand_cube.HandCubeFlip(config)
    self.config = self.env.config
    self.model = self.env.mj_model   # the env's own MjModel (same XML and timestep)

  def start(self, qpos: np.ndarray, ctrl: np.ndarray) -> Tuple[Episode, np.ndarray]:
    """An episode at rest at `qpos` with `ctrl` (e.g. an MJX reset's) and its observation."""
    d = mujoco.MjData(self.model)
    d.qpos[:] = qpos
    d.ctrl[:] = ctrl
    queue = np.broadcast_to(np.asarray(ctrl, np.float64), (self.env.queue_length, len(ctrl))).copy()
    align = hand_cube.delta_align_quat(self.env.cube_quat(d.qpos))
    # Like the env's reset: no forward pass, so qfrc_actuator is 0 (exact at rest, ctrl = q).
    return Episode(d, queue), self.env.observation(d.qpos, d.qvel, d.qfrc_actuator, align, 0.0, xp=np)

  def reset(self, rng: np.random.Generator) -> Tuple[Episode, np.ndarray]:
    """A start drawn with numpy from the env's start distribution."""
    qpos, ctrl = self.env.start_state(rng.random(hand_cube.NUM_START_UNIFORMS), xp=np)
    return self.start(qpos, ctrl)

  def step(self, ep: Episode, action: np.ndarray, target: Optional[float] = None
           ) -> Tuple[np.ndarray, float, bool, Dict[str, float]]:
    """One control step in place: (obs [27], reward, terminated, info) as the env's step.

    info: align, align_prev, success, final_success, dropped, unstable (floats 0/1 but align)
    and reward/<term>. target defaults to the env's final criterion.
    """
    env, d = self.env, ep.data
    target = env.final_target if target is None else target
    ep.queue, ctrl = env.actuate(ep.queue, d.ctrl.copy(), np.asarray(action, np.float64), xp=np)
    d.ctrl[:] = ctrl
    saved = (d.qpos.copy(), d.qvel.copy(), d.qfrc_actuator.copy(), d.act.copy(), d.time)
    align_prev = hand_cube.delta_align_quat(env.cube_quat(saved[0]))
    bad0 = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
    for _ in range(env.n_substeps):
      mujoco.mj_step(self.model, d)
    unstable = np.bool_(env.is_unstable(d.qpos, d.qvel, xp=np)
                        | (d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > bad0))
    if unstable:  # the env keeps the pre-step state of a blown-up sim
      d.qpos[:], d.qvel[:], d.qfrc_actuator[:], d.act[:], d.time = saved
    out = env.outcome(d.qpos, target, unstable, xp=np)
    terms = env.reward_terms(out["align"], align_prev, out["success"], out["dropped"], xp=np)
    reward = 0.0 if unstable else float(sum(terms.values()))
    info = dict(align=float(out["align"]), align_prev=float(align_prev),
                success=float(out["success"]), final_success=float(out["final_success"]),
                dropped=float(out["dropped"]), unstable=float(unstable),
                **{f"reward/{k}": 0.0 if unstable else float(v) for k, v in terms.items()})
    obs = env.observation(d.qpos, d.qvel, d.qfrc_actuator, out["align"], out["dropped"], xp=np)
    return obs, reward, bool(out["success"] | out["dropped"] | unstable), info
