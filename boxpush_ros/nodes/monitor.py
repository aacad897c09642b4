"""TeamMonitor: collects a team run's episode summaries and final Q-tables.

``experiment`` and the integration tests use it to turn a ROS 2 run into the same
episode table as the headless ``train``.
"""

from __future__ import annotations

import time

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String

from ..team import cdr
from ..team import integrity
from ..team import protocol as P
from . import qos
from .status import parse_status


class TeamMonitor(Node):
    def __init__(self, n_robots: int, expected_episodes: int, progress=None, algorithm="",
                 key: bytes | None = None, **node_kwargs):
        # one name per team: an experiment runs its teams side by side in one process,
        # and rcl's rosout logging keys its publisher by node name
        super().__init__(f"team_monitor_{algorithm}" if algorithm else "team_monitor",
                         **node_kwargs)
        self.expected = expected_episodes
        self.progress = progress    # progress(episodes received, expected) or None
        self.episodes = []
        self.arrivals = []      # time.monotonic() of each summary: steady-state step rates
        self.tables = {}
        self.table_counts = {i: 0 for i in range(n_robots)}   # snapshots received per robot
        self.dropped = 0
        self.key = key          # the team key: summaries and snapshots without its MAC dropped
        self.forged = 0         # ... and counted here
        self.status = {}        # node name -> (dropped-message counts, final) from /boxpush/status
        self.create_subscription(String, P.STATUS_TOPIC, self.on_status, qos.LATCHED_READER_QOS)
        self.replayed = 0       # summaries that superseded an earlier one (recovery)
        self._index = {}        # (trial, episode) -> position in episodes
        self.create_subscription(Float64MultiArray, P.EPISODE_TOPIC, self.on_episode,
                                 qos.EPISODE_READER_QOS, raw=True)
        for i in range(n_robots):
            # a deep history (the writers keep 1): every episode's snapshot is counted.
            # Raw: rclpy's conversion of a snapshot's 49,158 values costs ~1.3 ms, a
            # view of the bytes ~0.07 ms (a batched team sends K per episode and robot)
            self.create_subscription(Float64MultiArray, P.robot_topic(i, "q_table"),
                                     lambda data, i=i: self.on_table(i, data),
                                     qos.LATCHED_READER_QOS, raw=True)

    def _refused(self, topic, data) -> bool:
        bad = integrity.check_array(self.key, topic, data)
        if bad == integrity.FORGED:
            self.forged += 1
        elif bad:
            self.dropped += 1
        return bool(bad)

    def on_episode(self, data: bytes):
        if self._refused(P.EPISODE_TOPIC, data):
            return
        try:
            values = cdr.float64_array_values(data)
            if values is None:
                raise P.MessageError("not a Float64MultiArray")
            summary = P.unpack(P.EPISODE_FIELDS, values, "episode")
        except P.MessageError:
            self.dropped += 1
            return
        key = (summary["trial"], summary["episode"])
        if key in self._index:          # replayed after a restart: the last complete
            self.episodes[self._index[key]] = summary   # version counts
            self.replayed += 1
            return
        self._index[key] = len(self.episodes)
        self.episodes.append(summary)
        self.arrivals.append(time.monotonic())
        if self.progress is not None:
            self.progress(len(self.episodes), self.expected)

    def on_table(self, robot, data: bytes):
        if self._refused(P.robot_topic(robot, "q_table"), data):
            return
        values = cdr.float64_array_view(data)     # read-only, a view of the bytes
        try:
            if values is None:
                raise P.MessageError("not a Float64MultiArray")
            header, tables = P.unpack_snapshot(values)
        except P.MessageError:
            self.dropped += 1
            return
        self.tables[robot] = (header, tables[0])
        self.table_counts[robot] += 1

    def on_status(self, msg):
        got = parse_status(msg.data)
        if got is None:
            self.dropped += 1
            return
        node, counts, final = got
        self.status[node] = (counts, final)

    def dropped_counts(self) -> dict:
        """node -> its latest dropped-message counts (the monitor's own ``forged``
        summaries and snapshots as ``team_monitor``)."""
        out = {node: counts for node, (counts, _final) in sorted(self.status.items())}
        if self.forged:
            out["team_monitor"] = {"forged": self.forged}
        return out

    def finals(self) -> int:
        return sum(1 for _counts, final in self.status.values() if final)

    def steady_rate(self) -> float:
        """Box moves per second between the first and the last episode end."""
        if len(self.arrivals) < 2:
            return float("nan")
        moves = sum(e["iterations"] for e in self.episodes[1:])
        return moves / max(self.arrivals[-1] - self.arrivals[0], 1e-9)

    @property
    def complete(self) -> bool:
        return len(self.episodes) >= self.expected
