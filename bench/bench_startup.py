"""Benchmark (not a test): how long a team takes to start, and a tiny experiment end to end.

    .venv/bin/python bench/bench_startup.py [--repeat 5] [--baseline DIR]

Runs ``python -m boxpush_ros experiment --algorithm cooperative --episodes 1
--max-iterations 5`` (1 training + 1 evaluation episode of 5 moves) as a new process
and splits its wall time with the nodes' log stamps (rcutils stamps are wall-clock):
command -> first node constructed -> every learner matched ('ready') -> first tick (the
world's 'starting') -> world 'done' -> command exit.  Then the pieces, each in a fresh
interpreter (median wall and CPU seconds): the interpreter with and without the ROS
wheels' re-exec (their .pth sets LD_LIBRARY_PATH and exec()s Python again), rclpy,
numba, a node module, and numba's cache loads of the kernels (the first in-memory team).

``--baseline DIR``: a source tree of another version (e.g. ``git archive <commit> | tar
-x -C DIR``), run with ``PYTHONPATH=DIR`` in the same venv, alternating with this tree
in every repetition, so that both see the same load; the figures are medians.
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LOG_LINE = re.compile(r"\[\w+\] \[(\d+\.\d+)\] \[(\w+)\]: (.*)")
TINY = ["--algorithm", "cooperative", "--episodes", "1", "--max-iterations", "5", "--quiet"]


def timed(cmd, env) -> tuple[float, float, subprocess.CompletedProcess]:
    """(wall s, CPU s of the process and the children it waited for, result)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    # cwd: not a source tree ('' heads sys.path), so PYTHONPATH picks the version
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600,
                       cwd=tempfile.gettempdir())
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, r


def experiment_phases(env) -> dict:
    """One tiny experiment: seconds from the command's start to each phase."""
    out = tempfile.mkdtemp(prefix="bench_startup_")
    try:
        t0 = time.time()
        wall, cpu, r = timed([sys.executable, "-m", "boxpush_ros", "experiment", *TINY,
                              "--out", out], env)
        if r.returncode != 0:
            raise RuntimeError(f"experiment failed ({r.returncode}): {r.stderr[-2000:]}")
        stamps = {}
        for path in glob.glob(os.path.join(out, "logs", "*", "*.log")):
            for line in open(path):
                m = LOG_LINE.match(line)
                if m:
                    stamps.setdefault(m[2], []).append((float(m[1]) - t0, m[3]))
        learners = [v for k, v in stamps.items() if k.startswith("learner")]
        world = stamps["world_sim"]

        def first(lines, text):
            return next(t for t, msg in lines if text in msg)
        up = [first(v, "waiting") for v in learners] + [first(world, "waiting")]
        return {"first node up": min(up), "all nodes up": max(up),
                "learners matched": max(first(v, " ready") for v in learners),
                "first tick": first(world, "starting"), "world done": first(world, "done:"),
                "command exit": wall, "_cpu": cpu}
    finally:
        shutil.rmtree(out, ignore_errors=True)


PIECES = [
    ("interpreter (python -c pass), with the re-exec", "pass", False),
    ("interpreter, re-exec skipped (guard set)", "pass", True),
    ("import rclpy, rclpy.node", "import rclpy, rclpy.node", True),
    ("import numba", "import numba", True),
    ("import the learner node module", "import boxpush_ros.nodes.learner", True),
    ("import the world_sim node module", "import boxpush_ros.nodes.world_sim", True),
    ("import + numba cache loads (first in-memory team)",
     "from boxpush_ros.nodes.zygote import warm_kernels; warm_kernels()", True),
]


def pieces(env, guard_env) -> dict:
    """label -> (wall, CPU); NaN for a piece this version does not have."""
    out = {}
    for label, code, guard in PIECES:
        wall, cpu, r = timed([sys.executable, "-c", code], guard_env if guard else env)
        out[label] = (wall, cpu) if r.returncode == 0 else (float("nan"), float("nan"))
    return out


def median(values):
    return statistics.median(values) if values else float("nan")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--baseline", metavar="DIR", help="source tree of the version to compare")
    a = ap.parse_args()
    if a.repeat < 1:
        ap.error("--repeat must be >= 1")
    if a.baseline and not os.path.isfile(os.path.join(a.baseline, "boxpush_ros", "__init__.py")):
        ap.error(f"--baseline '{a.baseline}' holds no boxpush_ros package")
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)    # set by this interpreter's re-exec
    variants = {"this tree": dict(env, PYTHONPATH=ROOT)}
    if a.baseline:
        variants = {"baseline": dict(env, PYTHONPATH=os.path.abspath(a.baseline)), **variants}
    # what the wheels' .pth bootstrapper puts in the environment before it re-execs
    probe = subprocess.run([sys.executable, "-c", "import os; print(os.environ.get("
                            "'LD_LIBRARY_PATH', ''))"], env=env, capture_output=True, text=True)
    guard = dict(_ROS_WHEELS_BOOTSTRAP_COMPLETE="1", LD_LIBRARY_PATH=probe.stdout.strip())
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; python "
          f"{sys.version.split()[0]}; variants: {', '.join(variants)}; {a.repeat} repetitions")
    for name, venv in variants.items():      # warm-up: numba caches of each tree
        experiment_phases(venv)
    runs = {name: [] for name in variants}
    parts = {name: [] for name in variants}
    for k in range(a.repeat):
        for name, venv in variants.items():
            runs[name].append(experiment_phases(venv))
            parts[name].append(pieces(venv, dict(venv, **guard)))
            r = runs[name][-1]
            print(f"[{k + 1}/{a.repeat}] {name}: first tick {r['first tick']:.2f} s, exit "
                  f"{r['command exit']:.2f} s (load {os.getloadavg()[0]:.1f})", flush=True)
    for name in variants:
        print(f"\n{name}: tiny experiment (1 episode + 1 evaluation episode of 5 moves), "
              f"seconds from the command (median of {a.repeat})")
        keys = [k for k in runs[name][0] if not k.startswith("_")]
        for key in keys:
            print(f"  {key:<22} {median([r[key] for r in runs[name]]):6.2f}")
        done = [r["command exit"] - r["world done"] for r in runs[name]]
        print(f"  {'teardown (done->exit)':<22} {median(done):6.2f}")
        print(f"  CPU s of the command and its waited-for children: "
              f"{median([r['_cpu'] for r in runs[name]]):.2f} (forkserver children not counted)")
        print(f"{name}: pieces in a fresh interpreter, median wall s / CPU s")
        for label, _, _ in PIECES:
            w = median([p[label][0] for p in parts[name]])
            c = median([p[label][1] for p in parts[name]])
            print(f"  {label:<52} {w:6.2f} / {c:5.2f}")
    if a.baseline:
        ratio = [b["first tick"] / t["first tick"] for b, t in zip(runs["baseline"],
                                                                   runs["this tree"])]
        ratio_end = [b["command exit"] / t["command exit"] for b, t in zip(runs["baseline"],
                                                                          runs["this tree"])]
        print(f"\nbaseline / this tree, per repetition (median): first tick "
              f"{median(ratio):.2f}x, command exit {median(ratio_end):.2f}x")


if __name__ == "__main__":
    main()
