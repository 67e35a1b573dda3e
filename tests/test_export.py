"""mhsa_clppo/export.py: the ONNX policy equals the JAX one; the CLI's errors are one line, exit 2."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("jax2onnx")
pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

import onnx  # noqa: E402

from mhsa_clppo import evaluate, export  # noqa: E402
from mhsa_clppo.envs import hand_cube  # noqa: E402
from mhsa_clppo.training import ddpg, networks  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
CKPT = ROOT / "checkpoints" / "mhsa-cl-ppo"
N_OBS = 1000
ATOL = 1e-5


def _observations(normalizer, n=N_OBS, seed=0):
  """Independent of export.sample_observations: uniform in mean +- 3 std of the normaliser."""
  mean = np.asarray(normalizer.mean, np.float64)
  count = float(normalizer.count)
  std = np.sqrt(np.maximum(np.asarray(normalizer.m2) / max(count - 1, 1), 1e-6)) if count > 1 \
      else np.ones_like(mean)
  rng = np.random.default_rng(seed)
  return (mean + std * rng.uniform(-3, 3, (n, mean.size))).astype(np.float32)


def _run_onnx(path, obs):
  opts = ort.SessionOptions()
  opts.log_severity_level = 3
  sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
  return sess.run(["action"], {"obs": obs})[0]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
  out = tmp_path_factory.mktemp("onnx") / "policy.onnx"
  rc = export.main(["--checkpoint", str(CKPT), "--onnx", str(out), "--json"])
  assert rc == 0
  return out


@pytest.mark.slow
def test_checkpoint_policy_matches_jax(exported):
  loaded = evaluate.load(CKPT)
  obs = _observations(loaded.params.normalizer)
  policy = jax.jit(loaded.policy(deterministic=True))    # the trainer's own
  want = np.asarray(policy(obs, jax.random.PRNGKey(0))[0])
  got = _run_onnx(exported, obs)
  assert got.shape == (N_OBS, 12) and got.dtype == np.float32
  assert np.max(np.abs(got - want)) <= ATOL
  assert np.all(np.abs(got) <= 1.0)
  # any batch size, one observation included
  np.testing.assert_allclose(_run_onnx(exported, obs[:1]), want[:1], rtol=0, atol=ATOL)
  np.testing.assert_allclose(_run_onnx(exported, obs[:7]), want[:7], rtol=0, atol=ATOL)


@pytest.mark.slow
def test_metadata_and_signature(exported):
  loaded = evaluate.load(CKPT)
  model = onnx.load(str(exported))
  meta = {p.key: p.value for p in model.metadata_props}
  assert json.loads(meta["obs_names"]) == list(hand_cube.OBS_NAMES)
  assert len(json.loads(meta["action_names"])) == 12 and "position targets" in meta["action_layout"]
  assert meta["algo"] == "mhsa-cl-ppo" and meta["mhsa"] == "true"
  assert int(meta["env_steps_trained"]) == loaded.env_steps
  (inp,), (outp,) = model.graph.input, model.graph.output
  assert inp.name == "obs" and outp.name == "action"
  in_dims = inp.type.tensor_type.shape.dim
  assert in_dims[0].dim_param and not in_dims[0].dim_value and in_dims[1].dim_value == 27
  assert outp.type.tensor_type.shape.dim[1].dim_value == 12
  assert inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT


def _perturbed(params, key, scale=0.1):
  leaves, tree = jax.tree.flatten(params)
  keys = jax.random.split(key, len(leaves))
  return jax.tree.unflatten(tree, [x + scale * jax.random.normal(k, x.shape, x.dtype)
                                   for x, k in zip(leaves, keys)])


@pytest.mark.parametrize("kind", ["ppo-mlp", "ddpg", "mhsa-history"])
def test_other_actors_match_jax(kind, tmp_path):
  """A plain-MLP PPO actor (PPO / CL-PPO rows), DDPG's mu(s) and an MHSA actor over the 54
  floats of the env's obs_history 2, with non-trivial weights and normaliser (random, not
  trained: the conversion is what is tested)."""
  key = jax.random.PRNGKey(7)
  n = 54 if kind == "mhsa-history" else 27
  actor = {"ppo-mlp": networks.Actor(use_mhsa=False, hidden=64), "ddpg": ddpg.DetActor(12, 64),
           "mhsa-history": networks.Actor(hidden=32, head_dim=4)}[kind]
  params = _perturbed(jax.jit(actor.init)(key, jnp.zeros((1, n))), key)
  k1, k2 = jax.random.split(key)
  norm = networks.NormalizerState(jax.random.normal(k1, (n,)),
                                  50.0 * jnp.exp(jax.random.normal(k2, (n,))), jnp.asarray(51.0))
  path = tmp_path / f"{kind}.onnx"
  res = export.export_onnx(actor, params, norm, path, metadata={"algo": kind}, check=None)
  assert res["action_size"] == 12 and path.is_file()
  obs = _observations(norm)
  out = jax.jit(actor.apply)(params, networks.normalize(norm, jnp.asarray(obs)))
  want = np.asarray(out[0] if isinstance(out, tuple) else out)
  assert np.max(np.abs(_run_onnx(path, obs) - want)) <= ATOL


def test_onnx_runner_times_a_policy_and_refuses_what_it_cannot_run(tmp_path, capsys):
  """onnx_runner's latency timing and its errors on a small exported actor (its episodes on
  plain MuJoCo are the slow test below)."""
  from mhsa_clppo import onnx_runner  # pylint: disable=import-outside-toplevel
  actor = networks.Actor(use_mhsa=False, hidden=16)
  params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 27)))
  path = tmp_path / "mlp.onnx"
  export.export_onnx(actor, params, networks.normalizer_init(27), path, metadata={"algo": "ppo"},
                     check=None)
  sess, meta = onnx_runner.load_session(path)
  lat = onnx_runner.latency(sess, np.zeros(27), calls=20, warmup=2)
  assert lat["calls"] == 20 and 0 < lat["median_us"] <= lat["p99_us"], lat
  with pytest.raises(onnx_runner.RunnerError, match="names no env"):
    onnx_runner.make_env(meta)
  assert onnx_runner.main(["--onnx", str(tmp_path / "nope.onnx"), "--latency-calls", "0"]) == 2
  assert capsys.readouterr().err.startswith(f"error: cannot load {tmp_path / 'nope.onnx'}")


def _cli(argv, capsys):
  rc = export.main(argv)
  err = capsys.readouterr().err.strip().splitlines()
  return rc, err


@pytest.mark.parametrize("case", ["no-checkpoint", "not-a-checkpoint", "suffix", "no-folder",
                                  "folder", "no-args"])
def test_cli_errors(case, tmp_path, capsys):
  good_out = str(tmp_path / "p.onnx")
  argv = {
      "no-checkpoint": ["--checkpoint", str(tmp_path / "nope"), "--onnx", good_out],
      "not-a-checkpoint": ["--checkpoint", str(tmp_path), "--onnx", good_out],
      "suffix": ["--checkpoint", str(CKPT), "--onnx", str(tmp_path / "p.onx")],
      "no-folder": ["--checkpoint", str(CKPT), "--onnx", str(tmp_path / "missing" / "p.onnx")],
      "folder": ["--checkpoint", str(CKPT), "--onnx", str(tmp_path / "d.onnx")],
      "no-args": ["--onnx", good_out],
  }[case]
  if case == "folder":
    (tmp_path / "d.onnx").mkdir()
  rc, err = _cli(argv, capsys)
  assert rc == 2
  assert len(err) == 1 and err[0].startswith("error: "), err
  assert not (tmp_path / "p.onnx").exists()


@pytest.mark.slow
def test_cli_module_entry_point(tmp_path):
  """`python -m mhsa_clppo.export` with a bad path: exit 2, one line on stderr, nothing else."""
  res = subprocess.run([sys.executable, "-m", "mhsa_clppo.export", "--checkpoint",
                        str(tmp_path / "nope"), "--onnx", str(tmp_path / "p.onnx")],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
  assert res.returncode == 2
  assert res.stderr.strip().count("\n") == 0 and res.stderr.startswith("error: "), res.stderr
  assert "nope" in res.stderr and res.stdout == ""


@pytest.mark.slow
def test_onnx_runner_flips_on_plain_mujoco(exported, capsys):
  from mhsa_clppo import onnx_runner  # pylint: disable=import-outside-toplevel
  res = onnx_runner.run(str(exported), episodes=6, seed=1, latency_calls=200)
  assert res["env"] == "UnderactuatedHandCubeFlipLegacy" and res["episodes"] == 6
  assert res["success_rate"] >= 0.8, res          # this policy flips ~99.5% there
  lat = res["latency"]
  assert lat["calls"] == 200 and 0 < lat["median_us"] <= lat["p99_us"] < 1e6, lat
  assert "policy latency  median" in onnx_runner.format_result(res)
  assert onnx_runner.main(["--onnx", str(exported), "--episodes", "0"]) == 2
  assert "must be positive" in capsys.readouterr().err
  assert onnx_runner.main(["--onnx", str(exported), "--latency-calls", "-1"]) == 2
  assert "--latency-calls must be >= 0" in capsys.readouterr().err
  assert onnx_runner.run(str(exported), episodes=1, latency_calls=0)["latency"] is None


@pytest.mark.slow
def test_onnx_runner_same_starts_as_evaluate(exported, capsys):
  """--same-starts: the ONNX policy on plain MuJoCo ends each episode as evaluate's mujoco
  backend does, at the same step (same start, same observation noise; the two policies differ
  by ~1e-6). The numpy starts are other episodes."""
  from mhsa_clppo import onnx_runner  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.experiments import checks  # pylint: disable=import-outside-toplevel
  n, seed = 16, 3
  d = checks.paired_onnx(evaluate.load(CKPT), str(exported), n, seed)
  assert d["runs"]["onnx"]["starts"] == "evaluate's" and d["runs"]["mjx"]["backend"] == "mjx"
  assert d["same_outcome_and_length_onnx_mujoco"] == n and d["onnx_mujoco_differ"] == [], d
  assert d["onnx_success_rate"] == d["mujoco_success_rate"]
  assert d["same_outcome_onnx_mjx"] == d["same_outcome_mujoco_mjx"] <= n
  numpy_starts = onnx_runner.run(str(exported), n, seed, latency_calls=0, return_episodes=True)
  same = onnx_runner.run(str(exported), n, seed, latency_calls=0, same_starts=True,
                         return_episodes=True)
  assert numpy_starts["per_episode"]["length"] != same["per_episode"]["length"]
  argv = ["--onnx", str(exported), "--episodes", "2", "--same-starts", "--latency-calls", "0"]
  assert onnx_runner.main(argv) == 0
  assert "seed 0 (evaluate's starts)" in capsys.readouterr().out
