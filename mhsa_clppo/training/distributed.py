"""One training run over several processes: JAX's distributed runtime, one mesh of all devices.

Every process runs the same train.py command (plus its own --process-id). After
`jax.distributed.initialize` JAX sees every process's devices; `global_mesh` orders them by
process, so that sharding the env batch over mesh axis "batch" gives each process a contiguous
slice of envs on its own devices. The trainers' jitted update is then one global program
(GSPMD): everything it reduces over the env batch (policy and value gradients, the observation
normaliser's statistics, the curriculum's episode counts and moving success, the logged sums)
is reduced over all processes, and its replicated outputs (parameters, optimisers, normaliser,
curriculum, RNG) are the same on every process. Only process 0 logs and writes run files
(`is_lead`); checkpoints are saved by all processes together (orbax). docs/distributed.md.

On a CPU the processes talk through JAX's CPU collectives, "gloo" by default
(`jax_cpu_collectives_implementation`, JAX >= 0.5); on GPUs through NCCL.
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable, Optional

import jax
import numpy as np


# train.py's flags that say how a process joins: they may differ by process (process_id does;
# another may join by JAX_* variables instead), unlike every other flag.
JOIN_FLAGS = ("coordinator", "num_processes", "process_id")


def requested(coordinator: Optional[str] = None, num_processes: Optional[int] = None,
              process_id: Optional[int] = None) -> bool:
  """Whether this process is one of several: train.py's --coordinator/--num-processes/
  --process-id, JAX_COORDINATOR_ADDRESS, or a job step of several tasks that JAX detects
  itself (SLURM's srun, Open MPI's mpirun). A SLURM allocation alone (sbatch, salloc) is not:
  only srun starts the tasks that would join."""
  env = os.environ
  return (coordinator is not None or num_processes is not None or process_id is not None
          or bool(env.get("JAX_COORDINATOR_ADDRESS"))
          or int(env.get("SLURM_STEP_NUM_TASKS", "1")) > 1
          or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1)


def check_flags(coordinator: Optional[str], num_processes: Optional[int],
                process_id: Optional[int]) -> None:
  """ValueError (one line) for --coordinator/--num-processes/--process-id that cannot work."""
  given = [coordinator is not None, num_processes is not None, process_id is not None]
  if any(given) and not all(given):
    raise ValueError("--coordinator, --num-processes and --process-id go together (or none of "
                     "them: JAX_COORDINATOR_ADDRESS or a SLURM/MPI job step)")
  if not any(given):
    return
  host, _, port = coordinator.rpartition(":")
  if not host or not port.isdigit() or not 0 < int(port) < 65536:
    raise ValueError(f"--coordinator {coordinator!r}: expected HOST:PORT, e.g. 10.0.0.1:1234")
  if num_processes < 1:
    raise ValueError(f"--num-processes must be positive, got {num_processes}")
  if not 0 <= process_id < num_processes:
    raise ValueError(f"--process-id must be in 0..{num_processes - 1}, got {process_id}")


def initialize(coordinator: Optional[str] = None, num_processes: Optional[int] = None,
               process_id: Optional[int] = None) -> None:
  """Joins the other processes of the run (`jax.distributed.initialize`) when `requested`;
  otherwise nothing, the one-process path. Unset arguments come from JAX_NUM_PROCESSES /
  JAX_PROCESS_ID, else from the cluster JAX detects. Call before anything touches a device."""
  check_flags(coordinator, num_processes, process_id)
  if not requested(coordinator, num_processes, process_id):
    return
  env = os.environ
  if num_processes is None and "JAX_NUM_PROCESSES" in env:
    num_processes = int(env["JAX_NUM_PROCESSES"])
  if process_id is None and "JAX_PROCESS_ID" in env:
    process_id = int(env["JAX_PROCESS_ID"])
  jax.distributed.initialize(coordinator, num_processes, process_id)


def is_lead() -> bool:
  """Process 0 logs, writes metrics, TensorBoard, curves, plots and run configs: one copy of
  each, of the global metrics every process holds."""
  return jax.process_index() == 0


def global_mesh(num_devices: int) -> jax.sharding.Mesh:
  """A 1-D mesh ("batch") over every process's devices, process 0's first: the env batch's
  slice k lies on process k's devices. num_devices (the config's) must be all of them."""
  devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
  if num_devices != len(devices):
    raise ValueError(f"{jax.process_count()} processes train one seed data-parallel over all "
                     f"{len(devices)} of their devices (this run asks for {num_devices}): drop "
                     f"--devices and --num-seeds")
  return jax.sharding.Mesh(np.array(devices), ("batch",))


def to_global(x: Any, sharding: jax.sharding.Sharding) -> jax.Array:
  """An array of `sharding` from the host value `x` that every process holds in full (a
  restored checkpoint's parameters): each process places its own shards."""
  x = np.asarray(x)
  return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def _gather_texts(text: str) -> list:
  """[every process's `text`] in process order (two tiny all-gathers: lengths, then bytes)."""
  from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel
  data = text.encode()
  lengths = multihost_utils.process_allgather(np.array([len(data)], np.int32)).reshape(-1)
  padded = np.zeros(int(lengths.max()), np.uint8)
  padded[:len(data)] = np.frombuffer(data, np.uint8)
  rows = multihost_utils.process_allgather(padded)
  return [bytes(row[:n]).decode() for row, n in zip(rows, lengths)]


def _flat(tree: Any, prefix: str = "") -> dict:
  """{"a.b": leaf} of nested dicts (lists are leaves)."""
  if not isinstance(tree, dict):
    return {prefix: tree}
  out = {}
  for k, v in tree.items():
    out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
  return out


def agreed(build: Callable[[], Any], describe: Callable[[Any], dict]) -> Any:
  """build() on every process, checked alike everywhere: returns what it built, or raises on
  every process at once, so that none is left waiting for the others in a collective:
  - build's own exception where it raised;
  - ValueError naming the process and its reason where another process's build raised;
  - ValueError naming the first setting that differs where processes built different runs:
    describe(built), a JSON-able dict (the command line and what it built, without JOIN_FLAGS),
    is compared across processes.
  One process: just build()."""
  if jax.process_count() == 1:
    return build()
  error, built, mine = None, None, None
  try:
    built = build()
    mine = json.dumps(describe(built), sort_keys=True, default=str)
  except Exception as e:  # pylint: disable=broad-except  (re-raised below, after the exchange)
    error = e
  texts = _gather_texts(json.dumps({"build_error": str(error)}) if error is not None else mine)
  if error is not None:
    raise error
  views = [json.loads(t) for t in texts]
  for k, v in enumerate(views):
    if "build_error" in v:
      raise ValueError(f"process {k} stopped: {v['build_error']}")
  first = _flat(views[0])
  for k, v in enumerate(views[1:], 1):
    other = _flat(v)
    diff = sorted((key for key in set(first) | set(other) if first.get(key) != other.get(key)),
                  key=lambda key: (key.count("."), key))   # a flag before the config it set
    if diff:
      d = diff[0]
      raise ValueError(f"processes 0 and {k} were started differently: {d}={first.get(d)!r} on "
                       f"process 0, {other.get(d)!r} on process {k} (start every process with "
                       f"the same flags)")
  return built


def any_process(flag: bool) -> bool:
  """Whether `flag` is set on any process (one is asked to stop: all stop after the same
  update). One process: the flag itself."""
  if jax.process_count() == 1:
    return bool(flag)
  from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel
  return bool(np.any(multihost_utils.process_allgather(np.array([flag], np.bool_))))


def barrier(name: str) -> None:
  """Every process waits here for the others (after process 0 changed shared files)."""
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel
    multihost_utils.sync_global_devices(name)
