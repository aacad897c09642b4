"""How fast ``analysis.bagdata.load_bag`` reads a recorded team run.

Builds a bag of ``--steps`` step records (default 100 000) by running the transport-free
team (``boxpush_ros.testing.team_bag.record_team_bag``: every topic the nodes publish -- step,
box_pose, scan, cmd, q_delta, q_table snapshots, scene, clock), then times ``load_bag``
(best of ``--repeat``) and, for comparison, decoding every step record with rclpy.

    source scripts/env.sh && python bench/bench_bag_read.py            # ~1 min to build
    python bench/bench_bag_read.py --bag /tmp/bench_bag --keep         # reuse the bag

Target: <= 5 s for 100 000 steps.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from boxpush_ros.analysis.bagdata import load_bag  # noqa: E402
from boxpush_ros.testing.team_bag import record_team_bag  # noqa: E402
from boxpush_ros.bag import BagReader, deserialize  # noqa: E402
from boxpush_ros.core.params import ModelParams  # noqa: E402
from boxpush_ros.team import protocol as P  # noqa: E402


def bench_bag(bag, algorithm, params, **record_kwargs):
    """(bag directory, temporary directory or None): ``bag`` if it exists, else a team run
    recorded there (or in a new temporary directory when ``bag`` is None)."""
    tmp = None
    if bag is None:
        tmp = tempfile.mkdtemp(prefix="bench_bag_")
        bag = os.path.join(tmp, algorithm)
    if not os.path.exists(bag):
        t0 = time.perf_counter()
        record_team_bag(bag, params, algorithm, **record_kwargs)
        print(f"built {bag} in {time.perf_counter() - t0:.1f} s")
    return bag, tmp


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--algorithm", default="cooperative")
    ap.add_argument("--bag", help="bag directory (reused if it exists)")
    ap.add_argument("--keep", action="store_true", help="keep the bag")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    bag, tmp = bench_bag(args.bag, args.algorithm, ModelParams(episodes=1000, max_iterations=2000),
                         trials=1000, max_ticks=args.steps)
    size = sum(os.path.getsize(os.path.join(bag, f)) for f in os.listdir(bag))
    with BagReader(bag) as r:
        counts = {t.name: t.count for t in r.topics}
    print(f"bag: {size / 1e6:.1f} MB, {sum(counts.values())} messages, "
          f"{counts.get(P.STEP_TOPIC, 0)} step records, "
          f"{sum(c for n, c in counts.items() if n.endswith('/q_table'))} Q-table snapshots")

    best = float("inf")
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        run = load_bag(bag)
        best = min(best, time.perf_counter() - t0)
    n_poses = sum(len(p) for p in run.paths.values())
    print(f"load_bag: {best:.2f} s (best of {args.repeat}) -> {run.n_steps} steps, "
          f"{len(run.table['episode'])} episodes, {len(run.paths)} paths ({n_poses} poses), "
          f"{len(run.q_tables)} Q-tables; {run.n_steps / best / 1e3:.0f} k steps/s")

    t0 = time.perf_counter()
    with BagReader(bag) as r:
        blobs = [d for _t, _ty, d, _ns in r.messages([P.STEP_TOPIC])]
    t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    for b in blobs:
        np.asarray(deserialize("std_msgs/msg/Float64MultiArray", b).data)
    t_rclpy = time.perf_counter() - t0
    print(f"for comparison: reading the step topic alone {t_read:.2f} s; rclpy deserialize of "
          f"every step record {t_rclpy:.2f} s ({t_rclpy / max(len(blobs), 1) * 1e6:.1f} us each)")
    ok = best <= 5.0 * args.steps / 100_000
    print(f"target <= {5.0 * args.steps / 100_000:.1f} s: {'met' if ok else 'MISSED'}")
    if tmp and not args.keep:
        shutil.rmtree(tmp)
    elif tmp:
        print(f"bag kept in {bag}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
