"""Setup shared by every test module: the toy run that tests needing a trained checkpoint share,
and freeing the compiled XLA programs before the process runs out of memory mappings.

One pytest process compiles several hundred XLA:CPU programs, and JAX keeps each one alive in its
jit caches. Each program's machine code sits in memory mappings of its own (a full run reaches
about 20,000 in one test module), and Linux allows a process 65,530 by default
(vm.max_map_count). Once the suite holds that many, LLVM's next allocation fails ("LLVM
compilation error: Cannot allocate memory") and XLA aborts the whole process (SIGABRT, "Fatal
Python error: Aborted"): on the project's 2-core development machine (where .ci/run runs), at the
same late test in most full runs, while every file passed alone. So after a test that leaves the
process above half the limit, the jit caches are cleared; programs needed again are recompiled
or read from the persistent compilation cache that tests/test_evaluate.py turns on. Clearing
after every module instead made the suite much slower (more recompiles).
"""

import jax
import pytest

from mhsa_clppo import envs
from mhsa_clppo.training import cli
from tests.toy_env import STEPS_PER_UPDATE, TRAIN_FLAGS, ToyReach, default_config

envs.register("ToyReach", ToyReach, default_config)


@pytest.fixture(scope="session")
def toy_run(tmp_path_factory):
  """A run of train.py's command line on the toy env, once per pytest process: 3 updates of
  32 envs x 8 steps, checkpoints 1, 2 and 3. For every test that only needs a trained run (to
  load, evaluate, export, resume or damage); copy it before changing anything in it."""
  out = tmp_path_factory.mktemp("toy") / "run"
  assert cli.main(["--out", str(out), "--total-steps", str(3 * STEPS_PER_UPDATE), *TRAIN_FLAGS]) == 0
  return out


def _read_int(path: str, default: int) -> int:
  try:
    with open(path, encoding="ascii") as f:
      return int(f.read())
  except (OSError, ValueError):
    return default


def mappings() -> int:
  """Memory mappings this process holds now (0 where /proc is absent, e.g. macOS)."""
  try:
    with open("/proc/self/maps", "rb") as f:
      return sum(1 for _ in f)
  except OSError:
    return 0


MAX_MAPPINGS = _read_int("/proc/sys/vm/max_map_count", 65530)


@pytest.fixture(autouse=True)
def _free_compiled_programs_near_the_mapping_limit():
  yield
  if mappings() > MAX_MAPPINGS // 2:
    jax.clear_caches()
