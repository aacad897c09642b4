"""Benchmark (not a test): what /tf costs a recording world per tick.

    .venv/bin/python bench/bench_tf.py [--n 100000] [--repeat 3]

Times, per message, building the transforms world -> box -> robot_0..2 of a tick
(team/frames.py) and their TFMessage bytes (team/cdr.py), a PoseStamped encode for
comparison, and BagWriter.write of the TFMessage; prints the best of the repetitions.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from boxpush_ros.bag import BagWriter  # noqa: E402
from boxpush_ros.nodes import qos  # noqa: E402
from boxpush_ros.team import frames  # noqa: E402
from boxpush_ros.team.cdr import PoseStampedEncoder, TFMessageEncoder  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100000)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    tf = TFMessageEncoder(frames.frame_pairs(3))
    pose = PoseStampedEncoder("world")
    contacts = [(-60.0, 0.0), (0.0, -40.0), (0.0, 40.0)]
    best = {}
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        for k in range(a.n):
            data = tf.encode(k, 0, frames.frame_transforms((1.0, 2.0, 0.1, 0.99), contacts))
        t1 = time.perf_counter()
        for k in range(a.n):
            pose.encode(k, 0, 1.0, 2.0, 0.1, 0.99)
        t2 = time.perf_counter()
        with tempfile.TemporaryDirectory() as d:
            bag = BagWriter(os.path.join(d, "bag"))
            bag.add_topic("/tf", "tf2_msgs/msg/TFMessage", qos.STEP_QOS)
            t3 = time.perf_counter()
            for k in range(a.n):
                bag.write("/tf", data, k, k)
            t4 = time.perf_counter()
            bag.close()
        for name, dt in (("transforms + TFMessage bytes", t1 - t0), ("PoseStamped bytes", t2 - t1),
                         ("BagWriter.write of the TFMessage", t4 - t3)):
            best[name] = min(best.get(name, float("inf")), dt / a.n * 1e6)
    print(f"{len(data)}-byte TFMessage (4 transforms), best of {a.repeat} x {a.n}:")
    for name, us in best.items():
        print(f"  {name:34s} {us:6.2f} us")


if __name__ == "__main__":
    main()
