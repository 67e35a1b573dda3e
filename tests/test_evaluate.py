"""mhsa_clppo/evaluate.py: evaluation from orbax checkpoints, its errors, and the MuJoCo backend.

Compiles are the cost on a 2-core CPU (about a minute each), so the module builds one tiny
checkpoint (one PPO update through run.train), restores it once (`loaded`) and compiles one MJX
evaluation program: every MJX evaluation below goes through `_eval` (NUM_ENVS envs,
deterministic, with the attention map), the CLI subprocess too, which finds that program in the
persistent compile cache. The stochastic policy is exercised on the MuJoCo backend, which
compiles only the policy. Those tests are the slow tier. The fast tier trains nothing on the hand:
its error tests read the shared toy run (tests/conftest.py) or a fresh PPO learner saved as step
0 (`ppo_dir`), which also evaluates on the MuJoCo backend.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mhsa_clppo import envs, evaluate as ev, utils
from mhsa_clppo.envs import hand_cube, hand_cube_mujoco
from mhsa_clppo.training import checkpoint, loading, manifest, ppo, run
from tests.toy_env import ToyReach, default_config as toy_config

ROOT = pathlib.Path(__file__).resolve().parents[1]
NUM_ENVS = 8
EPISODES = 13           # not a multiple of NUM_ENVS: the last round is partly padding
SEED = 3

envs.register("ToyReach", ToyReach, toy_config)


def _enable_cache():
  utils.enable_compile_cache()
  try:  # a test module before this one may have compiled before the cache was configured
    from jax._src import compilation_cache  # pylint: disable=import-outside-toplevel
    compilation_cache.reset_cache()
  except Exception:  # pylint: disable=broad-except
    pass


_enable_cache()


def tiny_cfg(algo="mhsa-cl-ppo"):
  c = ppo.default_config(algo)
  c.num_envs, c.unroll_length, c.num_minibatches, c.num_epochs = 8, 8, 2, 1
  c.updates_per_call, c.total_steps, c.checkpoint_every = 1, 64, 1
  c.hidden, c.head_dim = 32, 4
  return c


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
  out = tmp_path_factory.mktemp("evalrun")
  run.train(tiny_cfg(), out, log=lambda _: None, plot=False)
  return out


@pytest.fixture(scope="module")
def loaded(run_dir):
  return ev.load(run_dir)


def _eval(loaded, out_dir, **kw):
  """The one compiled MJX program: NUM_ENVS envs, deterministic, attention on."""
  kw = dict(dict(episodes=EPISODES, seed=SEED), **kw)
  return ev.evaluate(loaded, num_envs=NUM_ENVS, attention=out_dir / "attention.png",
                     return_episodes=True, **kw)


@pytest.fixture(scope="module")
def result(loaded, tmp_path_factory):
  return _eval(loaded, tmp_path_factory.mktemp("eval"))


@pytest.fixture(scope="module")
def ppo_dir(tmp_path_factory):
  """A checkpoint of a policy without MHSA: a fresh learner state saved as step 0."""
  out = tmp_path_factory.mktemp("pporun")
  cfg = tiny_cfg("ppo")
  state = ppo.init_state(ppo.make_agent(cfg), jax.random.PRNGKey(0))
  mgr = checkpoint.manager(out)
  checkpoint.save(mgr, 0, state)
  mgr.close()
  manifest.write(out, cfg.to_dict(), manifest.provenance("jax", 0, cfg.num_envs, cfg.num_minibatches))
  return out


def _numbers(res):
  """The result without timings and output paths."""
  out = {k: v for k, v in res.items() if k not in ("wall_s", "compile_s", "rollout_s")}
  if "attention" in out:
    out["attention"] = {k: v for k, v in out["attention"].items() if k != "png"}
  return out


def _copy_step(run_dir, dst) -> pathlib.Path:
  """The run's latest step folder copied into a run folder `dst`, with its run.json."""
  src = checkpoint.find_step_dir(run_dir)
  shutil.copytree(src, dst / "checkpoints" / src.name)
  shutil.copy(pathlib.Path(run_dir) / manifest.FILE, dst)
  return dst / "checkpoints" / src.name


def _cli(argv, capsys):
  rc = ev.main([str(a) for a in argv])
  out, err = capsys.readouterr()
  return rc, out, err


