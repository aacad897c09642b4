"""A forger that copies the learners' identities (issue 9 s3; msg_docs/recovery.md,
"Team key").

    python -m boxpush_ros.testing.thief [--robots 3] [--batch] [--tick-ns 100000000]

Another participant in the team's domain, without the team key.  It reads the
identities of robots 0 and 1 from their latched ``progress`` (the identity is on the
wire) and sends well-formed messages that carry them:

* for every step record in which robot 0 acts, robot 0's command (action 1,
  ``push_x_neg``) at once, before the real learner can answer (a batched team: a
  ``cmd_batch`` row for each trial in which robot 0 acts);
* for every real delta of robot 1, robot 1's deltas of its next ten turns (step + 3,
  + 6, ..., + 30, the stamp of that step, the value + 1000), so that the real one, when
  it comes, is a duplicate.

It also replays genuine messages, whose MACs are valid: every step record again 5 ticks
later, and each of robot 0's commands again after its next one.  Without the team key
a world and peers take the forgeries (the results change); with it they drop every one
(``forged``), and the replays as ``stale`` / ``duplicate`` by their step ids.  It prints one line with what it sent and exits 0 at the
world's ``done`` (or when stopped).
"""

from __future__ import annotations

import argparse
import sys
from collections import deque

import numpy as np
import rclpy
from geometry_msgs.msg import TwistStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

from ..nodes import qos
from ..team import cdr
from ..team import protocol as P
from .junk import run_participant

CMD_BATCH = "cmd_batch"
# robot 1's next turns (cooperative: every 3rd step): far enough ahead that a forgery
# arrives before the real delta even when the thief lags a fast (batched) team
AHEAD = tuple(range(3, 31, 3))


