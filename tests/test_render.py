"""scripts/render.py: the CLI parses, and (where an offscreen OpenGL backend works) renders."""

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "render.py"


def test_render_help():
  out = subprocess.run([sys.executable, str(SCRIPT), "--help"], capture_output=True, text=True,
                       check=True, timeout=60)
  for flag in ("--camera", "--width", "--height", "--flip", "--out"):
    assert flag in out.stdout


def test_render_small_still(tmp_path):
  out = tmp_path / "scene.png"
  env = dict(os.environ, PYTHONPATH=str(ROOT))
  proc = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--width", "160",
                         "--height", "120", "--camera", "closeup"], capture_output=True,
                        text=True, env=env, timeout=120)
  if proc.returncode != 0 and ("GL" in proc.stderr or "gl" in proc.stderr):
    pytest.skip(f"no offscreen OpenGL here: {proc.stderr.strip().splitlines()[-1]}")
  assert proc.returncode == 0, proc.stderr
  from PIL import Image  # pylint: disable=import-outside-toplevel
  with Image.open(out) as img:
    assert img.size == (160, 120)
