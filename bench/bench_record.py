"""Benchmark (not a test): what recording costs the team's step rate.

    .venv/bin/python bench/bench_record.py [--algorithm cooperative] [--episodes 10]

Runs the same team (separate processes) without recording, recorded by world_sim itself
(``record:=``) and recorded by a separate recorder process, and prints box moves/s
between the first and last episode end for each.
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
        by_world = run_team_processes(params, a.algorithm, timeout=1800,
                                      world_extra={"record": os.path.join(d, "wbag")})
        wsize = sum(os.path.getsize(os.path.join(d, "wbag", f)) for f in os.listdir(os.path.join(d, "wbag")))
    its = [e["iterations"] for e in plain.episodes]
    same = its == [e["iterations"] for e in recorded.episodes] == [e["iterations"] for e in by_world.episodes]
    print(f"{a.algorithm}, {a.episodes} episodes x <= {a.max_iterations} iterations, separate processes")
    print(f"no recording:                {plain.steady_rate:.0f} moves/s")
    print(f"world_sim records (record:=): {by_world.steady_rate:.0f} moves/s ({wsize / 1e6:.1f} MB bag), "
          f"cost {1 - by_world.steady_rate / plain.steady_rate:.0%}")
    print(f"recorder process:            {recorded.steady_rate:.0f} moves/s ({size / 1e6:.1f} MB bag), "
          f"cost {1 - recorded.steady_rate / plain.steady_rate:.0%}")
    print(f"target: cost <= 10% of the step rate; episodes identical in all three: {same}")


if __name__ == "__main__":
    main()
