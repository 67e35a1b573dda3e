"""The command lines under scripts/ (and train.py): the Python ones are thin wrappers of the
package whose --help works and whose bad input is one line and exit code 2; the shell helpers
stop with a clear message on bad input (no GPU needed)."""
import hashlib
import io
import json
import os
import pathlib
import shutil
import subprocess
import sys
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PY_SCRIPTS = sorted(ROOT.glob("scripts/*.py")) + [ROOT / "train.py"]

# Each (command line relative to the project folder, text of its one-line error); {tmp} is a
# scratch folder. Checked before anything is loaded or trained.
BAD_INPUT = [
    ("train.py --num-envs 0", "--num-envs must be positive, got 0"),
    ("scripts/grid.py run --algos ppo --set lr_actor=-1 --out {tmp}/runs --results {tmp}/res",
     "lr_actor = -1.0 is out of range"),
    ("scripts/grid.py report --results {tmp}/none", "no results in {tmp}/none"),
    ("scripts/grid.py export --best ppo --results {tmp} --out {tmp}/x", "no ppo.json in {tmp}"),
    ("scripts/baselines.py --starts 0", "--starts must be positive"),
    ("scripts/paired_check.py --checkpoint {tmp} --episodes 0", "--episodes and --other-num-envs"),
    ("scripts/paired_check.py --checkpoint {tmp} --against onnx", "--against onnx and --onnx FILE"),
    ("scripts/rest_check.py --starts 0", "--starts and --steps must be positive"),
    ("scripts/rest_check.py --env-set init.cube_yawnoise=1", "cube_yawnoise"),
    ("scripts/contact_check.py --checkpoint {tmp} --every 0", "--every"),
    ("scripts/start_map.py --checkpoint {tmp} --episodes 0", "--episodes must be positive"),
    ("scripts/task_report.py --results {tmp}/none", "no results folder {tmp}/none"),
    ("scripts/robustness.py --checkpoint {tmp} --episodes 0", "--episodes must be positive"),
    ("scripts/feasibility.py --episodes 0", "--episodes must be positive"),
    ("scripts/feasibility.py --elites 9 --population 8", "--elites must be at most --population"),
    ("scripts/feasibility.py --resume", "--resume needs --out"),
    ("scripts/feasibility.py --unsolved-in {tmp}/none.json", "not a feasibility result"),
]

# Runs each command line of argv (JSON) as `python <script> ...` would, in this one process (one
# import of JAX for all of them): its exit code, stdout and stderr.
_DRIVER = r"""
import contextlib, io, json, runpy, sys
out = []
for argv in json.loads(sys.argv[1]):
  o, e, code = io.StringIO(), io.StringIO(), 0
  sys.argv = argv
  with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
    try:
      runpy.run_path(argv[0], run_name="__main__")
    except SystemExit as x:
      code = x.code if isinstance(x.code, int) else 1
  out.append([code, o.getvalue(), e.getvalue()])
print("RESULT " + json.dumps(out))
"""


