"""Benchmark (not a test): what a recovery costs, and what recovery costs when nothing fails.

    .venv/bin/python bench/bench_recovery.py [--repeat 3] [--baseline COMMIT [--rate-only
        [--in-process]]] [--batch K]

* Recovery time: a cooperative team (separate processes, as ``experiment`` runs it) in
  which one learner, then (another run) world_sim, is SIGKILLed after the first episode
  and respawned by the launcher.  Reported: seconds from the kill to the moment the
  world publishes the replay's first observation (the world's log line), and the run's
  wall time against a fault-free run's (the whole cost: respawn, matching, the replayed
  part of the episode).
* Fault-free rate: with ``--baseline COMMIT``, the same fault-free team (bench_ros's
  workload: cooperative, 20 episodes of at most 500 moves) alternately from a checkout
  of COMMIT (``git archive`` into a temporary directory, first on PYTHONPATH) and from
  this tree; the median of the per-pair ratios (this / baseline).  Each pair's order
  alternates (baseline first, then this tree first).  ``--in-process``: instead, the
  team's nodes on one executor in one process (``run_team_in_process``), and the
  figure is its CPU per box move (process time, every thread: what the machine's load
  moves least); the ratio is this / baseline, so below 1 is cheaper.
* ``--batch K``: the same on a trial-batched team (K trials per tick; the respawned world
  resumes each of its K worlds at its own episode), and the fault-free rate of a batched
  team.
* ``--stall SECONDS [--lease SECONDS]``: instead of the kills, learner 1, then (another
  run) the world, SIGSTOPped for SECONDS after the first episode, with that DDS
  participant lease (``BOXPUSH_DDS_LEASE``; default the nodes' 120 s).  Reported:
  seconds from the SIGCONT to the stopped process's "rejoined" line (when the stall
  outlasted 3/4 of the lease) and the run's wall time beyond a fault-free run's and the
  stall itself (what the stall cost on top of its length).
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

CPU_SNIPPET = """
import time
from boxpush_ros.core.params import ModelParams
from boxpush_ros.nodes.launch import run_team_in_process
run_team_in_process(ModelParams(episodes=1, max_iterations=5), "cooperative", trials=1)
p = ModelParams().with_overrides({{"episodes": "{episodes}", "max_iterations": "{iters}"}})
c0 = time.process_time()
run = run_team_in_process(p, "cooperative", trials=1, timeout=1800)
print("CPU_PER_MOVE", (time.process_time() - c0) / sum(e["iterations"] for e in run.episodes))
"""

LOG_TIME = re.compile(r"\[(\d+\.\d+)\] \[world_sim\]: (.*)")
ANY_LOG_TIME = re.compile(r"\[(\d+\.\d+)\] \[[\w.]+\]: (.*)")


def team_rate(pythonpath, episodes, iters, batch=0, in_process=False) -> float:
    """moves/s of a fault-free cooperative team, or (``in_process``) its CPU seconds per
    box move in one process."""
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    snippet = CPU_SNIPPET if in_process else RATE_SNIPPET
    out = subprocess.run([sys.executable, "-c", snippet.format(episodes=episodes, iters=iters,
                                                               trials=max(batch, 1),
                                                               batch=bool(batch))],
                         env=env, capture_output=True, text=True, timeout=3600, cwd="/")
    m = re.search(r"(?:RATE|CPU_PER_MOVE) ([\d.e-]+)", out.stdout)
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


def stall_cost(which, seconds: float, lease: float | None, batch: int = 0):
    """(seconds from SIGCONT to the "rejoined" line or None, run wall time) of a team
    whose process ``which`` is SIGSTOPped for ``seconds`` after the first episode;
    ``which`` None: fault-free."""
    from boxpush_ros.core.params import ModelParams
    from boxpush_ros.nodes.launch import run_team_processes
    params = ModelParams().with_overrides({"episodes": "3", "max_iterations": "250"})
    stopped, resumed = [], []

    def fault(team, monitor):
        if which is None:
            return
        if not stopped and len(monitor.episodes) >= max(batch, 1):
            team.procs[which].send_signal(signal.SIGSTOP)
            stopped.append(time.monotonic())
        elif stopped and not resumed and time.monotonic() - stopped[0] >= seconds:
            team.procs[which].send_signal(signal.SIGCONT)
            resumed.append(time.time())

    env = dict(os.environ, **({"BOXPUSH_DDS_LEASE": str(lease)} if lease else {}))
    with tempfile.TemporaryDirectory() as logs:
        run = run_team_processes(params, "cooperative", timeout=1800, log_dir=logs,
                                 fault=fault, trials=max(batch, 1), batch=bool(batch),
                                 env=env)
        if which is None:
            return None, run.wall_time
        kind = ("batch_" if batch else "") + ("world_sim" if which == -1 else "learner")
        log = open(os.path.join(logs, f"{kind}_{which % 4}.log")).read()
    times = [float(m.group(1)) for m in ANY_LOG_TIME.finditer(log)
             if "rejoined the team" in m.group(2)]
    return (times[0] - resumed[0] if times else None), run.wall_time


def stall_costs(repeat, seconds, lease, batch=0):
    clean = statistics.median(stall_cost(None, 0, lease, batch)[1] for _ in range(repeat))
    team = f"K = {batch} trials per tick, " if batch else ""
    print(f"fault-free run (cooperative, {team}4 episodes of at most 250 moves, lease "
          f"{lease or 120:g} s): wall time {clean:.1f} s (median of {repeat})")
    for name, which in (("learner 1", 1), ("world_sim", -1)):
        costs = [stall_cost(which, seconds, lease, batch) for _ in range(repeat)]
        rejoins = [c[0] for c in costs if c[0] is not None]
        extra = [c[1] - clean - seconds for c in costs]
        rejoin = (f"rejoined {statistics.median(rejoins):.2f} s after SIGCONT (median of "
                  f"{len(rejoins)}; max {max(rejoins):.2f})" if rejoins else "no rejoin")
        print(f"SIGSTOP of {name} for {seconds:g} s after episode 0: {rejoin}; run wall "
              f"time beyond the fault-free run and the stall: median "
              f"{statistics.median(extra):+.1f} s (min {min(extra):+.1f}, max "
              f"{max(extra):+.1f}; load {os.getloadavg()[0]:.1f})", flush=True)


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
    ap.add_argument("--in-process", action="store_true",
                    help="with --rate-only: CPU per move of the team in one process instead "
                         "of the rate across processes")
    ap.add_argument("--stall", type=float, metavar="SECONDS",
                    help="SIGSTOP instead of SIGKILL, for this long (no respawn)")
    ap.add_argument("--lease", type=float, metavar="SECONDS",
                    help="the DDS participant lease of the --stall runs (BOXPUSH_DDS_LEASE)")
    a = ap.parse_args()
    if a.rate_only and not a.baseline:
        ap.error("--rate-only needs --baseline")
    if a.in_process and (not a.rate_only or a.batch):
        ap.error("--in-process needs --rate-only and no --batch")
    if a.stall is not None:
        print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; "
              f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC")
        stall_costs(a.repeat, a.stall, a.lease, a.batch)
        return
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; "
          f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC")
    if not a.rate_only:
        recovery_costs(a.repeat, a.batch)
    if a.baseline:
        rate_against(a.baseline, a.repeat, a.episodes, a.max_iterations, a.batch, a.in_process)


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


def rate_against(baseline, repeat, episodes, iters, batch=0, in_process=False):
    with tempfile.TemporaryDirectory() as base:
        subprocess.run(f"git -C {ROOT} archive {baseline} boxpush_ros | tar -x -C {base}",
                       shell=True, check=True)
        ratios = []
        for k in range(repeat):
            if k % 2 == 0:
                old = team_rate(base, episodes, iters, batch, in_process)
                new = team_rate(None, episodes, iters, batch, in_process)
            else:
                new = team_rate(None, episodes, iters, batch, in_process)
                old = team_rate(base, episodes, iters, batch, in_process)
            ratios.append(new / old)
            team = f"cooperative team{f' (K = {batch})' if batch else ''}"
            if in_process:
                figures = (f" in one process: baseline {baseline[:10]} {old * 1e6:.0f} CPU-us/move, "
                           f"this tree {new * 1e6:.0f}")
            else:
                figures = (f": baseline {baseline[:10]} {old:.0f} moves/s, this tree {new:.0f} "
                           f"moves/s")
            print(f"[{k + 1}/{repeat}] fault-free {team}{figures}, ratio {new / old:.3f} "
                  f"(load {os.getloadavg()[0]:.1f})", flush=True)
        what = "CPU per move in one process" if in_process else "rate"
        print(f"fault-free {what} this/baseline: median {statistics.median(ratios):.3f} "
              f"(min {min(ratios):.3f}, max {max(ratios):.3f})")


if __name__ == "__main__":
    main()
