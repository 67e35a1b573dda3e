"""Tests of the MJX hand-cube flip env (mhsa_clppo/envs/hand_cube.py) on the first hand
(xml/hand_cube.xml, UnderactuatedHandCubeFlipLegacy); tests/test_task.py covers the RH56DFX variants.

Compiling the env is the cost here (~20 s per jitted function on a 2-core CPU), so every test
shares three compiled functions from module-scoped fixtures: `sim.reset` = jit(vmap(reset)),
`sim.step` = jit(vmap(step)), both on a batch of B envs, and one jitted step of the env under
Brax's training wrappers. Keep new tests on these (same batch size, same dtypes).
"""

from __future__ import annotations

import collections
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

from mhsa_clppo import envs, scripted
from mhsa_clppo.envs import contract, hand_cube

ENV_NAME = "UnderactuatedHandCubeFlipLegacy"   # the first hand: these tests pin its physics
B = 16                     # batch size of every compiled call below
CUBE_Q = slice(-7, None)   # the cube's free joint is the last joint in qpos
CUBE_POS, CUBE_QUAT = slice(-7, -4), slice(-4, None)
TERMS = ("align", "potential", "success", "drop", "hold", "hold_final")


# --- shared compiled functions --------------------------------------------------------------
def _jitted(env) -> types.SimpleNamespace:
  """jit(vmap(reset)) and jit(vmap(step)) of `env`, each counting its traces in `sim.traces`."""
  traces = collections.Counter()

  def reset(keys):
    traces["reset"] += 1
    return jax.vmap(env.reset)(keys)

  def step(state, action):
    traces["step"] += 1
    return jax.vmap(env.step)(state, action)

  return types.SimpleNamespace(env=env, reset=jax.jit(reset), step=jax.jit(step), traces=traces)


@pytest.fixture(scope="module")
def sim():
  return _jitted(envs.load(ENV_NAME))


@pytest.fixture(scope="module")
def state0(sim):
  """A batch of B reset states (seeded)."""
  return sim.reset(jax.random.split(jax.random.PRNGKey(0), B))


@pytest.fixture(scope="module")
def joint_range(sim):
  """(lo, hi) of the 6 actuated joints, from the XML."""
  return sim.env.jnt_lo, sim.env.jnt_hi


_ENV = envs.load(ENV_NAME)   # for the scripted actions' mapping (no compile)


def _hold(state, joint_range):
  """[B, 12] action holding each env's actuated joints where they are (velocity target 0)."""
  return scripted.hold_action(state.obs[:, 2:8], _ENV)


def _flip(t, rate=scripted.DEFAULT_RATE):
  return jnp.broadcast_to(scripted.flip_action(t, _ENV, rate=rate), (B, hand_cube.ACTION_SIZE))


def _with_qpos(state, env_idx, sl, values):
  """`state` with qpos[env_idx, sl] = values (the rest of the physics state untouched)."""
  ps = state.pipeline_state
  return state.replace(pipeline_state=ps.replace(qpos=ps.qpos.at[env_idx, sl].set(values)))


def _with_target(state, target):
  return state.replace(info={**state.info, contract.TARGET: target})


def _check_reward_sum(state):
  """metrics["reward/<term>"] are exactly the env's terms and add up to the reward."""
  keys = {k for k in state.metrics if k.startswith("reward/")}
  assert keys == {f"reward/{t}" for t in TERMS}
  total = sum(np.asarray(state.metrics[f"reward/{t}"]) for t in TERMS)
  np.testing.assert_allclose(total, np.asarray(state.reward), rtol=1e-6, atol=1e-6)


def _quat_angle_deg(q1, q2):
  dot = np.clip(np.abs(np.sum(q1 * q2, axis=-1)), 0.0, 1.0)
  return np.degrees(2.0 * np.arccos(dot))


# --- registry, sizes ------------------------------------------------------------------------
# Each env but ENV_NAME is a compile of its own (~1 min here): those are in the slow tier.
@pytest.mark.parametrize("name", [n if n == ENV_NAME else pytest.param(n, marks=pytest.mark.slow)
                                  for n in envs.ALL_ENVS])
def test_registered_env_resets_and_steps_a_batch(name, sim):
  s = sim if name == ENV_NAME else _jitted(envs.load(name))
  state = s.reset(jax.random.split(jax.random.PRNGKey(1), B))
  assert state.obs.shape == (B, s.env.observation_size)
  assert np.isfinite(np.asarray(state.obs)).all()
  for i in range(3):
    action = jax.random.uniform(jax.random.PRNGKey(10 + i), (B, s.env.action_size), minval=-1,
                                maxval=1)
    state = s.step(state, action)
    assert state.obs.shape == (B, s.env.observation_size) and state.reward.shape == (B,)
    assert np.isfinite(np.asarray(state.obs)).all()
    assert np.isfinite(np.asarray(state.reward)).all()
    assert set(np.unique(np.asarray(state.done))) <= {0.0, 1.0}
    _check_reward_sum(state)


