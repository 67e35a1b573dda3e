"""The env's obs_history option (not the paper's, off by default): the last k frames of the
27-float observation, newest first, in the MJX env, its plain-MuJoCo twin, the trainers and the
exports. The MJX tests share one jitted reset and step of the first hand with k = 2 (the step
takes ~20 s to compile on a 2-core CPU); the rest compile nothing of the hand."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from mhsa_clppo import envs, episodes
from mhsa_clppo.envs import hand_cube, hand_cube_mujoco
from mhsa_clppo.training import networks, ppo

ENV_NAME = "UnderactuatedHandCubeFlipLegacy"
K, B, N = 2, 4, hand_cube.OBS_SIZE


@pytest.fixture(scope="module")
def sim():
  """(env with obs_history K, jit(vmap(reset)), jit(vmap(step))) on batches of B."""
  env = envs.load(ENV_NAME, config_overrides={"obs_history": K})
  return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def test_the_default_is_the_papers_27_floats():
  env = envs.load(ENV_NAME)
  assert env.config.obs_history == 1 and env.observation_size == N
  assert env.obs_names() == list(hand_cube.OBS_NAMES)
  frame = np.arange(N, dtype=np.float64)
  assert env.stack_frames(frame, xp=np) is frame and env.stack_frames(frame, -frame, xp=np) is frame


@pytest.mark.parametrize("bad", [0, -1, "2", 1.5, True])
def test_a_bad_obs_history_is_one_line(bad):
  c = ml_collections.ConfigDict(dict(hand_cube.legacy_config().to_dict(), obs_history=bad))
  with pytest.raises(ValueError) as e:
    hand_cube.validate_config(c)
  assert str(e.value).startswith("obs_history must be") and "\n" not in str(e.value)


@pytest.mark.parametrize("value", ["0", '"2"'])
def test_train_cli_refuses_a_bad_obs_history_and_writes_nothing(value, tmp_path, capsys):
  from mhsa_clppo.training import cli  # pylint: disable=import-outside-toplevel
  out = tmp_path / "run"
  assert cli.main(["--env", ENV_NAME, "--env-set", f"obs_history={value}", "--out", str(out),
                   "--total-steps", "100"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "obs_history" in err[0], err
  assert not out.exists()


def test_reset_repeats_the_first_frame_and_each_step_shifts_the_history(sim):
  env, reset, step = sim
  assert env.observation_size == K * N and len(env.obs_names()) == K * N
  assert env.obs_names()[N + 4] == "q_index_prox@t-1"
  s = reset(jax.random.split(jax.random.PRNGKey(0), B))
  obs = np.asarray(s.obs)
  assert obs.shape == (B, K * N) and np.isfinite(obs).all()
  np.testing.assert_array_equal(obs[:, N:], obs[:, :N])     # a start reads as a cube at rest
  rng = np.random.default_rng(0)
  for _ in range(3):
    prev = np.asarray(s.obs)
    s = step(s, jnp.asarray(rng.uniform(-1, 1, (B, hand_cube.ACTION_SIZE)), jnp.float32))
    obs = np.asarray(s.obs)
    assert obs.shape == (B, K * N) and np.isfinite(obs).all()
    np.testing.assert_array_equal(obs[:, N:], prev[:, :N])
  assert not np.array_equal(obs[:, :N], obs[:, N:])          # random actions moved the hand


def test_mjx_and_the_plain_mujoco_twin_stack_the_same_observation(sim):
  """Evaluation's two backends from the same starts (episodes.evaluation_starts): equal at the
  start, so after one step equal in the older frame; the newest frames of 3 steps under a hold
  action within the simulators' own differences (up to ~2e-3 here, a settling cube)."""
  env, reset, step = sim
  twin = hand_cube_mujoco.HandCubeMujoco(env)
  idx = np.arange(B, dtype=np.int32)
  eps, obs, _ = episodes.evaluation_starts(twin, 0, idx)
  s = reset(episodes.episode_keys(jax.random.PRNGKey(0), jnp.asarray(idx))[0])
  assert obs.shape == (B, K * N)
  np.testing.assert_allclose(obs, np.asarray(s.obs), rtol=0, atol=1e-6)
  hold = env.hold_action(obs[:, 2:8], xp=np)
  for t in range(3):
    s = step(s, jnp.asarray(hold, jnp.float32))
    obs = np.stack([twin.step(ep, a)[0] for ep, a in zip(eps, hold)])
    np.testing.assert_allclose(obs, np.asarray(s.obs), rtol=0, atol=1e-2)
    if t == 0:
      np.testing.assert_allclose(obs[:, N:], np.asarray(s.obs)[:, N:], rtol=0, atol=1e-6)


