"""Trials: seeds derived from one base seed, and a comparison run as one batch."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .params import ModelParams, check_algorithm

if TYPE_CHECKING:
    from .engine import BatchResult

# The one range of a base seed, for every front end (train, experiment, report, the
# nodes' ``seed`` parameter): ROS 2 integer parameters are int64, but a C++ peer would
# read the seed as an int, so it stays within 31 bits.
SEED_MAX = 2**31 - 1


def check_seed(seed: int, name: str = "seed") -> int:
    """``seed`` if it is a base seed in 0..SEED_MAX; ValueError naming ``name`` otherwise."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) \
            or not 0 <= seed <= SEED_MAX:
        raise ValueError(f"{name} must be an integer in 0..{SEED_MAX}, got {seed!r}")
    return int(seed)


def trial_seeds(base_seed: int, trial: int) -> tuple[int, int]:
    """(layout_seed, learning_seed) of trial ``trial``: independent 32-bit seeds.

    Every algorithm of a trial gets the same pair, so they all see the same layout;
    the learning seed is shared too, which pairs the runs (less variance between them).
    """
    check_seed(base_seed)
    if trial < 0:
        raise ValueError("trial indices must be >= 0")
    layout, learning = np.random.SeedSequence(int(base_seed), spawn_key=(int(trial),)) \
        .generate_state(2, dtype=np.uint32)
    return int(layout), int(learning)


def run_comparison(params: ModelParams, algorithms, n_trials: int, base_seed: int = 0,
                   progress=None, record_paths=False) -> BatchResult:
    """Every algorithm on trials 0..n_trials-1, as one batch (runs algorithm-major)."""
    from .engine import run_batch      # not at import: check_seed's users need no engine
    algorithms = [check_algorithm(a) for a in algorithms]
    if n_trials < 1:
        raise ValueError(f"number of trials must be >= 1, got {n_trials}")
    seeds = [trial_seeds(base_seed, k) for k in range(n_trials)]
    names = [a for a in algorithms for _ in range(n_trials)]
    layout = [seeds[k][0] for _ in algorithms for k in range(n_trials)]
    learning = [seeds[k][1] for _ in algorithms for k in range(n_trials)]
    return run_batch(params, names, layout, learning, progress=progress,
                     record_paths=record_paths)


def trial_of_run(result: BatchResult) -> np.ndarray:
    """Trial index of each run of a ``run_comparison`` result."""
    n_alg = len(dict.fromkeys(result.algorithms))
    n_trials = len(result.algorithms) // max(n_alg, 1)
    return np.tile(np.arange(n_trials), n_alg)