def test_obs_and_action_sizes(sim, state0):
  env = sim.env
  assert env.observation_size == hand_cube.OBS_SIZE == len(hand_cube.OBS_NAMES) == 27
  assert env.action_size == hand_cube.ACTION_SIZE == env.mj_model.nu == 12
  assert state0.obs.shape == (B, 27)
  assert env.backend == "mjx" and env.dt == pytest.approx(0.02)


# --- delta_align ----------------------------------------------------------------------------
def _rot_y(angle):
  c, s = np.cos(angle), np.sin(angle)
  return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(angle):
  c, s = np.cos(angle), np.sin(angle)
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _quat(mat):
  q = np.zeros(4)
  mujoco.mju_mat2Quat(q, np.asarray(mat, np.float64).reshape(9))
  return q


def test_delta_align_on_rotation_matrices():
  da = lambda r: float(hand_cube.delta_align_quat(jnp.asarray(_quat(r), jnp.float32)))
  assert da(np.eye(3)) == pytest.approx(0.5, abs=1e-6)             # start: E horizontal
  assert da(_rot_z(0.7)) == pytest.approx(0.5, abs=1e-6)           # yaw keeps E horizontal
  assert da(_rot_y(-np.pi / 2)) == pytest.approx(1.0, abs=1e-6)    # local +x (E) -> world +z
  assert da(_rot_y(np.pi / 2)) == pytest.approx(0.0, abs=1e-6)     # E down
  assert da(_rot_y(-np.pi / 4)) == pytest.approx(0.5 * (np.sin(np.pi / 4) + 1), abs=1e-6)
  batch = hand_cube.delta_align_quat(np.stack([_quat(np.eye(3)), _quat(_rot_y(-np.pi / 2))]))
  np.testing.assert_allclose(batch, [0.5, 1.0], atol=1e-6)    # numpy in, numpy out


def test_delta_align_from_quaternion_matches_rotation_matrix():
  quats = np.random.default_rng(0).normal(size=(32, 4))
  quats /= np.linalg.norm(quats, axis=1, keepdims=True)
  mats = np.zeros((32, 9))
  for i, q in enumerate(quats):
    mujoco.mju_quat2Mat(mats[i], q)
  e_world = mats.reshape(32, 3, 3) @ np.asarray(hand_cube.FACE_E_LOCAL)   # face E's normal
  np.testing.assert_allclose(
      np.asarray(hand_cube.delta_align_quat(jnp.asarray(quats, jnp.float32))),
      0.5 * (e_world[:, 2] + 1.0), atol=1e-5)
  e_up = jnp.array([np.cos(-np.pi / 4), 0.0, np.sin(-np.pi / 4), 0.0])   # -90 deg about y
  assert float(hand_cube.delta_align_quat(e_up)) == pytest.approx(1.0, abs=1e-6)
  assert float(hand_cube.delta_align_quat(jnp.array([1.0, 0, 0, 0]))) == pytest.approx(0.5)


def test_delta_align_in_env_at_reset_and_with_face_e_up(sim, state0, joint_range):
  np.testing.assert_allclose(np.asarray(state0.obs[:, 0]), 0.5, atol=1e-4)
  np.testing.assert_allclose(np.asarray(state0.metrics["delta_align"]), 0.5, atol=1e-4)
  # Turn env 0's cube by -90 degrees about y (face E up), same centre: a 2 cm cube in the same
  # place, so no new contact; one 20 ms control step later it is still E up.
  half = -np.pi / 4
  state = _with_qpos(state0, 0, CUBE_QUAT, jnp.array([np.cos(half), 0.0, np.sin(half), 0.0]))
  nxt = sim.step(state, _hold(state, joint_range))
  assert float(nxt.obs[0, 0]) > 0.99 and float(nxt.metrics["delta_align"][0]) > 0.99
  # The others settle onto fingers flexed up to 0.05 rad at reset: tilted by a degree or two.
  np.testing.assert_allclose(np.asarray(nxt.obs[1:, 0]), 0.5, atol=0.02)
  # Past the criterion at this step (the paper's rule), but success must hold for hold_steps.
  assert float(nxt.metrics["aligned"][0]) == 1.0 and not np.asarray(nxt.metrics["aligned"][1:]).any()
  assert float(nxt.metrics["success"][0]) == 0.0 and float(nxt.done[0]) == 0.0


