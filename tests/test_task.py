"""The RH56DFX hand and its task variants: mass, caps, latency, randomisation, and the
baseline script. Most checks run the env's own rules through its plain-MuJoCo twin (no compile);
one jitted MJX reset/step of the DR variant checks the same on the device path."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mhsa_clppo import envs
from mhsa_clppo.envs import hand_cube, hand_cube_mujoco

ROOT = pathlib.Path(__file__).resolve().parents[1]
RH56 = ("UnderactuatedHandCubeFlip", "UnderactuatedHandCubeFlipDR", "UnderactuatedHandCubeFlipEasy",
        "UnderactuatedHandCubeFlipOverhang", "UnderactuatedHandCubeFlipWide")
B = 8


@pytest.fixture(scope="module")
def bench():
  return envs.load("UnderactuatedHandCubeFlip")


@pytest.fixture(scope="module")
def dr_mjx():
  env = envs.load("UnderactuatedHandCubeFlipDR")
  return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def test_variants_share_the_hand_and_the_paper_interface():
  for name in RH56:
    env = envs.load(name)
    assert env.config.model_xml == "rh56dfx_cube.xml"
    assert env.observation_size == 27 and env.action_size == 12 and env.final_target == 0.9
    assert env.config.latency_steps == hand_cube.RH56_LATENCY_STEPS and env.config.slew
  bench, easy, overhang = envs.load(RH56[0]), envs.load(RH56[2]), envs.load(RH56[3])
  assert bench.config.init.cube_yaw_noise >= 0.5          # the benchmark's yaw range
  assert overhang.config.init.cube_pos[0] + overhang.config.init.cube_xy_noise[0] < 0.0285  # behind the knuckles


def _start_poses(env, n, seed=0):
  """(x, y, yaw wrapped to [-pi, pi]) [n, 3] of n starts drawn by the env's own start_state."""
  out = []
  for u in np.random.default_rng(seed).random((n, hand_cube.NUM_START_UNIFORMS)):
    qpos, _ = env.start_state(u, xp=np)
    q = env.cube_quat(qpos)
    out.append([*env.cube_pos_palm(qpos)[:2], np.angle(np.exp(2j * np.arctan2(q[3], q[0])))])
  return np.array(out)


def test_benchmark_starts_lie_in_the_finger_grooves_away_from_a_plain_curl(bench):
  p = _start_poses(bench, 3000)
  assert np.all(np.abs(p[:, 2]) >= 0.8 - 1e-6)            # no heading that a curl flips
  assert np.all(np.abs(p[:, 2]) <= np.pi - 0.8 + 1e-6)    # nor one pointing back at the palm
  assert np.abs(p[:, 2]).max() > np.pi - 0.82 and np.abs(p[:, 2]).min() < 0.82
  # Centred on pi: every start quaternion has q_z > 0, as in the Wide region the 183M policy
  # was trained on (it reads q, and -q, the same rotation, is outside what it saw).
  u = np.random.default_rng(2).random((500, hand_cube.NUM_START_UNIFORMS))
  assert all(bench.cube_quat(bench.start_state(x, xp=np)[0])[3] > 0 for x in u)
  wide = _start_poses(envs.load("UnderactuatedHandCubeFlipWide"), 1000)
  assert np.abs(wide[:, 2]).min() >= 0.8 - 1e-6 and np.abs(wide[:, 2]).max() > 3.1
  gap = np.abs(p[:, 1, None] - np.array(hand_cube.FINGER_GROOVES)[None]).min(axis=1)
  assert gap.max() <= 0.003 + 1e-9                          # within 3 mm of a groove's centre
  counts = [(np.abs(p[:, 1] - g) <= 0.003 + 1e-9).sum() for g in hand_cube.FINGER_GROOVES]
  assert min(counts) > 0.28 * len(p), counts               # each groove equally likely
  assert 0.036 - 1e-9 <= p[:, 0].min() and p[:, 0].max() <= 0.050 + 1e-9
  easy = _start_poses(envs.load("UnderactuatedHandCubeFlipEasy"), 500)
  assert np.abs(easy[:, 2]).max() <= 0.5 + 1e-6


