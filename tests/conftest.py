"""Test-session setup: an XLA compilation cache of this run's own, not the user's.

`train.py`, evaluation and tests/test_evaluate.py turn on the persistent cache (default
~/.cache/mhsa_clppo/xla). Tests should neither read nor fill a developer's cache: CI starts from
an empty one, and old entries make a local run differ from CI's. Each run gets a fresh folder,
removed at the end; MHSA_CLPPO_CACHE set by the caller wins.
"""

import os
import shutil
import tempfile

_OWN = None
if "MHSA_CLPPO_CACHE" not in os.environ:
  _OWN = tempfile.mkdtemp(prefix="mhsa_clppo_test_xla_")
  os.environ["MHSA_CLPPO_CACHE"] = _OWN


def pytest_sessionfinish(session, exitstatus):  # pylint: disable=unused-argument
  if _OWN:
    shutil.rmtree(_OWN, ignore_errors=True)
