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
in a directory keyed on a hash of every source that holds compiled code (core/, envs/,
and team/batch_kernel.py with the protocol layout it compiles in)
(:func:`cache_dir`: ``core/__pycache__/numba-<hash>``, or ``$NUMBA_CACHE_DIR/boxpush-<hash>``).

numba is imported when a compiled function is first called (or looked at), not when a
module defining one is imported: ``import numba`` costs ~0.4 CPU-s, and the processes
that only need the model's constants and plain functions (the ``experiment`` command,
the team launcher, ``analyze``) never call compiled code.  Until then :func:`njit`
returns a stand-in (:class:`_Deferred`); the first call compiles every stand-in at once
(:func:`activate`: numba's dispatcher for each, loaded from the cache on its first call)
and puts the dispatchers in place of the stand-ins in this package's modules, so a
compiled caller finds its callees as numba dispatchers when it is compiled.
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
import threading

_HERE = os.path.dirname(os.path.abspath(__file__))
# the packages whose modules hold @njit functions (core, envs' vector kernels)
_JIT_SOURCE_DIRS = (_HERE, os.path.join(os.path.dirname(_HERE), "envs"))
# single files elsewhere that hold @njit code or the constants it compiles in
_JIT_SOURCE_FILES = tuple(os.path.join(os.path.dirname(_HERE), "team", name)
                          for name in ("batch_kernel.py", "protocol.py"))


def sources_hash() -> str:
    """sha256 (16 hex digits) of the .py files that hold compiled code (~0.2 ms)."""
    h = hashlib.sha256()
    for folder in _JIT_SOURCE_DIRS:
        for name in sorted(os.listdir(folder)):
            if name.endswith(".py"):
                with open(os.path.join(folder, name), "rb") as f:
                    h.update(name.encode() + b"\0" + f.read())
    for path in _JIT_SOURCE_FILES:
        if os.path.exists(path):
            with open(path, "rb") as f:
                h.update(os.path.basename(path).encode() + b"\0" + f.read())
    return h.hexdigest()[:16]


def cache_dir(env=os.environ) -> str:
    """Where numba caches this version of the sources' compiled code."""
    user = env.get("NUMBA_CACHE_DIR")
    digest = sources_hash()
    if user:
        return os.path.join(user, f"boxpush-{digest}")
    return os.path.join(_HERE, "__pycache__", f"numba-{digest}")


_UNSET = object()
_numba = _UNSET           # the numba module once imported, None without it
_deferred = []            # stand-ins made before numba was imported
_lock = threading.RLock()
_PACKAGE = __name__.split(".")[0]


def _import_numba():
    """numba (its cache directory set), or None with BOXPUSH_NO_JIT or without numba."""
    global _numba
    with _lock:
        if _numba is _UNSET:
            _numba = None if os.environ.get("BOXPUSH_NO_JIT") else _numba_with_cache_dir()
        return _numba


def _numba_with_cache_dir():
    # numba imports `coverage` (when installed: ~0.07 CPU-s) for its compiled-code line
    # coverage (NUMBA_JIT_COVERAGE); unless coverage is already running here (tests
    # under coverage import it first) or that is asked for, numba does without it.
    blocked = "coverage" not in sys.modules and not os.environ.get("NUMBA_JIT_COVERAGE")
    if blocked:
        sys.modules["coverage"] = None       # makes `import coverage` raise ImportError
    try:
        import numba
    except ImportError:  # pragma: no cover - numba not installed
        return None
    finally:
        if blocked and sys.modules.get("coverage", _UNSET) is None:
            del sys.modules["coverage"]
    # read by numba's cache locator when a function is decorated (in activate)
    numba.config.CACHE_DIR = cache_dir()
    return numba


def __getattr__(name):
    """``jit.numba``: the numba module in use (imported now), or None."""
    if name == "numba":
        return _import_numba()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _compile(f, options):
    numba = _import_numba()
    if numba is None:
        return _plain(f)
    return numba.njit(cache=True, **options)(f)


def njit(fn=None, **options):
    """``numba.njit(cache=True)`` or, without numba, the function unchanged; before numba
    is imported, a stand-in that compiles on first use (:func:`activate`)."""
    def wrap(f):
        with _lock:
            if _numba is not _UNSET or os.environ.get("BOXPUSH_NO_JIT"):
                return _compile(f, options)
            stand_in = _Deferred(f, options)
            _deferred.append(stand_in)
            return stand_in
    return wrap(fn) if fn is not None else wrap


def activate() -> None:
    """Import numba, make every stand-in's dispatcher, and put the dispatchers (and
    numba's ``prange``) in place of the stand-ins in this package's modules."""
    with _lock:
        _import_numba()
        pending, _deferred[:] = list(_deferred), []
        for stand_in in pending:
            stand_in.target = _compile(stand_in.py_func, stand_in.options)
        real_prange = _numba.prange if _numba is not None else range
        for name, module in list(sys.modules.items()):
            if module is None or name.split(".")[0] != _PACKAGE:
                continue
            for key, value in list(vars(module).items()):
                if isinstance(value, _Deferred) and value.target is not None:
                    setattr(module, key, value.target)
                elif isinstance(value, _DeferredPrange) and key != "_DEFERRED_PRANGE":
                    setattr(module, key, real_prange)


class _Deferred:
    """What :func:`njit` returns before numba is imported: calling it (or reading any
    attribute of the dispatcher) activates the compiled code and forwards."""

    def __init__(self, f, options):
        self.py_func, self.options, self.target = f, options, None
        functools.update_wrapper(self, f)

    def _dispatcher(self):
        if self.target is None:
            activate()
        return self.target

    def __call__(self, *args, **kwargs):
        return self._dispatcher()(*args, **kwargs)

    def __getattr__(self, name):      # only names the stand-in does not have itself
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self._dispatcher(), name)

    def __reduce__(self):             # pickled by name, as the function it stands for
        return (_by_name, (self.py_func.__module__, self.py_func.__qualname__))

    def __repr__(self):
        return f"<deferred numba function {self.py_func.__module__}.{self.py_func.__qualname__}>"


def _by_name(module, qualname):
    import importlib
    obj = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


class _DeferredPrange:
    """``prange`` before numba is imported; :func:`activate` replaces it with numba's in
    every module of the package (numba recognises its own object in a parallel loop)."""

    def __call__(self, *args):
        activate()
        return (_numba.prange if _numba is not None else range)(*args)


_DEFERRED_PRANGE = _DeferredPrange()


def _plain(f):
    """The uncompiled function, with numba's wrapping uint64 arithmetic (no warnings)."""
    import numpy as np

    @functools.wraps(f)
    def run(*args, **kwargs):
        with np.errstate(over="ignore"):
            return f(*args, **kwargs)
    return run


# A global bound to numba.prange is what numba recognises as a parallel loop.
prange = range if os.environ.get("BOXPUSH_NO_JIT") else _DEFERRED_PRANGE