class Thief(Node):
    def __init__(self, robots: int, batch: bool, tick_ns: int):
        super().__init__("thief")
        self.robots, self.batch, self.tick_ns = robots, batch, tick_ns
        self.identity = {}          # robot -> the identity copied from its progress
        self.sent = {"cmd": 0, "delta": 0, "replay": 0}
        self.done = False
        for r in (0, 1):
            self.create_subscription(Float64MultiArray, P.robot_topic(r, "progress"),
                                     lambda data, r=r: self.on_progress(r, data),
                                     qos.LATCHED_READER_QOS, raw=True)
        # only the newest step record and delta: a thief that lags behind the team's
        # ticks forges for ticks that are over (a fast batched team outruns this node)
        newest = QoSProfile(depth=1, reliability=qos.STEP_QOS.reliability,
                            durability=qos.STEP_QOS.durability)
        self.create_subscription(Float64MultiArray, P.STEP_TOPIC, self.on_step, newest,
                                 raw=True)
        self.create_subscription(Float64MultiArray, P.robot_topic(1, "q_delta"), self.on_delta,
                                 newest, raw=True)
        self.cmd = self.create_publisher(
            Float64MultiArray if batch else TwistStamped,
            P.robot_topic(0, CMD_BATCH if batch else "cmd"), qos.STEP_QOS)
        self.delta = self.create_publisher(Float64MultiArray, P.robot_topic(1, "q_delta"),
                                           qos.STEP_QOS)
        self.seen_ticks = set()
        self.mine = set()           # what it sent (its own readers get it too)
        # replays of genuine messages (valid MACs): step records 5 ticks old, robot 0's
        # previous command again
        self.step_pub = self.create_publisher(Float64MultiArray, P.STEP_TOPIC, qos.STEP_QOS)
        self.old_steps = deque(maxlen=6)
        self.last_cmd = None
        self.create_subscription(Float64MultiArray if batch else TwistStamped,
                                 P.robot_topic(0, CMD_BATCH if batch else "cmd"), self.on_cmd,
                                 newest, raw=True)

    def on_cmd(self, data):
        if data in self.mine:
            self.mine.discard(data)
            return
        if self.last_cmd is not None:       # the previous genuine command again: stale
            self._publish(self.cmd, self.last_cmd)
            self.sent["replay"] += 1
        self.last_cmd = data

    def _publish(self, pub, data: bytes):
        self.mine.add(data)
        pub.publish(data)

    def on_progress(self, robot, data):
        values = cdr.float64_array_values(data)
        if values and len(values) >= 4 and P.valid_identity(values[0]):
            self.identity[robot] = float(values[0])   # (a batched one: row 0's, the same for all)

    def on_step(self, data):
        values = cdr.float64_array_view(data)
        if values is None or values.size == 0:
            return
        n = len(P.STEP_FIELDS)
        k = _trials_of(data)
        rows = np.asarray(values).reshape(k, -1)[:, :n]
        f = {name: rows[:, i] for i, name in enumerate(P.STEP_FIELDS)}
        self.done = self.done or bool(f["done"].all())
        tick = int(f["tick"][0])
        if tick in self.seen_ticks:
            return                      # (its own replays among them)
        self.seen_ticks.add(tick)
        self.old_steps.append(data)
        if len(self.old_steps) == self.old_steps.maxlen:
            self.step_pub.publish(self.old_steps[0])      # a genuine record 5 ticks old
            self.sent["replay"] += 1
        if 0 not in self.identity:
            return
        acts = (~f["episode_over"].astype(bool)) & (~f["done"].astype(bool)) \
            & ((f["acting_robot"] == P.ALL_ROBOTS) | (f["acting_robot"] == 0))
        if not acts.any():
            return
        if self.batch:
            out = np.column_stack([f["stamp_sec"], f["stamp_nanosec"], f["trial"],
                                   np.where(acts, 1.0, float(P.NO_ACTION))])
            dims = P.batched_layout(P.BATCH_COMMAND_LAYOUT, k)
            self._publish(self.cmd, cdr.Float64ArrayEncoder(dims, out.size).encode(out))
        else:
            cmd = TwistStamped()
            cmd.header.frame_id = P.robot_frame(0)
            cmd.header.stamp.sec, cmd.header.stamp.nanosec = int(f["stamp_sec"][0]), \
                int(f["stamp_nanosec"][0])
            cmd.twist.linear.x = -10.0          # action 1, push_x_neg (step_length 10)
            cmd.twist.linear.z = self.identity[0]
            self._publish(self.cmd, serialize_message(cmd))
        self.sent["cmd"] += 1

    def on_delta(self, data):
        if data in self.mine:
            self.mine.discard(data)
            return
        values = cdr.float64_array_view(data)
        if values is None or 1 not in self.identity:
            return
        n = len(P.DELTA_FIELDS)
        if values.size == 0 or values.size % n:
            return
        rows = np.array(values).reshape(-1, n)
        col = {name: i for i, name in enumerate(P.DELTA_FIELDS)}
        for ahead in AHEAD:
            forged = rows.copy()
            ns = (rows[:, col["stamp_sec"]] * 1e9 + rows[:, col["stamp_nanosec"]]
                  + ahead * self.tick_ns)
            forged[:, col["stamp_sec"]], forged[:, col["stamp_nanosec"]] = np.divmod(ns, 1e9)
            forged[:, col["step"]] += ahead
            forged[:, col["value"]] += 1000.0
            forged[:, col["sender"]] = self.identity[1]
            out = cdr.Float64ArrayEncoder(_layout_of(data), forged.size).encode(forged)
            self._publish(self.delta, out)
            self.sent["delta"] += 1


def _layout_of(data: bytes) -> list:
    """The layout dims of a serialized Float64MultiArray, less a trailing MAC dim."""
    dims = []
    cdr._walk_float64_array(data, dims)
    return [(label.decode(), size, stride) for label, size, stride, _at in dims[:-1]
            if not label.startswith(cdr.MAC_LABEL_BYTES)]


def _trials_of(data: bytes) -> int:
    return P.batch_size(_layout_of(data))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--batch", action="store_true", help="a trial-batched team")
    ap.add_argument("--tick-ns", type=int, default=100_000_000)
    a = ap.parse_args(argv)

    def work(node):
        try:
            while not node.done:
                rclpy.spin_once(node, timeout_sec=0.1)
        finally:        # also when the launcher stops it (SIGINT) before it saw 'done'
            print(f"thief: copied identities {sorted(node.identity)}; sent "
                  f"{node.sent['cmd']} command(s), {node.sent['delta']} delta(s), "
                  f"{node.sent['replay']} replay(s)", flush=True)
    return run_participant(lambda: Thief(a.robots, a.batch, a.tick_ns), work)


if __name__ == "__main__":
    sys.exit(main())
