"""Benchmark (not a test): what a recovery costs, and what recovery costs when nothing fails.

    .venv/bin/python bench/bench_recovery.py [--repeat 3] [--baseline COMMIT [--rate-only]]
        [--batch K]

* Recovery time: a cooperative team (separate processes, as ``experiment`` runs it) in
  which one learner, then (another run) world_sim, is SIGKILLed after the first episode
  and respawned by the launcher.  Reported: seconds from the kill to the moment the
  world publishes the replay's first observation (the world's log line), and the run's
  wall time against a fault-free run's (the whole cost: respawn, matching, the replayed
  part of the episode).
* Fault-free rate: with ``--baseline COMMIT``, the same fault-free team (bench_ros's
  workload: cooperative, 20 episodes of at most 500 moves) alternately from a checkout
  of COMMIT (``git archive`` into a temporary directory, first on PYTHONPATH) and from
  this tree; the median of the per-pair ratios (this / baseline).
* ``--batch K``: the same on a trial-batched team (K trials per tick; the respawned world
  resumes each of its K worlds at its own episode), and the fault-free rate of a batched
  team.
"""

from __future__ import annotations

import argparse
import datetime
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

RATE_SNIPPET = """
from boxpush_ros.core.params import ModelParams
from boxpush_ros.nodes.launch import run_team_processes
p = ModelParams().with_overrides({{"episodes": "{episodes}", "max_iterations": "{iters}"}})
run = run_team_processes(p, "cooperative", timeout=1800, trials={trials}, batch={batch})
print("RATE", run.steady_rate)
"""

LOG_TIME = re.compile(r"\[(\d+\.\d+)\] \[world_sim\]: (.*)")


def team_rate(pythonpath, episodes, iters, batch=0) -> float:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", RATE_SNIPPET.format(episodes=episodes,
                                                                    iters=iters, trials=max(batch, 1),
                                                                    batch=bool(batch))],
                         env=env, capture_output=True, text=True, timeout=3600, cwd="/")
    m = re.search(r"RATE ([\d.]+)", out.stdout)
    if not m:
        raise RuntimeError(f"team run failed: {out.stderr[-500:]}")
    return float(m.group(1))


def recovery_time(which, episodes: int, iters: int, needle: str, batch: int = 0):
    """(seconds from SIGKILL to the replay's first observation, run wall time); ``which``
    None: a fault-free run (wall time only)."""
    from boxpush_ros.core.params import ModelParams
    from boxpush_ros.nodes.launch import run_team_processes
    params = ModelParams().with_overrides({"episodes": str(episodes),
                                           "max_iterations": str(iters)})
    killed = []

    def fault(team, monitor):
        if which is not None and not killed and len(monitor.episodes) >= 1:
            team.procs[which].send_signal(signal.SIGKILL)
            killed.append(time.time())

    with tempfile.TemporaryDirectory() as logs:
        run = run_team_processes(params, "cooperative", timeout=1800, log_dir=logs,
                                 fault=fault, respawn=1, trials=max(batch, 1),
                                 batch=bool(batch))
        name = "batch_world_sim_3.log" if batch else "world_sim_3.log"
        world_log = open(os.path.join(logs, name)).read()
    if which is None:
        return None, run.wall_time
    times = [float(m.group(1)) for m in LOG_TIME.finditer(world_log) if needle in m.group(2)]
    if not killed or not times:
        raise RuntimeError("no fault or no recovery seen")
    return times[-1] - killed[0], run.wall_time


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--max-iterations", type=int, default=500)
    ap.add_argument("--batch", type=int, default=0, metavar="K",
                    help="a trial-batched team of K trials per tick")
    ap.add_argument("--baseline", help="commit to compare the fault-free rate with")
    ap.add_argument("--rate-only", action="store_true",
                    help="only the fault-free rate against --baseline (no recovery runs)")
    a = ap.parse_args()
    if a.rate_only and not a.baseline:
        ap.error("--rate-only needs --baseline")
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; "
          f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC")
    if not a.rate_only:
        recovery_costs(a.repeat, a.batch)
    if a.baseline:
        rate_against(a.baseline, a.repeat, a.episodes, a.max_iterations, a.batch)


def recovery_costs(repeat, batch=0):
    clean = statistics.median(recovery_time(None, 3, 250, "", batch)[1] for _ in range(repeat))
    team = f"K = {batch} trials per tick, " if batch else ""
    print(f"fault-free run (cooperative, {team}4 episodes of at most 250 moves): wall time "
          f"{clean:.1f} s (median of {repeat})")
    cases = (("learner 1", 1, "restarted"), ("world_sim", -1, "resuming"))
    for name, which, needle in cases:
        costs = [recovery_time(which, 3, 250, needle, batch) for _ in range(repeat)]
        secs = [c[0] for c in costs]
        walls = [c[1] for c in costs]
        print(f"SIGKILL of {name} after episode 0, respawned: replay published "
              f"{statistics.median(secs):.1f} s after the kill (median of {repeat}; "
              f"min {min(secs):.1f}, max {max(secs):.1f}); run wall time median "
              f"{statistics.median(walls):.1f} s = {statistics.median(walls) - clean:+.1f} s "
              f"against the fault-free run")


def rate_against(baseline, repeat, episodes, iters, batch=0):
    with tempfile.TemporaryDirectory() as base:
        subprocess.run(f"git -C {ROOT} archive {baseline} boxpush_ros | tar -x -C {base}",
                       shell=True, check=True)
        ratios = []
        for k in range(repeat):
            old = team_rate(base, episodes, iters, batch)
            new = team_rate(None, episodes, iters, batch)
            ratios.append(new / old)
            print(f"[{k + 1}/{repeat}] fault-free cooperative team{f' (K = {batch})' if batch else ''}: baseline "
                  f"{baseline[:10]} {old:.0f} moves/s, this tree {new:.0f} moves/s, "
                  f"ratio {new / old:.3f} (load {os.getloadavg()[0]:.1f})", flush=True)
        print(f"fault-free rate this/baseline: median {statistics.median(ratios):.3f} "
              f"(min {min(ratios):.3f}, max {max(ratios):.3f})")


if __name__ == "__main__":
    main()
