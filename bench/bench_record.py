"""Benchmark (not a test): what recording costs the team's step rate.

    .venv/bin/python bench/bench_record.py [--algorithm cooperative] [--episodes 10]

Runs the same team (separate processes) without and with a recorder process and
prints box moves/s between the first and last episode end for both.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from boxpush_ros.core.algorithms import get_spec  # noqa: E402
from boxpush_ros.core.params import ModelParams  # noqa: E402
from boxpush_ros.nodes.launch import executable_path, ros_args, run_team_processes  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algorithm", default="cooperative")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--max-iterations", type=int, default=500)
    a = ap.parse_args()
    params = ModelParams().with_overrides({"episodes": str(a.episodes),
                                           "max_iterations": str(a.max_iterations)})
    plain = run_team_processes(params, a.algorithm, timeout=1800)
    with tempfile.TemporaryDirectory() as d:
        rec = [executable_path("recorder"), *ros_args({"output": os.path.join(d, "bag"),
                                                       "robots": get_spec(a.algorithm).n_robots})]
        recorded = run_team_processes(params, a.algorithm, timeout=1800, extra_commands=[rec],
                                      observers=1)
        size = sum(os.path.getsize(os.path.join(d, "bag", f)) for f in os.listdir(os.path.join(d, "bag")))
    same = [e["iterations"] for e in plain.episodes] == [e["iterations"] for e in recorded.episodes]
    print(f"{a.algorithm}, {a.episodes} episodes x <= {a.max_iterations} iterations, separate processes")
    print(f"without recorder: {plain.steady_rate:.0f} moves/s")
    print(f"with recorder:    {recorded.steady_rate:.0f} moves/s ({size / 1e6:.1f} MB bag)")
    print(f"cost: {1 - recorded.steady_rate / plain.steady_rate:.0%} of the step rate (target <= 10%); "
          f"episodes identical: {same}")


if __name__ == "__main__":
    main()