# --- held success ---------------------------------------------------------------------------
E_UP = jnp.array([np.cos(-np.pi / 4), 0.0, np.sin(-np.pi / 4), 0.0])   # -90 deg about y


def _with_qvel(state, env_idx, sl, values):
  ps = state.pipeline_state
  return state.replace(pipeline_state=ps.replace(qvel=ps.qvel.at[env_idx, sl].set(values)))


@pytest.fixture(scope="module")
def e_up_at_rest(sim, state0, joint_range):
  """Env 0's cube turned E up where it lay and left to settle (15 steps, hand held): a cube lying
  still E up, its hold counters set back to 0."""
  state = _with_qpos(state0, 0, CUBE_QUAT, E_UP)
  action = _hold(state0, joint_range)
  for _ in range(15):
    state = sim.step(state, action)
  return state.replace(info={**state.info, "hold": jnp.zeros_like(state.info["hold"])})


def test_cube_placed_e_up_at_rest_succeeds_after_exactly_hold_steps(sim, e_up_at_rest, state0,
                                                                     joint_range):
  n = sim.env.hold_steps
  assert n == 10
  state = e_up_at_rest
  assert float(state.metrics["delta_align"][0]) > 0.99
  action = _hold(state0, joint_range)
  for t in range(1, n + 1):
    state = sim.step(state, action)
    assert int(state.info["hold"][0, 0]) == t
    assert float(state.metrics["success"][0]) == float(t == n), t
    assert float(state.done[0]) == float(t == n), t
    assert float(state.metrics["reward/success"][0]) == 70.0 * (t == n)
  assert float(state.metrics["final_success"][0]) == 1.0
  assert not np.asarray(state.metrics["success"][1:]).any()   # A up all along


def test_cube_thrown_through_e_up_is_no_success(sim, state0, joint_range):
  # E up, 2 cm above the palm, spinning at 10 rad/s about x and rising at 0.3 m/s: the paper's
  # rule counts it at the first step; in flight it is never at rest, so no held success.
  state = _with_qpos(state0, 0, CUBE_QUAT, E_UP)
  state = _with_qpos(state, 0, slice(-5, -4), jnp.array([0.03]))
  state = _with_qvel(state, 0, slice(-6, None), jnp.array([0.0, 0.0, 0.3, 10.0, 0.0, 0.0]))
  action = _hold(state0, joint_range)
  aligned, success = [], []
  for _ in range(15):
    state = sim.step(state, action)
    aligned.append(float(state.metrics["aligned"][0]))
    success.append(float(state.metrics["success"][0]))
  assert aligned[0] == 1.0
  assert not any(success), (aligned, success)


def test_drop_during_the_hold_window_fails(sim, e_up_at_rest, state0, joint_range):
  state = e_up_at_rest
  action = _hold(state0, joint_range)
  for _ in range(5):
    state = sim.step(state, action)
  assert int(state.info["hold"][0, 0]) == 5 and float(state.done[0]) == 0.0
  state = _with_qpos(state, 0, CUBE_POS, jnp.array([0.20, 0.0, 0.01]))   # off the hand, E up
  state = sim.step(state, action)
  assert float(state.done[0]) == 1.0 and float(state.metrics["dropped"][0]) == 1.0
  assert float(state.metrics["success"][0]) == 0.0 and int(state.info["hold"][0, 0]) == 0