# --- the evaluation --------------------------------------------------------------------------
@pytest.mark.slow
def test_restores_agent_from_saved_config(loaded, run_dir):
  assert loaded.algo == "mhsa-cl-ppo" and loaded.config.hidden == 32
  assert loaded.step == 1 and loaded.env_steps == 64
  assert loaded.step_dir == checkpoint.find_step_dir(run_dir)
  restored = loaded.params.actor_params["params"]["fc"]["kernel"]
  assert restored.shape == (27, 32) and np.all(np.isfinite(restored))
  # The same policy as the trainer's own state at the end of training.
  saved = checkpoint.restore(loaded.step_dir, ppo.init_state(loaded.agent, jax.random.PRNGKey(0)))
  np.testing.assert_array_equal(restored, saved.actor_params["params"]["fc"]["kernel"])


@pytest.mark.slow
def test_counts_exactly_n_episodes(result):
  assert result["episodes"] == EPISODES
  pe = result["per_episode"]
  assert pe["index"] == list(range(EPISODES))
  assert len(pe["outcome"]) == EPISODES and min(pe["outcome"]) >= 0
  rates = result["success_rate"] + result["drop_rate"] + result["timeout_rate"] + result["unstable_rate"]
  assert rates == pytest.approx(1.0)
  assert result["successes"] == sum(o == ev.SUCCESS for o in pe["outcome"])
  assert result["rounds"] == 1 and result["num_envs"] == NUM_ENVS and result["physics"] == "jax"
  assert 1 <= min(pe["length"]) and max(pe["length"]) <= result["episode_length"]
  lo, hi = result["success_ci95"]
  assert lo <= result["success_rate"] <= hi
  if result["successes"]:
    succ_len = [n for n, o in zip(pe["length"], pe["outcome"]) if o == ev.SUCCESS]
    assert result["min_steps"] == min(succ_len)
    assert result["avg_steps"] == pytest.approx(np.mean(succ_len))
  assert result["mean_return"] == pytest.approx(np.mean(pe["ret"]), rel=1e-5)
  for key in ("success_rate", "success_ci95", "drop_rate", "timeout_rate", "unstable_rate",
              "avg_steps", "min_steps", "mean_return", "episodes", "algo", "checkpoint_step",
              "env_steps_trained", "backend", "device", "wall_s"):
    assert key in result


@pytest.mark.slow
def test_same_seed_same_numbers_and_episodes_independent_of_n(loaded, result, tmp_path):
  again = _eval(loaded, tmp_path)
  assert _numbers(again) == _numbers(result)
  # Episode i depends on (seed, i) only: the first 5 of 13 are the 5 of a 5-episode run.
  five = _eval(loaded, tmp_path, episodes=5)
  assert five["episodes"] == 5
  for k in ("outcome", "length", "ret"):
    assert five["per_episode"][k] == result["per_episode"][k][:5]
  other = _eval(loaded, tmp_path, seed=SEED + 1)
  assert other["per_episode"]["ret"] != result["per_episode"]["ret"]


@pytest.mark.slow
def test_progress_moves_between_device_calls_and_changes_no_number(loaded, result, tmp_path,
                                                                    capsys, monkeypatch):
  """The MJX runner reports finished episodes after each device call (a quarter episode length
  of steps; 13 episodes in 8 slots take several), and the numbers are those of the run without
  progress. On a non-tty stderr each report past its limits (set to 0 here) is
  a line."""
  monkeypatch.setattr(ev.runners.Progress, "EVERY_FRACTION", 0.0)
  monkeypatch.setattr(ev.runners.Progress, "EVERY_S", 0.0)
  reports, update = [], ev.runners.Progress.update
  monkeypatch.setattr(ev.runners.Progress, "update",
                      lambda self, done: (reports.append(done), update(self, done))[1])
  shown = _eval(loaded, tmp_path, log=lambda _: None)
  assert _numbers(shown) == _numbers(result)
  assert len(reports) >= 3, reports
  assert reports == sorted(reports) and reports[-1] == EPISODES and 0 < reports[-2] < EPISODES
  lines = [l for l in capsys.readouterr().err.splitlines() if l.startswith("evaluated ")]
  assert lines and all(f"/{EPISODES} episodes" in l for l in lines), lines


