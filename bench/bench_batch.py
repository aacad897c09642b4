"""Benchmark (not a test): trial-batched lockstep, K trials per tick, against K = 1.

    .venv/bin/python bench/bench_batch.py [--trials 30] [--episodes 2] [--max-iterations 200] [--repeat 2]

Each repetition runs a cooperative team across processes (world + 3 learners, forked
nodes) once with one trial (today's protocol) and once with K trials per tick
(``batch=True``), right after each other, and prints box moves per second between the
first and the last episode end (start-up excluded) and the whole run's wall time; then
the raw-bytes echo (bench/echo.py --raw: one publisher, three responders, serialized
bytes both ways) carrying the K = 30 team's payload per tick (a batched step record out,
a batched command back), whose steps/s x K is the most moves/s this lockstep layout
gives in Python.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "bench"))

from boxpush_ros.core.params import ModelParams  # noqa: E402
from boxpush_ros.core.algorithms import get_spec  # noqa: E402
from boxpush_ros.nodes.launch import run_team_processes  # noqa: E402
from boxpush_ros.team import protocol as P  # noqa: E402
from bench_ros import echo_rate  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--max-iterations", type=int, default=200)
    ap.add_argument("--algorithm", default="cooperative")
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    if a.repeat < 1 or a.trials < 2:
        ap.error("--repeat must be >= 1 and --trials >= 2")
    params = ModelParams().with_overrides({"episodes": str(a.episodes),
                                           "max_iterations": str(a.max_iterations)})
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; {a.algorithm}, "
          f"{a.episodes} episodes (+ evaluation) x <= {a.max_iterations} iterations")
    ratios = []
    for k in range(a.repeat):
        rates = {}
        for trials, batch in ((1, False), (a.trials, True)):
            t0 = time.monotonic()
            run = run_team_processes(params, a.algorithm, trials=trials, timeout=3600,
                                     batch=batch)
            moves = sum(int(e["iterations"]) for e in run.episodes)
            rates[trials] = run.steady_rate
            print(f"[{k + 1}/{a.repeat}] K = {trials}: {run.steady_rate:,.0f} moves/s once "
                  f"running ({moves} moves, {len(run.episodes)} episodes, "
                  f"{time.monotonic() - t0:.1f} s with start-up; load {os.getloadavg()[0]:.1f})",
                  flush=True)
        ratios.append(rates[a.trials] / rates[1])
        n = get_spec(a.algorithm).n_robots
        sizes = (a.trials * P.step_length(n), a.trials * len(P.BATCH_COMMAND_FIELDS))
        echo = echo_rate(2000, in_process=False, raw=True, sizes=sizes)
        print(f"[{k + 1}/{a.repeat}] raw echo with the K = {a.trials} payload ({sizes[0]} / "
              f"{sizes[1]} values): {echo:,.0f} steps/s = {echo * a.trials:,.0f} trial-steps/s; "
              f"team / echo {rates[a.trials] / (echo * a.trials):.2f}", flush=True)
    print(f"K = {a.trials} / K = 1 moves/s: median {statistics.median(ratios):.1f}x "
          f"({', '.join(f'{r:.1f}' for r in ratios)})")


if __name__ == "__main__":
    main()
