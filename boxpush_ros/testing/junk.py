"""A junk burst on every team topic (issue 9 s3; msg_docs/recovery.md, "Junk traffic").

    python -m boxpush_ros.testing.junk [--robots 3] [--rate 1000] [--seconds 10]

Another participant in the team's ROS domain: once the run is under way (a step record
of tick >= ``--after-tick`` seen), it publishes ``--rate`` messages per second on every
topic of the team for ``--seconds``, cycling through malformed payloads (bytes that are
no CDR message of the type, records of the wrong length, NaN, bad snapshot headers) and
well-formed but foreign ones (commands and deltas with an identity that is not the
robot's learner's, ready and progress records with an invalid identity or another
robot's frame, copies of step records the world published ticks ago).  It prints one
line with what it sent and exits 0 (or at the world's ``done``).
"""

from __future__ import annotations

import argparse
import random
import sys
import time

import rclpy
from geometry_msgs.msg import TwistStamped
from rclpy.node import Node
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, Header, String

from ..nodes import qos
from ..nodes.discovery import apply_discovery_defaults
from ..team import cdr
from ..team import protocol as P

# the topics of a team (type, QoS of the real writers), per robot and team-wide
ROBOT_TOPICS = (("cmd", TwistStamped, "STEP_QOS"), ("q_delta", Float64MultiArray, "STEP_QOS"),
                ("ready", Header, "LATCHED_QOS"), ("progress", Float64MultiArray, "LATCHED_QOS"),
                ("restore", Float64MultiArray, "RESTORE_QOS"),
                ("q_table", Float64MultiArray, "LATCHED_QOS"))
POOL = 40          # payloads per topic, made again every 0.25 s
TEAM_TOPICS = ((P.STEP_TOPIC, Float64MultiArray, "STEP_QOS"),
               (P.EPISODE_TOPIC, Float64MultiArray, "EPISODE_QOS"),
               (P.STATUS_TOPIC, String, "LATCHED_QOS"))


def _array(values, label="junk") -> bytes:
    return cdr.Float64ArrayEncoder([(label, len(values), len(values))], len(values)).encode(values)


