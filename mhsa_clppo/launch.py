"""Start N local processes of one train.py run, for a quick try of multi-process training.

  python -m mhsa_clppo.launch -n 2 -- --num-envs 64 --total-steps 100000 --out runs/two
  python -m mhsa_clppo.launch -n 2 -- --out runs/two --resume

Each process runs train.py's command line (`python -m mhsa_clppo.training.cli`, or --script)
with <args> and `--coordinator localhost:PORT --num-processes N --process-id I` (PORT a free
one unless --port names it), on this machine's CPU unless JAX_PLATFORMS says otherwise: on a
host with GPUs, start one process per host and let it use all of them (docs/distributed.md).
Process 0 prints the log; the others print errors only.

SIGINT/SIGTERM reach every process: they stop after the same update and save it. If a process
dies, the others cannot go on (every update needs all of them): they are stopped, the run's last
complete checkpoint stays, and `--resume` continues it. Exit code: the first failing process's
(128 + signal for a killed one), else 0.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from typing import List

from mhsa_clppo import utils

# After one process failed, how long the others get to finish on their own (a bad flag stops
# every process within seconds; survivors of a killed peer wait for it until JAX's heartbeat
# timeout, 100 s).
GRACE_S = 30.0


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def build_parser() -> argparse.ArgumentParser:
  p = utils.OneLineParser(prog="python -m mhsa_clppo.launch", description=__doc__,
                          formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("-n", "--num-processes", type=int, required=True, help="processes to start")
  p.add_argument("--port", type=int, default=None, help="coordinator port (default: a free one)")
  p.add_argument("--script", default=None,
                 help="a script to run instead of train.py's command line (same flags)")
  p.add_argument("args", nargs=argparse.REMAINDER, help="-- then the script's flags")
  return p


def commands(script: str | None, args: List[str], n: int, port: int) -> List[List[str]]:
  """The command line of each process."""
  run = [script] if script else ["-m", "mhsa_clppo.training.cli"]
  return [[sys.executable, *run, *args, "--coordinator", f"localhost:{port}",
           "--num-processes", str(n), "--process-id", str(i)] for i in range(n)]


def exit_code(rc: int) -> int:
  return 128 - rc if rc < 0 else rc   # killed by signal s: Popen says -s, shells 128 + s


def problem(args: argparse.Namespace, rest: List[str]) -> str | None:
  """What is wrong with the launcher's own flags, in one line, or None."""
  if args.num_processes < 1:
    return f"-n must be positive, got {args.num_processes}"
  if args.script and not os.path.isfile(args.script):
    return f"--script {args.script}: no such file"
  if any(a.split("=")[0] in ("--coordinator", "--num-processes", "--process-id") for a in rest):
    return "the launcher sets --coordinator, --num-processes and --process-id itself"
  return None


def main(argv=None) -> int:
  try:
    args = build_parser().parse_args(argv)
  except utils.ArgError as e:
    print(f"error: {e} (the script's flags go after --)", file=sys.stderr)
    return 2
  rest = args.args[1:] if args.args[:1] == ["--"] else args.args
  msg = problem(args, rest)
  if msg:
    print(f"error: {msg}", file=sys.stderr)
    return 2
  port = args.port or free_port()
  env = dict(os.environ)
  env.setdefault("JAX_PLATFORMS", "cpu")
  # Own sessions: a terminal's Ctrl-C reaches the launcher alone, which passes it on once (a
  # second one would make train.py stop at once, unsaved).
  procs = [subprocess.Popen(c, env=env, start_new_session=True)
           for c in commands(args.script, rest, args.num_processes, port)]
  print(f"launch: {len(procs)} processes, coordinator localhost:{port}, pids "
        f"{' '.join(str(p.pid) for p in procs)}", file=sys.stderr, flush=True)

  def forward(signum, frame):  # pylint: disable=unused-argument
    for p in procs:
      if p.poll() is None:
        p.send_signal(signum)
  old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
  try:
    return wait(procs)
  finally:
    for s, h in old.items():
      signal.signal(s, h)


def wait(procs: List[subprocess.Popen]) -> int:
  """Waits for every process; once one fails, the others get GRACE_S to end (none after a
  killed one). Returns the first failure's exit code, else theirs (0, or 130: stopped, saved)."""
  failed_at, code = None, 0
  while True:
    rcs = [p.poll() for p in procs]
    if all(rc is not None for rc in rcs):
      return code if failed_at is not None else max(exit_code(rc) for rc in rcs)
    for i, rc in enumerate(rcs):
      if failed_at is None and rc not in (None, 0, 130):
        code = exit_code(rc)
        # A killed process leaves the others waiting for it in a collective for good.
        failed_at = time.time() - (GRACE_S if rc < 0 else 0.0)
        print(f"launch: process {i} exited with {code}; stopping the others", file=sys.stderr,
              flush=True)
    if failed_at is not None and time.time() - failed_at >= GRACE_S:
      for p in procs:
        if p.poll() is None:
          p.kill()
    time.sleep(0.2)


if __name__ == "__main__":
  sys.exit(main())
