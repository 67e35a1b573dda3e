"""Builds MuJoCo Warp's kernels for a model in a background thread, while JAX traces and compiles.

On a machine with an empty Warp kernel cache, the kernels a MuJoCo Warp step needs are compiled
(NVRTC) the first time they launch: inside MJX's jitted FFI call, that is after JAX has traced
and XLA has compiled the whole training update, and one after another. Stepping one world with
mujoco_warp directly launches the same kernels; doing that in a thread while XLA compiles the
update overlaps the two, and the jitted step then finds the kernels built (or in Warp's kernel
cache, `WARP_CACHE_PATH`). With a warm cache the thread only loads them (about a second).

The caller must `wait` for the build before it runs anything that launches Warp kernels: a
step running its CUDA graph capture while the thread loads modules and launches kernels failed
with CUDA_ERROR_ILLEGAL_ADDRESS (one H200). run.train starts it after the first env batch exists
and waits between compiling the first update and running it. Only on a CUDA device;
MHSA_CLPPO_WARP_PREBUILD=0 turns it off (the A/B in the benchmark's start-up rows).
"""

from __future__ import annotations

import atexit
import os
import threading
import time
from typing import Dict, Optional, Tuple

import jax
import mujoco

_BUILDS: Dict[Tuple, "KernelBuild"] = {}


class KernelBuild(threading.Thread):
  """One model's kernel build; `seconds` (wall) and `error` (a string) once it has finished."""

  def __init__(self, mj_model: mujoco.MjModel, device: jax.Device, naconmax: int, njmax: int,
               n_substeps: int):
    super().__init__(name="warp-kernel-build", daemon=True)
    self.mj_model, self.device = mj_model, device
    self.naconmax, self.njmax, self.n_substeps = naconmax, njmax, n_substeps
    self.seconds: Optional[float] = None
    self.error: Optional[str] = None

  def run(self) -> None:
    t0 = time.perf_counter()
    try:
      import warp as wp  # pylint: disable=import-outside-toplevel
      from mujoco.mjx.third_party import mujoco_warp as mjw  # pylint: disable=import-outside-toplevel
      # ScopedDevice also makes the device's CUDA context current in this new thread.
      with wp.ScopedDevice(wp.device_from_jax(self.device)):
        m = mjw.put_model(self.mj_model)
        d = mjw.make_data(self.mj_model, nworld=1, naconmax=self.naconmax, njmax=self.njmax)
        for _ in range(self.n_substeps):
          mjw.step(m, d)
        wp.synchronize_device()
    except Exception as e:  # pylint: disable=broad-except
      # Nothing is lost: the jitted step builds whatever is missing itself, as without the thread.
      self.error = f"{type(e).__name__}: {e}"
    self.seconds = time.perf_counter() - t0


def start(env) -> Optional[KernelBuild]:
  """Starts (once per process and model) building the kernels of one step of `env` (an env
  with MuJoCo Warp physics, or a wrapper of one) on this process's first device; returns the
  build, or None where there is nothing to do (other physics, not a CUDA device, turned off)."""
  env = env.unwrapped
  device = jax.local_devices()[0]
  if (env.physics != "warp" or device.platform != "gpu"
      or os.environ.get("MHSA_CLPPO_WARP_PREBUILD", "1") == "0"):
    return None
  mj_model, c = env.mj_model, env.config
  # The kernels depend on the model's structure and options, not on which MjModel object holds it.
  key = (mj_model.nq, mj_model.nv, mj_model.ngeom, mj_model.nu, int(c.naconmax), int(c.njmax),
         env.n_substeps)
  if key not in _BUILDS:
    _BUILDS[key] = KernelBuild(mj_model, device, int(c.naconmax), int(c.njmax), env.n_substeps)
    _BUILDS[key].start()
  return _BUILDS[key]


def wait(timeout: Optional[float] = None) -> None:
  """Returns once every build this process started has finished (at once if none), or after
  `timeout` seconds per build."""
  for b in _BUILDS.values():
    b.join(timeout)


def summary() -> Optional[str]:
  """One phrase on this process's builds for the start-up line, or None if it started none."""
  if not _BUILDS:
    return None
  parts = []
  for b in _BUILDS.values():
    parts.append("still building" if b.seconds is None else
                 f"failed after {b.seconds:.1f} s ({b.error})" if b.error else f"{b.seconds:.1f} s")
  return f"MuJoCo Warp kernels built beside it in a thread: {', '.join(parts)}"


# A daemon thread cut off inside a CUDA call at interpreter exit can crash it; let it finish.
atexit.register(wait, 300)