def test_hold_counter_rules_on_hand_made_states():
  """outcome's counters (numpy): up while E-up at rest on the hand, back to 0 on a spin above
  rest.max_ang_speed, a speed above rest.max_lin_speed, a centre outside rest's region, or an
  alignment below the target; the target and the final criterion count apart."""
  env = _ENV
  c = env.config.rest
  qpos, qvel = np.array(env.qpos0), np.zeros(env.mj_model.nv)
  qpos[env.cube_qadr:env.cube_qadr + 3] = env.palm_pos + np.array([0.0, 0.0, 0.01])
  qpos[env.cube_qadr + 3:env.cube_qadr + 7] = np.asarray(E_UP)
  hold = np.zeros(2, np.int32)
  out = lambda qp, qv, h, target=0.7: env.outcome(qp, qv, target, np.bool_(False), h, xp=np)
  for t in range(1, env.hold_steps + 1):
    o = out(qpos, qvel, hold)
    hold = o["hold"]
    assert list(hold) == [t, t] and bool(o["success"]) == (t == env.hold_steps)
    assert bool(o["held"]) and bool(o["held_final"])   # the hold reward terms' flags
  assert env.at_rest_on_hand(qpos, qvel, xp=np)
  spin = qvel.copy()
  spin[env.cube_dadr + 3] = 1.01 * c.max_ang_speed
  fast = qvel.copy()
  fast[env.cube_dadr + 2] = 1.01 * c.max_lin_speed
  high = qpos.copy()
  high[env.cube_qadr + 2] = env.palm_pos[2] + c.z[1] + 1e-3
  for qp, qv in ((qpos, spin), (qpos, fast), (high, qvel)):
    assert not env.at_rest_on_hand(qp, qv, xp=np)
    assert list(out(qp, qv, hold)["hold"]) == [0, 0] and not bool(out(qp, qv, hold)["held"])
  # Tilted to delta_align 0.85: above a 0.7 target, below the final 0.9.
  tilt = qpos.copy()
  ang = np.arccos(2 * 0.85 - 1)                       # angle between face E and +z
  half = -(0.5 * np.pi - ang) / 2
  tilt[env.cube_qadr + 3:env.cube_qadr + 7] = [np.cos(half), 0.0, np.sin(half), 0.0]
  o = out(tilt, qvel, np.array([3, 3], np.int32))
  assert float(o["align"]) == pytest.approx(0.85, abs=1e-6) and list(o["hold"]) == [4, 0]
  assert bool(o["held"]) and not bool(o["held_final"])   # resting tilted: only the target's
  # hold_steps 0: the paper's instantaneous rule, no rest needed.
  paper = envs.load(ENV_NAME, config_overrides={"hold_steps": 0})
  o = paper.outcome(qpos, spin, 0.9, np.bool_(False), np.zeros(2, np.int32), xp=np)
  assert bool(o["success"]) and bool(o["final_success"]) and not bool(o["held"])
  assert not bool(o["held_final"])
  assert "one control step" in paper.success_rule and "10 consecutive" in env.success_rule


def test_same_rotation_either_quaternion_sign_gives_the_same_observation_and_action(sim, state0):
  """q and -q are one orientation: the policy reads the same observation, hence acts the same."""
  from mhsa_clppo.training import networks  # pylint: disable=import-outside-toplevel
  for name in (ENV_NAME, "UnderactuatedHandCubeFlip", "UnderactuatedHandCubeFlipWide"):
    env = envs.load(name, config_overrides={"physics": "jax"})
    u = np.random.default_rng(0).random((8, hand_cube.NUM_START_UNIFORMS))
    obs = {}
    for sign in (1.0, -1.0):
      rows = []
      for k in range(len(u)):
        qpos, _ = env.start_state(u[k], xp=np)
        qpos[env.cube_qadr + 3:env.cube_qadr + 7] *= sign
        rows.append(env.observation(qpos, np.zeros(env.mj_model.nv), np.zeros(env.mj_model.nv),
                                    np.float64(0.0), xp=np))
      obs[sign] = np.stack(rows)
    np.testing.assert_array_equal(obs[1.0], obs[-1.0])
  # And through a policy, from MJX resets whose quaternions are negated.
  actor = networks.Actor()
  obs0 = state0.obs
  ps = state0.pipeline_state
  neg = ps.qpos.at[:, CUBE_QUAT].multiply(-1.0)
  obs1 = jax.vmap(lambda q, v, f: sim.env.observation(q, v, f, jnp.zeros(())))(neg, ps.qvel, ps.qfrc_actuator)
  np.testing.assert_array_equal(np.asarray(obs0), np.asarray(obs1))
  params = actor.init(jax.random.PRNGKey(0), obs0)
  np.testing.assert_array_equal(np.asarray(actor.apply(params, obs0)[0]),
                                np.asarray(actor.apply(params, obs1)[0]))
  raw = envs.load(ENV_NAME, config_overrides={"obs_quat": "raw"})
  o_raw = raw.observation(np.asarray(neg[0]), np.asarray(ps.qvel[0]), np.asarray(ps.qfrc_actuator[0]),
                          np.float64(0.0), xp=np)
  np.testing.assert_allclose(o_raw[23:27], -np.asarray(obs0[0, 23:27]), atol=1e-6)


