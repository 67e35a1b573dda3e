"""Files shipped inside the package: the MJCF models and their textures.

The repository's top-level `xml/` folder is the source of truth. pyproject.toml maps it onto the
data-only subpackage `mhsa_clppo.xml` (setuptools `package-dir`; package-data `*.xml`,
`assets/*.png`), so a wheel carries a copy in `site-packages/mhsa_clppo/xml/`, found here with
importlib.resources as the package's `xml` folder. An editable install (or a checkout on
PYTHONPATH) has no such folder inside the package; the checkout's `xml/` beside it is used then
(setuptools' editable finder cannot map a subpackage without `__init__.py`, and `xml/` must not
get one: run from the repository root it would shadow the standard library's `xml`). Textures
are referenced relative to the XML file, so MuJoCo must load the XML by this path
(`mujoco.MjModel.from_xml_path`), not from a string.

  from mhsa_clppo import resources
  resources.xml_path()                   # .../xml/hand_cube.xml
  resources.xml_path("rh56dfx_cube.xml")
"""

from __future__ import annotations

import importlib.resources
import pathlib
from typing import List

PACKAGE = "mhsa_clppo.xml"
# A checkout used without installing (PYTHONPATH=.): the folder beside the package.
_SOURCE_DIR = pathlib.Path(__file__).resolve().parents[1] / "xml"


def _dirs() -> List[pathlib.Path]:
  """Folders that hold the models, installed location first (de-duplicated, existing only)."""
  found: List[pathlib.Path] = []
  try:
    found.append(pathlib.Path(str(importlib.resources.files("mhsa_clppo") / "xml")))
  except (ModuleNotFoundError, TypeError, ValueError):  # e.g. a zipped install: no real folder
    pass
  found.append(_SOURCE_DIR)
  out: List[pathlib.Path] = []
  for d in found:
    if d.is_dir() and d.resolve() not in [o.resolve() for o in out]:
      out.append(d)
  return out


def xml_dir() -> pathlib.Path:
  """The folder the models are read from (raises FileNotFoundError if there is none)."""
  dirs = _dirs()
  if not dirs:
    raise FileNotFoundError(f"no model folder: neither {PACKAGE} in the install nor {_SOURCE_DIR}")
  return dirs[0]


def available() -> List[str]:
  """Names of the MJCF files shipped (sorted)."""
  names = set()
  for d in _dirs():
    names.update(p.name for p in d.glob("*.xml"))
  return sorted(names)


def xml_path(name: str = "hand_cube.xml") -> pathlib.Path:
  """Absolute path of the shipped MJCF file `name` (a bare file name, e.g. "hand_cube.xml")."""
  for d in _dirs():
    p = d / name
    if p.is_file():
      return p.resolve()
  where = ", ".join(str(d) for d in _dirs()) or f"package {PACKAGE}"
  raise FileNotFoundError(
      f"model {name!r} not found in {where}; available: {', '.join(available()) or 'none'}")
