"""Compile the model's scalar functions with numba when it is there.

The model is written as plain scalar Python (it reads like the paper's equations) and
compiled to machine code by numba, so a batch of runs costs nanoseconds per step.  The
same compiled functions serve the headless engine and the ROS 2 nodes, which is what
makes their results bit-identical.  ``BOXPUSH_NO_JIT=1`` runs the plain Python (slow;
for debugging with pdb).  Compiled code is cached on disk, so only the first run on a
machine pays for compilation.

numba's cache notices a change of the file holding a compiled function, not of the
files holding the functions it calls (compiled into it), so an edit of core/world.py
would leave the engine's cached kernel running the old code.  The cache therefore lives
in a directory keyed on a hash of every source that holds compiled code
(:func:`cache_dir`: ``core/__pycache__/numba-<hash>``, or ``$NUMBA_CACHE_DIR/boxpush-<hash>``).
"""

from __future__ import annotations

import hashlib
import os

_HERE = os.path.dirname(os.path.abspath(__file__))
# the packages whose modules hold @njit functions (core, envs' vector kernels)
_JIT_SOURCE_DIRS = (_HERE, os.path.join(os.path.dirname(_HERE), "envs"))


def sources_hash() -> str:
    """sha256 (16 hex digits) of the .py files that hold compiled code (~0.2 ms)."""
    h = hashlib.sha256()
    for folder in _JIT_SOURCE_DIRS:
        for name in sorted(os.listdir(folder)):
            if name.endswith(".py"):
                with open(os.path.join(folder, name), "rb") as f:
                    h.update(name.encode() + b"\0" + f.read())
    return h.hexdigest()[:16]


def cache_dir(env=os.environ) -> str:
    """Where numba caches this version of the sources' compiled code."""
    user = env.get("NUMBA_CACHE_DIR")
    digest = sources_hash()
    if user:
        return os.path.join(user, f"boxpush-{digest}")
    return os.path.join(_HERE, "__pycache__", f"numba-{digest}")


try:
    if os.environ.get("BOXPUSH_NO_JIT"):
        raise ImportError
    import numba
except ImportError:  # pragma: no cover - exercised with BOXPUSH_NO_JIT=1
    numba = None
else:
    # read by numba's cache locator when a function is decorated (below, at import)
    numba.config.CACHE_DIR = cache_dir()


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
