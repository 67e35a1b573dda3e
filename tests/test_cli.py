"""train.py's command line (mhsa_clppo.training.cli): overrides through the one config path, and every bad input gets one
line on stderr, exit code 2 and no output written (table-driven; nothing here compiles)."""

from __future__ import annotations

import json

import pytest

from mhsa_clppo import config as config_lib, training
from mhsa_clppo.training import cli


def _cfg(argv, tmp_path):
  args = cli.build_parser().parse_args(["--out", str(tmp_path / "run"), *argv])
  return cli.make_config(args)[0]


def test_set_and_dotted_env_set_reach_the_config(tmp_path):
  cfg = _cfg(["--set", "lr_actor=1e-4", "--set", "curriculum.window=50",
              "--env-set", "init.cube_yaw_noise=0.1", "--set", "env.drop.max_dist=0.08",
              "--env-set", "init.cube_xy_noise=(0.001, 0.002)", "--num-envs", "8"], tmp_path)
  assert cfg.lr_actor == 1e-4 and cfg.curriculum.window == 50.0 and cfg.num_envs == 8
  assert cfg.env.init.cube_yaw_noise == 0.1 and cfg.env.drop.max_dist == 0.08
  assert tuple(cfg.env.init.cube_xy_noise) == (0.001, 0.002)
  assert isinstance(cfg.curriculum.window, float)       # int 50 widened to the field's float


def test_the_grid_builds_its_configs_as_train_py_does(tmp_path):
  from mhsa_clppo.experiments import grid  # pylint: disable=import-outside-toplevel
  flags = ["--algo", "cl-ppo", "--env", "UnderactuatedHandCubeFlipWide", "--total-steps", "640",
           "--seed", "3", "--num-envs", "16", "--set", "lr_actor=1e-4", "--env-set",
           "init.finger_noise=0.01"]
  want = _cfg(flags, tmp_path)
  got = grid.config("cl-ppo", "cpu", 640, 3, 16, ["lr_actor=1e-4"], ["init.finger_noise=0.01"],
                    "UnderactuatedHandCubeFlipWide")
  assert dict(got.to_dict(), num_devices=want.num_devices) == want.to_dict()
  assert got.num_minibatches == cli.CPU_DEFAULTS["num_minibatches"] and got.env.init.finger_noise == 0.01
  # On a GPU both size the run by GPU_DEFAULTS; without --env the grid trains the benchmark.
  gpu = grid.config("ppo", "gpu", 640, 0)
  assert gpu.num_envs == cli.GPU_DEFAULTS["num_envs"] and gpu.env_name == "UnderactuatedHandCubeFlip"
  # A plain `python train.py` on a CPU trains the RH56DFX hand (Easy), under the held rule.
  plain = _cfg([], tmp_path)
  assert plain.env_name == cli.CPU_ENV == "UnderactuatedHandCubeFlipEasy" and plain.env.hold_steps == 10


def test_overrides_are_copies_and_type_checked():
  base = training.default_config("ppo")
  out = config_lib.apply_overrides(base, {"env.init.finger_noise": 0.0})
  assert base.env.init.finger_noise != 0.0 and out.env.init.finger_noise == 0.0
  with pytest.raises(config_lib.ConfigError, match="did you mean 'lr_actor'"):
    config_lib.apply_overrides(base, {"lr_actr": 1e-3})
  with pytest.raises(config_lib.ConfigError, match="group of settings"):
    config_lib.apply_overrides(base, {"env.init": 3})
  with pytest.raises(config_lib.ConfigError, match="must be bool"):
    config_lib.apply_overrides(base, {"use_cl": 1})
  # As typed in a shell: --set use_cl=false, any case; other words still fail.
  assert config_lib.apply_overrides(base, config_lib.parse_sets(["use_cl=false"])).use_cl is False
  assert config_lib.apply_overrides(base, {"use_cl": "TRUE"}).use_cl is True
  with pytest.raises(config_lib.ConfigError, match="must be bool"):
    config_lib.apply_overrides(base, {"use_cl": "no"})
  # A list field (cube_y_slots) takes any count of numbers, not the default's length.
  one = config_lib.apply_overrides(base, config_lib.parse_sets(["env.init.cube_y_slots=0.003"]))
  assert one.env.init.cube_y_slots == (0.003,) and len(base.env.init.cube_y_slots) == 3
  assert config_lib.apply_overrides(base, {"env.init.cube_y_slots": ()}).env.init.cube_y_slots == ()
  with pytest.raises(config_lib.ConfigError, match="takes numbers"):
    config_lib.apply_overrides(base, {"env.init.cube_y_slots": "middle"})
  with pytest.raises(config_lib.ConfigError, match="takes 3 values"):   # a vector keeps its length
    config_lib.apply_overrides(base, {"env.init.cube_pos": (0.01, 0.0)})