def test_yaw_gap_leaves_out_the_headings_near_the_centre():
  sideways = envs.load("UnderactuatedHandCubeFlip", config_overrides={
      "init.cube_yaw": 0.0, "init.cube_yaw_noise": 2.3, "init.cube_yaw_gap": 0.8})
  yaw = np.abs(_start_poses(sideways, 2000)[:, 2])
  assert yaw.min() >= 0.8 - 1e-6 and yaw.max() <= 2.3 + 1e-6
  assert yaw.min() < 0.82 and yaw.max() > 2.28              # both bands, filled to their ends
  assert abs(np.mean(yaw < 1.55) - 0.5) < 0.05               # uniform over them
  # The MJX path maps the uniforms the same way.
  u = np.random.default_rng(1).random((16, hand_cube.NUM_START_UNIFORMS))
  q_np = np.stack([sideways.start_state(x, xp=np)[0] for x in u])
  q_jx = jax.vmap(lambda x: sideways.start_state(x)[0])(jnp.asarray(u))
  np.testing.assert_allclose(q_np, np.asarray(q_jx), atol=1e-6)
  with pytest.raises(ValueError, match="cube_yaw_gap"):
    envs.load("UnderactuatedHandCubeFlip", config_overrides={"init.cube_yaw_gap": 3.0})


def test_benchmark_starts_rest_with_the_hand_open(bench):
  # "A region where it rests": centred over a finger's round pad the cube rolls off sideways
  # (why y is limited to the grooves); in a groove it stays put for a second with the hand open.
  sim = hand_cube_mujoco.HandCubeMujoco(bench)
  rng = np.random.default_rng(6)
  hold = np.r_[-np.ones(6), np.zeros(6)]                    # targets at the joints' lower limits
  for _ in range(12):
    ep, obs = sim.reset(rng)
    p0 = bench.cube_pos_palm(ep.data.qpos)
    for _ in range(50):
      obs, _, done, info = sim.step(ep, hold)
      assert not done
    assert np.linalg.norm(bench.cube_pos_palm(ep.data.qpos)[:2] - p0[:2]) < 0.002
    assert abs(info["align"] - 0.5) < 0.03
  # The same check catches an unstable start: on the middle finger's pad it rolls off.
  on_pad = envs.load("UnderactuatedHandCubeFlip", config_overrides={
      "init.cube_y_slots": (-0.007,), "init.cube_xy_noise": (0.0, 0.0), "init.cube_yaw_noise": 0.0,
      "init.cube_yaw_gap": 0.0, "init.cube_yaw": 1.7})
  sim = hand_cube_mujoco.HandCubeMujoco(on_pad)
  ep, _ = sim.reset(rng)
  for _ in range(50):
    _, _, done, info = sim.step(ep, hold)
    if done:
      break
  assert abs(info["align"] - 0.5) > 0.03


