"""MHSA-CL-PPO: PPO with multi-head self-attention and curriculum learning, on MJX."""

__version__ = "0.1.0"


def _import_mjx_quietly() -> None:
  """Imports mujoco.mjx once, here, without the two lines it prints on stdout when warp-lang is
  absent ("Failed to import warp: ..." and "Failed to import mujoco_warp: ...", plain print()s in
  mujoco/mjx/warp/__init__.py). Any other output passes through. Brax imports mujoco.mjx too, so
  this runs before brax or mjx are first imported: the package __init__ runs first."""
  import contextlib  # pylint: disable=import-outside-toplevel
  import io  # pylint: disable=import-outside-toplevel
  import sys  # pylint: disable=import-outside-toplevel
  if "mujoco.mjx" in sys.modules:
    return
  buf = io.StringIO()
  with contextlib.redirect_stdout(buf):
    import mujoco.mjx  # noqa: F401  pylint: disable=import-outside-toplevel,unused-import
  sys.stdout.write("".join(line for line in buf.getvalue().splitlines(True)
                           if not line.startswith(("Failed to import warp",
                                                   "Failed to import mujoco_warp"))))


_import_mjx_quietly()