def test_python_scripts_are_thin_and_their_command_lines_work(tmp_path):
  for f in PY_SCRIPTS:   # the logic is in the package: scripts import it as users do
    text = f.read_text()
    assert "sys.path" not in text and "import train" not in text, f.name
  helps = [[str(f.relative_to(ROOT)), "--help"] for f in PY_SCRIPTS]
  helps += [["scripts/grid.py", cmd, "--help"] for cmd in ("run", "report", "export")]
  bad = [line.format(tmp=tmp_path).split() for line, _ in BAD_INPUT]
  r = subprocess.run([sys.executable, "-c", _DRIVER, json.dumps(helps + bad)], cwd=ROOT,
                     env=dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu"),
                     capture_output=True, text=True, timeout=600)
  got = json.loads(r.stdout.split("RESULT ")[-1]) if "RESULT " in r.stdout else None
  assert got is not None, r.stderr[-3000:]
  for argv, (code, out, err) in zip(helps, got):
    assert code == 0 and out.startswith("usage: ") and not err, (argv, code, err[-500:])
  for (line, needle), (code, out, err) in zip(BAD_INPUT, got[len(helps):]):
    lines = [l for l in err.splitlines() if l.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (line, code, err[-500:])
    assert needle.format(tmp=tmp_path) in lines[0], (line, lines[0])
  assert sorted(p.name for p in tmp_path.iterdir()) == []      # nothing written


def _repo(tmp_path):
  """A scratch git repo holding only scripts/pack_warp.sh (the script works in its repo root);
  .warp/ and .whl/ are ignored there as in the project (the device tool would not carry it otherwise)."""
  repo = tmp_path / "repo"
  subprocess.run(["git", "init", "-q", str(repo)], check=True)
  (repo / ".git" / "info" / "exclude").write_text("/.warp/\n/.whl/\n")
  (repo / "scripts").mkdir()
  shutil.copy(ROOT / "scripts" / "pack_warp.sh", repo / "scripts")
  return repo


def _pack(repo, *args, **env):
  env = dict(os.environ, WARP_STAGE=str(repo.parent / "stage"), WARP_SITE=str(repo.parent / "site"),
             **{k: str(v) for k, v in env.items()})
  return subprocess.run(["bash", "scripts/pack_warp.sh", *args], cwd=repo, env=env,
                        capture_output=True, text=True, timeout=120)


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
def test_pack_warp_install_without_the_last_part_says_so(tmp_path):
  r = _pack(_repo(tmp_path), "--install")   # the scratch repo carries no .warp/slim
  assert r.returncode == 2 and "not carried" in r.stderr and "warp unpacked" not in r.stdout


@pytest.mark.skipif(shutil.which("git") is None or shutil.which("xz") is None,
                    reason="needs git and xz")
def test_pack_warp_cuts_parts_that_fit_and_joins_them_call_by_call(tmp_path):
  """A stand-in wheel (incompressible, so xz keeps its size) cut for a 200 kB call limit: every
  part fits beside the tree, the first also beside the wheels; staged one call at a time they
  unpack into the site folder, without the parts CUDA runs do not need."""
  repo = _repo(tmp_path)
  payload = os.urandom(400_000)
  buf = io.BytesIO()
  with zipfile.ZipFile(buf, "w") as z:
    z.writestr("warp/__init__.py", "x = 1\n")
    z.writestr("warp/native.bin", payload)
    z.writestr("warp/bin/warp-clang.so", os.urandom(1000))
    z.writestr("warp/examples/demo.py", "print()\n")
    z.writestr("warp_lang-9.9.dist-info/METADATA", "Name: warp-lang\n")
  wheel = buf.getvalue()
  for part, (a, b) in (("a/p1", (0, 1000)), ("b/p2", (1000, 2000)), ("c/p3", (2000, None))):
    (repo / ".warp" / part).parent.mkdir(parents=True, exist_ok=True)
    (repo / ".warp" / part).write_bytes(wheel[a:b])
  (repo / ".warp" / "c" / "sha256").write_text(hashlib.sha256(wheel).hexdigest() + "\n")
  (repo / ".whl").mkdir()
  (repo / ".whl" / "w.whl").write_bytes(os.urandom(50_000))
  limits = {"PACK_WARP_LIMIT": 200_000, "PACK_WARP_MARGIN": 1000}
  r = _pack(repo, **limits)
  assert r.returncode == 0, r.stderr
  parts = sorted((repo / ".warp" / "slim").iterdir(), key=lambda d: int(d.name))
  assert [d.name for d in parts] == ["1", "2", "3"]       # ~400 kB: ~142 kB, then ~192 kB a part
  assert "call 3: carry [\".warp/slim/3\"]: bash scripts/pack_warp.sh --install" in r.stdout
  tree = (repo / "scripts" / "pack_warp.sh").stat().st_size
  sizes = [sum(f.stat().st_size for f in d.iterdir()) for d in parts]
  assert sizes[0] + tree + 50_000 <= 200_000 and all(s + tree <= 200_000 for s in sizes[1:])
  assert _pack(repo, "--check", **limits).returncode == 0
  assert _pack(repo, "--check", PACK_WARP_LIMIT=150_000).returncode == 1   # the tree "grew"
  # The device: each call carries one part folder (the rest stay here).
  away = tmp_path / "away"
  shutil.move(str(repo / ".warp" / "slim"), away)
  (repo / ".warp" / "slim").mkdir()
  def carry(k):
    for d in (repo / ".warp" / "slim").iterdir():
      shutil.rmtree(d)
    shutil.copytree(away / str(k), repo / ".warp" / "slim" / str(k))
  carry(3)   # the last part first: --install names the parts not staged yet
  r = _pack(repo, "--install")
  assert r.returncode == 2 and "x00 (.warp/slim/1)" in r.stderr and "x01 (.warp/slim/2)" in r.stderr
  for k in (1, 2):
    carry(k)
    assert _pack(repo, "--stage").returncode == 0
  carry(3)
  r = _pack(repo, "--install")
  assert r.returncode == 0 and "warp unpacked" in r.stdout, r.stderr
  site = tmp_path / "site"
  assert (site / "warp" / "native.bin").read_bytes() == payload
  assert (site / "warp_lang-9.9.dist-info" / "METADATA").exists()
  assert not (site / "warp" / "bin" / "warp-clang.so").exists()
  assert not (site / "warp" / "examples").exists()


def _recording_python3(tmp_path):
  """A stand-in python3 in tmp_path/bin that appends its arguments to the returned log; a
  `python3 -c ...` (gpu_grid.sh's done-for-budget check) goes to the real interpreter."""
  shim = tmp_path / "bin"
  shim.mkdir()
  log = tmp_path / "argv.txt"
  (shim / "python3").write_text(f'#!/bin/sh\n[ "$1" = "-c" ] && exec {sys.executable} "$@"\n'
                                f'echo "$@" >> {log}\n')
  (shim / "python3").chmod(0o755)
  return shim, log


@pytest.mark.parametrize("env_name", [None, "UnderactuatedHandCubeFlipDR"])
def test_gpu_grid_passes_each_row_its_recipe(tmp_path, env_name):
  """gpu_grid.sh with a stand-in python3 that records its arguments: every row gets the budget,
  batch, ENV_SETS and (only when set) ENV_NAME; DDPG alone gets its replay settings; a row
  already done for this budget is skipped only if it was trained on ENV_NAME's env."""
  shim, log = _recording_python3(tmp_path)
  env = {"PATH": f"{shim}:/usr/bin:/bin", "ALGOS": "ddpg ppo cl-ppo", "ENV_SETS": "physics=warp",
         "RESULTS": str(tmp_path / "res"), "RUNS": str(tmp_path / "runs")}
  # A finished CL-PPO row of this budget on the benchmark: skipped, unless ENV_NAME asks for
  # another env (a DR row must not count a nominal one as done).
  (tmp_path / "res").mkdir()
  (tmp_path / "res" / "cl-ppo.json").write_text(json.dumps(
      {"num_envs": 8, "num_seeds": 3,
       "config": {"total_steps": 1000, "env_name": "UnderactuatedHandCubeFlip"}}))
  if env_name:
    env["ENV_NAME"] = env_name
  r = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_grid.sh"), "1000", "8"], env=env,
                     capture_output=True, text=True, timeout=60)
  assert r.returncode == 0, r.stderr
  rows = {line.split("--algos ")[1].split()[0]: line for line in log.read_text().splitlines()}
  assert set(rows) == ({"ddpg", "ppo", "cl-ppo"} if env_name else {"ddpg", "ppo"})
  assert ("cl-ppo.json done, skipped" in r.stdout) == (not env_name)
  for algo, line in rows.items():
    assert line.startswith("scripts/grid.py run ") and "--total-steps 1000 --num-envs 8" in line
    assert "--env-set physics=warp" in line
    assert ("--env " + env_name in line) if env_name else ("--env " not in line)
    assert ("buffer_size=1048576" in line) == (algo == "ddpg")
    assert "--seeds 3 " in line


