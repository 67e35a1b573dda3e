"""The run manifest (mhsa_clppo.training.manifest): run.json's round trip with settings and
provenance apart, its one-line errors, and the one migration of folders written before 0.3.0,
with every patch their older layouts need."""

import json

import jax
import numpy as np
import pytest

from mhsa_clppo import envs, evaluate, training
from mhsa_clppo.training import checkpoint, loading, manifest, ppo
from tests.toy_env import ToyReach, default_config as toy_config

envs.register("ToyReach", ToyReach, toy_config)


def toy_checkpoint(folder):
  """A fresh ToyReach PPO learner saved as step 3, without a manifest: (trainer config, state)."""
  cfg = ppo.default_config("ppo", "ToyReach")
  cfg.num_envs, cfg.unroll_length, cfg.num_minibatches, cfg.hidden = 8, 4, 2, 16
  state = ppo.init_state(ppo.make_agent(cfg), jax.random.PRNGKey(1))
  mgr = checkpoint.manager(folder)
  checkpoint.save(mgr, 3, state)
  mgr.close()
  return cfg, state


def test_round_trip_keeps_settings_and_provenance_apart(tmp_path):
  cfg, state = toy_checkpoint(tmp_path)
  prov = manifest.provenance("n/a", 3 * 8 * 4, cfg.num_envs, cfg.num_minibatches)
  manifest.write(tmp_path, cfg.to_dict(), prov)
  doc = json.loads((tmp_path / manifest.FILE).read_text())
  assert sorted(doc) == ["provenance", "schema_version", "settings"] and doc["schema_version"] == 1
  settings, got = manifest.read(tmp_path)
  assert got == prov and settings == json.loads(json.dumps(cfg.to_dict()))
  # No provenance among the settings (num_envs, num_minibatches: both, the latter as trained).
  assert set(settings) & set(prov) == {"num_envs", "num_minibatches"}
  assert sorted(prov) == ["commit", "created", "env_steps_trained", "init_from", "num_envs",
                          "num_minibatches", "physics", "versions"]
  assert {"mhsa_clppo", "jax", "mujoco", "mujoco_mjx", "brax", "flax"} <= set(prov["versions"])
  assert prov["versions"]["jax"] == jax.__version__ and prov["created"].endswith("+00:00")
  assert prov["commit"] is None or (len(prov["commit"].removesuffix("-dirty")) == 40
                                    and int(prov["commit"][:40], 16) >= 0)
  assert loading.config_from_settings(settings).to_dict() == cfg.to_dict()
  loaded = loading.load(tmp_path)
  assert loaded.provenance == prov
  assert loaded.env_steps == 0 and loaded.init_from is None   # a fresh learner: update 0
  for x, y in zip(jax.tree.leaves(loaded.params.actor_params), jax.tree.leaves(state.actor_params)):
    np.testing.assert_array_equal(x, y)


def test_unknown_schema_version_and_missing_manifest_are_one_line(tmp_path, capsys):
  cfg, _ = toy_checkpoint(tmp_path)
  with pytest.raises(loading.LoadError, match=f"no run.json in {tmp_path}"):
    loading.load(tmp_path)
  (tmp_path / manifest.FILE).write_text(json.dumps(
      {"schema_version": 2, "settings": cfg.to_dict(), "provenance": {}}))
  with pytest.raises(manifest.ManifestError, match="has schema_version 2; this version of "
                                                   "mhsa_clppo reads 1"):
    manifest.read(tmp_path)
  assert evaluate.main(["--checkpoint", str(tmp_path), "--episodes", "1"]) == 2
  err = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
  assert len(err) == 1 and "schema_version 2" in err[0], err


