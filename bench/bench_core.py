#!/usr/bin/env python3
"""Benchmark of the headless core (not a test: it prints figures, asserts nothing).

    .venv/bin/python bench/bench_core.py                 # everything
    .venv/bin/python bench/bench_core.py --batches 256   # only some batch sizes
    .venv/bin/python bench/bench_core.py --no-train      # skip the train subprocess runs

Figures:
  1. env-steps/s (box moves per second) of one environment: a batch of one run of one
     algorithm over many episodes (one core: numba's prange has one iteration).
  2. env-steps/s of batches of 256, 1024, 2048 runs (the four algorithms in equal
     shares, trial seeds as in ``train``, 80 episodes + greedy evaluation), spread over
     the cores by numba ``prange``.  Memory: a run holds up to 3 Q-tables of
     8192 x 6 doubles (1.2 MB), so a batch of 2048 needs about 2.4 GB.
  3. wall time of ``python -m boxpush_ros train --algorithm all --trials 30`` as a
     subprocess, process start included, run twice with the default numba cache (the
     first pays for compilation when the cache is cold), then once with an empty
     NUMBA_CACHE_DIR (a guaranteed cold start).

Compilation is excluded from the steps/s figures: every configuration is warmed up
with a short run first, and each figure is the best of ``--repeat`` timed runs.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from boxpush_ros.core.engine import run_batch  # noqa: E402
from boxpush_ros.core.params import ALGORITHMS, ModelParams  # noqa: E402
from boxpush_ros.core.trials import run_comparison, trial_seeds  # noqa: E402


def machine() -> str:
    model = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import numba
    return (f"nproc={os.cpu_count()}  cpu='{model}'  {platform.machine()}  "
            f"python={platform.python_version()}  numpy={np.__version__}  "
            f"numba={numba.__version__}  numba threads={numba.config.NUMBA_NUM_THREADS}")


def best_of(fn, repeat):
    best, steps = None, 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        steps = fn()
        dt = time.perf_counter() - t0
        best = dt if best is None else min(best, dt)
    return steps, best


def bench_single_env(episodes, repeat):
    print(f"\n[1] one environment (batch of 1 run, {episodes} training episodes, one core)")
    layout, learning = trial_seeds(0, 0)
    warm = ModelParams().with_overrides({"episodes": "2"})
    p = ModelParams().with_overrides({"episodes": str(episodes)})
    for alg in ALGORITHMS:
        run_batch(warm, alg, [layout], [learning])  # compile / load the cache
        steps, dt = best_of(lambda: run_batch(p, alg, [layout], [learning]).env_steps, repeat)
        print(f"    {alg:<12} {steps:>10d} box moves in {dt:7.3f} s = {steps / dt:>12,.0f} env-steps/s")


def bench_batches(sizes, repeat):
    print("\n[2] batches (the four algorithms in equal shares, 80 episodes + greedy eval; "
          "numba prange over the cores)")
    p = ModelParams()
    run_comparison(ModelParams().with_overrides({"episodes": "2"}), ALGORITHMS, 2)  # warm-up
    for n in sizes:
        per_alg = max(1, n // len(ALGORITHMS))
        steps, dt = best_of(lambda: run_comparison(p, ALGORITHMS, per_alg).env_steps, repeat)
        print(f"    batch {per_alg * len(ALGORITHMS):>5d} runs: {steps:>11d} box moves in "
              f"{dt:7.3f} s = {steps / dt:>12,.0f} env-steps/s")


def bench_train(runs):
    cmd = [sys.executable, "-m", "boxpush_ros", "train", "--algorithm", "all", "--trials", "30",
           "--quiet"]
    print(f"\n[3] wall time of: {' '.join(cmd[1:])}  (subprocess, process start included)")

    def once(label, env):
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL)
        print(f"    {label:<44} {time.perf_counter() - t0:7.2f} s wall")

    env = dict(os.environ)
    for k in range(runs):
        once(f"run {k + 1}, default numba cache", env)
    with tempfile.TemporaryDirectory(prefix="boxpush_numba_cache_") as cache:
        cold = dict(env, NUMBA_CACHE_DIR=cache)
        once("empty NUMBA_CACHE_DIR (cold: compiles)", cold)
        once("same NUMBA_CACHE_DIR again (warm)", cold)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="256,1024,2048",
                    help="comma list of batch sizes (default: 256,1024,2048)")
    ap.add_argument("--episodes", type=int, default=1000,
                    help="training episodes of the one-environment runs (default: 1000)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per figure, best kept")
    ap.add_argument("--train-runs", type=int, default=2,
                    help="train subprocess runs with the default cache (default: 2)")
    ap.add_argument("--no-train", action="store_true", help="skip the train subprocess runs")
    args = ap.parse_args(argv)
    print("machine:", machine())
    bench_single_env(args.episodes, args.repeat)
    bench_batches([int(s) for s in args.batches.split(",") if s.strip()], args.repeat)
    if not args.no_train:
        bench_train(args.train_runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
