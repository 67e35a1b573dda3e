"""File-system faults, as a table: each row injects one fault into a command line (train.py,
`python -m mhsa_clppo.evaluate`, `python -m mhsa_clppo.export`, run in this process through its
main(argv)) and names the exit code, the one line on stderr and the files it must leave.

Exit codes: 2 for bad input found before any work (an output path that cannot be written), 74
(EX_IOERR) for a write that fails during the run (a full disk). No row may leave a file half
written or a temporary file behind, or change an output file that was there before.

Faults are injected where the bytes go: `os.write` (the project's own logs and JSON), the ONNX
and PIL writers, orbax's JSON item (a checkpoint that fails half-way, its arrays written). The
read-only folders are real: chmod 0o555 for a normal user; for root, whom mode bits do not stop,
a read-only tmpfs where the machine lets root mount one (else those rows skip, saying why); one
row fills a real tmpfs. A SIGKILL mid-run, then --resume, is the test after the table.
"""

from __future__ import annotations

import errno
import json
import os
import pathlib
import shutil
import signal
import struct
import subprocess
import sys
import time
from typing import Callable, Dict, NamedTuple

import jax
import pytest

import train
from mhsa_clppo import envs, evaluate, export, utils
from mhsa_clppo.training import checkpoint, manifest, ppo
from tests.toy_env import STEPS_PER_UPDATE as UPDATE, TRAIN_FLAGS as TOY, ToyReach, default_config as toy_config

envs.register("ToyReach", ToyReach, toy_config)
ROOT = pathlib.Path(__file__).resolve().parents[1]
NO_SPACE = os.strerror(errno.ENOSPC)


# --- faults -----------------------------------------------------------------------------------
def enospc() -> OSError:
  return OSError(errno.ENOSPC, NO_SPACE)


