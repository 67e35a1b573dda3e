"""scripts/render.py: the CLI parses, and (where an offscreen OpenGL backend works) renders."""

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "render.py"


@pytest.mark.slow   # tests/test_scripts.py runs every script's --help in one process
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


@pytest.mark.slow
def test_start_map_and_filmstrip_of_the_shipped_policy(tmp_path):
  """scripts/start_map.py: the start-region plot, its JSON, and the filmstrip of the flipped start
  of largest |yaw| (skipped only where no offscreen OpenGL works)."""
  import json  # pylint: disable=import-outside-toplevel
  png, strip, js = tmp_path / "map.png", tmp_path / "strip.png", tmp_path / "map.json"
  proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "start_map.py"), "--checkpoint",
                         str(ROOT / "checkpoints" / "mhsa-cl-ppo"), "--episodes", "12", "--out",
                         str(png), "--strip", str(strip), "--json", str(js)],
                        capture_output=True, text=True, timeout=600, cwd=ROOT,
                        env=dict(os.environ, PYTHONPATH=str(ROOT)))
  if proc.returncode != 0 and "rendering failed" in proc.stderr:
    pytest.skip(f"no offscreen OpenGL here: {proc.stderr.strip().splitlines()[-1]}")
  assert proc.returncode == 0, proc.stderr
  rec = json.loads(js.read_text())
  assert len(rec["outcome"]) == len(rec["yaw"]) == 12 and png.stat().st_size > 1000
  flipped = [abs(y) for y, o in zip(rec["yaw"], rec["outcome"]) if o == 1]
  assert flipped, "the shipped policy flips most Legacy starts"
  from PIL import Image  # pylint: disable=import-outside-toplevel
  with Image.open(strip) as img:
    assert img.size == (6 * 320 + 20, 240)
  # The strip's episode is the flipped start of largest |yaw| (printed with its start).
  import re  # pylint: disable=import-outside-toplevel
  printed = float(re.search(r"yaw (-?[0-9.]+), flipped", proc.stdout).group(1))
  assert abs(abs(printed) - max(flipped)) < 0.006


def test_start_map_record_and_plot_of_a_measured_map(tmp_path):
  """scripts/start_map.py's JSON and figure from a measure() result, made up here (the MJX
  measurement is the slow test above)."""
  import types  # pylint: disable=import-outside-toplevel
  import numpy as np  # pylint: disable=import-outside-toplevel
  from mhsa_clppo import evaluate  # pylint: disable=import-outside-toplevel
  from mhsa_clppo.experiments import start_map  # pylint: disable=import-outside-toplevel
  loaded = types.SimpleNamespace(config=types.SimpleNamespace(env_name="UnderactuatedHandCubeFlip"),
                                 algo="ppo", env_steps=64)
  smap = {"x_mm": np.array([40.126, 51.0, 60.0]), "y_mm": np.array([-16.5, 3.004, 22.5]),
          "yaw": np.array([1.23456, -2.0, 3.0]),
          "outcome": np.array([evaluate.SUCCESS, evaluate.TIMEOUT, evaluate.DROPPED]),
          "eval": {"success_rate": 1 / 3, "episodes": 3}}
  assert start_map.record(loaded, smap, 5) == {
      "env": "UnderactuatedHandCubeFlip", "algo": "ppo", "env_steps_trained": 64, "seed": 5,
      "x_mm": [40.13, 51.0, 60.0], "y_mm": [-16.5, 3.0, 22.5], "yaw": [1.235, -2.0, 3.0],
      "outcome": [evaluate.SUCCESS, evaluate.TIMEOUT, evaluate.DROPPED]}
  start_map.plot(loaded, smap, tmp_path / "map.png")
  assert (tmp_path / "map.png").stat().st_size > 1000