def test_progress_lines_on_a_non_tty(monkeypatch):
  """Without a terminal: a line at each further 10% of the episodes, at most one per 10 s, none
  at the end (the table follows)."""
  import io  # pylint: disable=import-outside-toplevel
  clock = [0.0]
  monkeypatch.setattr(ev.runners.time, "time", lambda: clock[0])
  out = io.StringIO()
  bar = ev.runners.Progress(1000, stream=out)
  for t, done in ((5, 300), (12, 350), (13, 400), (20, 420), (30, 460), (31, 600), (45, 1000)):
    clock[0] = float(t)
    bar.update(done)
  bar.close()
  lines = out.getvalue().splitlines()
  assert lines == ["evaluated 350/1,000 episodes (35%), 29.2 episodes/s, about 22 s left",
                   "evaluated 460/1,000 episodes (46%), 15.3 episodes/s, about 35 s left"], lines
  quiet = io.StringIO()
  ev.runners.Progress(10, enabled=False, stream=quiet).update(10)
  assert not quiet.getvalue()


def test_table_names_a_warm_starts_first_stage():
  res = json.loads((ROOT / "results" / "task" / "eval_benchmark-cpu-4m_10k.json").read_text())
  assert "warm-started" not in ev.format_table(res)
  res["init_from"] = {"checkpoint": "checkpoints/x/checkpoints/9", "env_steps_trained": 182_845_440,
                      "env_name": "UnderactuatedHandCubeFlip"}
  assert ("4,014,080 env steps trained, warm-started from checkpoints/x/checkpoints/9: "
          "182,845,440 env steps on UnderactuatedHandCubeFlip)") in ev.format_table(res)
  # A warm start of a warm start names every stage.
  res["init_from"] = {"checkpoint": "checkpoints/y/checkpoints/7", "env_steps_trained": 3_014_656,
                      "env_name": "UnderactuatedHandCubeFlipDR", "init_from": res["init_from"]}
  assert ("warm-started from checkpoints/y/checkpoints/7: 3,014,656 env steps on "
          "UnderactuatedHandCubeFlipDR, itself warm-started from checkpoints/x/checkpoints/9: "
          "182,845,440 env steps on UnderactuatedHandCubeFlip)") in ev.format_table(res)


def test_wilson_interval():
  lo, hi = ev.wilson_interval(8231, 10_000)
  assert lo == pytest.approx(0.8155, abs=5e-4) and hi == pytest.approx(0.8305, abs=5e-4)
  assert ev.wilson_interval(0, 10)[0] == 0.0 and ev.wilson_interval(10, 10)[1] == pytest.approx(1.0)


@pytest.mark.slow
def test_attention_map(result):
  att = result["attention"]
  assert pathlib.Path(att["png"]).stat().st_size > 10_000
  assert att["heads"] == 3 and att["states"] == sum(result["per_episode"]["length"])
  assert list(att["received"]) == list(hand_cube.OBS_NAMES)
  # Each query's weights sum to 1, so the mean over queries of what each key receives does too.
  assert sum(att["received"].values()) == pytest.approx(1.0, abs=1e-4)
  assert [k for k, _ in att["top_keys"]] == sorted(att["received"], key=att["received"].get,
                                                   reverse=True)[:5]


@pytest.mark.slow
def test_cli_json_agrees_with_function_and_renders_video(run_dir, result, tmp_path):
  gif, thumb = tmp_path / "eval.gif", tmp_path / "thumb.png"
  env = dict(os.environ, PYTHONPATH=str(ROOT))
  proc = subprocess.run(
      [sys.executable, "-m", "mhsa_clppo.evaluate", "--checkpoint", str(run_dir), "--episodes",
       str(EPISODES), "--num-envs", str(NUM_ENVS), "--seed", str(SEED), "--json", "--video",
       str(gif), "--video-size", "160", "120", "--thumbnail", str(thumb), "--attention",
       str(tmp_path / "attention.png")],
      capture_output=True, text=True, env=env, timeout=600, cwd=ROOT)
  if proc.returncode != 0 and "rendering failed" in proc.stderr:
    pytest.skip(f"no offscreen OpenGL here: {proc.stderr.strip().splitlines()[-1]}")
  assert proc.returncode == 0, proc.stderr
  assert "success rate" in proc.stdout
  cli = json.loads(proc.stdout.strip().splitlines()[-1])
  want = {k: v for k, v in _numbers(result).items() if k not in ("per_episode", "attention")}
  got = {k: v for k, v in _numbers(cli).items()
         if k not in ("video", "video_episodes", "thumbnail", "attention")}
  assert cli["attention"]["received"] == pytest.approx(result["attention"]["received"])
  assert got.keys() == want.keys()
  for k, v in want.items():
    assert got[k] == (pytest.approx(v) if isinstance(v, float) else v), k
  from PIL import Image  # pylint: disable=import-outside-toplevel
  with Image.open(gif) as img:
    assert img.size == (160, 120) and img.n_frames > 5
  with Image.open(thumb) as img:
    assert img.size == (3 * 160, 120)
  assert [e["index"] for e in cli["video_episodes"]]


