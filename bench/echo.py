"""A bare lockstep echo: one node publishes a tick, N nodes answer it, repeat.

The reference the team system is compared with (same executor, same process layout):
    python bench/echo.py leader --responders 3 --steps 5000 [--raw]
    python bench/echo.py responder --index 0 [--raw]    (one process per responder)

By default each side builds and reads rclpy message objects.  With ``--raw`` both sides
use raw subscriptions and publish serialized bytes (boxpush_ros.team.cdr), the technique
the team's nodes use: the fastest this layout gets in Python.
"""

from __future__ import annotations

import argparse
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

sys.path.insert(0, __file__.rsplit("/bench/", 1)[0])
from boxpush_ros.nodes.runner import make_executor  # noqa: E402
from boxpush_ros.team import cdr  # noqa: E402

QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


# payload sizes (values): a step record and a command of a K = 1 team by default;
# --ping-size/--pong-size carry a trial-batched team's (bench/bench_batch.py)
SIZES = {"ping": 13, "pong": 6}
PING = cdr.Float64ArrayEncoder([], SIZES["ping"])
PONG = cdr.Float64ArrayEncoder([], SIZES["pong"])


def set_sizes(ping: int, pong: int):
    global PING, PONG
    SIZES.update(ping=ping, pong=pong)
    PING, PONG = cdr.Float64ArrayEncoder([], ping), cdr.Float64ArrayEncoder([], pong)


class Leader(Node):
    def __init__(self, responders, steps, raw=False, **kw):
        super().__init__("echo_leader", **kw)
        self.n, self.steps, self.tick, self.got, self.raw = responders, steps, 0, set(), raw
        self.pub = self.create_publisher(Float64MultiArray, "/echo/ping", QOS)
        self.subs = [self.create_subscription(Float64MultiArray, f"/echo/pong_{i}",
                                              lambda m, i=i: self.on_pong(i, m), QOS, raw=raw)
                     for i in range(responders)]
        self.t0 = None
        self.done = rclpy.task.Future()
        self.timer = self.create_timer(0.05, self.try_start)

    def try_start(self):
        if self.pub.get_subscription_count() >= self.n and all(s.get_publisher_count() for s in self.subs):
            self.timer.cancel()
            time.sleep(0.5)  # let the responders' side finish matching too
            self.t0 = time.perf_counter()
            self.send()

    def send(self):
        self.got = set()
        values = [float(self.tick)] * SIZES["ping"]
        self.pub.publish(PING.encode(values) if self.raw else Float64MultiArray(data=values))

    def on_pong(self, i, msg):
        data = cdr.float64_array_values(msg) if self.raw else msg.data
        if data[0] != self.tick:
            return
        self.got.add(i)
        if len(self.got) == self.n:
            self.tick += 1
            if self.tick >= self.steps:
                self.rate = self.steps / (time.perf_counter() - self.t0)
                self.done.set_result(True)
            else:
                self.send()


class Responder(Node):
    def __init__(self, index, raw=False, **kw):
        super().__init__(f"echo_responder_{index}", **kw)
        self.pub = self.create_publisher(Float64MultiArray, f"/echo/pong_{index}", QOS)
        self.create_subscription(Float64MultiArray, "/echo/ping",
                                 self.on_raw_ping if raw else self.on_ping, QOS, raw=raw)

    def on_ping(self, msg):
        self.pub.publish(Float64MultiArray(data=list(msg.data[:SIZES["pong"]])))

    def on_raw_ping(self, data):
        self.pub.publish(PONG.encode(cdr.float64_array_values(data)[:SIZES["pong"]]))


def spin_until(ex, future, timeout):
    end = time.monotonic() + timeout
    while not future.done() and time.monotonic() < end:
        ex.spin_until_future_complete(future, timeout_sec=0.5)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("role", choices=("leader", "responder", "inprocess"))
    ap.add_argument("--responders", type=int, default=3)
    ap.add_argument("--index", type=int, default=0)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--executor", default="events")
    ap.add_argument("--raw", action="store_true", help="raw subscriptions, serialized bytes")
    ap.add_argument("--ping-size", type=int, default=13, help="values per ping (default 13)")
    ap.add_argument("--pong-size", type=int, default=6, help="values per pong, <= ping size")
    a = ap.parse_args()
    if not 1 <= a.pong_size <= a.ping_size:
        ap.error("--pong-size must be in 1..--ping-size")
    set_sizes(a.ping_size, a.pong_size)
    rclpy.init()
    ex = make_executor(a.executor)
    if a.role == "responder":
        ex.add_node(Responder(a.index, a.raw))
        try:
            while rclpy.ok():
                ex.spin_once(timeout_sec=0.5)
        except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
            pass
        return
    leader = Leader(a.responders, a.steps, a.raw)
    ex.add_node(leader)
    if a.role == "inprocess":
        for i in range(a.responders):
            ex.add_node(Responder(i, a.raw))
    spin_until(ex, leader.done, 300)
    print(f"echo {a.role} {a.executor}{' raw' if a.raw else ''}: {getattr(leader, 'rate', float('nan')):.0f} steps/s")


if __name__ == "__main__":
    main()
