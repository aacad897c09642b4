"""Benchmark (not a test): what recording costs the team's step rate.

    .venv/bin/python bench/bench_record.py [--algorithm cooperative] [--episodes 10] [--repeat 3]

Runs the same team (separate processes) without recording, recorded by world_sim itself
(``record:=``) and recorded by a separate recorder process, and prints box moves/s
between the first and last episode end for each.  Rates on this shared machine drift
between minutes, so each repetition runs the three back to back and the costs reported
are the medians of the repetitions' costs (each against its own repetition's plain run).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from boxpush_ros.core.algorithms import get_spec  # noqa: E402
from boxpush_ros.core.params import ModelParams  # noqa: E402
from boxpush_ros.nodes.launch import executable_path, ros_args, run_team_processes  # noqa: E402


def _size(path: str) -> float:
    return sum(os.path.getsize(os.path.join(path, f)) for f in os.listdir(path)) / 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algorithm", default="cooperative")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--max-iterations", type=int, default=500)
    ap.add_argument("--repeat", type=int, default=3, help="repetitions (median cost)")
    a = ap.parse_args()
    if a.repeat < 1:
        ap.error("--repeat must be >= 1")
    params = ModelParams().with_overrides({"episodes": str(a.episodes),
                                           "max_iterations": str(a.max_iterations)})
    print(f"{a.algorithm}, {a.episodes} episodes x <= {a.max_iterations} iterations, separate processes")
    costs = {"world": [], "recorder": []}
    same = True
    for k in range(a.repeat):
        plain = run_team_processes(params, a.algorithm, timeout=1800)
        with tempfile.TemporaryDirectory() as d:
            by_world = run_team_processes(params, a.algorithm, timeout=1800,
                                          world_extra={"record": os.path.join(d, "wbag")})
            wsize = _size(os.path.join(d, "wbag"))
            rec = [executable_path("recorder"),
                   *ros_args({"output": os.path.join(d, "bag"),
                              "robots": get_spec(a.algorithm).n_robots})]
            recorded = run_team_processes(params, a.algorithm, timeout=1800, extra_commands=[rec],
                                          observers=1)
            size = _size(os.path.join(d, "bag"))
        its = [e["iterations"] for e in plain.episodes]
        same = same and its == [e["iterations"] for e in recorded.episodes] \
            == [e["iterations"] for e in by_world.episodes]
        costs["world"].append(1 - by_world.steady_rate / plain.steady_rate)
        costs["recorder"].append(1 - recorded.steady_rate / plain.steady_rate)
        print(f"[{k + 1}/{a.repeat}] no recording {plain.steady_rate:.0f} moves/s; "
              f"world_sim records (record:=) {by_world.steady_rate:.0f} moves/s "
              f"({wsize:.1f} MB bag), cost {costs['world'][-1]:.0%}; "
              f"recorder process {recorded.steady_rate:.0f} moves/s ({size:.1f} MB bag), "
              f"cost {costs['recorder'][-1]:.0%}")
    for mode, label in (("world", "world_sim records (record:=)"), ("recorder", "recorder process")):
        c = costs[mode]
        print(f"{label}: median cost {statistics.median(c):.0%} (min {min(c):.0%}, max {max(c):.0%})")
    print(f"target: cost <= 10% of the step rate; episodes identical in all runs: {same}")


if __name__ == "__main__":
    main()
