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

With ``BOXPUSH_STARTUP_TRACE`` (``util.startup_mark``) the processes of this tree also
mark their own phases -- the command's interpreter up and its imports done, the
forkserver's preload (rclpy, the node modules, numba and the kernels' cache loads, node
construction), each fork, the launcher's monitor, the world's exit seen, the team closed,
the command's exit handlers -- each with that process's CPU seconds; the bench prints
their medians.  CPU time is counted for every process of the run (the command, the
forkserver and the nodes forked from it, multiprocessing's resource tracker): the bench
is their subreaper (``PR_SET_CHILD_SUBREAPER``) and reaps them.

``--discovery-defaults``: also this tree with Fast DDS's participant discovery defaults
(a profiles file with the writer profile only), alternating, to measure what the
participant profile of ``nodes/discovery.py`` changes (node up -> first tick).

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


def become_subreaper() -> bool:
    """Orphaned descendants (the forkserver outlives the command by a moment) are
    re-parented to this process, so their CPU time reaches RUSAGE_CHILDREN once reaped."""
    import ctypes
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0) == 0  # PR_SET_CHILD_SUBREAPER
    except (OSError, AttributeError):
        return False


def reap_orphans(seconds: float = 10.0) -> None:
    """Wait (bounded) for every descendant re-parented to this process."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            time.sleep(0.01)


def timed(cmd, env) -> tuple[float, float, subprocess.CompletedProcess]:
    """(wall s, CPU s of the process and all its descendants, result)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    # cwd: not a source tree ('' heads sys.path), so PYTHONPATH picks the version
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600,
                       cwd=tempfile.gettempdir())
    wall = time.monotonic() - t0
    reap_orphans()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, r


def experiment_phases(env) -> dict:
    """One tiny experiment: seconds from the command's start to each phase."""
    out = tempfile.mkdtemp(prefix="bench_startup_")
    trace = os.path.join(out, "trace.txt")
    try:
        t0 = time.time()
        wall, cpu, r = timed([sys.executable, "-m", "boxpush_ros", "experiment", *TINY,
                              "--out", out], dict(env, BOXPUSH_STARTUP_TRACE=trace))
        if r.returncode != 0:
            raise RuntimeError(f"experiment failed ({r.returncode}): {r.stderr[-2000:]}")
        marks, cpu_of = read_trace(trace, t0)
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
                "command exit": wall, "_cpu": cpu, "_marks": marks, "_cpu_of": cpu_of}
    finally:
        shutil.rmtree(out, ignore_errors=True)


def read_trace(path, t0) -> tuple[dict, dict]:
    """({mark: s from the command (the first of that label)}, {process kind: CPU s at
    its last mark}) from a BOXPUSH_STARTUP_TRACE file (none from a tree without it)."""
    marks, last, at_mark = {}, {}, {}
    if not os.path.exists(path):
        return marks, {}
    for line in open(path):
        stamp, pid, cpu, label = line.rstrip("\n").split(" ", 3)
        marks.setdefault(label, float(stamp) - t0)
        at_mark.setdefault(label, float(cpu))
        marks.setdefault(f"{label} [CPU]", float(cpu))
        last[pid] = (label.split(":")[0], float(cpu))
    cpu_of = {}
    for kind, cpu in last.values():
        cpu_of.setdefault(kind, []).append(cpu)
    cpu_of = {kind: sum(v) / len(v) for kind, v in cpu_of.items()}
    # the chain the first tick waits for: the command until it starts the forkserver,
    # the forkserver's preload, the world's construction (forked last)
    chain = ("experiment: interpreter up", "forkserver: node creation warm",
             "world_sim: node created")
    if all(k in at_mark for k in chain):
        cpu_of["critical path to the first tick (CPU s)"] = sum(at_mark[k] for k in chain)
    return marks, cpu_of


