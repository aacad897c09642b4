"""Compile the model's scalar functions with numba when it is there.

The model is written as plain scalar Python (it reads like the paper's equations) and
compiled to machine code by numba, so a batch of runs costs nanoseconds per step.  The
same compiled functions serve the headless engine and the ROS 2 nodes, which is what
makes their results bit-identical.  ``BOXPUSH_NO_JIT=1`` runs the plain Python (slow;
for debugging with pdb).  Compiled code is cached on disk next to the sources (or in
``NUMBA_CACHE_DIR``), so only the first run on a machine pays for compilation.
"""

from __future__ import annotations

import os

try:
    if os.environ.get("BOXPUSH_NO_JIT"):
        raise ImportError
    import numba
except ImportError:  # pragma: no cover - exercised with BOXPUSH_NO_JIT=1
    numba = None


def njit(fn=None, **options):
    """``numba.njit(cache=True)`` or, without numba, the function unchanged."""
    def wrap(f):
        if numba is None:
            return _plain(f)
        return numba.njit(cache=True, **options)(f)
    return wrap(fn) if fn is not None else wrap


def _plain(f):
    """The uncompiled function, with numba's wrapping uint64 arithmetic (no warnings)."""
    import functools

    import numpy as np

    @functools.wraps(f)
    def run(*args, **kwargs):
        with np.errstate(over="ignore"):
            return f(*args, **kwargs)
    return run


# A global bound to numba.prange is what numba recognises as a parallel loop.
prange = numba.prange if numba is not None else range
