"""Reading one whole recorded team run: BagReader against rosbags and mcap's reader.

The reasons for boxpush_ros.bag's own reader (bag/reader.py) are recovery and speed; this
measures the speed.  It records one cooperative run with the paper's protocol (80
episodes, cap 2000, trial 0 of seed 0) through the transport-free team
(``boxpush_ros.testing.team_bag.record_team_bag``: every topic the nodes publish, the
bytes world_sim's own recording writes), then reads every message's bytes, in log-time
order, with each reader (best of ``--repeat``, wall and CPU time: CPU time is what
load on a shared machine changes least).  All three yield the same messages
(test_bag_io.test_reason_speed_compares_like_for_like).

    source scripts/env.sh && python bench/bench_bag_readers.py            # ~30 s to build
    python bench/bench_bag_readers.py --bag runs/coop_bag                # build once, reuse
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench_bag_read import bench_bag  # noqa: E402  (bench/ is on the path: the script's dir)

from boxpush_ros.bag import BagReader  # noqa: E402
from boxpush_ros.core.params import ModelParams  # noqa: E402


def read_boxpush(bag):
    with BagReader(bag) as r:
        return sum(len(m.data) for m in r.messages())


def read_rosbags(bag):
    from rosbags.rosbag2 import Reader
    with Reader(bag) as r:
        return sum(len(raw) for _c, _t, raw in r.messages())


def read_mcap(bag):
    from mcap.reader import make_reader
    total = 0
    for name in sorted(os.listdir(bag)):
        if name.endswith(".mcap"):
            with open(os.path.join(bag, name), "rb") as f:
                total += sum(len(m.data) for _s, _c, m in
                             make_reader(f).iter_messages(log_time_order=True))
    return total


READERS = {"boxpush_ros.bag.BagReader": read_boxpush, "rosbags.rosbag2.Reader": read_rosbags,
           "mcap.reader (make_reader)": read_mcap}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algorithm", default="cooperative")
    ap.add_argument("--bag", help="bag directory (reused if it exists)")
    ap.add_argument("--keep", action="store_true", help="keep the bag")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    bag, tmp = bench_bag(args.bag, args.algorithm, ModelParams(), trials=1)
    size = sum(os.path.getsize(os.path.join(bag, f)) for f in os.listdir(bag))
    with BagReader(bag) as r:
        n = r.message_count
    print(f"bag: {size / 1e6:.1f} MB, {n} messages ({args.algorithm}, paper protocol)")
    sizes = set()
    for name, read in READERS.items():
        best = cpu = float("inf")
        for _ in range(args.repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            sizes.add(read(bag))
            best = min(best, time.perf_counter() - t0)
            cpu = min(cpu, time.process_time() - c0)
        print(f"{name:28s} {best:6.2f} s wall, {cpu:6.2f} s CPU (best of {args.repeat}), "
              f"{n / cpu / 1e3:6.0f} k msg/s of CPU")
    if len(sizes) != 1:
        print(f"readers disagree on the bytes read: {sorted(sizes)}")
        return 1
    if tmp and not args.keep:
        shutil.rmtree(tmp)
    elif tmp:
        print(f"bag kept in {bag}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