def test_older_frames_keep_the_noise_they_were_seen_with():
  """Plain MuJoCo, the randomised env with observation noise and 3 frames: each step's older
  frames are the previous observation's newest ones, noise and all; a copied episode runs on
  with a history of its own."""
  env = envs.load("UnderactuatedHandCubeFlipDR", config_overrides={"obs_history": 3})
  twin = hand_cube_mujoco.HandCubeMujoco(env)
  ep, obs = twin.reset(np.random.default_rng(0))
  assert obs.shape == (3 * N,) and (obs.reshape(3, N) == obs[:N]).all()
  hold = env.hold_action(obs[2:8], xp=np)
  for _ in range(3):
    prev = obs
    obs, *_ = twin.step(ep, hold)
    np.testing.assert_array_equal(obs[N:], prev[:2 * N])
  d = ep.data
  clean = env.observation(d.qpos, d.qvel, d.qfrc_actuator, np.float64(0.0), xp=np)
  assert np.abs(obs[:N] - clean).max() > 1e-4                # the newest frame is noisy
  other = ep.copy()
  twin.step(other, hold)
  np.testing.assert_array_equal(ep.obs, obs)


def _small_cfg(algo, k, **kw):
  """A trainer config on the first hand with obs_history k: 4 envs x 4 steps, small networks."""
  cfg = ppo.default_config(algo, ENV_NAME)
  cfg.env.obs_history = k
  cfg.update(num_envs=4, unroll_length=4, num_minibatches=2, num_epochs=1, hidden=32, head_dim=4, **kw)
  return cfg


@pytest.mark.parametrize("algo,asymmetric,k", [("mhsa-cl-ppo", True, 2), ("ppo", False, 3)])
def test_the_trainers_size_from_the_stacked_observation(algo, asymmetric, k):
  """Shapes only (traced, not compiled): the actor, critic and normaliser read 27 k floats."""
  cfg = _small_cfg(algo, k, asymmetric_critic=asymmetric)
  agent = ppo.make_agent(cfg)
  state = jax.eval_shape(lambda key: ppo.init_state(agent, key), jax.random.PRNGKey(0))
  state, metrics = jax.eval_shape(lambda s: ppo.train_chunk(agent, s, 1), state)
  assert state.env_state.obs.shape == (4, k * N) and state.normalizer.mean.shape == (k * N,)
  priv = agent.env.privileged_size if asymmetric else 0
  assert state.critic_params["params"]["Dense_0"]["kernel"].shape == (k * N + priv, 128)
  if cfg.use_mhsa:
    assert state.actor_params["params"]["mhsa"]["embed_w"].shape == (k * N, 3 * 4)
  assert metrics["policy_loss"].shape == (1,)


def test_the_xla_mhsa_layer_takes_54_tokens_and_pallas_only_32(monkeypatch):
  s = jax.random.normal(jax.random.PRNGKey(0), (5, K * N))
  fused, plain = networks.MHSA(head_dim=4), networks.MHSA(head_dim=4, fused_grad=False)
  params = jax.jit(fused.init)(jax.random.PRNGKey(1), s)
  w = jnp.cos(jnp.arange(K * N, dtype=s.dtype))
  loss = lambda layer: lambda p, x: jnp.sum(jnp.sin(layer.apply(p, x)) * w)
  got = jax.jit(jax.grad(loss(fused), argnums=(0, 1)))(params, s)
  want = jax.jit(jax.grad(loss(plain), argnums=(0, 1)))(params, s)
  for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
    np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5)
  monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
  cfg = ppo.default_config()
  assert ppo.uses_pallas(cfg, N) and not ppo.uses_pallas(cfg, K * N)


@pytest.mark.slow
def test_a_history_run_trains_restores_exports_and_keeps_its_observation(tmp_path):
  """Two updates of MHSA-CL-PPO on the first hand with obs_history 2, then the paths that read
  a run back: the checkpoint restore, the slim export, the ONNX export (and onnx_runner's
  single-observation timing), and --env-set refusing another history."""
  from mhsa_clppo import export, onnx_runner  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.training import loading, run, slim  # pylint: disable=import-outside-toplevel
  pytest.importorskip("jax2onnx")
  pytest.importorskip("onnxruntime")
  cfg = _small_cfg("mhsa-cl-ppo", K, total_steps=2 * 4 * 4, updates_per_call=1, checkpoint_every=1)
  state = run.train(cfg, tmp_path / "run", log=lambda _: None, plot=False)["final_state"]
  for f in ("actor_params", "critic_params", "normalizer"):
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(getattr(state, f))), f
  slim.write(tmp_path / "run", tmp_path / "slim", tmp_path)
  for path in (tmp_path / "run", tmp_path / "slim"):
    loaded = loading.load(path)
    assert loaded.env.observation_size == K * N
    for x, y in zip(jax.tree.leaves(loaded.params), jax.tree.leaves((state.actor_params, state.normalizer))):
      np.testing.assert_array_equal(x, y)
  onnx_path = tmp_path / "policy.onnx"
  res = export.export_checkpoint(tmp_path / "slim", onnx_path, check=200)
  assert res["max_abs_diff"] <= 1e-5, res
  sess, meta = onnx_runner.load_session(onnx_path)
  assert sess.get_inputs()[0].shape[1] == K * N
  assert meta["obs_names"].count("@t-1") == N
  assert onnx_runner.latency(sess, np.zeros(K * N), calls=5, warmup=1)["calls"] == 5
  with pytest.raises(loading.LoadError, match="keep obs_history as trained"):
    loading.with_env(loaded, {"obs_history": 1})
