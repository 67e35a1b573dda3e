"""MHSA-CL-PPO: PPO with multi-head self-attention and curriculum learning, on MJX."""

__version__ = "0.3.0"


def _setup_gl() -> None:
  """MUJOCO_GL / PYOPENGL_PLATFORM for offscreen rendering, unless MUJOCO_GL is set already.
  MuJoCo binds its GL backend when first imported, which the line below does, so this runs first.
  egl wherever libEGL is installed (Mesa's renders without a GPU too; MuJoCo's osmesa binding
  failed with this machine's PyOpenGL), else osmesa. Only a library that is installed: `import
  mujoco` fails on an absent one, and nothing but rendering needs it."""
  import ctypes.util  # pylint: disable=import-outside-toplevel
  import os  # pylint: disable=import-outside-toplevel
  import sys  # pylint: disable=import-outside-toplevel
  if "MUJOCO_GL" not in os.environ and "mujoco" not in sys.modules:
    for gl, lib in (("egl", "EGL"), ("osmesa", "OSMesa")):
      if ctypes.util.find_library(lib) is not None:
        os.environ["MUJOCO_GL"] = gl
        break
  if os.environ.get("MUJOCO_GL") in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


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


_setup_gl()
_import_mjx_quietly()
