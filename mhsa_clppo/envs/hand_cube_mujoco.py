"""The hand-cube flip stepped with plain MuJoCo (C, CPU, float64) instead of MJX.

`HandCubeMujoco` runs the same task on `mujoco.MjData`: the model, sim_dt / substeps, the start
distribution, domain randomisation, actuation (latency, slew), observation (and its noise),
termination and reward all come from the MJX env's own rule methods (`HandCubeFlip.start_state`,
`.sample_dr`, `.model_fields`, `.actuate`, `.outcome`, ...) called with numpy; nothing is
restated here. Uses: evaluation's `--backend mujoco` cross-check, the renderer, the
constant-action / scripted baselines and the ONNX runner (no JAX computation involved).

Start states either come from numpy draws (`reset`) or from given qpos/ctrl/physics parameters
(`start`), e.g. an MJX reset's, so that the two simulators can be compared episode by episode.

Differences that remain are the simulators' own: MJX's contact generation (e.g. box-box gives MJX
at most 4 contacts, MuJoCo up to 8), solver details and float32 vs float64. MuJoCo may also reset
an MjData itself when its accelerations blow up (warning BADQACC); that counts as a blow-up
here, like a non-finite or too fast state in the MJX env.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any, Dict, Optional, Tuple

import mujoco
import numpy as np

from mhsa_clppo.envs import hand_cube


@dataclasses.dataclass
class Episode:
  """One episode's simulator state: its model (randomised or the env's), data, actuation queue
  [L, 12], physics parameters, the generator of its observation noise, its last observation
  [env.observation_size] (the MJX env's state.obs: the frames the next one keeps) and the
  held-success counters [2] (the MJX env's info["hold"])."""
  model: mujoco.MjModel
  data: mujoco.MjData
  queue: np.ndarray
  dr: Dict[str, Any]
  rng: np.random.Generator
  obs: np.ndarray
  hold: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2, np.int32))

  def copy(self) -> "Episode":
    """An independent copy (shared model), to run on from the same state in two ways."""
    return Episode(self.model, copy.deepcopy(self.data), self.queue.copy(), self.dr,
                   copy.deepcopy(self.rng), self.obs.copy(), self.hold.copy())


class HandCubeMujoco:
  """One plain-MuJoCo simulator for many episodes; `env` (HandCubeFlip) decides every rule."""
  physics = "mujoco"   # the env contract's name for this backend (float64, on the CPU)

  def __init__(self, env: Optional[hand_cube.HandCubeFlip] = None, config=None):
    self.env = env if env is not None else hand_cube.HandCubeFlip(config)
    self.config = self.env.config
    self.model = self.env.mj_model   # the env's own MjModel (same XML and timestep)

  def _model(self, dr: Dict[str, Any]) -> mujoco.MjModel:
    if not self.config.randomize.enabled:
      return self.model
    m = copy.copy(self.model)
    for field, value in self.env.model_fields(dr, xp=np).items():
      getattr(m, field)[...] = value
    # And the constants MuJoCo's compiler derives from masses and sizes, as MuJoCo recomputes
    # them. Plain MuJoCo takes a free body's mass-matrix diagonal from dof_M0 (MJX computes it
    # from body_mass / body_inertia): without this a lighter cube kept the nominal inertia.
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return m

  def start(self, qpos: np.ndarray, ctrl: np.ndarray, dr: Optional[Dict[str, Any]] = None,
            rng: Optional[np.random.Generator] = None) -> Tuple[Episode, np.ndarray]:
    """An episode at rest at `qpos` with `ctrl` and physics parameters `dr` (default the
    nominal ones; e.g. an MJX reset's info["dr"]) and its observation."""
    dr = self.env.nominal_dr(xp=np) if dr is None else dr
    dr = {k: np.asarray(v) for k, v in dr.items()}
    rng = np.random.default_rng(0) if rng is None else rng
    model = self._model(dr)
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    d.ctrl[:] = ctrl
    queue = np.broadcast_to(np.asarray(ctrl, np.float64), (self.env.queue_length, len(ctrl))).copy()
    # Like the env's reset: no forward pass, so qfrc_actuator is 0 (exact at rest, ctrl = q).
    frame = self.env.observation(d.qpos, d.qvel, d.qfrc_actuator, np.float64(0.0),
                                 rng.standard_normal(hand_cube.OBS_SIZE), xp=np)
    obs = self.env.stack_frames(frame, xp=np)
    return Episode(model, d, queue, dr, rng, obs.copy()), obs

  def reset(self, rng: np.random.Generator) -> Tuple[Episode, np.ndarray]:
    """A start and physics parameters drawn with numpy from the env's distributions."""
    dr = self.env.sample_dr(rng.random(len(hand_cube.DR_NAMES)), xp=np)
    qpos, ctrl = self.env.start_state(rng.random(hand_cube.NUM_START_UNIFORMS), xp=np,
                                      cube_edge=dr["cube_edge"])
    return self.start(qpos, ctrl, dr, rng)

  def step(self, ep: Episode, action: np.ndarray, target: Optional[float] = None
           ) -> Tuple[np.ndarray, float, bool, Dict[str, float]]:
    """One control step in place: (obs [env.observation_size], reward, terminated, info) as the
    env's step.

    info: align, align_prev, success, final_success, aligned, dropped, unstable (floats 0/1 but
    align)
    and reward/<term>. target defaults to the env's final criterion.
    """
    env, d = self.env, ep.data
    target = env.final_target if target is None else target
    ep.queue, ctrl = env.actuate(ep.queue, d.ctrl.copy(), np.asarray(action, np.float64),
                                 int(ep.dr["latency"]), xp=np)
    d.ctrl[:] = ctrl
    saved = (d.qpos.copy(), d.qvel.copy(), d.qfrc_actuator.copy(), d.act.copy(), d.time)
    align_prev = hand_cube.delta_align_quat(env.cube_quat(saved[0]))
    bad0 = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
    for _ in range(env.n_substeps):
      mujoco.mj_step(ep.model, d)
    unstable = np.bool_(env.is_unstable(d.qpos, d.qvel, xp=np)
                        | (d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > bad0))
    if unstable:  # the env keeps the pre-step state of a blown-up sim
      d.qpos[:], d.qvel[:], d.qfrc_actuator[:], d.act[:], d.time = saved
    out = env.outcome(d.qpos, d.qvel, target, unstable, ep.hold, xp=np)
    ep.hold = out["hold"]
    terms = env.reward_terms(out["align"], align_prev, out["success"], out["dropped"], out["held"],
                             out["held_final"], xp=np)
    reward = 0.0 if unstable else float(sum(terms.values()))
    info = dict(align=float(out["align"]), align_prev=float(align_prev),
                success=float(out["success"]), final_success=float(out["final_success"]),
                aligned=float(out["aligned"]), dropped=float(out["dropped"]), unstable=float(unstable),
                **{f"reward/{k}": 0.0 if unstable else float(v) for k, v in terms.items()})
    noise = ep.rng.standard_normal(hand_cube.OBS_SIZE) if env.has_obs_noise else None
    frame = env.observation(d.qpos, d.qvel, d.qfrc_actuator, out["dropped"], noise, xp=np)
    obs = env.stack_frames(frame, ep.obs, xp=np)
    ep.obs = obs.copy()
    return obs, reward, bool(out["success"] | out["dropped"] | unstable), info