# --- the MuJoCo backend ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def mjx_env():
  # The overhang start: there the cube rests on the palm through these few steps, so the two
  # simulators stay close enough for tight tolerances. On the benchmark the fingers under the
  # cube move it from the first step, and contact chaos alone drifts its quaternion by ~0.01 in
  # 5 steps (measured); the paired check compares whole episodes there instead.
  env = envs.load("UnderactuatedHandCubeFlipOverhang")
  return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


@pytest.mark.slow
def test_mujoco_backend_obs_match_mjx(mjx_env):
  """Reset and 5 steps of a fixed action: the MuJoCo backend's obs track the MJX env's.

  At reset they are equal; then the simulators drift apart a little (measured: hand joints
  1e-4 rad, cube 0.4 mm and 0.003 in its quaternion after 5 steps), so the tolerances are a few
  times that, far below what a wrong obs construction or action mapping gives."""
  env, reset, step = mjx_env
  sim = hand_cube_mujoco.HandCubeMujoco(env)
  state = reset(jax.random.split(jax.random.PRNGKey(1), 2))
  ep, obs = sim.start(np.asarray(state.pipeline_state.qpos[0]), np.asarray(state.pipeline_state.ctrl[0]))
  np.testing.assert_allclose(obs, np.asarray(state.obs[0]), atol=1e-6)
  action = np.array([0.2, 0.4, -0.2, -0.2, -0.3, -0.3, 0.5, 0.5, 0.5, 0.5, 0.0, 0.0])
  tol = [(slice(0, 2), 1e-2), (slice(2, 8), 1e-3), (slice(8, 14), 0.05), (slice(14, 20), 5e-3),
         (slice(20, 23), 1e-3), (slice(23, 27), 1e-2)]   # align+drop, q, qd, tau, cube pos, quat
  for t in range(5):
    state = step(state, jnp.broadcast_to(jnp.asarray(action, jnp.float32), (2, 12)))
    obs, reward, done, flags = sim.step(ep, action, float(state.info["target"][0]))
    mjx_obs = np.asarray(state.obs[0])
    np.testing.assert_allclose(np.asarray(state.pipeline_state.ctrl[0]), ep.data.ctrl, atol=1e-6)
    for sl, atol in tol:
      np.testing.assert_allclose(obs[sl], mjx_obs[sl], atol=atol, err_msg=f"step {t}, obs[{sl}]")
    assert obs[0] == pytest.approx(float(hand_cube.delta_align_quat(obs[23:27])), abs=1e-9)
    assert obs[0] == pytest.approx(float(mjx_obs[0]), abs=1e-2) and flags["align"] == obs[0]
    for k in ("dropped", "success", "unstable"):
      assert flags[k] == float(state.metrics[k][0]), k
    assert flags["unstable"] == 0.0 and done == bool(state.done[0])
    assert reward == pytest.approx(float(state.reward[0]), abs=0.2)   # 8 x the align drift


@pytest.mark.slow
def test_mujoco_backend_exact_count_and_stochastic_policy(loaded):
  run = lambda **kw: ev.evaluate(loaded, episodes=3, seed=SEED, num_envs=2, backend="mujoco",
                                 return_episodes=True, **kw)
  res = run()
  assert res["backend"] == "mujoco" and res["physics"] == "mujoco"
  assert res["episodes"] == 3 and res["rounds"] == 2
  assert res["per_episode"]["index"] == [0, 1, 2]
  assert 0.0 <= res["success_rate"] <= 1.0 and "MuJoCo" in res["device"]
  stoch = run(deterministic=False)
  assert stoch["policy"] == "stochastic" and stoch["episodes"] == 3
  assert _numbers(run(deterministic=False)) == _numbers(stoch)   # same seed, same noise
  assert stoch["per_episode"]["ret"] != res["per_episode"]["ret"]


