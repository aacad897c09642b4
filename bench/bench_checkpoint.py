"""Benchmark (not a test): what the batched learners' checkpoint journals write.

    .venv/bin/python bench/bench_checkpoint.py [--trials 30] [--episodes 80]
        [--max-iterations 2000] [--algorithm cooperative] [--ros]

Runs a trial-batched team in memory (team/batch.py BatchLoopback, the learners' compiled
kernels, no DDS) with every learner keeping its checkpoint journal as the node does
(team/batch_checkpoint.py: each snapshot submitted to the journal's thread, the thread
waited for before each command), and prints per learner: snapshots written, bytes
written (records and fresh copies), the file's size at the end, what whole tables would
have taken (384 KiB per snapshot), the lockstep's waits for the thread, and the thread's
CPU time (time.thread_time around each write).  In memory the next record is processed
at once (no DDS round trip for the thread to write in), so the waits are an upper bound.

``--ros``: the same team over ROS 2 instead (run_team_processes, separate processes, a
log folder): each learner's own line at its end (``checkpoint journal: ... wait(s) of
the lockstep for it``), as the node counts them.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from boxpush_ros.core.params import ModelParams  # noqa: E402
from boxpush_ros.team import batch_checkpoint as BC  # noqa: E402
from boxpush_ros.team.batch import BatchLoopback  # noqa: E402


class JournalLoopback(BatchLoopback):
    folder = None

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.journals = [BC.CheckpointJournal(os.path.join(self.folder, f"robot_{i}.journal"),
                                              self.world.k, i)
                         for i in range(len(self.learners))]

    def on_snapshot(self, robot, snapshot):
        super().on_snapshot(robot, snapshot)
        self.journals[robot].submit(snapshot.header, snapshot.tables[0])

    def on_command(self, robot, rows):
        self.journals[robot].wait()
        super().on_command(robot, rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--episodes", type=int, default=80)
    ap.add_argument("--max-iterations", type=int, default=2000)
    ap.add_argument("--algorithm", default="cooperative")
    ap.add_argument("--ros", action="store_true", help="over ROS 2, separate processes")
    a = ap.parse_args()
    params = ModelParams().with_overrides({"episodes": str(a.episodes),
                                           "max_iterations": str(a.max_iterations)})
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; {a.algorithm}, "
          f"K = {a.trials}, {a.episodes} episodes (+ evaluation) x <= {a.max_iterations}")
    if a.ros:
        import glob
        from boxpush_ros.nodes.launch import run_team_processes
        with tempfile.TemporaryDirectory(prefix="bench_ckpt_logs_") as logs:
            t0 = time.monotonic()
            run = run_team_processes(params, a.algorithm, trials=a.trials, timeout=3600,
                                     batch=True, log_dir=logs)
            moves = sum(int(e["iterations"]) for e in run.episodes)
            for path in sorted(glob.glob(os.path.join(logs, "batch_learner_*.log"))):
                for line in open(path):
                    if "checkpoint journal:" in line:
                        said = line.split("checkpoint journal:")[1].strip()
                        print(f"{os.path.basename(path)}: {said}")
            print(f"{moves} box moves, {run.steady_rate:,.0f} moves/s once running, "
                  f"{time.monotonic() - t0:.1f} s (load {os.getloadavg()[0]:.1f})")
        return
    with tempfile.TemporaryDirectory(prefix="bench_ckpt_") as folder:
        JournalLoopback.folder = folder
        team = JournalLoopback(params, a.algorithm, a.trials)
        t0 = time.monotonic()
        team.run()
        wall = time.monotonic() - t0
        moves = sum(e["iterations"] for e in team.episodes)
        for i, j in enumerate(team.journals):
            size = os.path.getsize(j.path)
            j.close()
            whole = j.records * BC.CELLS * 8
            print(f"robot {i}: {j.records} snapshots, {j.bytes_written / 1e6:.2f} MB written "
                  f"({j.compactions} fresh copies; file {size / 1e6:.2f} MB at the end), "
                  f"whole tables {whole / 1e6:.0f} MB ({whole / j.bytes_written:.0f}x); "
                  f"{j.bytes_written / j.records / 1e3:.1f} kB per snapshot; lockstep "
                  f"waited {j.waits} times, {j.wait_s * 1e3:.1f} ms in all; the thread's CPU "
                  f"{j.cpu_s:.2f} s")
        print(f"{moves} box moves in {wall:.1f} s (in memory)")


if __name__ == "__main__":
    main()