BAD = [
    (["--set", "lr_actor=notanumber"], "lr_actor must be float"),
    (["--set", "nope=1"], "unknown trainer config key 'nope'"),
    (["--set", "lr_actor"], "--set expects KEY=VALUE"),
    (["--env-set", "init.cube_yaw_noise=-1"], "init.cube_yaw_noise must be >= 0"),
    (["--env-set", "init.finger_noise=-0.1"], "init.finger_noise must be >= 0"),
    (["--env-set", "init.cube_xy_noise=(0.1,)"], "takes 2 values"),
    (["--env-set", "init.cube_xy_noise=(-0.1, 0.1)"], "init.cube_xy_noise must be >= 0"),
    (["--env-set", "align_target=0.8"], "unknown trainer config key 'env.align_target'"),
    (["--env-set", "success_align=1.5"], "success_align must lie in"),
    (["--env-set", "sim_dt=0.003"], "whole multiple"),
    (["--env-set", "episode_length=0"], "episode_length must be positive"),
    (["--env-set", "drop.max_dist=-0.07"], "drop.max_dist must be positive"),
    (["--env-set", "vel_limit=(1, 1, 1, 1, 1, 0)"], "vel_limit needs 6 positive"),
    (["--num-envs", "0"], "--num-envs must be positive"),
    (["--algo", "a2c"], "unknown --algo"),
    (["--env", "Nope"], "unknown env 'Nope'"),
    (["--env-set", "impl=jax"], "env has no 'impl': the key is now 'physics'"),
    (["--env-set", "warp_graph_mode=fast"], "warp_graph_mode must be one of auto, jax, warp, "
                                            "warp_staged, warp_staged_ex, none, got 'fast'"),
]


@pytest.mark.parametrize("argv,needle", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_one_line_and_writes_nothing(argv, needle, tmp_path, capsys):
  out = tmp_path / "run"
  rc = cli.main(["--out", str(out), "--no-plot", *argv])
  _, err = capsys.readouterr()
  lines = [l for l in err.splitlines() if l.strip() and "Failed to import warp" not in l]
  assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
  assert needle in lines[0], lines[0]
  assert not out.exists()


def test_out_that_is_a_file_and_resume_with_nothing(tmp_path, capsys):
  f = tmp_path / "a_file"
  f.write_text("keep me")
  assert cli.main(["--out", str(f)]) == 2
  assert "is a file" in capsys.readouterr().err and f.read_text() == "keep me"
  (tmp_path / "empty").mkdir()
  for target in (tmp_path / "empty", tmp_path / "missing"):
    assert cli.main(["--out", str(target), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "no checkpoint to resume" in err and "drop --resume" in err
  assert not (tmp_path / "missing").exists() and not any((tmp_path / "empty").iterdir())


def test_no_import_noise_without_warp():
  """mujoco.mjx prints "Failed to import warp" twice when warp-lang is absent; users see nothing."""
  import subprocess, sys  # pylint: disable=import-outside-toplevel,multiple-imports
  code = "import sys; sys.modules['warp'] = None; import mhsa_clppo.envs, brax.envs"
  proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                        env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
  assert proc.returncode == 0, proc.stderr
  assert "Failed to import" not in proc.stdout + proc.stderr, proc.stdout


def test_first_stop_signal_sets_a_flag_and_the_second_raises(capsys):
  import os, signal  # pylint: disable=import-outside-toplevel,multiple-imports
  before = signal.getsignal(signal.SIGTERM)
  with cli.stop_signals() as should_stop:
    assert not should_stop()
    os.kill(os.getpid(), signal.SIGTERM)      # handled here, between bytecodes: no exception
    assert should_stop()
    assert "SIGTERM: stopping after the current update" in capsys.readouterr().err
    with pytest.raises(KeyboardInterrupt):
      os.kill(os.getpid(), signal.SIGINT)
  assert signal.getsignal(signal.SIGTERM) is before


def test_plotting_cli_draws_a_run_and_refuses_a_missing_file(tmp_path, capsys):
  from mhsa_clppo import plotting
  rows = [{"env_steps": 1000 * (i + 1), "episode_reward": float(i), "success_rate": 0.1 * i,
           "final_success_rate": 0.05 * i, "dropped_rate": 0.0, "align_target": 0.7}
          for i in range(5)]
  (tmp_path / "m.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
  assert plotting.main([str(tmp_path / "m.jsonl"), str(tmp_path / "c.png")]) == 0
  assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG" and "5 points" in capsys.readouterr().out
  assert plotting.main([str(tmp_path / "none.jsonl"), str(tmp_path / "d.png")]) == 2
  assert not (tmp_path / "d.png").exists()
  # Several runs: one comparison figure; labels must match the inputs one to one.
  (tmp_path / "n.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows[:3]))
  two = [str(tmp_path / "m.jsonl"), str(tmp_path / "n.jsonl")]
  assert plotting.main(two + [str(tmp_path / "e.png"), "--labels", "a", "b"]) == 0
  assert (tmp_path / "e.png").read_bytes()[:4] == b"\x89PNG" and "2 runs" in capsys.readouterr().out
  assert plotting.main(two + [str(tmp_path / "f.png"), "--labels", "a"]) == 2
  assert "2 inputs" in capsys.readouterr().err and not (tmp_path / "f.png").exists()


@pytest.mark.slow
def test_warp_buffer_overflow_stops_training(tmp_path, capsys):
  """Contact buffers far too small (1 contact per env) on MuJoCo Warp (its CPU device, 2 envs):
  training stops at the first logged update with one line naming the setting, exit code 3, and
  saves no checkpoint of the overflowed state."""
  pytest.importorskip("warp")
  out = tmp_path / "run"
  code = cli.main(["--env", "UnderactuatedHandCubeFlipEasy", "--env-set", "physics=warp",
                   "--env-set", "naconmax=1", "--num-envs", "2", "--total-steps", "64",
                   "--set", "unroll_length=8", "--set", "num_minibatches=1", "--set", "num_epochs=1",
                   "--no-plot", "--out", str(out)])
  err = [l for l in capsys.readouterr().err.splitlines() if l.startswith("error:")]
  assert code == cli.EX_OVERFLOW == 3
  assert len(err) == 1 and "ran out of contact/constraint buffers" in err[0]
  assert "env.naconmax (now 1)" in err[0] and "no checkpoint was saved" in err[0]
  assert not list((out / "checkpoints").glob("[0-9]*"))