def test_a_folder_of_an_older_version_names_the_migration_which_then_loads(tmp_path, capsys):
  cfg, state = toy_checkpoint(tmp_path)
  old = dict(cfg.to_dict(), physics="n/a")   # config.json before 0.3.0: provenance among settings
  (tmp_path / manifest.OLD_FILE).write_text(json.dumps(old))
  with pytest.raises(loading.LoadError, match=f"convert it once with `{manifest.MIGRATE} {tmp_path}`"):
    loading.load(tmp_path)
  assert evaluate.main(["--checkpoint", str(tmp_path), "--episodes", "1"]) == 2
  err = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
  assert len(err) == 1 and manifest.MIGRATE in err[0], err
  # One bad folder among several: one line, exit 2, nothing written in any.
  assert manifest.main(["migrate", str(tmp_path), str(tmp_path / "nope")]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "no config.json in" in err[0]
  assert not (tmp_path / manifest.FILE).exists() and (tmp_path / manifest.OLD_FILE).exists()
  assert manifest.main(["migrate", str(tmp_path)]) == 0
  assert not (tmp_path / manifest.OLD_FILE).exists()
  settings, prov = manifest.read(tmp_path)
  assert settings == json.loads(json.dumps(cfg.to_dict()))
  assert prov == {"physics": "n/a", "env_steps_trained": 3 * 8 * 4, "num_envs": 8,
                  "num_minibatches": 2, "init_from": None, "versions": None, "commit": None,
                  "created": None}
  loaded = loading.load(tmp_path)
  for x, y in zip(jax.tree.leaves(loaded.params.actor_params), jax.tree.leaves(state.actor_params)):
    np.testing.assert_array_equal(x, y)
  assert manifest.main(["migrate", str(tmp_path)]) == 2   # once only
  assert "holds run.json already" in capsys.readouterr().err


def test_migration_applies_every_older_layouts_patch():
  bench = "UnderactuatedHandCubeFlip"
  saved = training.default_config("ppo").to_dict()
  saved["env"]["impl"] = saved["env"].pop("physics")
  init = saved["env"]["init"]
  init.update(cube_pos=[0.015, 0.0, 0.01], cube_xy_noise=[0.0025, 0.015], cube_yaw_noise=0.5)
  del init["cube_yaw"], init["cube_y_slots"], init["cube_yaw_gap"], saved["env"]["obs_quat"]
  # A slim export of a Warp run, warm-started from another checkpoint.
  source = {"checkpoint": "checkpoints/x/checkpoints/9", "env_name": bench, "env_steps_trained": 7}
  export = dict(saved, algo="ppo", env_name=bench, num_envs=1, num_minibatches=1,
                env_steps_trained=1234, trained_num_envs=4096, trained_num_minibatches=16,
                physics="jax", trained_physics="warp", init_from=source)
  settings, prov = manifest.from_config_json(export, latest_update=5)
  assert prov == {"physics": "warp", "env_steps_trained": 1234, "num_envs": 4096,
                  "num_minibatches": 16, "init_from": source, "versions": None, "commit": None,
                  "created": None}
  assert set(settings) & set(prov) == {"num_envs", "num_minibatches"} and settings["num_envs"] == 1
  assert not [k for k in settings if k.startswith("trained_") or k in ("physics", "env_overrides")]
  env = settings["env"]
  assert env["physics"] == "auto" and "impl" not in env
  # Saved before the yaw centre, y slots and yaw gap: yaw centred on 0, y uniform, no gap;
  # before version 0.2 the policy saw the simulator's quaternion.
  assert (env["init"]["cube_yaw"], env["init"]["cube_y_slots"], env["init"]["cube_yaw_gap"]) == (0.0, (), 0.0)
  assert env["obs_quat"] == "raw"
  assert manifest.as_trained(settings, prov)["num_envs"] == 4096 and manifest.is_export(settings, prov)
  # An export that did not record its minibatches cannot be resumed from.
  _, old = manifest.from_config_json({k: v for k, v in export.items()
                                      if k != "trained_num_minibatches"}, 5)
  with pytest.raises(manifest.ManifestError, match="does not record the number of minibatches"):
    manifest.as_trained(settings, old)
  # Before the env config lived under `env`: dotted env_overrides, and the benchmark's name
  # meant the first hand; DDPG saved placeholders for PPO-only keys.
  ddpg = {k: v for k, v in training.default_config("ddpg").to_dict().items() if k != "env"}
  first, prov = manifest.from_config_json(
      dict(ddpg, env_name=bench, env_overrides={"episode_length": 50}, num_minibatches=4,
           num_epochs=8), latest_update=2)
  assert first["env_name"] == "UnderactuatedHandCubeFlipLegacy" and first["env"]["episode_length"] == 50
  assert "num_minibatches" not in first and prov["num_minibatches"] is None
  assert prov["physics"] == "jax"      # before it was recorded: MJX-JAX, the only backend then
  assert prov["env_steps_trained"] == 2 * first["num_envs"] * first["unroll_length"]
  assert loading.config_from_settings(json.loads(json.dumps(first))).to_dict() == first


def test_commit_says_when_the_files_differ_from_it(tmp_path, monkeypatch):
  """A run from a tree with uncommitted changes (or a copy whose git metadata lags its files)
  records the rev with "-dirty", not as if the tree were that commit."""
  import shutil
  import subprocess
  if shutil.which("git") is None:
    pytest.skip("no git")
  git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True)
  git("init", "-q")
  (tmp_path / "f.py").write_text("a = 1\n")
  git("add", "f.py")
  git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
  monkeypatch.setattr(manifest, "CHECKOUT", tmp_path)
  rev = manifest.commit()
  assert len(rev) == 40 and not rev.endswith("-dirty")
  (tmp_path / "f.py").write_text("a = 2\n")
  assert manifest.commit() == rev + "-dirty"