def fail_os_write(monkeypatch, name: str, after: int = 0) -> None:
  """os.write to a file whose name starts with `name` (or to its utils.atomic_write temporary,
  .<stem>.*.tmp<suffix>) writes half its bytes and raises ENOSPC from the (after + 1)-th such
  write on: a disk that fills up mid-row."""
  real, seen = os.write, []
  stem, suffix = os.path.splitext(name)

  def write(fd, data):
    try:
      base = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
    except OSError:
      base = ""
    if base.startswith(name) or (base.startswith(f".{stem}.") and base.endswith(f".tmp{suffix}")):
      seen.append(base)
      if len(seen) > after:
        real(fd, bytes(data)[: max(1, len(data) // 2)])
        raise enospc()
    return real(fd, data)
  monkeypatch.setattr(os, "write", write)


def fail_half_way(write_half: Callable[..., None]) -> Callable[..., None]:
  """A library's file writer that writes half a file, then raises ENOSPC."""
  def fn(*args, **kwargs):
    write_half(*args, **kwargs)
    raise enospc()
  return fn


def fail_checkpoint(monkeypatch, after: int) -> None:
  """The (after + 1)-th checkpoint fails as orbax writes its arrays (their writes under way)."""
  import orbax.checkpoint as ocp  # pylint: disable=import-outside-toplevel
  real, calls = ocp.StandardCheckpointHandler.async_save, []

  async def async_save(self, directory, *args, **kwargs):
    calls.append(directory)
    futures = await real(self, directory, *args, **kwargs)
    if len(calls) > after:
      raise enospc()
    return futures
  monkeypatch.setattr(ocp.StandardCheckpointHandler, "async_save", async_save)


def mount_tmpfs(where: pathlib.Path, options: str, request) -> pathlib.Path:
  where.mkdir(parents=True, exist_ok=True)
  proc = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
                        capture_output=True, text=True, check=False)
  if proc.returncode != 0:
    pytest.skip(f"root cannot mount a tmpfs here ({proc.stderr.strip() or 'mount failed'})")
  request.addfinalizer(lambda: subprocess.run(["umount", "-l", str(where)], check=False))
  return where


def read_only(where: pathlib.Path, request) -> pathlib.Path:
  """A folder no file can be created in: chmod 0o555, or for root a read-only tmpfs."""
  if os.geteuid() == 0:   # root writes through any mode bits
    return mount_tmpfs(where, "ro,size=64k", request)
  where.mkdir()
  where.chmod(0o555)
  request.addfinalizer(lambda: where.chmod(0o755))
  return where


def a_file(where: pathlib.Path) -> pathlib.Path:
  where.write_text("not a folder")
  return where


def kept(path: pathlib.Path) -> pathlib.Path:
  """An output file from before, which a failed write must leave as it was."""
  path.write_text("keep me")
  return path


# --- what is left -----------------------------------------------------------------------------
def no_temporary_files(folder: pathlib.Path) -> None:
  left = [p for p in folder.rglob("*") if ".tmp" in p.name or "orbax-checkpoint-tmp" in p.name]
  assert not left, left


def steps(run: pathlib.Path):
  return sorted(int(d.name) for d in (run / "checkpoints").iterdir() if d.name.isdigit())


def data_files(step_dir: pathlib.Path):
  return [f for f in (step_dir / "state").rglob("*") if f.is_file() and "/d/" in str(f)]


def jsonl_updates(path: pathlib.Path):
  """The update of every row of a jsonl log, each row whole (every line parses)."""
  text = path.read_text()
  assert text.endswith("\n"), text[-80:]
  return [json.loads(line)["update"] for line in text.splitlines()]


def tb_records(folder: pathlib.Path) -> int:
  """Records in a run's TensorBoard events files, each one whole (its length and CRCs)."""
  from tensorboardX.record_writer import masked_crc32c  # pylint: disable=import-outside-toplevel
  n = 0
  for f in folder.glob("events.out.tfevents.*"):
    b, i = f.read_bytes(), 0
    while i < len(b):
      (size,) = struct.unpack("Q", b[i:i + 8])
      assert struct.unpack("I", b[i + 8:i + 12])[0] == masked_crc32c(b[i:i + 8])
      data = b[i + 12:i + 12 + size]
      assert struct.unpack("I", b[i + 12 + size:i + 16 + size])[0] == masked_crc32c(data)
      i, n = i + 16 + size, n + 1
    assert i == len(b)
  return n


def resumes_from(run: pathlib.Path, update: int, capfd) -> None:
  """--resume continues the run from checkpoint `update` and finishes one more update."""
  rc = train.main(["--out", str(run), "--resume", "--total-steps", str(UPDATE * (update + 1))])
  out, err = capfd.readouterr()
  assert rc == 0, err
  assert f"resumed from {run} at update {update}" in out, out


# --- the table --------------------------------------------------------------------------------
class Row(NamedTuple):
  fault: str
  tool: str               # train | evaluate | export
  argv: Callable          # (paths, request) -> argv, making the folders the fault needs
  inject: Callable        # (paths, monkeypatch) -> None
  rc: int
  message: str            # in the one error line, the last on stderr
  left: Callable          # (paths, stdout, capfd) -> None, asserting what is on disk


P = Dict[str, pathlib.Path]


def train_into(out: pathlib.Path, updates: int = 3):
  return ["--out", str(out), "--total-steps", str(updates * UPDATE), *TOY]


def resume_trained(p: P, _):
  return ["--out", str(p["trained"]), "--resume", "--total-steps", str(5 * UPDATE)]


def evaluate_with(p: P, *extra):
  return ["--checkpoint", str(p["ckpt"]), "--backend", "mujoco", "--episodes", "2",
          "--num-envs", "2", "--stays-steps", "0", *[str(a) for a in extra]]


def train_on_a_small_disk(p: P, request):
  if os.geteuid() != 0:
    pytest.skip("mounting a tmpfs needs root")
  return train_into(mount_tmpfs(p["tmp"] / "disk", "size=2400k", request) / "run", 20)


def nothing(*_):
  pass


def no_run_started(p: P, *_):
  assert not (p["tmp"] / "ro" / "run").exists() and not (p["tmp"] / "f").is_dir()


def no_table(p: P, out: str, _):
  assert not out, out


def run_json_absent(p: P, *_):
  assert not (p["run"] / "run.json").exists()
  no_temporary_files(p["run"])


def checkpoint_3_failed(p: P, _, capfd):
  assert steps(p["run"]) == [1, 2]
  no_temporary_files(p["run"])
  resumes_from(p["run"], 2, capfd)


def metrics_row_3_failed(p: P, _, capfd):
  assert jsonl_updates(p["run"] / "metrics.jsonl") == [1, 2] and steps(p["run"]) == [1, 2]
  resumes_from(p["run"], 2, capfd)


def tb_row_3_failed(p: P, *_):
  assert tb_records(p["run"] / "tb") > 1 and steps(p["run"]) == [1, 2]


def curve_row_2_failed(p: P, *_):
  assert jsonl_updates(p["run"] / "curve.jsonl") == [1] and steps(p["run"]) == [1]


def real_disk_full(p: P, _, capfd):
  run = p["tmp"] / "disk" / "run"
  no_temporary_files(run)
  have = steps(run)
  assert len(have) >= 1 and have == list(range(have[0], have[-1] + 1))
  shutil.copytree(run, p["run"])   # where there is room to go on
  resumes_from(p["run"], have[-1], capfd)


def nothing_moved(p: P, *_):
  assert steps(p["trained"]) == [1, 2, 3] and not list((p["trained"] / "checkpoints").glob("*.damaged"))


def table_then_no_json(p: P, out: str, _):
  assert "success rate" in out and not (p["tmp"] / "r.json").exists()
  no_temporary_files(p["tmp"])


def table_and_json_then_no_video(p: P, out: str, _):
  assert "success rate" in out and json.loads((p["tmp"] / "r.json").read_text())["episodes"] == 2
  assert (p["tmp"] / "v.gif").read_text() == "keep me"
  no_temporary_files(p["tmp"])


def old_onnx_kept(p: P, *_):
  assert (p["tmp"] / "p.onnx").read_text() == "keep me"
  no_temporary_files(p["tmp"])


ROWS = [
    Row("read-only --out folder", "train",
        lambda p, r: train_into(read_only(p["tmp"] / "ro", r) / "run"), nothing,
        2, "cannot write in", no_run_started),
    Row("--out under a file", "train", lambda p, r: train_into(a_file(p["tmp"] / "f") / "run"),
        nothing, 2, "is a file, not a folder", no_run_started),
    Row("ENOSPC writing run.json", "train", lambda p, r: train_into(p["run"]),
        lambda p, mp: fail_os_write(mp, "run.json"),
        74, f"run.json: {NO_SPACE}", run_json_absent),
    Row("ENOSPC in a checkpoint (the third)", "train", lambda p, r: train_into(p["run"]),
        lambda p, mp: fail_checkpoint(mp, after=2),
        74, f"checkpoints/3: {NO_SPACE}; training stopped at update 3; the latest complete "
            f"checkpoint is", checkpoint_3_failed),
    Row("ENOSPC in a metrics.jsonl row (the third)", "train", lambda p, r: train_into(p["run"]),
        lambda p, mp: fail_os_write(mp, "metrics.jsonl", after=2),
        74, f"metrics.jsonl: {NO_SPACE}", metrics_row_3_failed),
    Row("ENOSPC in a TensorBoard event (the third row)", "train", lambda p, r: train_into(p["run"]),
        lambda p, mp: fail_os_write(mp, "events.out.tfevents.", after=3),
        74, NO_SPACE, tb_row_3_failed),
    Row("ENOSPC in a curve.jsonl row (the second)", "train", lambda p, r: train_into(p["run"]),
        lambda p, mp: fail_os_write(mp, "curve.jsonl", after=1),
        74, f"curve.jsonl: {NO_SPACE}", curve_row_2_failed),
    Row("a real full disk (a 2.4 MB tmpfs holds ~3 checkpoints)", "train", train_on_a_small_disk,
        nothing, 74, f"{NO_SPACE}; training stopped at update", real_disk_full),
    Row("a truncated checkpoint array", "train", resume_trained,
        lambda p, _: [f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
                      for f in data_files(p["trained"] / "checkpoints" / "3")],
        2, "the latest checkpoint is damaged", nothing_moved),
    Row("a deleted checkpoint data file", "train", resume_trained,
        lambda p, _: max(data_files(p["trained"] / "checkpoints" / "3"),
                         key=lambda f: f.stat().st_size).unlink(),
        2, "the newest intact one is update 2", nothing_moved),
    Row("read-only --video folder", "evaluate",
        lambda p, r: evaluate_with(p, "--video", read_only(p["tmp"] / "ro", r) / "x.gif"),
        nothing, 2, "cannot write in", no_table),
    Row("--video under a file", "evaluate",
        lambda p, r: evaluate_with(p, "--video", a_file(p["tmp"] / "f") / "x.gif"),
        nothing, 2, "is a file, not a folder", no_table),
    Row("read-only --json folder", "evaluate",
        lambda p, r: evaluate_with(p, "--json", read_only(p["tmp"] / "ro", r) / "r.json"),
        nothing, 2, "cannot write in", no_table),
    Row("ENOSPC writing the JSON", "evaluate",
        lambda p, r: evaluate_with(p, "--json", p["tmp"] / "r.json"),
        lambda p, mp: fail_os_write(mp, "r.json"), 74, f"r.json: {NO_SPACE}", table_then_no_json),
    Row("ENOSPC writing the video", "evaluate",
        lambda p, r: evaluate_with(p, "--json", p["tmp"] / "r.json", "--video",
                                   kept(p["tmp"] / "v.gif"), "--video-size", "64", "48"),
        lambda p, mp: mp.setattr("PIL.Image.Image.save", fail_half_way(
            lambda img, f, **kw: pathlib.Path(f).write_bytes(b"GIF89a"))),
        74, f"v.gif: {NO_SPACE}", table_and_json_then_no_video),
    Row("read-only --onnx folder", "export",
        lambda p, r: ["--checkpoint", str(p["ckpt"]), "--onnx", str(read_only(p["tmp"] / "ro", r) / "p.onnx")],
        nothing, 2, "cannot write in", nothing),
    Row("ENOSPC writing the ONNX file", "export",
        lambda p, r: ["--checkpoint", str(p["ckpt"]), "--onnx", str(kept(p["tmp"] / "p.onnx"))],
        lambda p, mp: mp.setattr("onnx.save", fail_half_way(
            lambda model, f: pathlib.Path(f).write_bytes(model.SerializeToString()[:100]))),
        74, f"p.onnx: {NO_SPACE}", old_onnx_kept),
]


@pytest.fixture(scope="module")
def eval_checkpoint(tmp_path_factory):
  """A PPO learner as initialised, saved as step 0: what the evaluate and export rows read
  (MuJoCo episodes of the first hand and a small MLP: little to compile)."""
  out = tmp_path_factory.mktemp("ckpt")
  cfg = ppo.default_config("ppo", "UnderactuatedHandCubeFlipLegacy")
  cfg.num_envs, cfg.unroll_length, cfg.num_minibatches, cfg.hidden = 8, 8, 2, 32
  mgr = checkpoint.manager(out)
  checkpoint.save(mgr, 0, ppo.init_state(ppo.make_agent(cfg), jax.random.PRNGKey(0)))
  mgr.close()
  manifest.write(out, cfg.to_dict(), manifest.provenance("jax", 0, 8, 2))
  return out


# Rows that train, render or export for real (10-30 s each on a 2-core CPU): the slow tier.
SLOW = {"ENOSPC in a checkpoint (the third)", "ENOSPC in a metrics.jsonl row (the third)",
        "a real full disk (a 2.4 MB tmpfs holds ~3 checkpoints)", "ENOSPC writing the video",
        "ENOSPC writing the ONNX file"}
assert SLOW <= {r.fault for r in ROWS}


@pytest.mark.parametrize("row", [pytest.param(r, marks=pytest.mark.slow) if r.fault in SLOW else r
                                 for r in ROWS], ids=[r.fault for r in ROWS])
def test_fault(row, tmp_path, monkeypatch, capfd, request, eval_checkpoint, toy_run):
  if row.tool == "export":
    pytest.importorskip("jax2onnx")
  paths = {"tmp": tmp_path, "run": tmp_path / "run", "ckpt": eval_checkpoint,
           "trained": tmp_path / "trained"}
  shutil.copytree(toy_run, paths["trained"])   # toy_run: checkpoints 1, 2, 3
  argv = row.argv(paths, request)
  row.inject(paths, monkeypatch)
  capfd.readouterr()
  rc = {"train": train.main, "evaluate": evaluate.main, "export": export.main}[row.tool](argv)
  out, err = capfd.readouterr()
  monkeypatch.undo()   # what `left` runs (a resume) writes as usual
  if "rendering failed" in err:
    pytest.skip(f"no offscreen OpenGL here: {err.strip().splitlines()[-1]}")
  lines = [l for l in err.splitlines() if l.strip() and "Failed to import warp" not in l]
  errors = [l for l in lines if l.startswith("error: ")]
  assert rc == row.rc and errors == lines[-1:] and "Traceback" not in err, (rc, err)
  if rc == 2:   # bad input: that line alone, before any work
    assert len(lines) == 1, err
  assert row.message in errors[0], errors[0]
  row.left(paths, out, capfd)


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_continues_from_the_last_complete_checkpoint(tmp_path, capfd):
  """A run killed with SIGKILL (no handler runs) while it trains and saves: its logs hold whole
  rows only, and --resume continues from the newest complete checkpoint. A step folder that a
  kill during a save leaves (orbax's temporary one, half written) is neither picked nor kept."""
  run = tmp_path / "run"
  code = ("import sys; from mhsa_clppo import envs; from tests.toy_env import ToyReach, "
          "default_config; envs.register('ToyReach', ToyReach, default_config); import train; "
          "sys.exit(train.main(sys.argv[1:]))")
  proc = subprocess.Popen([sys.executable, "-c", code, *train_into(run, 100_000)], cwd=ROOT,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
  try:
    deadline = time.time() + 300
    while (checkpoint.latest(run) or (0,))[0] < 3 and time.time() < deadline:
      time.sleep(0.1)
    assert proc.poll() is None, "the run ended before it was killed"
  finally:
    proc.send_signal(signal.SIGKILL)
    proc.wait()
  last = checkpoint.latest(run)[0]
  assert last >= 3
  half = run / "checkpoints" / f"{last + 1}.orbax-checkpoint-tmp"
  if not half.exists():   # what a kill during the next save would have left
    shutil.copytree(run / "checkpoints" / str(last) / "state", half / "state")
  assert checkpoint.latest(run)[0] == last
  assert jsonl_updates(run / "metrics.jsonl")[-1] >= last
  resumes_from(run, last, capfd)
  assert not half.exists() and steps(run)[-1] == last + 1
  assert jsonl_updates(run / "metrics.jsonl") == list(range(1, last + 2))
