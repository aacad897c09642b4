"""Benchmark (not a test): trial-batched lockstep, K trials per tick, against K = 1.

    .venv/bin/python bench/bench_batch.py [--trials 30] [--episodes 2] [--max-iterations 200]
        [--repeat 2] [--algorithm cooperative[,separate,shared,single]] [--no-k1] [--cpu]
        [--record last|all|none | --key-cost]

Each repetition runs, for each algorithm (in an order rotated by one each repetition),
a team across processes (world + one learner per robot, forked nodes) once with one
trial (today's protocol; not with ``--no-k1``) and once with K trials per tick
(``batch=True``), and prints box moves per second between the first and the last episode
end (start-up excluded) and the whole run's wall time; then the raw-bytes echo
(bench/echo.py --raw: one publisher, three responders, serialized bytes both ways)
carrying the K-trial cooperative team's payload per tick (a batched step record out, a
batched command back), whose steps/s x K is the most moves/s this lockstep layout gives
in Python.  The figures at the end are medians over the repetitions.

``--cpu``: the team's processes are started as programs through bench/cpu_wrap.py
(not forked), which adds each one's CPU seconds from its executor's creation to its exit
(every thread): the run's CPU microseconds per box move, the figure the machine's load
moves least.

``--record TABLES``: each K-trial run is followed by the same team recording into a bag
(``record_tables=TABLES``, as ``experiment --record``), alternating which goes first;
the cost is 1 - recorded / unrecorded moves/s per pair (and the CPU's ratio with --cpu).

``--key-cost``: likewise each K-trial run (with a team key, as every run here and
``experiment``'s) is paired with the same team without one (``team_key=False``): the
cost of signing and checking every message, 1 - keyed / unkeyed moves/s per pair.
"""

from __future__ import annotations

import argparse
import glob
import os
import statistics
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "bench"))

from boxpush_ros.core.params import ModelParams  # noqa: E402
from boxpush_ros.core.algorithms import get_spec  # noqa: E402
from boxpush_ros.nodes.launch import run_team_processes  # noqa: E402
from boxpush_ros.team import protocol as P  # noqa: E402
from bench_ros import echo_rate  # noqa: E402


