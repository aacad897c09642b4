#!/usr/bin/env python3
"""Benchmark of ``explore`` (not a test: it prints figures, asserts nothing).

    .venv/bin/python bench/bench_explore.py                       # 64 configurations x 30 trials
    .venv/bin/python bench/bench_explore.py --configs 8 --engines 0,1,2   # compare engines

Runs a factorial design of ``--configs`` configurations (a prefix of step_length x
sensing_radius x epsilon_schedule x combine, 4 x 4 x 2 x 2 = 64; every configuration a
full ``--trials``-trial four-algorithm study, nothing cached: each engine gets a fresh
cache) with each engine of ``--engines``: 0 = in this process (numba prange over the
cores), N = a Dask LocalCluster of N worker processes sharing the cores as numba threads.
Prints wall time, configurations per minute and box moves per second; the numba cache
is warmed first (a one-configuration run), so compilation is not timed.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from boxpush_ros.analysis import explore as X  # noqa: E402
from boxpush_ros.core.params import ModelParams  # noqa: E402

FULL = {"step_length": ["10", "5", "20", "15"], "sensing_radius": ["100", "50", "150", "75"],
        "epsilon_schedule": ["constant", "linear"], "combine": ["mean", "sum"]}


def design_of(n: int) -> dict:
    """The first n configurations of FULL as a design (last parameters first to shrink)."""
    d = {k: list(v) for k, v in FULL.items()}
    for name in reversed(list(d)):
        while len(X.configurations(d)) > n and len(d[name]) > 1:
            d[name].pop()
    return d


def load() -> str:
    try:
        return " ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "?"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", type=int, default=64)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--engines", default="2", help="comma list: 0 = in-process, N = workers")
    args = ap.parse_args()
    design = design_of(args.configs)
    n = len(X.configurations(design))
    base = ModelParams()
    print(f"design: {design} -> {n} configurations x {args.trials} trials x 4 algorithms; "
          f"{os.cpu_count()} CPUs; load average {load()}")
    with tempfile.TemporaryDirectory() as tmp:   # warm the numba cache
        X.run_design({"combine": ["mean"]}, base, 2, 0, cache_dir=tmp)
    for e in [int(x) for x in args.engines.split(",")]:
        with tempfile.TemporaryDirectory() as tmp:
            client, engine, threads = (None, "in-process", None) if e == 0 else \
                X.make_client(workers=e)
            t0 = time.monotonic()
            try:
                ex = X.run_design(design, base, args.trials, 0, cache_dir=tmp, client=client,
                                  engine=engine, numba_threads=threads)
            finally:
                if client is not None:
                    cluster = client.cluster
                    client.close()
                    cluster.close()
            wall = time.monotonic() - t0
            steps = ex.record["env_steps"]
            print(f"{engine}: {n} configurations ({ex.record['units_run']} algorithm-studies: "
                  f"units an algorithm does not read are shared) in {wall:.1f} s = "
                  f"{60 * n / wall:.1f} configurations/min, {steps} box moves, "
                  f"{steps / wall:,.0f} moves/s "
                  f"(load average after: {load()})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