@pytest.mark.slow
def test_paired_check_compares_the_same_episodes(loaded):
  from mhsa_clppo.experiments import checks  # pylint: disable=import-outside-toplevel
  d = checks.paired(loaded, 4, 0)
  assert d["episodes"] == 4 and 0 <= d["same_outcome"] <= 1 and d["mjx_float"] == "float32"
  assert d["start"]["cube_yaw_noise"] >= 0 and "MuJoCo" in d["mujoco_device"]
  # Rates from the same 4 episodes: they can differ by at most the episodes that differ.
  assert abs(d["mjx_success_rate"] - d["mujoco_success_rate"]) <= 1 - d["same_outcome"] + 1e-9
  # MJX against itself with another batch size: the chaos ceiling of the agreement.
  d = checks.paired(loaded, 4, 0, against="mjx-batch", other_num_envs=2)
  assert d["against"].startswith("MJX with 2 episodes at once") and "other_success_rate" in d
  assert "mujoco_success_rate" not in d


@pytest.mark.slow
def test_robustness_rows_in_both_simulators_and_a_rerun_of_some_cells(run_dir, tmp_path):
  from mhsa_clppo.experiments import robustness as rob  # pylint: disable=import-outside-toplevel
  env_set = ["init.finger_noise=0.02"]
  here = loading.load_with_env_set(run_dir, env_set)
  d = rob.run_table(here, ["friction x0.5"], ["mjx", "mujoco"], 2, 0, env_set=env_set)
  assert d["env_set"] == ["init.finger_noise=0.02"]
  (row,) = d["rows"]
  assert row["name"] == "friction x0.5" and row["overrides"]["randomize.friction"] == (0.5, 0.5)
  assert "MuJoCo" in row["mujoco"]["device"] and 0 <= row["mjx"]["success_rate"] <= 1
  png = tmp_path / "r.png"
  rob.plot(d, png)
  assert png.stat().st_size > 1000 and any(l.startswith("| friction x0.5 |") for l in rob.table_lines(d))
  # A rerun of some cells of the saved table (robustness.py --update): the row's mjx cell and the
  # other row are new, the mujoco cell is kept, and the rerun is recorded.
  kept = json.loads(json.dumps(row["mujoco"]))
  saved = json.loads(json.dumps(d))
  new = rob.run_table(here, ["friction x0.5", "nominal"], ["mjx"], 2, 0, env_set=env_set)
  assert rob.mismatch(saved, new) == ""
  m = rob.merge(saved, new)
  assert [r["name"] for r in m["rows"]] == ["friction x0.5", "nominal"]
  assert m["rows"][0]["mujoco"] == kept and "mujoco" not in m["rows"][1]
  assert m["updates"][-1]["rows"] == ["friction x0.5", "nominal"] and m["backends"] == ["mjx", "mujoco"]
  assert any(l.startswith("| nominal |") for l in rob.table_lines(m))
  assert "episodes differs" in rob.mismatch(saved, dict(new, episodes=3))
  assert "env_set differs" in rob.mismatch(saved, dict(new, env_set=[]))
  with pytest.raises(ValueError, match="unknown row 'nope'"):
    rob.run_table(here, ["nope"], ["mjx"], 2, 0)
  with pytest.raises(ev.ERRORS, match="nope"):
    loading.load_with_env_set(run_dir, ["init.nope=1"])


# --- errors: one line on stderr, exit code 2, nothing written --------------------------------
@pytest.fixture
def sentinels(tmp_path):
  """Existing output files that a failing run must leave alone."""
  paths = {"video": tmp_path / "old.gif", "attention": tmp_path / "old.png"}
  for p in paths.values():
    p.write_bytes(b"keep me")
  yield ["--video", paths["video"], "--attention", paths["attention"]]
  for p in paths.values():
    assert p.read_bytes() == b"keep me"