def test_palm_frame_is_the_world_frame():
  for name in RH56 + ("UnderactuatedHandCubeFlipLegacy",):
    env = envs.load(name)            # start positions are given in it, drops measured in it
    np.testing.assert_allclose(env.palm_rot, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(env.palm_pos, 0.0, atol=1e-9)


def test_cube_is_10_grams_and_the_hand_about_540(bench):
  m = bench.mj_model
  cube = m.body("cube").id
  assert m.body_subtreemass[cube] == pytest.approx(0.010, abs=1e-9)      # face plates: no mass
  hand = sum(m.body_mass[i] for i in range(m.nbody) if i != cube)
  assert 0.50 < hand < 0.58, hand


def test_latency_delays_the_command_by_the_configured_steps(bench):
  env = envs.load("UnderactuatedHandCubeFlip", config_overrides={"slew": False})
  sim = hand_cube_mujoco.HandCubeMujoco(env)
  ep, _ = sim.reset(np.random.default_rng(0))
  actions = np.random.default_rng(1).uniform(-1, 1, (8, 12))
  ctrls = []
  for a in actions:
    sim.step(ep, a)
    ctrls.append(ep.data.ctrl.copy())
  L = env.config.latency_steps
  assert L == 3
  for t in range(L, 8):
    np.testing.assert_allclose(ctrls[t], env.command(actions[t - L], xp=np), atol=1e-12)
  for t in range(L):         # before that, the start's own command (hold still)
    np.testing.assert_allclose(ctrls[t][6:], 0.0)


def test_speed_and_torque_caps_hold_under_a_saturating_action(bench):
  sim = hand_cube_mujoco.HandCubeMujoco(bench)
  ep, _ = sim.reset(np.random.default_rng(2))
  m = bench.mj_model
  caps = np.array([m.jnt_actfrcrange[m.joint(j).id][1] for j in hand_cube.ACTUATED_JOINTS])
  speed, torque, prev = [], [], ep.data.ctrl[:6].copy()
  for t in range(40):
    a = np.ones(12) if t < 20 else -np.ones(12)            # full close, then full open
    sim.step(ep, a)
    slew = np.abs(ep.data.ctrl[:6] - prev) / bench.dt
    prev = ep.data.ctrl[:6].copy()
    assert np.all(slew <= bench.vel_limit * (1 + 1e-9))     # the target moves at most the cap
    speed.append(np.abs(ep.data.qvel[bench.dadr]))
    torque.append(np.abs(ep.data.qfrc_actuator[bench.dadr]))
  speed, torque = np.array(speed), np.max(torque, axis=0)
  assert np.all(torque <= caps + 1e-6), (torque, caps)
  # The servo tracks the capped target at 0.8-0.9 x the cap; right after a step change of the
  # command (it reaches the actuators 3 steps late) the joint overshoots for 1-2 control steps
  # while it catches up with the target (measured peak 1.37 x; docs/task.md).
  settled = np.r_[np.arange(7, 22), np.arange(27, 40)]
  assert np.all(speed[settled].max(axis=0) <= bench.vel_limit), (speed[settled].max(0), bench.vel_limit)
  assert np.all(speed.max(axis=0) <= 1.4 * bench.vel_limit), (speed.max(0), bench.vel_limit)
  assert np.all(speed.max(axis=0) >= 0.5 * bench.vel_limit), (speed.max(0), bench.vel_limit)


@pytest.mark.slow
def test_dr_ranges_are_honoured_numpy_and_mjx(dr_mjx):
  env, reset, step = dr_mjx
  r = env.config.randomize
  draws = [env.sample_dr(u, xp=np) for u in np.random.default_rng(3).random((2000, 6))]
  for k in hand_cube.DR_NAMES:
    v = np.array([d[k] for d in draws])
    assert r[k][0] <= v.min() and v.max() <= r[k][1], k
    assert v.max() - v.min() > 0.8 * (r[k][1] - r[k][0]), k          # the whole range is used
  assert set(np.unique([d["latency"] for d in draws])) == set(range(r.latency[0], r.latency[1] + 1))
  state = reset(jax.random.split(jax.random.PRNGKey(4), B))
  dr = jax.tree.map(np.asarray, state.info["dr"])
  for k in hand_cube.DR_NAMES:
    assert np.all((r[k][0] <= dr[k]) & (dr[k] <= r[k][1])), k
  # The drawn values reach the physics: the cube's mass and edge, the servos' gain.
  f = env.model_fields({k: v[0] for k, v in dr.items()}, xp=np)
  cube = env.mj_model.body("cube").id
  assert f["body_mass"][cube] == pytest.approx(0.010 * dr["cube_mass"][0], rel=1e-6)
  assert f["geom_size"][env.mj_model.geom("cube").id][0] == pytest.approx(dr["cube_edge"][0] / 2, rel=1e-6)
  assert f["actuator_gainprm"][0, 0] == pytest.approx(env.mj_model.actuator_gainprm[0, 0] * dr["actuator_gain"][0], rel=1e-6)
  # The start height follows the edge: each cube rests on the palm.
  z = np.asarray(state.pipeline_state.qpos[:, env.cube_qadr + 2])
  np.testing.assert_allclose(z - dr["cube_edge"] / 2, env.config.init.cube_pos[2] - 0.01 + 3e-4, atol=1e-6)
  for _ in range(3):
    state = step(state, jnp.zeros((B, 12)))
  assert np.isfinite(np.asarray(state.obs)).all() and not np.asarray(state.done).any()
  # The observation is noisy (obs_noise), the rules are not: delta_align metric is the true one.
  true = hand_cube.delta_align_quat(np.asarray(state.pipeline_state.qpos[:, -4:]))
  np.testing.assert_allclose(np.asarray(state.metrics["delta_align"]), true, atol=1e-5)
  assert np.abs(np.asarray(state.obs[:, 23:27]) - np.asarray(state.pipeline_state.qpos[:, -4:])).max() > 1e-4


def test_twin_applies_the_same_randomised_physics(dr_mjx):
  env = dr_mjx[0]
  sim = hand_cube_mujoco.HandCubeMujoco(env)
  ep, obs = sim.reset(np.random.default_rng(5))
  cube = env.mj_model.body("cube").id
  assert ep.model is not env.mj_model
  assert ep.model.body_mass[cube] == pytest.approx(0.010 * ep.dr["cube_mass"])
  assert env.mj_model.body_mass[cube] == pytest.approx(0.010)          # the env's model untouched
  assert obs.shape == (27,) and np.isfinite(obs).all()


def test_randomised_model_matches_what_mujoco_derives_from_it(dr_mjx):
  """A randomised cube is the cube in every engine: model_fields keeps the inverse weights
  (contact softness; MJX reads them) as MuJoCo's mj_setConst derives them, and the twin's
  model moves the constants plain MuJoCo reads, e.g. dof_M0, its mass matrix for a free body."""
  env = dr_mjx[0]
  sim = hand_cube_mujoco.HandCubeMujoco(env)
  lin = env.mj_model.jnt_dofadr[env.mj_model.joint("cube").id] + np.arange(3)
  for u in np.random.default_rng(7).random((3, len(hand_cube.DR_NAMES))):
    dr = env.sample_dr(u, xp=np)
    f = env.model_fields(dr, xp=np)
    m = copy.copy(env.mj_model)
    for k, v in f.items():
      getattr(m, k)[...] = v
    mujoco.mj_setConst(m, mujoco.MjData(m))
    for k in ("body_invweight0", "dof_invweight0"):
      np.testing.assert_allclose(f[k], getattr(m, k), rtol=1e-6, err_msg=k)
    start = env.start_state(np.full(hand_cube.NUM_START_UNIFORMS, 0.5), xp=np, cube_edge=dr["cube_edge"])
    ep, _ = sim.start(*start, dr)
    mujoco.mj_forward(ep.model, ep.data)
    full = np.zeros((ep.model.nv, ep.model.nv))
    mujoco.mj_fullM(ep.model, ep.data, full)
    np.testing.assert_allclose(np.diag(full)[lin], 0.010 * dr["cube_mass"], rtol=1e-6)


def test_a_larger_cube_rests_on_the_palm_as_the_nominal_one_does(dr_mjx):
  """The edge reaches the collision filters too (geom_aabb): plain MuJoCo tests a geom's local
  bounding box before the narrow phase, so with the XML's 2 cm box a 2.2 cm cube sank ~1 mm
  further into the palm before it touched it (the robustness table's cube-edge row)."""
  env = dr_mjx[0]
  sim = hand_cube_mujoco.HandCubeMujoco(env)
  u = np.full(hand_cube.NUM_START_UNIFORMS, 0.5)
  sink = {}
  for edge in (0.020, 0.022):
    dr = {**env.nominal_dr(xp=np), "cube_edge": np.float64(edge)}
    qpos, ctrl = env.start_state(u, xp=np, cube_edge=edge)
    ep, _ = sim.start(qpos, ctrl, dr)
    aabb = ep.model.geom_aabb[env.mj_model.geom("cube").id]
    np.testing.assert_allclose(aabb, [0, 0, 0, edge / 2, edge / 2, edge / 2], atol=1e-12)
    for _ in range(300):   # 0.6 s holding the start pose: the cube settles
      mujoco.mj_step(ep.model, ep.data)
    sink[edge] = qpos[env.cube_qadr + 2] - ep.data.qpos[env.cube_qadr + 2]
  assert abs(sink[0.022] - sink[0.020]) < 3e-4, sink


@pytest.mark.slow
def test_a_float64_step_keeps_every_dtype():
  """Under jax.enable_x64 (the paired check's --x64, MJX in float64 like plain MuJoCo) a step
  returns each state leaf in the dtype it came in, as an episode loop's carry needs."""
  with jax.enable_x64(True):
    bench = envs.load("UnderactuatedHandCubeFlip")   # its MJX model in float64 too
    s0 = jax.jit(bench.reset)(jax.random.PRNGKey(0))
    s1 = jax.jit(bench.step)(s0, jnp.full((bench.action_size,), 0.3))
    assert s0.pipeline_state.qpos.dtype == jnp.float64
    assert np.isfinite(np.asarray(s1.obs)).all()
    before = {jax.tree_util.keystr(k): v.dtype for k, v in jax.tree_util.tree_leaves_with_path(s0)}
    after = {jax.tree_util.keystr(k): v.dtype for k, v in jax.tree_util.tree_leaves_with_path(s1)}
    assert after == before, {k: (before[k], after.get(k)) for k in before if before[k] != after.get(k)}


def test_baseline_actions_and_table():
  """The constant actions a person would try (in range, all different) and the table printed
  from a measured result (the committed one README cites; the script's own run is slow)."""
  from mhsa_clppo.experiments import baselines  # pylint: disable=import-outside-toplevel
  actions = baselines.structured_actions()
  assert actions.shape == (288, 12) and np.abs(actions).max() == 1.0
  assert len(np.unique(actions, axis=0)) == len(actions)
  res = json.loads((ROOT / "results" / "held" / "checks" / "baselines_easy.json").read_text())
  assert baselines.table_lines(res)[2:] == [
      "| best constant action | 52.3% | 46.2-58.4% |", "| open-loop scripted flip | 44.1% | 38.2-50.3% |",
      "| random actions | 46.1% | 40.1-52.2% |", "(searched 100 constant actions on 32 starts; 952 s)"]


@pytest.mark.slow
def test_baseline_script_runs(tmp_path):
  out = tmp_path / "b.json"
  proc = subprocess.run([sys.executable, "scripts/baselines.py", "--env", "UnderactuatedHandCubeFlipEasy",
                         "--starts", "4", "--search", "3", "--search-starts", "2", "--out", str(out),
                         "--env-set", "init.cube_yaw_noise=0.1"],
                        capture_output=True, text=True, cwd=ROOT, timeout=900,
                        env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
  assert proc.returncode == 0, proc.stderr[-2000:]
  res = json.loads(out.read_text())
  assert [b["name"] for b in res["baselines"]] == ["best constant action", "open-loop scripted flip",
                                                   "random actions"]
  assert all(0.0 <= b["success_rate"] <= 1.0 and b["starts"] == 4 for b in res["baselines"])
  assert res["env_set"] == ["init.cube_yaw_noise=0.1"]


def test_rest_check_counts_starts_and_reads_cubes_at_rest(bench):
  from mhsa_clppo.experiments import checks  # pylint: disable=import-outside-toplevel
  res, lines = checks.rest(bench, "UnderactuatedHandCubeFlip", [], 3, 5, 2.0, 0.03, 0)
  assert res["starts"] == 3 and 0 <= res["flipped"] <= res["moved"] <= 3
  assert lines[0].startswith(f"UnderactuatedHandCubeFlip: {res['moved']} of 3 starts moved")
  out, lines = checks.place_e_up(bench, "UnderactuatedHandCubeFlip", 3, 8, 0)
  assert out["dropped"] + out["at_rest"] + out["rolling"] == 3
  assert out["thresholds"]["max_lin_speed"] == bench.config.rest.max_lin_speed
  assert lines[-1].startswith("  held-success thresholds: speed <")


@pytest.mark.slow
def test_contact_check_compares_the_two_engines_per_geom_pair():
  """The contact check on the shipped policy: one row per geom pair in contact (all of them cube
  pairs: hand geoms never collide with each other), the comparison at a second solver setting,
  and the what-ifs on the palm-cube contact."""
  from mhsa_clppo.experiments import checks  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.training import loading  # pylint: disable=import-outside-toplevel
  loaded = loading.load(ROOT / "checkpoints" / "mhsa-cl-ppo")
  rec = checks.contacts(loaded, 3, 12, 3, 20, 0.0, None, 0)
  assert rec["pairs"] and all(r["states"] > 0 and "cube" in r["pair"] for r in rec["pairs"])
  assert [a["solver_iterations"] for a in rec["acceleration"]][1] == 20
  assert all(a["states_in_contact"] > 0 for a in rec["acceleration"])
  lines = checks.contact_lines(rec)
  assert lines[0].startswith("| geom pair |") and len(lines) == 2 + len(rec["pairs"]) + 2
  # The what-ifs: the palm box's cube contact as capsules (one pair in the table), plus a margin.
  rec = checks.contacts(loaded, 3, 12, 3, 0, 0.0002, (0.01, 0.004), 0)
  assert rec["margin"] == 0.0002 and rec["palm_capsules"] == [0.01, 0.004]
  labels = [r["pair"] for r in rec["pairs"]]
  assert not any(l.startswith("palm-") for l in labels)       # the box no longer collides
  assert sum(l == "palm_caps-cube (capsule-box)" for l in labels) == 1   # one row for all capsules


def test_warp_cuda_output_reaches_warps_config(monkeypatch):
  """MHSA_CLPPO_WARP_CUDA_OUTPUT=cubin makes Warp compile straight to the card's code (a start-up
  lever on a fresh GPU machine); unset, Warp chooses (None)."""
  warp = pytest.importorskip("warp")
  monkeypatch.setattr(warp.config, "cuda_output", None)    # restored after the test
  monkeypatch.setattr(warp.config, "log_level", warp.config.log_level)
  monkeypatch.setenv("MHSA_CLPPO_WARP_CUDA_OUTPUT", "cubin")
  assert hand_cube.resolve_physics("warp") == "warp" and warp.config.cuda_output == "cubin"
  monkeypatch.delenv("MHSA_CLPPO_WARP_CUDA_OUTPUT")
  assert hand_cube.resolve_physics("warp") == "warp" and warp.config.cuda_output is None


def test_physics_backend_choice(monkeypatch):
  """physics "auto" keeps MJX-JAX on a CPU; "warp" named without warp-lang stops with the install
  line (not MJX's traceback from deep inside the first step); a typo is refused; the env
  declares the backend it runs on; the key's name before 0.3.0 says the new one."""
  assert hand_cube.resolve_physics("jax") == "jax"
  if jax.default_backend() == "cpu":
    assert hand_cube.resolve_physics("auto") == "jax"
    assert envs.load("UnderactuatedHandCubeFlip").physics == "jax"
  monkeypatch.setitem(sys.modules, "warp", None)   # import warp -> ImportError
  with pytest.raises(ImportError, match=r"pip install -e \"\.\[warp\]\""):
    hand_cube.resolve_physics("warp")
  with pytest.raises(ValueError, match="physics must be one of"):
    hand_cube.resolve_physics("wrap")
  monkeypatch.setenv("MHSA_CLPPO_WARP_CUDA_OUTPUT", "sass")   # refused on any backend
  with pytest.raises(ValueError, match="MHSA_CLPPO_WARP_CUDA_OUTPUT must be auto, ptx or cubin, got 'sass'"):
    hand_cube.resolve_physics("jax")
  monkeypatch.delenv("MHSA_CLPPO_WARP_CUDA_OUTPUT")
  monkeypatch.setenv("MHSA_CLPPO_WARP_BUILD_WORKERS", "many")    # the same for the build's workers
  with pytest.raises(ValueError, match="MHSA_CLPPO_WARP_BUILD_WORKERS must be a whole number >= 1, got 'many'"):
    hand_cube.resolve_physics("jax")
  monkeypatch.delenv("MHSA_CLPPO_WARP_BUILD_WORKERS")
  with pytest.raises(ValueError, match="the key is now 'physics'"):
    envs.load("UnderactuatedHandCubeFlip", config_overrides={"impl": "jax"})


def test_warp_graph_mode_is_checked_and_reaches_mjx():
  """warp_graph_mode: every registered env has it ("auto"); a name outside the list is refused in
  one line naming the key, the value and the choices; with physics "warp" it becomes MJX's
  graph_mode ("auto": MJX's own, JAX on a CPU), with "jax" it changes nothing. Building a Warp
  env compiles nothing."""
  for name in envs.ALL_ENVS:
    assert envs.get_default_config(name).warp_graph_mode == "auto", name
  c = hand_cube.default_config()
  for mode in hand_cube.WARP_GRAPH_MODES:
    c.warp_graph_mode = mode
    hand_cube.validate_config(c)
  c.warp_graph_mode = "fast"
  with pytest.raises(ValueError) as e:
    hand_cube.validate_config(c)
  assert str(e.value) == ("warp_graph_mode must be one of auto, jax, warp, warp_staged, "
                          "warp_staged_ex, none, got 'fast'")
  jax_env = envs.load("UnderactuatedHandCubeFlip", config_overrides={"physics": "jax",
                                                                     "warp_graph_mode": "warp"})
  assert jax_env.physics == "jax"
  pytest.importorskip("warp")
  from mujoco.mjx.warp import types as mjxw_types  # pylint: disable=import-outside-toplevel
  mode = mjxw_types.GraphMode
  auto = mode.JAX if jax.default_backend() == "cpu" else mode.WARP
  for name, want in (("jax", mode.JAX), ("none", mode.NONE), ("warp_staged", mode.WARP_STAGED),
                     ("auto", auto)):
    env = envs.load("UnderactuatedHandCubeFlip",
                    config_overrides={"physics": "warp", "warp_graph_mode": name})
    assert env.physics == "warp"
    assert env.mjx_model.opt._impl.graph_mode is want, name  # pylint: disable=protected-access


def test_graph_mode_jax_on_a_gpu_runs_the_solver_without_its_conditional_loop():
  """Under warp_graph_mode "jax" on a GPU, MuJoCo Warp's solver loop must not be a conditional
  graph node (CUDA cannot nest one in XLA's command buffer); elsewhere the model is MJX's own."""
  assert hand_cube.graph_mode_options("jax", "gpu") == {"opt._impl.graph_conditional": False}
  for name, platform in (("jax", "cpu"), ("auto", "gpu"), ("warp", "gpu"), ("none", "gpu")):
    assert hand_cube.graph_mode_options(name, platform) == {}, (name, platform)
  pytest.importorskip("warp")
  env = envs.load("UnderactuatedHandCubeFlip",
                  config_overrides={"physics": "warp", "warp_graph_mode": "jax"})
  model = env.mjx_model.tree_replace(hand_cube.graph_mode_options("jax", "gpu"))
  assert not model.opt._impl.graph_conditional  # pylint: disable=protected-access
  # On this CPU the model stays as MJX made it.
  assert env.mjx_model.opt._impl.graph_conditional  # pylint: disable=protected-access