def test_gpu_grid_seeds_sets_the_seed_count_and_a_smaller_row_is_not_done(tmp_path):
  """SEEDS=1 trains one seed per row; a finished 1-seed row does not count as done for SEEDS=3
  (the grid's rows need their spread), while a 3-seed row counts as done for SEEDS=1."""
  shim, log = _recording_python3(tmp_path)
  (tmp_path / "res").mkdir()
  for algo, n in (("ppo", 1), ("cl-ppo", 3)):
    (tmp_path / "res" / f"{algo}.json").write_text(json.dumps(
        {"num_envs": 8, "num_seeds": n, "config": {"total_steps": 1000}}))
  env = {"PATH": f"{shim}:/usr/bin:/bin", "ALGOS": "ppo cl-ppo mhsa-cl-ppo",
         "RESULTS": str(tmp_path / "res"), "RUNS": str(tmp_path / "runs")}
  # A one-seed run cut short keeps its checkpoints in the row's own folder (no seed0/).
  (tmp_path / "runs" / "mhsa-cl-ppo" / "checkpoints" / "40").mkdir(parents=True)
  ran = {}
  for seeds in ("1", "3"):
    log.unlink(missing_ok=True)
    r = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_grid.sh"), "1000", "8"],
                       env={**env, "SEEDS": seeds}, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = log.read_text().splitlines() if log.exists() else []
    ran[seeds] = {line.split("--algos ")[1].split()[0] for line in lines if "grid.py run" in line}
    assert all(f"--seeds {seeds} " in line for line in lines if "grid.py run" in line)
    assert all(line.endswith("--resume") == ("mhsa-cl-ppo" in line) for line in lines)
  assert ran["1"] == {"mhsa-cl-ppo"}               # 1- and 3-seed rows both count for SEEDS=1
  assert ran["3"] == {"ppo", "mhsa-cl-ppo"}        # the 1-seed PPO row is not a 3-seed row