def _assert_error(rc, out, err, *needles):
  assert rc == 2, (out, err)
  lines = [l for l in err.splitlines() if l.strip()]
  assert len(lines) == 1 and lines[0].startswith("error: "), err
  for n in needles:
    assert n in lines[0], lines[0]


def test_error_missing_path(tmp_path, capsys, sentinels):
  _assert_error(*_cli(["--checkpoint", tmp_path / "nope", *sentinels], capsys), "no such path")


def test_error_not_a_checkpoint(tmp_path, capsys, sentinels):
  (tmp_path / "empty").mkdir()
  (tmp_path / "empty" / "notes.txt").write_text("hi")
  _assert_error(*_cli(["--checkpoint", tmp_path / "empty", *sentinels], capsys), "no checkpoint")
  _assert_error(*_cli(["--checkpoint", tmp_path / "empty" / "notes.txt"], capsys), "not a checkpoint")


@pytest.mark.parametrize("key,value", [("hidden", 64), ("head_dim", 8),
                                       ("env_name", "UnderactuatedHandCubeFlipLegacy")])
def test_error_network_or_obs_size_mismatch(toy_run, tmp_path, capsys, sentinels, key, value):
  step = _copy_step(toy_run, tmp_path)
  cfg, prov = manifest.read(tmp_path)
  cfg[key] = value
  if key == "env_name":   # a whole other env: its own config too
    cfg["env"] = envs.get_default_config(value).to_dict()
  manifest.write(tmp_path, cfg, prov)
  _assert_error(*_cli(["--checkpoint", step, *sentinels], capsys), "do not match")


