"""Benchmark (not a test): the ROS 2 team's step rate against a bare lockstep echo.

    .venv/bin/python bench/bench_ros.py [--episodes 20] [--max-iterations 500] [--repeat 3]

Both use the same layout: one publishing process and three answering processes,
EventsExecutor, Fast DDS, localhost discovery, a domain of their own.  The team is a
3-robot cooperative run (world_sim + 3 learners); its rate is box moves per second
between the first and the last episode end (start-up excluded).  The echo's rate is
steps per second of one ping answered by three pongs.  Rates on a shared 2-core machine
drift by +-20 % between minutes, so each repetition runs the team and then the echo right
after it, and the ratio reported is the median of the repetitions' ratios.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from boxpush_ros.core.params import ModelParams  # noqa: E402
from boxpush_ros.nodes.launch import DomainLease, run_team_processes  # noqa: E402


def echo_rate(steps: int, in_process: bool, raw: bool = False, sizes=()) -> float:
    """Steps/s of bench/echo.py; ``sizes``: (ping, pong) values per message."""
    script = os.path.join(ROOT, "bench", "echo.py")
    size_args = ["--ping-size", str(sizes[0]), "--pong-size", str(sizes[1])] if sizes else []
    with DomainLease() as lease:
        env = dict(os.environ, ROS_DOMAIN_ID=str(lease.domain_id),
                   ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        responders = [] if in_process else [
            subprocess.Popen([sys.executable, script, "responder", "--index", str(i),
                              *(["--raw"] if raw else []), *size_args], env=env)
            for i in range(3)]
        try:
            out = subprocess.run([sys.executable, script, "inprocess" if in_process else "leader",
                                  "--steps", str(steps), *(["--raw"] if raw else []), *size_args],
                                 env=env, capture_output=True, text=True,
                                 timeout=600).stdout
        finally:
            for p in responders:
                p.terminate()
                p.wait()
    m = re.search(r"([\d.]+) steps/s", out)
    return float(m.group(1)) if m else float("nan")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--max-iterations", type=int, default=500)
    ap.add_argument("--echo-steps", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=3, help="team+echo pairs (median ratio)")
    a = ap.parse_args()
    if a.repeat < 1:
        ap.error("--repeat must be >= 1")
    print(f"machine: {os.cpu_count()} cores; python {sys.version.split()[0]}")
    params = ModelParams().with_overrides({"episodes": str(a.episodes),
                                           "max_iterations": str(a.max_iterations)})
    ratios, raw_ratios = [], []
    for k in range(a.repeat):
        t0 = time.monotonic()
        run = run_team_processes(params, "cooperative", timeout=1800)
        moves = sum(int(e["iterations"]) for e in run.episodes)
        team = run.steady_rate
        echo = echo_rate(a.echo_steps, in_process=False)
        raw_echo = echo_rate(a.echo_steps, in_process=False, raw=True)
        ratios.append(team / echo)
        raw_ratios.append(team / raw_echo)
        print(f"[{k + 1}/{a.repeat}] team (cooperative, 3 learners, separate processes): "
              f"{team:.0f} moves/s ({moves} moves, {time.monotonic() - t0:.1f} s with start-up); "
              f"echo (1 leader + 3 responders): {echo:.0f} steps/s, ratio {team / echo:.2f}; "
              f"raw echo: {raw_echo:.0f} steps/s, ratio {team / raw_echo:.2f}")
    print(f"ratio team/echo: median {statistics.median(ratios):.2f} "
          f"(min {min(ratios):.2f}, max {max(ratios):.2f}; target >= 0.6)")
    print(f"ratio team/raw echo (both sides serialized bytes, informational): median "
          f"{statistics.median(raw_ratios):.2f} (min {min(raw_ratios):.2f}, max {max(raw_ratios):.2f})")


if __name__ == "__main__":
    main()