# --- rewards --------------------------------------------------------------------------------
def test_reward_terms_on_hand_made_values(sim):
  env = sim.env
  f = lambda x: jnp.asarray(x, jnp.float32)

  def terms(align, prev, success=False, dropped=False, held=False, held_final=False):
    t = env.reward_terms(f(align), f(prev), jnp.asarray(success), jnp.asarray(dropped),
                         jnp.asarray(held), jnp.asarray(held_final))
    assert set(t) == set(TERMS)
    return {k: float(v) for k, v in t.items()}

  assert terms(0.4, 0.4)["align"] == 0.0
  assert terms(0.5, 0.5)["align"] == 0.0                     # paid only above 0.5
  assert terms(0.8, 0.8)["align"] == pytest.approx(0.05 * 0.8)
  assert terms(1.0, 1.0)["align"] == pytest.approx(0.05)
  assert terms(0.7, 0.6)["potential"] == pytest.approx(8.0 * 0.1, rel=1e-5)
  assert terms(0.6, 0.7)["potential"] == pytest.approx(-8.0 * 0.1, rel=1e-5)
  assert terms(0.95, 0.95, success=True)["success"] == 70.0
  assert terms(0.95, 0.95, success=False)["success"] == 0.0
  assert terms(0.5, 0.5, dropped=True)["drop"] == -10.0
  assert terms(0.5, 0.5, dropped=False)["drop"] == 0.0
  assert terms(0.95, 0.95, held=True)["hold"] == 0.0          # the paper's reward: scale 0
  assert terms(0.95, 0.95, held_final=True)["hold_final"] == 0.0
  every = terms(0.95, 0.85, success=True)
  assert sum(every.values()) == pytest.approx(0.05 * 0.95 + 8.0 * 0.1 + 70.0, rel=1e-5)
  # Batched, and the scales come from the config.
  batched = env.reward_terms(f([0.3, 0.9]), f([0.3, 0.5]), jnp.array([False, True]),
                             jnp.array([True, False]))
  np.testing.assert_allclose(np.asarray(batched["align"]), [0.0, 0.045], rtol=1e-6)
  np.testing.assert_allclose(np.asarray(batched["drop"]), [-10.0, 0.0])
  other = envs.load(ENV_NAME, config_overrides={"reward_config.scales.drop": -5.0,
                                                "reward_config.scales.potential": 2.0})
  t = other.reward_terms(f(0.7), f(0.6), jnp.asarray(False), jnp.asarray(True))
  assert float(t["drop"]) == -5.0 and float(t["potential"]) == pytest.approx(0.2, rel=1e-5)
  shaped = envs.load(ENV_NAME, config_overrides={"reward_config.scales.hold": 1.5})
  t = shaped.reward_terms(f([0.9, 0.9]), f([0.9, 0.9]), jnp.array([False, False]),
                          jnp.array([False, False]), jnp.array([True, False]))
  np.testing.assert_allclose(np.asarray(t["hold"]), [1.5, 0.0])
  shaped = envs.load(ENV_NAME, config_overrides={"reward_config.scales.hold_final": 2.0})
  t = shaped.reward_terms(f([0.9, 0.9]), f([0.9, 0.9]), jnp.array([False, False]),
                          jnp.array([False, False]), jnp.array([True, True]),
                          jnp.array([False, True]))
  np.testing.assert_allclose(np.asarray(t["hold"]), [0.0, 0.0])
  np.testing.assert_allclose(np.asarray(t["hold_final"]), [0.0, 2.0])


def test_drop_ends_the_episode_with_penalty(sim, state0, joint_range):
  state = _with_qpos(state0, 1, CUBE_POS, jnp.array([0.0, 0.0, -0.05]))   # under the palm
  state = _with_qpos(state, 2, CUBE_POS, jnp.array([0.20, 0.0, 0.01]))    # far off the hand
  nxt = sim.step(state, _hold(state, joint_range))
  _check_reward_sum(nxt)
  for i in (1, 2):
    assert float(nxt.done[i]) == 1.0
    assert float(nxt.metrics["dropped"][i]) == 1.0 and float(nxt.obs[i, 1]) == 1.0
    assert float(nxt.metrics["reward/drop"][i]) == -10.0
    assert float(nxt.reward[i]) <= -10.0 + 0.05 + 1e-3   # drop + (align <= 0.05) + potential ~0
    assert float(nxt.metrics["success"][i]) == 0.0
  others = np.array([i for i in range(B) if i not in (1, 2)])
  assert not np.asarray(nxt.done)[others].any()
  assert not np.asarray(nxt.obs)[others, 1].any()


# --- physics --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def hold_run(sim, state0, joint_range):
  """Settle 20 steps, then hold the hand still for 200 control steps; per-step records."""
  action = _hold(state0, joint_range)       # the reset joint positions, velocity target 0
  state, rec = state0, collections.defaultdict(list)
  for t in range(220):
    state = sim.step(state, action)
    rec["cube"].append(np.asarray(state.pipeline_state.qpos[:, CUBE_Q]))
    rec["min_dist"].append(np.asarray(state.pipeline_state._impl.contact.dist.min(axis=1)))  # pylint: disable=protected-access
    rec["done"].append(np.asarray(state.done))
    rec["cube_speed"].append(np.abs(np.asarray(state.pipeline_state.qvel[:, -6:])).max(axis=1))
  return {k: np.stack(v) for k, v in rec.items()}


