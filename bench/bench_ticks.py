"""Benchmark (not a test): where a trial-batched tick's CPU goes, per process and thread.

    .venv/bin/python bench/bench_ticks.py [--trials 3] [--episodes 4] [--max-iterations 300]
        [--algorithm cooperative,separate,shared,single] [--repeat 1] [--record last]
        [--baseline DIR] [--no-calls]

Each run starts a K-trial team (world + one learner per robot) as programs through
bench/tick_wrap.py and prints, per process, its CPU microseconds per tick (every
thread, from its executor's creation to its exit) split into the main (Python) thread
and the rest (Fast DDS's receive and event threads, the bag's chunk writer), and the
main thread's hot calls (inclusive us per tick, calls per tick); "executor" is the main
thread's time outside the node's callbacks.  At small K the fixed per-tick part
dominates.  ``--baseline DIR``: another tree of the package (e.g. ``git archive`` of
an older commit), run alternately with this one (its modules first on PYTHONPATH);
``--no-calls``: no method timing (its own overhead is ~1 us a call).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import statistics
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from boxpush_ros.core.params import ModelParams  # noqa: E402
from boxpush_ros.nodes.launch import run_team_processes  # noqa: E402

TOP = ("learner.on_step", "learner.on_delta", "learner.on_table", "learner.check_ready",
       "learner.check_world", "world.on_cmd", "world.on_table", "world.on_timer",
       "world._record_listen")


def team_cpu(params, algorithm, trials, tree=None, record=None, calls=True):
    """[(kind, main us/tick, other threads us/tick, {call: (us/tick, calls/tick)})], ticks,
    wall s, moves."""
    folder = tempfile.TemporaryDirectory(prefix="bench_ticks_")
    wrapper = os.path.join(ROOT, "bench", "tick_wrap.py")
    env = dict(os.environ, TICK_WRAP_OUT=os.path.join(folder.name, "t"),
               TICK_WRAP_CALLS="1" if calls else "0")
    if tree:
        env["PYTHONPATH"] = os.pathsep.join([tree, env.get("PYTHONPATH", "")])
    kw = {}
    bag = None
    if record:
        bag = tempfile.TemporaryDirectory(prefix="bench_ticks_bag_")
        kw["world_extra"] = {"record": os.path.join(bag.name, "bag"), "record_tables": record}
    t0 = time.monotonic()
    run = run_team_processes(params, algorithm, trials=trials, timeout=3600, batch=True,
                             wrap=lambda k, c: [sys.executable, wrapper, *c], env=env, **kw)
    wall = time.monotonic() - t0
    moves = sum(int(e["iterations"]) for e in run.episodes)
    reports = [json.load(open(p)) for p in glob.glob(os.path.join(folder.name, "t.*.json"))]
    ticks = max(r["ticks"] for r in reports)
    out = []
    for r in sorted(reports, key=lambda r: r["kind"]):
        other = sum(ns for _n, ns in r["threads"])
        c = {name: (ns / 1e3 / ticks, n / ticks) for name, (ns, n) in r["calls"].items() if n}
        out.append((r["kind"], r["main_ns"] / 1e3 / ticks, other / 1e3 / ticks, c,
                    r["threads"]))
    folder.cleanup()
    if bag is not None:
        bag.cleanup()
    return out, ticks, wall, moves


def show(label, procs, ticks, wall, moves, calls):
    total = sum(m + o for _k, m, o, _c, _t in procs)
    print(f"{label}: {ticks} ticks, {moves} moves, {wall:.1f} s; all processes "
          f"{total:.0f} CPU-us/tick, {total * ticks / max(moves, 1):.1f} CPU-us/move "
          f"(load {os.getloadavg()[0]:.1f})", flush=True)
    for kind, main, other, c, threads in procs:
        top = sum(us for name, (us, _n) in c.items() if name in TOP)
        line = f"    {kind:16s} main {main:6.0f} us/tick, other threads {other:5.0f}"
        if calls:
            line += f"; executor (main outside callbacks) {main - top:5.0f}"
        print(line)
        busy = [f"{n} {ns / 1e3 / ticks:.0f}" for n, ns in threads[:4] if ns / ticks > 5e3]
        if busy:
            print(f"        threads: {', '.join(busy)}")
        if calls:
            for name, (us, n) in sorted(c.items(), key=lambda x: -x[1][0]):
                if us >= 2:
                    print(f"        {name:28s} {us:6.1f} us/tick  {n:5.2f} calls/tick")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--max-iterations", type=int, default=300)
    ap.add_argument("--algorithm", default="cooperative,separate,shared,single")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--record", choices=("last", "all", "none"))
    ap.add_argument("--baseline", help="a package tree to run alternately (PYTHONPATH)")
    ap.add_argument("--no-calls", action="store_true")
    a = ap.parse_args()
    params = ModelParams().with_overrides({"episodes": str(a.episodes),
                                           "max_iterations": str(a.max_iterations)})
    trees = [("this tree", None)] + ([("baseline", os.path.abspath(a.baseline))]
                                     if a.baseline else [])
    per = {}
    for rep in range(a.repeat):
        order = trees if rep % 2 == 0 else trees[::-1]
        for alg in a.algorithm.split(","):
            for label, tree in order:
                procs, ticks, wall, moves = team_cpu(params, alg, a.trials, tree, a.record,
                                                     not a.no_calls)
                show(f"[{rep + 1}/{a.repeat}] {label} {alg} K = {a.trials}", procs, ticks,
                     wall, moves, not a.no_calls)
                total = sum(m + o for _k, m, o, _c, _t in procs)
                per.setdefault((alg, label), []).append((total, wall))
    print(f"medians (load {os.getloadavg()[0]:.1f} at the end):")
    for (alg, label), v in per.items():
        print(f"  {alg} {label}: {statistics.median(x[0] for x in v):.0f} CPU-us/tick, "
              f"wall {statistics.median(x[1] for x in v):.1f} s "
              f"({', '.join(f'{x[0]:.0f}' for x in v)})")


if __name__ == "__main__":
    main()
