"""A built wheel works outside the checkout: models and textures ship inside the package.

Builds the wheel from a copy of the sources, installs it (no deps) into a fresh venv whose
site-packages reach the parent environment's packages by a .pth line (so jax, mujoco, ... resolve)
while the parent's editable-install finder stays inactive, then, from a folder outside the
checkout, finds the models with mhsa_clppo.resources, loads each with MuJoCo (textures are
relative to the XML), builds the env and restores the committed checkpoint.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import site
import subprocess
import sys
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
CKPT = ROOT / "checkpoints" / "mhsa-cl-ppo"

CHILD = r"""
import json, sys
out = {}
def report():
  print("RESULT " + json.dumps(out), flush=True)
import mhsa_clppo
out["file"] = mhsa_clppo.__file__
out["editable_finder"] = any("editable" in repr(f).lower() for f in sys.meta_path)
from mhsa_clppo import resources
import mujoco
out["xml"] = str(resources.xml_path())
out["available"] = resources.available()
out["textures"] = {n: int(mujoco.MjModel.from_xml_path(str(resources.xml_path(n))).ntex)
                   for n in resources.available()}
report()
from mhsa_clppo import envs
env = envs.load("UnderactuatedHandCubeFlip")
out["env"] = [int(env.observation_size), int(env.action_size)]
report()
import jax, jax.numpy as jnp
from mhsa_clppo import evaluate
loaded = evaluate.load(sys.argv[1])
policy = loaded.policy(deterministic=True)
act, _ = policy(jnp.zeros((1, env.observation_size)), jax.random.PRNGKey(0))
out["checkpoint"] = [loaded.algo, loaded.env_steps, list(act.shape)]
report()
from mhsa_clppo.training import cli
from mhsa_clppo import render
from mhsa_clppo.experiments import baselines, checks, grid, report as results_report, start_map, task_report
cfg = cli.device_config("ppo", None)
out["cli"] = [int(cfg.num_envs), grid.ORDER[-1]]
report()
"""


def _run(cmd, **kw):
  res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kw)
  assert res.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
  return res


def _can_build_without_isolation() -> bool:
  """The installed setuptools is new enough for pyproject.toml (and wheel is there)."""
  try:
    import setuptools  # pylint: disable=import-outside-toplevel
    import wheel  # pylint: disable=import-outside-toplevel,unused-import
  except ImportError:
    return False
  return int(setuptools.__version__.split(".")[0]) >= 77


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
  tmp = tmp_path_factory.mktemp("wheel")
  src = tmp / "src"
  src.mkdir()
  ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
  for name in ("pyproject.toml", "README.md"):
    shutil.copy2(ROOT / name, src / name)
  for name in ("mhsa_clppo", "xml"):
    shutil.copytree(ROOT / name, src / name, ignore=ignore)
  dist = tmp / "dist"
  cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(src)]
  if _can_build_without_isolation():
    cmd.insert(4, "--no-build-isolation")
  _run(cmd, env={**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"})
  wheels = sorted(dist.glob("mhsa_clppo-*.whl"))
  assert len(wheels) == 1, wheels
  venv = tmp / "venv"
  _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
  py = venv / "bin" / "python"
  purelib = pathlib.Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])
                         .stdout.strip())
  _run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "-q", "--target",
        str(purelib), str(wheels[0])], env={**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"})
  # The parent's packages as plain path entries: their .pth files (the editable finder) don't run.
  parents = [p for p in site.getsitepackages() + [site.getusersitepackages()]
             if pathlib.Path(p).is_dir() and pathlib.Path(p).resolve() != ROOT]
  (purelib / "_parent_env.pth").write_text("\n".join(parents) + "\n")
  return {"wheel": wheels[0], "python": py, "purelib": purelib, "tmp": tmp}


@pytest.mark.slow
def test_wheel_holds_every_module_and_model(installed):
  names = set(zipfile.ZipFile(installed["wheel"]).namelist())
  want = {p.relative_to(ROOT).as_posix() for p in (ROOT / "mhsa_clppo").rglob("*.py")
          if "__pycache__" not in p.parts}
  missing = sorted(want - names)
  assert not missing, f"not in the wheel (a subpackage missing from [tool.setuptools] packages?): {missing}"
  xml = [p for p in (ROOT / "xml").rglob("*") if p.is_file() and "__pycache__" not in p.parts
         and (p.suffix == ".xml" or "assets" in p.relative_to(ROOT / "xml").parts)]
  assert any(p.name == "hand_cube.xml" for p in xml) and any(p.suffix == ".png" for p in xml)
  missing = sorted(f"mhsa_clppo/xml/{p.relative_to(ROOT / 'xml').as_posix()}" for p in xml
                   if f"mhsa_clppo/xml/{p.relative_to(ROOT / 'xml').as_posix()}" not in names)
  assert not missing, f"model files not in the wheel: {missing}"
  (meta,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
  entry = zipfile.ZipFile(installed["wheel"]).read(meta).decode()
  assert "mhsa-clppo-train = mhsa_clppo.training.cli:main" in entry, entry


@pytest.mark.slow
def test_wheel_install_runs_outside_the_checkout(installed):
  work = installed["tmp"] / "elsewhere"
  work.mkdir()
  env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
  env["JAX_PLATFORMS"] = "cpu"
  res = subprocess.run([str(installed["python"]), "-c", CHILD, str(CKPT)], cwd=work, env=env,
                       capture_output=True, text=True, timeout=300)
  lines = [l for l in res.stdout.splitlines() if l.startswith("RESULT ")]
  out = json.loads(lines[-1][len("RESULT "):]) if lines else {}
  where = f"\nstdout:\n{res.stdout[-2000:]}\nstderr:\n{res.stderr[-3000:]}"
  purelib = installed["purelib"].resolve()
  # 1. the package and its models come from the wheel install, not the checkout
  assert "file" in out, where
  assert pathlib.Path(out["file"]).resolve().is_relative_to(purelib), out["file"]
  assert not out["editable_finder"], "the parent's editable finder is active in the venv"
  assert "xml" in out, where
  assert pathlib.Path(out["xml"]) == purelib / "mhsa_clppo" / "xml" / "hand_cube.xml", out["xml"]
  shipped = sorted(p.name for p in (ROOT / "xml").glob("*.xml"))
  assert "textures" in out, f"MuJoCo could not load a shipped model{where}"
  assert out["available"] == shipped
  assert out["textures"]["hand_cube.xml"] >= 6, out["textures"]   # face_A..F, from assets/
  # 2. the env builds from the installed model
  assert "env" in out, f"the env does not load from a wheel install{where}"
  assert out["env"] == [27, 12]
  # 3. the committed checkpoint restores and acts
  assert "checkpoint" in out, f"the committed checkpoint does not load from a wheel install{where}"
  assert out["checkpoint"][0] == "mhsa-cl-ppo" and out["checkpoint"][2] == [1, 12], out
  # 4. the command-line logic and the experiments are in the package, not in the checkout
  assert out.get("cli") == [64, "mhsa-cl-ppo"], f"train.py's config or the grid do not import{where}"
  assert res.returncode == 0, where