class Junk(Node):
    def __init__(self, robots: int, seed: int):
        super().__init__("junk")
        self.rng = random.Random(seed)
        self.robots = robots
        self.pubs = []          # (topic, leaf or None, robot or None, publisher)
        for topic, typ, q in TEAM_TOPICS:
            pub = self.create_publisher(typ, topic, getattr(qos, q))
            self.pubs.append((topic, None, None, pub))
        for i in range(robots):
            for leaf, typ, q in ROBOT_TOPICS:
                topic = P.robot_topic(i, leaf)
                pub = self.create_publisher(typ, topic, getattr(qos, q))
                self.pubs.append((topic, leaf, i, pub))
        self.steps = []         # raw step records seen (stale copies to send)
        self.last = None        # fields of the newest step record
        self.done = False
        self.create_subscription(Float64MultiArray, P.STEP_TOPIC, self.on_step, qos.STEP_QOS,
                                 raw=True)
        self.identity = P.new_identity()
        self.sent = {topic: 0 for topic, *_ in self.pubs}
        self.kinds = {}

    def on_step(self, data: bytes):
        values = cdr.float64_array_values(data)
        if values is None or len(values) != P.step_length(self.robots) \
                or any(v != v for v in values):
            return              # our own junk
        f = dict(zip(P.STEP_FIELDS, values))
        if self.last is not None and f["tick"] <= self.last["tick"]:
            return              # a stale copy (ours) or a re-send
        self.last = f
        self.steps.append(data)
        del self.steps[:-50]
        self.done = self.done or f["done"] == 1.0

    # --- payloads -------------------------------------------------------------------
    def garbage(self) -> bytes:
        return self.rng.randbytes(self.rng.randrange(0, 64))

    def malformed_array(self) -> bytes:
        n = self.rng.choice([0, 1, 3, 12, 16, 40, 42, 5 + 6])
        values = [self.rng.uniform(-1e6, 1e6) for _ in range(n)]
        if values and self.rng.random() < 0.3:
            values[self.rng.randrange(n)] = float("nan")
        return _array(values)

    def foreign(self, topic, leaf, robot):
        """A well-formed message that is not the team's (None: this topic has none)."""
        f, rng = self.last, self.rng
        if leaf is None and topic == P.STEP_TOPIC:
            return self.steps[rng.randrange(max(len(self.steps) - 5, 1))] \
                if len(self.steps) > 5 else None      # a copy of a step >= 5 ticks old
        if leaf == "cmd":
            msg = TwistStamped()
            msg.header.frame_id = P.robot_frame(robot if rng.random() < 0.8 else robot + 1)
            msg.header.stamp.sec, msg.header.stamp.nanosec = int(f["stamp_sec"]), \
                int(f["stamp_nanosec"])
            msg.twist.linear.x = -10.0
            msg.twist.linear.z = float(self.identity)
            return serialize_message(msg)
        if leaf == "q_delta":
            values = {k: 0.0 for k in P.DELTA_FIELDS}
            values.update(stamp_sec=f["stamp_sec"], stamp_nanosec=f["stamp_nanosec"],
                          trial=f["trial"], episode=f["episode"],
                          step=f["step"] + rng.randrange(0, 6), robot=robot,
                          state=rng.randrange(P.N_STATES), action=rng.randrange(P.N_ACTIONS),
                          next_state=rng.randrange(P.N_STATES), value=rng.uniform(-1e3, 1e3),
                          reward=-1.0, sender=float(self.identity))
            return cdr.Float64ArrayEncoder(P.DELTA_LAYOUT, len(P.DELTA_FIELDS)).encode(
                P.pack(P.DELTA_FIELDS, values))
        if leaf == "ready":
            msg = Header()
            if rng.random() < 0.5:       # an invalid identity
                msg.frame_id = P.robot_frame(robot)
                msg.stamp.sec = 0
            else:                        # another robot's frame
                msg.frame_id = P.robot_frame(robot + self.robots)
                msg.stamp.sec, msg.stamp.nanosec = P.split_stamp(self.identity)
            return serialize_message(msg)
        if leaf == "progress":          # an invalid identity
            bad = rng.choice([0.0, -5.0, 0.5, float(P.IDENTITY_LIMIT)])
            return _array([bad, f["trial"], f["episode"], f["tick"]],
                          ",".join(P.PROGRESS_FIELDS))
        if leaf in ("q_table", "restore"):   # a header that is no snapshot's
            return _array([f["trial"], f["episode"], robot, 0.0, rng.choice([0.0, 2.0, 1.5])]
                          + [0.0] * rng.randrange(0, 20))
        if topic == P.STATUS_TOPIC:
            return serialize_message(String(data=rng.choice(["{", "[]", '{"node": 3}', "junk"])))
        return None

    def payload(self, topic, leaf, robot) -> tuple:
        kind = self.rng.choice(("garbage", "array", "foreign", "foreign"))
        data = self.foreign(topic, leaf, robot) if kind == "foreign" else None
        if data is None:
            kind = "garbage" if kind == "garbage" else "array"
            data = self.garbage() if kind == "garbage" else self.malformed_array()
        return kind, data

    def refill(self):
        """A pool of payloads per topic (making each one costs more than sending it),
        made again as the run goes on (the foreign ones follow the newest step)."""
        self.pool = {topic: [self.payload(topic, leaf, robot) for _ in range(POOL)]
                     for topic, leaf, robot, _ in self.pubs}
        self.pool_time = time.monotonic()

    def burst(self, rate: float, seconds: float):
        t0 = time.monotonic()
        total = int(rate * seconds)
        self.refill()
        while not self.done:
            if time.monotonic() >= self.pool_time + 0.25:
                self.refill()
            elapsed = time.monotonic() - t0
            due = min(total, int(rate * elapsed) + 1)
            behind = False
            for topic, leaf, robot, pub in self.pubs:
                pool = self.pool[topic]
                for _ in range(min(due - self.sent[topic], 20)):
                    kind, data = pool[self.sent[topic] % POOL]
                    pub.publish(data)
                    self.sent[topic] += 1
                    self.kinds[kind] = self.kinds.get(kind, 0) + 1
                behind = behind or self.sent[topic] < due
            if all(n >= total for n in self.sent.values()):
                break
            rclpy.spin_once(self, timeout_sec=0 if behind else 0.002)
        return time.monotonic() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--rate", type=float, default=1000.0, help="messages/s per topic")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--after-tick", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)

    def work(node):
        while node.last is None or node.last["tick"] < a.after_tick:
            rclpy.spin_once(node, timeout_sec=0.1)
        tick = node.last["tick"]
        took = node.burst(a.rate, a.seconds)
        n = min(node.sent.values())
        print(f"junk: from tick {tick:.0f}, {n} to {max(node.sent.values())} messages on each of "
              f"{len(node.sent)} topics in {took:.1f} s ({n / max(took, 1e-9):.0f}/s per topic; "
              f"{dict(sorted(node.kinds.items()))}){' (the world was done)' if node.done else ''}",
              flush=True)
    return run_participant(lambda: Junk(a.robots, a.seed), work)


def run_participant(make, work) -> int:
    """Another participant's process (junk, thief): rclpy up with the nodes' discovery
    defaults, ``work(make())``, exit 0 (also on Ctrl-C / the launcher's SIGINT)."""
    apply_discovery_defaults(__import__("os").environ)
    rclpy.init()
    node = make()
    try:
        work(node)
    except KeyboardInterrupt:
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
