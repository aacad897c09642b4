"""Imported by the forkserver of a command that starts trial-batched teams (see
:mod:`boxpush_ros.nodes.zygote`): as zygote_preload, with the batched kernels loaded
(compiled once here when numba's cache is cold) instead of the single-trial ones, so
that no batched node loads them itself."""

import atexit

from .zygote import exit_at_once, preload

preload(batch=True)
atexit.register(exit_at_once)      # registered last: the first thing the server's exit runs
