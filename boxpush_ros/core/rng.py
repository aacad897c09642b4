"""Counter-based random numbers: a robot's n-th draw is a pure function of (key, n).

A learner node and the headless engine must draw the same numbers for the same robot
without sharing a generator object.  SplitMix64 evaluated at ``key + (n + 1) * golden``
gives exactly that: the n-th output of the SplitMix64 sequence seeded with ``key``.
Every decision (one action choice of one robot) takes two draws: explore-or-not, and
which action.
"""

from __future__ import annotations

import numpy as np

from .jit import njit

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_ONE, _TWO = np.uint64(1), np.uint64(2)
_TO_UNIT = 2.0 ** -53


@njit
def mix64(z):
    """SplitMix64's output function (uint64 -> uint64, wrapping arithmetic)."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit
def stream_key(learning_seed, robot_id):
    """The key of robot ``robot_id``'s stream under ``learning_seed``."""
    k = mix64(np.uint64(learning_seed) * _GOLDEN + _M1)
    return mix64(k + np.uint64(robot_id) * _M2 + _GOLDEN)


@njit
def uniform(key, index):
    """Draw number ``index`` (0-based) of stream ``key``: a double in [0, 1)."""
    z = mix64(np.uint64(key) + (np.uint64(index) + _ONE) * _GOLDEN)
    return np.float64(z >> _S11) * _TO_UNIT


@njit
def decision_uniforms(key, decision):
    """The (explore, pick) draws of a robot's ``decision``-th action choice."""
    base = np.uint64(decision) * _TWO
    return uniform(key, base), uniform(key, base + _ONE)