def team_run(params, algorithm, trials, batch, cpu, record=None, team_key=True,
             per_process=None):
    """(moves/s once running, moves, wall s, CPU us per move or nan); ``record``: the
    world records a bag with that record_tables; ``team_key``: the launcher's (a fresh
    key, every message signed), False: none; ``per_process``: a list that gets each
    process's CPU us per move (with ``cpu``), lowest first."""
    kw = {"team_key": team_key}
    bag_dir = None
    if record:
        bag_dir = tempfile.TemporaryDirectory(prefix="bench_bag_")
        kw["world_extra"] = {"record": os.path.join(bag_dir.name, "bag"),
                             "record_tables": record}
    folder = None
    if cpu:
        folder = tempfile.TemporaryDirectory(prefix="bench_cpu_")
        wrapper = os.path.join(ROOT, "bench", "cpu_wrap.py")
        kw.update(wrap=lambda k, c: [sys.executable, wrapper, *c],
                  env=dict(os.environ, CPU_WRAP_OUT=os.path.join(folder.name, "cpu")))
    t0 = time.monotonic()
    run = run_team_processes(params, algorithm, trials=trials, timeout=3600, batch=batch, **kw)
    wall = time.monotonic() - t0
    if bag_dir is not None:
        bag_dir.cleanup()
    moves = sum(int(e["iterations"]) for e in run.episodes)
    per_move = float("nan")
    if folder is not None:
        spent = 0.0
        for path in glob.glob(os.path.join(folder.name, "cpu.*")):
            total, at_spin = (float(v) for v in open(path).read().split())
            spent += total - at_spin
            if per_process is not None:
                per_process.append(1e6 * (total - at_spin) / max(moves, 1))
        if per_process is not None:
            per_process.sort()
        per_move = 1e6 * spent / max(moves, 1)
        folder.cleanup()
    return run.steady_rate, moves, wall, per_move


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--max-iterations", type=int, default=200)
    ap.add_argument("--algorithm", default="cooperative", help="comma-separated")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-k1", action="store_true", help="only the K-trial teams")
    ap.add_argument("--cpu", action="store_true", help="CPU us per box move (processes "
                    "started through bench/cpu_wrap.py)")
    ap.add_argument("--record", choices=("last", "all", "none"),
                    help="also run each K-trial team recording (record_tables)")
    ap.add_argument("--key-cost", action="store_true",
                    help="also run each K-trial team without a team key (the others have "
                         "one, as experiment's), alternating which goes first")
    a = ap.parse_args()
    if a.record and a.key_cost:
        ap.error("--record and --key-cost: one pairing at a time")
    algorithms = a.algorithm.split(",")
    if a.repeat < 1 or a.trials < 2:
        ap.error("--repeat must be >= 1 and --trials >= 2")
    for alg in algorithms:
        get_spec(alg)
    params = ModelParams().with_overrides({"episodes": str(a.episodes),
                                           "max_iterations": str(a.max_iterations)})
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; "
          f"{', '.join(algorithms)}, {a.episodes} episodes (+ evaluation) x <= "
          f"{a.max_iterations} iterations")
    rates = {(alg, k): [] for alg in algorithms for k in (1, a.trials)}
    cpus = {alg: [] for alg in algorithms}
    echo_ratios = []
    record_costs = []       # (rate cost, CPU cost) per recorded/unrecorded pair
    key_costs = []          # (rate cost, CPU cost) per keyed/unkeyed pair
    sizes = (a.trials * P.batched_step_row(get_spec("cooperative").n_robots, a.trials),
             a.trials * len(P.BATCH_COMMAND_FIELDS))
    for rep in range(a.repeat):
        order = algorithms[rep % len(algorithms):] + algorithms[:rep % len(algorithms)]
        for alg in order:
            for trials, batch in ((1, False), (a.trials, True)):
                if trials == 1 and a.no_k1:
                    continue
                if batch and (a.record or a.key_cost):
                    first = rep % 2 == 0
                    pair = {}
                    # the pair: recording or not (--record), without a key or with (--key-cost)
                    what = (' recording ' + a.record) if a.record else ' without a team key'
                    for recorded in ((False, True) if first else (True, False)):
                        pair[recorded] = team_run(params, alg, trials, batch, a.cpu,
                                                  a.record if recorded else None,
                                                  team_key=not (recorded and a.key_cost))
                        r = pair[recorded]
                        print(f"[{rep + 1}/{a.repeat}] {alg} K = {trials}"
                              f"{what if recorded else ''}: {r[0]:,.0f} "
                              f"moves/s once running ({r[1]} moves"
                              + (f", {r[3]:.1f} CPU-us/move" if a.cpu else "")
                              + f"; load {os.getloadavg()[0]:.1f})", flush=True)
                    if a.key_cost:      # keyed (False) against no key (True)
                        key_costs.append((1 - pair[False][0] / pair[True][0],
                                          pair[False][3] / pair[True][3] - 1))
                    else:
                        record_costs.append((1 - pair[True][0] / pair[False][0],
                                             pair[True][3] / pair[False][3] - 1))
                    rates[(alg, trials)].append(pair[False][0])
                    cpus[alg].append(pair[False][3])
                    continue
                rate, moves, wall, per_move = team_run(params, alg, trials, batch, a.cpu)
                rates[(alg, trials)].append(rate)
                if batch:
                    cpus[alg].append(per_move)
                cpu_text = f", {per_move:.1f} CPU-us/move" if a.cpu and batch else ""
                print(f"[{rep + 1}/{a.repeat}] {alg} K = {trials}: {rate:,.0f} moves/s once "
                      f"running ({moves} moves, {wall:.1f} s with start-up{cpu_text}; load "
                      f"{os.getloadavg()[0]:.1f})", flush=True)
        echo = echo_rate(2000, in_process=False, raw=True, sizes=sizes)
        coop = rates.get(("cooperative", a.trials), [])
        ratio = coop[-1] / (echo * a.trials) if coop else float("nan")
        echo_ratios.append(ratio)
        print(f"[{rep + 1}/{a.repeat}] raw echo with the K = {a.trials} cooperative payload "
              f"({sizes[0]} / {sizes[1]} values): {echo:,.0f} steps/s = "
              f"{echo * a.trials:,.0f} trial-steps/s; cooperative team / echo {ratio:.2f} "
              f"(load {os.getloadavg()[0]:.1f})", flush=True)
    print(f"medians over {a.repeat} repetitions (load {os.getloadavg()[0]:.1f} at the end):")
    for alg in algorithms:
        k30 = rates[(alg, a.trials)]
        line = f"  {alg}: K = {a.trials} {statistics.median(k30):,.0f} moves/s " \
               f"(min {min(k30):,.0f}, max {max(k30):,.0f})"
        if not a.no_k1:
            ratios = [x / y for x, y in zip(k30, rates[(alg, 1)])]
            line += f"; K = 1 {statistics.median(rates[(alg, 1)]):,.0f} moves/s; " \
                    f"K = {a.trials} / K = 1 {statistics.median(ratios):.1f}x"
        if a.cpu:
            line += f"; {statistics.median(cpus[alg]):.1f} CPU-us/move"
        print(line)
    if key_costs:
        print(f"  team key: rate cost median {statistics.median(c[0] for c in key_costs):.1%} "
              f"({', '.join(f'{c[0]:.1%}' for c in key_costs)})"
              + (f"; CPU per move {statistics.median(c[1] for c in key_costs):+.1%} "
                 f"({', '.join(f'{c[1]:+.1%}' for c in key_costs)})" if a.cpu else ""))
    if record_costs:
        print(f"  recording ({a.record}): rate cost median "
              f"{statistics.median(c[0] for c in record_costs):.0%} "
              f"({', '.join(f'{c[0]:.0%}' for c in record_costs)})"
              + (f"; CPU per move +{statistics.median(c[1] for c in record_costs):.0%} "
                 f"({', '.join(f'{c[1]:+.0%}' for c in record_costs)})" if a.cpu else ""))
    if "cooperative" in algorithms:
        print(f"  cooperative team / raw echo: median {statistics.median(echo_ratios):.2f} "
              f"({', '.join(f'{r:.2f}' for r in echo_ratios)})")


if __name__ == "__main__":
    main()