def _levers(tmp_path, *recipes, **env):
  env = dict(os.environ, RUNS=str(tmp_path / "runs"), RESULTS=str(tmp_path / "results"),
             **{k: str(v) for k, v in env.items()})
  env.pop("OUT", None)
  return subprocess.run(["bash", "scripts/gpu_levers.sh", "64", *recipes], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=60)


@pytest.mark.skipif(shutil.which("tar") is None, reason="needs tar")
def test_gpu_levers_restores_an_earlier_calls_exports(tmp_path):
  """RESTORE=<an earlier call's tarball> on a fresh machine: each exported run without a
  checkpoint here gets the export and its curve, finished recipes stay finished (skipped, so
  nothing trains in this test), and a missing tarball is one line."""
  # The earlier machine's folders, at the same RUNS / RESULTS paths as here, then removed.
  run = tmp_path / "runs" / "_export" / "a" / "mhsa-cl-ppo"
  (run / "checkpoints" / "8").mkdir(parents=True)
  (run / "run.json").write_text("{}")
  (run / "checkpoints" / "8" / "state").write_text("learner")
  (tmp_path / "runs" / "a" / "mhsa-cl-ppo").mkdir(parents=True)
  (tmp_path / "runs" / "a" / "mhsa-cl-ppo" / "curve.jsonl").write_text('{"update": 8}\n')
  (tmp_path / "results" / "b").mkdir(parents=True)
  (tmp_path / "results" / "b" / "mhsa-cl-ppo.json").write_text("{}")
  tgz = tmp_path / "levers.tgz"   # laid out as the device returns it: absolute paths, "/" cut
  root = tmp_path.anchor
  names = [str((tmp_path / d).relative_to(root)) for d in ("runs", "results")]
  subprocess.run(["tar", "czf", str(tgz), "-C", root, *names], check=True)
  for d in ("runs", "results"):
    shutil.rmtree(tmp_path / d)
  r = _levers(tmp_path, "b=", RESTORE=tgz)
  assert r.returncode == 0, r.stderr
  here = tmp_path / "runs" / "a" / "mhsa-cl-ppo"
  assert (here / "checkpoints" / "8" / "state").read_text() == "learner"
  assert (here / "run.json").exists() and (here / "curve.jsonl").read_text() == '{"update": 8}\n'
  assert "restored" in r.stdout and "b: " in r.stdout and "skipped" in r.stdout
  assert (tmp_path / "results" / "b" / "mhsa-cl-ppo.json").exists()
  r = _levers(tmp_path, "b=", RESTORE=tmp_path / "nothing.tgz")
  assert r.returncode == 2 and "no such file" in r.stderr
