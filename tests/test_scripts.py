"""The shell helpers under scripts/ stop with a clear message on bad input (no GPU needed)."""
import pathlib
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _repo(tmp_path):
  """A scratch git repo holding only scripts/pack_warp.sh (the script works in its repo root)."""
  subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
  (tmp_path / "scripts").mkdir()
  shutil.copy(ROOT / "scripts" / "pack_warp.sh", tmp_path / "scripts")
  return tmp_path


def _pack(repo, *args):
  return subprocess.run(["bash", "scripts/pack_warp.sh", *args], cwd=repo,
                        capture_output=True, text=True, timeout=60)


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_pack_warp_without_the_wheel_parts_says_what_to_run(tmp_path):
  r = _pack(_repo(tmp_path))
  assert r.returncode == 2
  assert "fetch-warp.sh" in r.stderr and ".warp/a/p1" in r.stderr
  assert not (tmp_path / ".warp" / "slim").exists()


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_pack_warp_refuses_parts_whose_hash_does_not_match(tmp_path):
  repo = _repo(tmp_path)
  for part, data in (("a/p1", b"x" * 10), ("b/p2", b"y" * 10), ("c/p3", b"z" * 10)):
    (repo / ".warp" / part).parent.mkdir(parents=True, exist_ok=True)
    (repo / ".warp" / part).write_bytes(data)
  (repo / ".warp" / "c" / "sha256").write_text("0" * 64 + "\n")
  r = _pack(repo)
  assert r.returncode == 4 and "hash mismatch" in r.stderr
  assert not (repo / ".warp" / "slim").exists()


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_pack_warp_install_without_the_second_part_says_which_is_missing(tmp_path):
  r = _pack(_repo(tmp_path), "--install")   # the scratch repo carries no .warp/slim/b
  assert r.returncode == 2 and "missing" in r.stderr and "warp unpacked" not in r.stdout


@pytest.mark.parametrize("env_name", [None, "UnderactuatedHandCubeFlipDR"])
def test_gpu_grid_passes_each_row_its_recipe(tmp_path, env_name):
  """gpu_grid.sh with a stand-in python3 that records its arguments: every row gets the budget,
  batch, ENV_SETS and (only when set) ENV_NAME; DDPG alone gets its replay settings."""
  shim = tmp_path / "bin"
  shim.mkdir()
  log = tmp_path / "argv.txt"
  # `python3 -c ...` is the done-for-budget check: answer "not done" so that every row runs.
  (shim / "python3").write_text(f'#!/bin/sh\n[ "$1" = "-c" ] && exit 1\necho "$@" >> {log}\n')
  (shim / "python3").chmod(0o755)
  env = {"PATH": f"{shim}:/usr/bin:/bin", "ALGOS": "ddpg ppo", "ENV_SETS": "impl=warp",
         "RESULTS": str(tmp_path / "res"), "RUNS": str(tmp_path / "runs")}
  if env_name:
    env["ENV_NAME"] = env_name
  r = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_grid.sh"), "1000", "8"], env=env,
                     capture_output=True, text=True, timeout=60)
  assert r.returncode == 0, r.stderr
  rows = {line.split("--algos ")[1].split()[0]: line for line in log.read_text().splitlines()}
  assert set(rows) == {"ddpg", "ppo"}
  for algo, line in rows.items():
    assert line.startswith("scripts/grid.py run ") and "--total-steps 1000 --num-envs 8" in line
    assert "--env-set impl=warp" in line
    assert ("--env " + env_name in line) if env_name else ("--env " not in line)
    assert ("buffer_size=1048576" in line) == (algo == "ddpg")
