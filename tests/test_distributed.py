"""Multi-process training with real processes on localhost (JAX's distributed runtime, gloo CPU
collectives): train.py's command line on the toy env (tests/toy_train.py), started by
mhsa_clppo.launch."""

from __future__ import annotations

import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from mhsa_clppo import envs, launch
from mhsa_clppo.training import checkpoint, cli, loading, ppo
from tests import toy_train
from tests.toy_env import ToyReach, default_config

envs.register("ToyReach", ToyReach, default_config)

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = str(pathlib.Path("tests") / "toy_train.py")
TINY = ["--env", "ToyReach", "--num-envs", "32", "--unroll-length", "8", "--num-minibatches", "4",
        "--epochs", "2", "--set", "hidden=32", "--set", "head_dim=4", "--updates-per-call", "1",
        "--checkpoint-every", "2", "--no-plot"]
STEPS_PER_UPDATE = 32 * 8


def _env(**extra):
  return dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1",
              **extra)


def _launch(argv, log: pathlib.Path, **env) -> subprocess.Popen:
  cmd = [sys.executable, "-m", "mhsa_clppo.launch", "-n", "2", "--script", SCRIPT, "--", *argv]
  return subprocess.Popen(cmd, cwd=ROOT, env=_env(**env), stdout=log.open("w"),
                          stderr=subprocess.STDOUT)


def _finish(proc: subprocess.Popen, log: pathlib.Path, timeout: float = 300) -> str:
  proc.wait(timeout=timeout)
  return log.read_text()


def _steps(run: pathlib.Path) -> list:
  return sorted(p.name for p in (run / "checkpoints").iterdir())


@pytest.mark.slow
def test_two_processes_train_resume_after_a_kill_and_match_one_process(tmp_path):
  run, digests = tmp_path / "two", tmp_path / "digests"
  # 1. A long 2-process run; once it has saved twice, process 1 is killed (SIGKILL).
  log = tmp_path / "first.log"
  proc = _launch([*TINY, "--total-steps", str(1000 * STEPS_PER_UPDATE), "--out", str(run)], log,
                 TOY_DIGESTS=str(digests))
  deadline = time.time() + 300
  while not (run / "checkpoints" / "4").is_dir():
    assert proc.poll() is None and time.time() < deadline, log.read_text()[-3000:]
    time.sleep(0.5)
  pid1 = int(re.search(r"pids \d+ (\d+)", log.read_text()).group(1))
  os.kill(pid1, signal.SIGKILL)
  t_kill = time.time()
  text = _finish(proc, log, timeout=120)
  assert proc.returncode == 128 + signal.SIGKILL, text[-3000:]
  assert time.time() - t_kill < launch.GRACE_S, "the launcher left the survivor running"
  assert "process 1 exited with 137; stopping the others" in text
  found = checkpoint.latest(run)       # the last complete checkpoint, whatever was in flight
  assert found is not None and found[0] >= 4
  last = found[0]

  # 2. Resumed with 2 processes to two updates past it.
  total = last + 2
  log = tmp_path / "resume.log"
  (tmp_path / "digests.0").unlink()
  (tmp_path / "digests.1").unlink()
  text = _finish(_launch(["--out", str(run), "--resume", "--total-steps",
                          str(total * STEPS_PER_UPDATE)], log, TOY_DIGESTS=str(digests)), log)
  assert f"resumed from {run} at update {last}" in text, text[-3000:]
  assert f"done: {total * STEPS_PER_UPDATE:,} env steps" in text
  # One checkpoint per save (orbax's multi-process save), no per-process copies.
  assert all(s.isdigit() for s in _steps(run)) and str(total) in _steps(run)
  # Process 0 alone writes the logs: one row per update, the killed run's later rows dropped.
  rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
  assert [r["update"] for r in rows] == list(range(1, total + 1))
  assert len(re.findall(r"^update ", text, re.M)) == 2            # one console line per update
  # Both processes hold the same learner state after every update.
  d0, d1 = ((tmp_path / f"digests.{k}").read_text().split() for k in (0, 1))
  assert len(d0) == 2 and d0 == d1

  # 3. The same seed and global batch in one process over 2 forced host devices: the same curve.
  one = tmp_path / "one"
  res = subprocess.run([sys.executable, SCRIPT, *TINY, "--total-steps",
                        str(total * STEPS_PER_UPDATE), "--out", str(one)], cwd=ROOT, timeout=300,
                       env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"),
                       capture_output=True, text=True)
  assert res.returncode == 0, res.stderr[-3000:]
  curve = lambda d: [json.loads(l) for l in (d / "curve.jsonl").read_text().splitlines()]
  two_rows, one_rows = curve(run), curve(one)
  assert len(two_rows) == len(one_rows) == total
  for a, b in zip(two_rows, one_rows):
    assert a.keys() == b.keys()
    np.testing.assert_allclose([a[k] for k in a], [b[k] for k in a], rtol=1e-6)

  # 4. Its checkpoint in a single process (this one, one device): the evaluation's loader
  # restores what both processes held, and a 1-process run warm-starts from it.
  loaded = loading.load(run)
  template = ppo.init_state(loaded.agent, jax.random.PRNGKey(0))
  state = template.replace(**checkpoint.restore_learner(loaded.step_dir, template))
  assert toy_train.digest(state) == d0[-1]
  np.testing.assert_array_equal(jax.tree.leaves(loaded.params.actor_params)[0],
                                jax.tree.leaves(state.actor_params)[0])
  rc = cli.main([*TINY, "--init-from", str(run), "--out", str(tmp_path / "warm"),
                   "--total-steps", str(STEPS_PER_UPDATE)])
  assert rc == 0 and checkpoint.latest(tmp_path / "warm")[0] == 1


