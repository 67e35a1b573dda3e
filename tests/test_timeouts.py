"""Sorting the ends of time-outs (mhsa_clppo/experiments/timeouts.py) by the env's rules."""

import numpy as np
import pytest

from mhsa_clppo.envs import hand_cube
from mhsa_clppo.experiments import timeouts


def _state(env, quat, spin=0.0):
  """The benchmark's first start (A up, at rest on the fingers), the cube turned to `quat`
  [w, x, y, z] and spinning at `spin` rad/s about z."""
  qpos, _ = env.start_state(np.full(hand_cube.NUM_START_UNIFORMS, 0.5), xp=np)
  qpos = np.array(qpos)
  qpos[env.cube_qadr + 3:env.cube_qadr + 7] = quat
  qvel = np.zeros(env.mj_model.nv)
  qvel[env.cube_dadr + 5] = spin
  return qpos, qvel


def _about_y(deg):
  a = np.deg2rad(deg) / 2
  return np.array([np.cos(a), 0.0, np.sin(a), 0.0])


@pytest.mark.parametrize("quat,spin,kind", [
    (_about_y(-90), 0.0, "E up at rest"),
    (_about_y(-90), 10.0, "E up, moving"),
    (_about_y(-45), 0.0, "tilted at rest"),
    (_about_y(0), 0.0, "flat, not E up"),      # the start: face A up
    (_about_y(0), 3.0, "moving"),
])
def test_end_kinds_follow_the_envs_rules(quat, spin, kind):
  env = hand_cube.HandCubeFlip()
  qpos, qvel = _state(env, quat, spin)
  align = hand_cube.delta_align_quat(env.cube_quat(qpos))
  assert timeouts.end_kind(env, qpos, qvel) == kind, (kind, float(align))
  # the kinds agree with the rule that counts a held success
  at_rest_e_up = bool(env.flipped_at_rest(qpos, qvel, xp=np))
  assert at_rest_e_up == (kind == "E up at rest")


def test_a_run_sorts_every_time_out():
  import pathlib
  from mhsa_clppo.training import loading
  loaded = loading.load(pathlib.Path(__file__).resolve().parents[1] / "checkpoints" / "mhsa-cl-ppo")
  res = timeouts.run(loaded, 8, seed=0)
  assert sum(res["rates"].values()) == pytest.approx(1.0)
  assert sum(v["episodes"] for v in res["ends"].values()) == res["timeouts"]
  assert len(timeouts.table_lines(res)) == 4 + len(timeouts.KINDS)
