"""Setup shared by every test module: free the compiled XLA programs before the process runs
out of memory mappings.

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
