"""Benchmark (not a test): a batched team's CPU and wall time in each team layout.

    .venv/bin/python bench/bench_layouts.py [--algorithm separate] [--trials 30]
        [--episodes 10] [--max-iterations 2000] [--repeat 2]
        [--layouts team,learners,processes]

Runs the same K-trial team once per layout (nodes/launch.py ``LAYOUTS``: one process per
node, the learners in one container, the whole team in one container), the layouts
alternated in each repetition, each run in a fresh interpreter started as a program
(``BOXPUSH_SPAWN=exec``, so that every node process is a child whose CPU ``getrusage``
counts; each pays ~1 CPU-s of start-up, which the per-tick figure includes).  Prints per
run the wall time, the CPU of all processes, the CPU per box move, and whether the
episodes equal the first run's; then the medians per layout and their ratio to
``processes``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHILD = r"""
import hashlib, json, resource, sys, time
from boxpush_ros.core.params import ModelParams
from boxpush_ros.nodes.launch import run_team_processes
algorithm, trials, episodes, cap, layout = sys.argv[1:6]
params = ModelParams(episodes=int(episodes), max_iterations=int(cap))
t0 = time.monotonic()
run = run_team_processes(params, algorithm, trials=int(trials), batch=True, timeout=3600,
                         layout=layout)
wall = time.monotonic() - t0
cpu = sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                             resource.getrusage(resource.RUSAGE_CHILDREN)))
episodes = sorted((e["trial"], e["episode"], e["iterations"], e["return"]) for e in run.episodes)
print(json.dumps({"wall": wall, "cpu": cpu, "moves": sum(int(e[2]) for e in episodes),
                  "digest": hashlib.sha256(repr(episodes).encode()).hexdigest()[:16]}))
"""


def one_run(algorithm, trials, episodes, cap, layout) -> dict:
    env = dict(os.environ, BOXPUSH_SPAWN="exec")
    out = subprocess.run([sys.executable, "-c", CHILD, algorithm, str(trials), str(episodes),
                          str(cap), layout], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=3600)
    if out.returncode != 0:
        raise SystemExit(f"{layout} run failed: {out.stderr.strip().splitlines()[-1:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algorithm", default="separate")
    p.add_argument("--trials", type=int, default=30)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--max-iterations", type=int, default=2000)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--layouts", default="team,learners,processes")
    a = p.parse_args()
    layouts = a.layouts.split(",")
    runs = {layout: [] for layout in layouts}
    first = None
    for rep in range(a.repeat):
        for layout in layouts:
            r = one_run(a.algorithm, a.trials, a.episodes, a.max_iterations, layout)
            first = first or r["digest"]
            runs[layout].append(r)
            print(f"rep {rep + 1} {layout:9s}: wall {r['wall']:6.1f} s, CPU {r['cpu']:6.1f} s, "
                  f"{r['cpu'] / r['moves'] * 1e6:6.1f} CPU-us/move, {r['moves']} moves, "
                  f"episodes {'equal' if r['digest'] == first else 'DIFFERENT'} "
                  f"(load {os.getloadavg()[0]:.1f})", flush=True)
    base = statistics.median(r["cpu"] for r in runs.get("processes", [])) \
        if "processes" in runs else None
    for layout, rs in runs.items():
        cpu = statistics.median(r["cpu"] for r in rs)
        wall = statistics.median(r["wall"] for r in rs)
        ratio = f", CPU {cpu / base:.2f}x processes'" if base else ""
        print(f"median {layout:9s}: wall {wall:6.1f} s, CPU {cpu:6.1f} s{ratio}")


if __name__ == "__main__":
    main()
