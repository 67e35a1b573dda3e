"""A Warp kernel for the build thread's tests (tests/test_benchmarks.py): a module of its own, so
that what a test lists is this module alone."""

import warp as wp


@wp.kernel
def add_one(a: wp.array(dtype=float)):
  a[wp.tid()] += 1.0