def test_cube_at_rest_stays_put_under_hold(hold_run):
  cube = hold_run["cube"][20:]                        # [200, B, 7] after settling
  moved_mm = 1e3 * np.linalg.norm(cube[:, :, :3] - cube[:1, :, :3], axis=-1).max(axis=0)
  turned_deg = _quat_angle_deg(cube[:, :, 3:], cube[:1, :, 3:]).max(axis=0)
  min_dist_mm = 1e3 * hold_run["min_dist"].min(axis=0)   # includes the 0.3 mm drop at reset
  report = (f"max over envs: moved {moved_mm.max():.3f} mm, turned {turned_deg.max():.3f} deg, "
            f"penetration {min_dist_mm.min():.3f} mm, cube speed after settling "
            f"{hold_run['cube_speed'][20:].max():.2e}")
  print(report)
  assert not hold_run["done"].any(), report
  assert (moved_mm < 1.0).all(), report
  assert (turned_deg < 1.0).all(), report
  assert (min_dist_mm > -1.0).all(), report


def test_mjx_agrees_with_plain_mujoco(sim, state0):
  """Same XML, same start, same open-loop flip: MJX and MuJoCo stay within a few mm."""
  env = sim.env
  i = int(np.argmax(np.asarray(state0.obs[:, 20]) >= 0.046))   # a start that flips
  m = env.mj_model                                             # sim_dt already set
  d = mujoco.MjData(m)
  d.qpos[:] = np.asarray(state0.pipeline_state.qpos[i])
  d.ctrl[:] = np.asarray(state0.pipeline_state.ctrl[i])
  mujoco.mj_forward(m, d)
  state, worst = state0, 0.0
  for t in range(20):
    state = sim.step(state, _flip(t, rate=None))
    d.ctrl[:] = np.asarray(state.pipeline_state.ctrl[i])
    for _ in range(round(env.config.ctrl_dt / env.config.sim_dt)):
      mujoco.mj_step(m, d)
    worst = max(worst, np.linalg.norm(np.asarray(state.pipeline_state.qpos[i, CUBE_POS])
                                      - d.qpos[CUBE_POS]))
  mjx_q = np.asarray(state.pipeline_state.qpos[i])
  assert worst < 3e-3, f"cube positions {1e3 * worst:.2f} mm apart"
  assert _quat_angle_deg(mjx_q[CUBE_QUAT], d.qpos[CUBE_QUAT]) < 5.0
  np.testing.assert_allclose(mjx_q[:-7], d.qpos[:-7], atol=0.01)      # hand joints, rad
  # Both flipped it; and MJX applied the joints' actuatorfrcrange (0.5 N m finger cap).
  assert float(state.obs[i, 0]) > 0.9 and 0.5 * (d.xmat[m.body("cube").id][6] + 1) > 0.9
  np.testing.assert_allclose(np.asarray(state.obs[i, 14:20]), d.qfrc_actuator[
      m.jnt_dofadr[[m.joint(j).id for j in hand_cube.ACTUATED_JOINTS]]], atol=0.05)


def test_nan_in_one_env_ends_only_that_env(sim, state0, joint_range):
  action = _hold(state0, joint_range)
  clean = sim.step(state0, action)
  ps = state0.pipeline_state
  bad = state0.replace(pipeline_state=ps.replace(qvel=ps.qvel.at[3, 0].set(jnp.nan)))
  nxt = sim.step(bad, action)
  assert float(nxt.done[3]) == 1.0 and float(nxt.metrics["unstable"][3]) == 1.0
  assert float(nxt.reward[3]) == 0.0
  others = np.arange(B) != 3
  assert not np.asarray(nxt.done)[others].any()
  assert not np.asarray(nxt.metrics["unstable"])[others].any()
  assert np.isfinite(np.asarray(nxt.obs)[others]).all()
  # The batch is independent: the other envs step exactly as without the NaN.
  np.testing.assert_array_equal(np.asarray(nxt.obs)[others], np.asarray(clean.obs)[others])