# orbax leaves async tasks behind when a restore fails: harmless "Event loop is closed" noise
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("damage", ["truncate", "garble", "metadata", "manifest"])
def test_error_corrupted_files(toy_run, tmp_path, capsys, sentinels, damage):
  step = _copy_step(toy_run, tmp_path)
  data = sorted((p for p in (step / "state").rglob("*") if p.is_file() and "/d/" in str(p)),
                key=lambda p: -p.stat().st_size)
  if damage == "truncate":
    for p in data:
      p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
  elif damage == "garble":   # bytes that restore without a read error: NaNs in the arrays
    for p in data:
      b = bytearray(p.read_bytes())
      for i in range(len(b) // 8, len(b) * 7 // 8, 16):
        b[i:i + 4] = b"\xff\xff\xff\xff"
      p.write_bytes(bytes(b))
  elif damage == "metadata":
    p = step / "state" / "_METADATA"
    p.write_bytes(p.read_bytes()[:100])
  else:
    (tmp_path / manifest.FILE).write_text("{not json")
  where = tmp_path / manifest.FILE if damage == "manifest" else step
  _assert_error(*_cli(["--checkpoint", step, *sentinels], capsys), str(where))


def test_error_bad_arguments(toy_run, capsys, sentinels):
  _assert_error(*_cli(["--checkpoint", toy_run, "--backend", "brax", *sentinels], capsys),
                "unknown --backend")
  for bad in ("0", "-5"):
    _assert_error(*_cli(["--checkpoint", toy_run, "--episodes", bad, *sentinels], capsys),
                  "--episodes must be positive")
  _assert_error(*_cli(["--checkpoint", toy_run, "--episodes", "many"], capsys), "invalid int")
  _assert_error(*_cli(["--checkpoint", toy_run, "--video", "x.avi"], capsys), ".gif or .mp4")
  _assert_error(*_cli(["--checkpoint", toy_run, "--env-set", "init.cube_yawnoise=0.1", *sentinels],
                      capsys), "cube_yawnoise")
  with pytest.raises(ValueError):
    ev.evaluate(toy_run, episodes=0)


def test_error_attention_without_mhsa(ppo_dir, tmp_path, capsys):
  png = tmp_path / "a.png"
  _assert_error(*_cli(["--checkpoint", ppo_dir, "--episodes", "2", "--attention", png], capsys),
                "has no attention")
  assert not png.exists()
  # Without --attention the same checkpoint evaluates (plain MuJoCo: no MJX compile needed).
  rc, out, err = _cli(["--checkpoint", ppo_dir, "--episodes", "2", "--backend", "mujoco", "--json"],
                      capsys)
  assert rc == 0, err
  res = json.loads(out.strip().splitlines()[-1])
  assert res["algo"] == "ppo" and "env_set" not in res
  # --env-set overrides make it another task: the record and the table say which.
  rc, out, err = _cli(["--checkpoint", ppo_dir, "--episodes", "2", "--backend", "mujoco", "--json",
                       "--env-set", "init.finger_noise=0.02"], capsys)
  assert rc == 0, err
  assert json.loads(out.strip().splitlines()[-1])["env_set"] == ["init.finger_noise=0.02"]
  assert " --env-set init.finger_noise=0.02: 2 episodes" in out
  # A library caller gets the same record from evaluate() itself.
  res = ev.evaluate(ev.loading.load_with_env_set(ppo_dir, ["init.finger_noise=0.02"]), episodes=2,
                    backend="mujoco")
  assert res["env_set"] == ["init.finger_noise=0.02"]


@pytest.mark.slow
def test_cli_error_is_one_line_as_a_module(ppo_dir, tmp_path):
  """The real command line, on a truncated checkpoint (orbax's noisiest failure)."""
  step = _copy_step(ppo_dir, tmp_path)
  for p in (step / "state").rglob("*"):
    if p.is_file() and "/d/" in str(p):
      p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
  proc = subprocess.run([sys.executable, "-m", "mhsa_clppo.evaluate", "--checkpoint", str(step)],
                        capture_output=True, text=True, timeout=300, cwd=ROOT,
                        env=dict(os.environ, PYTHONPATH=str(ROOT)))
  assert proc.returncode == 2
  lines = [l for l in proc.stderr.splitlines() if l.strip()]
  assert len(lines) == 1 and lines[0].startswith(f"error: cannot restore {step}"), proc.stderr


def test_nan_weights_are_reported(toy_run):
  """Damaged array bytes can restore without an orbax error; non-finite weights are caught."""
  loaded = ev.load(toy_run)
  bad = jax.tree.map(lambda x: x, loaded.params)
  kernel = np.array(bad.actor_params["params"]["fc"]["kernel"])
  kernel[3, 4] = np.nan
  bad.actor_params["params"]["fc"]["kernel"] = kernel
  with pytest.raises(checkpoint.CheckpointError, match="actor_params/params/fc/kernel holds NaN"):
    checkpoint._check_finite(loaded.step_dir, bad)  # pylint: disable=protected-access


@pytest.mark.slow
def test_committed_pretrained_policy_evaluates():
  """The checkpoint the README points users to loads from its saved config alone and flips."""
  import pathlib
  from mhsa_clppo import evaluate as ev
  ckpt = pathlib.Path(__file__).resolve().parents[1] / "checkpoints" / "mhsa-cl-ppo"
  res = ev.evaluate(str(ckpt), episodes=32, num_envs=32, seed=0)
  assert res["algo"] == "mhsa-cl-ppo" and res["episodes"] == 32
  assert res["env_steps_trained"] == 3145728
  assert res["success_rate"] >= 0.8, res


@pytest.mark.slow
@pytest.mark.parametrize("name,steps,least,env", [
    ("benchmark-cpu-4m", 4014080, 0.2, "UnderactuatedHandCubeFlip"),
    ("benchmark-gpu-98m", 97648640, 0.4, "UnderactuatedHandCubeFlip"),
    ("benchmark-gpu-183m", 182845440, 0.42, "UnderactuatedHandCubeFlip"),
    ("benchmark-grid21m", 20971520, 0.55, "UnderactuatedHandCubeFlip"),
    ("benchmark-grid52m", 52428800, 0.7, "UnderactuatedHandCubeFlip"),
    ("benchmark-dr-ft3m", 3014656, 0.5, "UnderactuatedHandCubeFlipDR"),
    ("benchmark-dr-ft3m-fw", 3014656, 0.5, "UnderactuatedHandCubeFlipDR"),
    ("benchmark-dr-gpu-ft21m", 20971520, 0.5, "UnderactuatedHandCubeFlipDR")])
def test_committed_0_1_policies_still_reproduce_under_their_own_rule(name, steps, least, env):
  """The benchmark checkpoints of version 0.1 (RH56DFX; 4M CPU env steps, 98M and 183M H200 env
  steps, the grid's 21M H100 one and its 52M one trained on MuJoCo Warp, the 183M one fine-tuned
  on the DR env: 3M CPU steps before and after its inverse-weight fix, 21M H100 steps) trained on
  the instantaneous rule and the raw quaternion. They load from their slim exports (obs_quat
  "raw", set by loading), act on MJX-JAX whatever they trained on, and under their own rule
  (--env-set hold_steps=0) flip as in 0.1 (40%, 60%, 62.5%, 75% and 87% of 10,000, the DR ones
  67.8%, 69.0% and 69.8% of 1,000 of their randomised episodes); the bars sit about 3 standard
  errors of 64 episodes below those rates. Under the held rule they flip a few percent (the
  policies throw the cube: docs/task.md, "Success")."""
  loaded = loading.load_with_env_set(str(ROOT / "checkpoints" / name), ["hold_steps=0"])
  assert loaded.env.config.obs_quat == "raw"
  res = ev.evaluate(loaded, episodes=64, num_envs=64, seed=0, stays_steps=0)
  assert res["env"] == env and res["env_steps_trained"] == steps and res["physics"] == "jax"
  assert res["hold_steps"] == 0 and res["stays_flipped_rate"] is None
  assert res["success_rate"] >= least, res


@pytest.mark.slow
@pytest.mark.parametrize("name,steps,least", [("benchmark-held147m", 146_800_640, 0.04),
                                              ("benchmark-held329m", 67_108_864, 0.09),
                                              ("benchmark-held67m", 67_108_864, 0.08),
                                              ("benchmark-held335m", 335_544_320, 0.18)])
def test_committed_held_success_policy_evaluates(name, steps, least):
  """The policies trained on the held rule: benchmark-held147m (MHSA-CL-PPO, 146.8M env steps on
  one H200, MJX-JAX) flips 15.2% of 10,000 benchmark episodes by the held rule, 98.8% of them
  still E-up at rest 1 s later; benchmark-held329m (benchmark-held262m + 67.1M env steps at 12x
  the paper's learning rates, one H100, MuJoCo Warp) 22.2%; benchmark-held67m (the same rates
  from scratch, 67.1M env steps) 20.2%; benchmark-held335m (the same rates straight to the final
  criterion with the std capped, 335.5M env steps on one H200) 32.9%. On 64 episodes: the bars
  sit 2.4 standard errors below, env_steps_trained counts the last run only (a resumed run's
  whole count)."""
  res = ev.evaluate(str(ROOT / "checkpoints" / name), episodes=64, num_envs=64, seed=0)
  assert res["hold_steps"] == 10 and res["env_steps_trained"] == steps
  assert res["success_rate"] >= least, res
  assert res["paper_success_rate"] >= res["success_rate"]


@pytest.mark.slow
def test_evaluate_says_whether_deterministic_gpu_ops_are_in_force():
  """XLA reads XLA_FLAGS once, when JAX starts its backends. Imported after that (as by
  scripts/grid.py run, which trains first), evaluate cannot make GPU runs reproducible, and its
  result must not imply it can; a flag the caller set before JAX started is in force."""
  code = ("import sys, jax\n"
          "if sys.argv[1] == 'late':\n"
          "  jax.default_backend()\n"
          "from mhsa_clppo import evaluate\n"
          "print(evaluate.DETERMINISTIC_GPU_OPS)\n")
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}

  def in_force(when, **extra):
    out = subprocess.run([sys.executable, "-c", code, when], capture_output=True, text=True,
                         cwd=ROOT, env={**env, **extra}, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.split()[-1]

  assert in_force("early") == "True"
  assert in_force("late") == "False"
  assert in_force("late", XLA_FLAGS="--xla_gpu_deterministic_ops=true") == "True"
  assert in_force("early", XLA_FLAGS="--xla_gpu_deterministic_ops=false") == "False"


def test_mp4_without_ffmpeg_is_one_line_before_any_episode(toy_run, tmp_path, capsys, monkeypatch):
  """An mp4 asked for without the video extra stops at once with one line (no GIF written in
  its place, no evaluation run)."""
  from mhsa_clppo import media  # pylint: disable=import-outside-toplevel
  monkeypatch.setattr(media, "_ffmpeg_available", lambda: False)
  out = tmp_path / "x.mp4"
  _assert_error(*_cli(["--checkpoint", toy_run, "--video", out, "--episodes", "2"], capsys),
                "imageio-ffmpeg", "x.gif")
  assert not list(tmp_path.iterdir())