PIECES = [
    ("interpreter (python -c pass), with the re-exec", "pass", False),
    ("interpreter, re-exec skipped (guard set)", "pass", True),
    ("import rclpy, rclpy.node", "import rclpy, rclpy.node", True),
    ("import numba", "import numba", True),
    ("import the experiment command (numba not loaded)",
     "import sys, boxpush_ros.cli.experiment, boxpush_ros.nodes.launch, "
     "boxpush_ros.nodes.monitor; assert 'numba' not in sys.modules", True),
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


def writer_only_profile() -> str:
    """A Fast DDS profiles file with nodes/discovery.py's writer profile and no
    participant profile (Fast DDS's discovery defaults)."""
    sys.path.insert(0, ROOT)
    from boxpush_ros.nodes import discovery
    text = re.sub(r"\s*<participant .*?</participant>", "", discovery.FASTDDS_PROFILE,
                  flags=re.S)
    if "<participant" in text or "<data_writer" not in text:
        raise RuntimeError("cannot take the participant profile out of FASTDDS_PROFILE")
    path = os.path.join(tempfile.gettempdir(), "bench_startup_writer_only.xml")
    with open(path, "w") as f:
        f.write(text)
    return path


def median(values):
    return statistics.median(values) if values else float("nan")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--baseline", metavar="DIR", help="source tree of the version to compare")
    ap.add_argument("--discovery-defaults", action="store_true",
                    help="also run this tree with Fast DDS's participant discovery defaults")
    a = ap.parse_args()
    counted = become_subreaper()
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
    if a.discovery_defaults:
        variants["discovery defaults"] = dict(variants["this tree"],
                                              FASTRTPS_DEFAULT_PROFILES_FILE=writer_only_profile())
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
                  f"{r['command exit']:.2f} s, CPU {r['_cpu']:.2f} s "
                  f"(load {os.getloadavg()[0]:.1f})", flush=True)
    for name in variants:
        print(f"\n{name}: tiny experiment (1 episode + 1 evaluation episode of 5 moves), "
              f"seconds from the command (median of {a.repeat})")
        keys = [k for k in runs[name][0] if not k.startswith("_")]
        for key in keys:
            print(f"  {key:<22} {median([r[key] for r in runs[name]]):6.2f}")
        matching = [r["first tick"] - r["all nodes up"] for r in runs[name]]
        print(f"  {'last node up->tick':<22} {median(matching):6.2f}  (discovery and matching; "
              f"each: {', '.join(f'{m:.2f}' for m in matching)})")
        done = [r["command exit"] - r["world done"] for r in runs[name]]
        print(f"  {'teardown (done->exit)':<22} {median(done):6.2f}")
        print(f"  CPU s of the command and all its descendants: "
              f"{median([r['_cpu'] for r in runs[name]]):.2f}"
              + ("" if counted else " (no subreaper: forkserver and nodes not counted)"))
        labels = list(dict.fromkeys(k for r in runs[name] for k in r["_marks"]
                                    if not k.endswith(" [CPU]")))
        if labels:
            print(f"{name}: the processes' own marks (BOXPUSH_STARTUP_TRACE), s from the "
                  f"command / CPU s of that process then, median")

            def at(key):
                return median([r["_marks"][key] for r in runs[name] if key in r["_marks"]])
            for label in sorted(labels, key=at):
                print(f"  {label:<44} {at(label):6.2f} / {at(label + ' [CPU]'):5.2f}")
            kinds = list(dict.fromkeys(k for r in runs[name] for k in r["_cpu_of"]))
            print(f"{name}: CPU s per process at its last mark (median; nodes: per node), "
                  f"and the CPU s of the chain the first tick waits for")
            for kind in kinds:
                print(f"  {kind:<44} "
                      f"{median([r['_cpu_of'][kind] for r in runs[name] if kind in r['_cpu_of']]):6.2f}")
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
        ratio_cpu = [b["_cpu"] / t["_cpu"] for b, t in zip(runs["baseline"], runs["this tree"])]
        print(f"\nbaseline / this tree, per repetition (median): first tick "
              f"{median(ratio):.2f}x, command exit {median(ratio_end):.2f}x, CPU "
              f"{median(ratio_cpu):.2f}x")


if __name__ == "__main__":
    main()