# --- termination and the curriculum hook ----------------------------------------------------
def test_success_threshold_follows_align_target(sim):
  # Envs i and i + B/2 start identically; the first half has target 0.55, the second 0.9.
  keys = jax.random.split(jax.random.PRNGKey(2), B // 2)
  state = sim.reset(jnp.concatenate([keys, keys]))
  target = jnp.where(jnp.arange(B) < B // 2, 0.55, 0.9).astype(jnp.float32)
  state = _with_target(state, target)
  align, success, hold = [], [], []
  for t in range(40):
    state = sim.step(state, _flip(t, rate=None))
    _check_reward_sum(state)
    align.append(np.asarray(state.obs[:, 0]))
    success.append(np.asarray(state.metrics["success"]))
    hold.append(np.asarray(state.info["hold"]))
    np.testing.assert_allclose(np.asarray(state.metrics["reward/success"]), 70.0 * success[-1])
  align, success, hold = np.stack(align), np.stack(success), np.stack(hold)   # [T, B(, 2)]
  lo, hi = slice(0, B // 2), slice(B // 2, B)
  np.testing.assert_allclose(align[:, lo], align[:, hi], atol=1e-4)  # target changes no physics
  # The counter against info["target"] runs only above it; success is that counter at hold_steps.
  assert (align[hold[..., 0] > 0] > np.broadcast_to(np.asarray(target), align.shape)[hold[..., 0] > 0]).all()
  np.testing.assert_array_equal(success, hold[..., 0] >= sim.env.hold_steps)
  # The lower target counts at least as long (a cube resting tilted between them counts apart:
  # test_hold_counter_rules_on_hand_made_states); the final criterion's counter does not
  # depend on the target.
  assert (hold[:, lo, 0] >= hold[:, hi, 0]).all()
  np.testing.assert_array_equal(hold[:, lo, 1], hold[:, hi, 1])
  assert success[:, lo].any()


def test_changing_align_target_does_not_recompile(sim, state0, joint_range):
  # The target is data (a float32 [B] leaf of info), not a constant baked into the trace. Set it
  # with the same dtype: a weak-typed array (e.g. jnp.full((B,), 0.7)) would trace once more.
  action = _hold(state0, joint_range)
  counts = []
  for value in (0.55, 0.7, 0.9):
    sim.step(_with_target(state0, jnp.full_like(state0.info[contract.TARGET], value)), action)
    counts.append(sim.traces["step"])
  # One trace in all: these calls and every other test's calls share it.
  assert counts == [1, 1, 1], dict(sim.traces)
  assert sim.traces["reset"] == 1, dict(sim.traces)


# --- Brax training wrappers -----------------------------------------------------------------
@pytest.mark.slow
def test_brax_training_wrappers(sim):
  length = 40    # the scripted flip lies E up after ~15 steps, then holds for hold_steps
  env = brax_training.wrap(sim.env, episode_length=length)   # AutoReset(Episode(Vmap(env)))
  vmapped = env.env.env
  assert isinstance(vmapped, brax_training.VmapWrapper)
  vmapped.reset = sim.reset        # = jax.vmap(env.reset), already compiled: share it
  state = env.reset(jax.random.split(jax.random.PRNGKey(3), B))
  first_obs = np.asarray(state.info["first_obs"])
  first_q = np.asarray(state.info["first_pipeline_state"].qpos)
  step = jax.jit(env.step)
  rec = collections.defaultdict(list)
  # The first half of the batch flips; the second half keeps the hand open (position targets at
  # the lower limits), so its episodes run into the time limit.
  open_hand = jnp.concatenate([-jnp.ones(6), jnp.zeros(6)])
  flips = jnp.arange(B)[:, None] < B // 2
  for t in range(length + 5):
    state = step(state, jnp.where(flips, _flip(t, rate=None), open_hand))
    for k in ("truncation", "steps"):
      rec[k].append(np.asarray(state.info[k]))
    rec["success"].append(np.asarray(state.metrics["success"]))
    rec["hold"].append(np.asarray(state.info["hold"]))
    rec["done"].append(np.asarray(state.done))
    rec["potential"].append(np.asarray(state.metrics["reward/potential"]))
    rec["obs"].append(np.asarray(state.obs))
    rec["qpos"].append(np.asarray(state.pipeline_state.qpos))
    _check_reward_sum(state)
  r = {k: np.stack(v) for k, v in rec.items()}
  assert r["obs"].shape == (length + 5, B, 27) and np.isfinite(r["obs"]).all()

  succeeded = r["success"][:length - 1].any(axis=0)
  assert succeeded[:B // 2].all() and not succeeded[B // 2:].any()   # both kinds of episode
  for i in range(B):
    if succeeded[i]:             # ended by success: done, not truncation; reset; no reward jump
      t = int(r["success"][:, i].argmax())
      assert r["done"][t, i] == 1.0 and r["truncation"][t, i] == 0.0
      np.testing.assert_array_equal(r["obs"][t, i], first_obs[i])
      np.testing.assert_array_equal(r["qpos"][t, i], first_q[i])
      # The first step of the next episode compares with the reset pose, not the flipped one.
      assert abs(r["potential"][t + 1, i]) < 1.0, r["potential"][t + 1, i]
      assert r["steps"][t + 1, i] == 1.0
      # Brax's AutoResetWrapper keeps the old info; the A-up start zeroes the hold counters.
      assert (r["hold"][t + 1, i] == 0).all()
    else:                        # hit the time limit: truncation, then reset
      t = length - 1
      assert not r["done"][:t, i].any()
      assert r["done"][t, i] == 1.0 and r["truncation"][t, i] == 1.0
      assert r["steps"][t, i] == length and r["steps"][t + 1, i] == 1.0
      np.testing.assert_array_equal(r["obs"][t, i], first_obs[i])
      np.testing.assert_array_equal(r["qpos"][t, i], first_q[i])
  assert not r["truncation"][r["done"] == 0].any()


# --- the scripted flip ----------------------------------------------------------------------
def test_scripted_actions_map_to_the_intended_targets(sim, joint_range):
  env, (lo, hi) = sim.env, joint_range
  to_q = lambda a: np.asarray(lo) + 0.5 * (np.asarray(a[:6]) + 1) * (np.asarray(hi) - np.asarray(lo))
  q = np.array([0.3, 0.2, 0.5, 1.0, 0.0, 1.62])
  np.testing.assert_allclose(to_q(scripted.hold_action(jnp.asarray(q), env)), q, atol=1e-6)
  np.testing.assert_allclose(np.asarray(env.command(scripted.hold_action(jnp.asarray(q), env)))[:6],
                             q, atol=1e-6)    # the env's own mapping agrees
  full = np.asarray(scripted.flip_action(0, env, rate=None))
  np.testing.assert_allclose(to_q(full), [0, 0, 1.62, 1.62, 0, 0], atol=1e-6)
  np.testing.assert_allclose(full[6:] * np.asarray(env.config.vel_limit), [0, 0, 2, 2, 0, 0])
  ramp = np.stack([np.asarray(scripted.flip_action(t, env)) for t in (0, 9, 100)])
  np.testing.assert_allclose([to_q(a)[2] for a in ramp], [0.04, 0.4, 1.62], atol=1e-5)
  released = np.asarray(scripted.flip_action(50, env, release_at=40))
  assert to_q(released)[2] == pytest.approx(0.0) and released[8] == -1.0
  traced = jax.jit(jax.vmap(lambda t: scripted.flip_action(t, env)))(jnp.arange(3))  # in jit/scan
  assert traced.shape == (3, 12) and np.all(np.abs(np.asarray(traced)) <= 1.0)


@pytest.mark.slow
def test_scripted_flip_succeeds_from_most_starts(sim, joint_range):
  """The open-loop script (mhsa_clppo/scripted.py) flips the cube within 100 steps, no drop."""
  caps = np.array([0.8, 0.8, 0.5, 0.5, 0.5, 0.5])   # joints' actuatorfrcrange, N m
  x0, ok, steps = [], [], []
  for batch in range(4):                               # 4 x 16 = 64 seeded starts
    state = sim.reset(jax.random.split(jax.random.PRNGKey(100 + batch), B))
    x0.append(np.asarray(state.obs[:, 20]))
    first_success = np.full(B, 10 ** 6)
    first_drop = np.full(B, 10 ** 6)
    for t in range(100):
      state = sim.step(state, _flip(t))
      obs = np.asarray(state.obs)
      assert np.isfinite(obs).all() and not np.asarray(state.metrics["unstable"]).any()
      assert (np.abs(obs[:, 14:20]) <= caps + 1e-4).all()
      now = np.asarray(state.metrics["success"]) > 0
      first_success = np.where(now & (first_success == 10 ** 6), t, first_success)
      now = np.asarray(state.metrics["dropped"]) > 0
      first_drop = np.where(now & (first_drop == 10 ** 6), t, first_drop)
    ok.append((first_success < 10 ** 6) & (first_success < first_drop))
    steps.append(first_success)
  x0, ok, steps = np.concatenate(x0), np.concatenate(ok), np.concatenate(steps)
  frac = ok.mean()
  print(f"scripted flip: {ok.sum()}/{ok.size} = {frac:.3f} flipped (delta_align > 0.9, no drop); "
        f"steps median {np.median(steps[ok]):.0f}, max {steps[ok].max()}; "
        f"failed starts x0 = {np.sort(x0[~ok]).astype(float).round(4).tolist()}")
  assert frac >= 0.7, frac
  # The ones it misses are the starts it cannot tip (cube centre behind ~0.0445 m, see
  # scripted.py); every start at x0 >= 0.046 m must flip.
  assert ok[x0 >= 0.046].all(), x0[~ok]