# Two processes trace one update of the hand env over their global mesh. MJX puts its model on
# jax.devices()[0] unless told otherwise: process 0's device, which process 1 cannot use.
MJX_LOWERS = """
import sys
import jax
from mhsa_clppo.training import acting, distributed, ppo
distributed.initialize(sys.argv[1], 2, int(sys.argv[2]))
c = ppo.default_config("mhsa-cl-ppo", "UnderactuatedHandCubeFlip")
c.update(num_envs=4, unroll_length=2, num_minibatches=2, num_epochs=1, num_devices=2)
agent = ppo.make_agent(c, mesh=acting.make_mesh(2))
state = jax.eval_shape(lambda k: ppo.init_state(agent, k), jax.random.PRNGKey(0))
ppo.train_chunk.lower(agent, state, 1)
"""


@pytest.mark.slow
def test_the_hand_env_lowers_over_two_processes():
  addr = f"localhost:{launch.free_port()}"
  procs = [subprocess.Popen([sys.executable, "-c", MJX_LOWERS, addr, str(i)], cwd=ROOT, env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
           for i in (0, 1)]
  for p in procs:
    _, err = p.communicate(timeout=400)
    assert p.returncode == 0, err[-3000:]


@pytest.mark.slow
def test_processes_started_with_different_flags_all_stop_with_one_line(tmp_path):
  """Process 0 joins by flags, process 1 by JAX_* variables; their --num-envs differ."""
  port = launch.free_port()
  common = ["--env", "ToyReach", "--unroll-length", "8", "--num-minibatches", "4",
            "--out", str(tmp_path / "run")]
  p0 = subprocess.Popen([sys.executable, SCRIPT, *common, "--num-envs", "32", "--coordinator",
                         f"localhost:{port}", "--num-processes", "2", "--process-id", "0"],
                        cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                        text=True)
  p1 = subprocess.Popen([sys.executable, SCRIPT, *common, "--num-envs", "64"], cwd=ROOT,
                        env=_env(JAX_COORDINATOR_ADDRESS=f"localhost:{port}",
                                 JAX_NUM_PROCESSES="2", JAX_PROCESS_ID="1"),
                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  for p in (p0, p1):
    _, err = p.communicate(timeout=240)
    assert p.returncode == 2, err[-3000:]
    assert err.strip().splitlines() == [
        "error: processes 0 and 1 were started differently: num_envs=32 on process 0, 64 on "
        "process 1 (start every process with the same flags)"]
  assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("argv,msg", [
    (["--num-processes", "2", "--process-id", "0"], "go together"),
    (["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    (["--coordinator", "localhost:1234", "--num-processes", "2", "--process-id", "2"],
     "--process-id must be in 0..1"),
    (["--coordinator", "localhost:1234", "--num-processes", "0", "--process-id", "0"],
     "--num-processes must be positive"),
])
def test_bad_process_flags_are_one_line(tmp_path, capsys, argv, msg):
  assert cli.main(["--out", str(tmp_path / "run"), *argv]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and msg in err[0], err
  assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("argv,msg", [
    (["-n", "0", "--"], "-n must be positive"),
    (["-n", "2", "--script", "nowhere.py", "--"], "--script nowhere.py: no such file"),
    (["-n", "2", "--", "--process-id", "1"], "sets --coordinator, --num-processes"),
    (["-n", "2", "--out", "x"], "the script's flags go after --"),
])
def test_launcher_bad_input_is_one_line(capsys, argv, msg):
  assert launch.main(argv) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and msg in err[0], err
