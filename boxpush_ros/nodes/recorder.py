"""``recorder``: a team run into a rosbag2-compatible bag (metadata.yaml + MCAP).

    ros2 run boxpush_ros recorder --ros-args -p output:=runs/bag1 -p robots:=3

Subscribes with raw (serialized) subscriptions, so the CDR bytes go into the MCAP
file untouched, with the QoS each topic is offered with (transient-local topics are
recorded from their latched value on).  It takes the episode topic last, after every
other subscription sees its publisher: a world_sim waiting for ``observers`` then
starts only when nothing can be missed.  Each message's log and publish time are its
time of receipt (rosbag2 takes the publish time from the sender's timestamp, which
rclpy's EventsExecutor cannot deliver with raw messages; the two differ by the
delivery latency, ~0.1 ms here).  SIGINT/SIGTERM close the bag properly;
after a SIGKILL every chunk written before it still reads back (boxpush_ros.bag).
"""

from __future__ import annotations

import json
import time

from rclpy.node import Node
from rclpy.task import Future

from ..bag import BagError, BagWriter, get_message_class
from ..team import cdr
from ..team import protocol as P
from . import qos
from .ros_params import descriptor
from .runner import spin_node

DESCRIPTION = "Record the boxpush topics of a team run into a rosbag2-compatible MCAP bag."


class RecorderNode(Node):
    def __init__(self, name: str = "recorder", **node_kwargs):
        super().__init__(name, **node_kwargs)
        self.declare_parameter("output", "", descriptor("bag directory to create (required)"))
        self.declare_parameter("robots", 3, descriptor("robots of the team", 1, 3, integer=True))
        self.declare_parameter("topics", [""], descriptor(
            "topics to record (default: every boxpush topic of the team)"))
        self.declare_parameter("compression", "zstd", descriptor("MCAP chunk compression: "
                                                                 "zstd, lz4 or none"))
        self.declare_parameter("chunk_size", 768 * 1024, descriptor(
            "MCAP chunk size in bytes (smaller: less lost if the recorder is killed)",
            1024, 64 * 1024 * 1024, integer=True))
        self.declare_parameter("metadata", "{}", descriptor(
            "JSON object stored in the bag's custom_data (e.g. algorithm, parameters)"))
        self.declare_parameter("exit_when_done", True, descriptor(
            "close the bag and exit after the world's 'done' record"))
        output = self.get_parameter("output").value
        if not output:
            raise ValueError("parameter 'output' (the bag directory) is required")
        available = P.team_topics(self.get_parameter("robots").value)
        wanted = [t for t in self.get_parameter("topics").value if t] or list(available)
        unknown = [t for t in wanted if t not in available]
        if unknown:
            raise ValueError(f"parameter 'topics': not a boxpush topic: {', '.join(unknown)}")
        try:
            custom = json.loads(self.get_parameter("metadata").value)
            if not isinstance(custom, dict):
                raise ValueError
        except ValueError:
            raise ValueError("parameter 'metadata' must be a JSON object") from None
        try:
            self.bag = BagWriter(output, compression=self.get_parameter("compression").value,
                                 chunk_size=self.get_parameter("chunk_size").value,
                                 custom_data={k: v if isinstance(v, str) else json.dumps(v)
                                              for k, v in custom.items()})
        except (BagError, OSError) as e:
            raise ValueError(f"parameter 'output': {e}") from None
        self.exit_when_done = self.get_parameter("exit_when_done").value
        self.finished = Future()
        self.count = 0
        self.subs = []
        self.deferred = []
        for topic in wanted:
            type_name, qos_name = available[topic]
            profile = getattr(qos, qos_name)
            self.bag.add_topic(topic, type_name, profile)
            if topic == P.EPISODE_TOPIC:
                self.deferred.append((topic, type_name, profile))
            else:
                self._subscribe(topic, type_name, profile)
        self.ready_timer = self.create_timer(0.02, self.subscribe_deferred)
        self.get_logger().info(f"recording {len(wanted)} topics to {output}")

    def _subscribe(self, topic, type_name, profile):
        record = self.on_step if topic == P.STEP_TOPIC else self.record(topic)
        self.subs.append((topic, self.create_subscription(
            get_message_class(type_name), topic, record, profile, raw=True)))

    def subscribe_deferred(self):
        """Take the episode topic once every world/learner topic has its publisher."""
        world_and_learners = [s for t, s in self.subs if not t.endswith("/ready")]
        if all(s.get_publisher_count() >= 1 for s in world_and_learners):
            for args in self.deferred:
                self._subscribe(*args)
            self.deferred = []
            self.ready_timer.cancel()

    # One-argument callbacks: rclpy's EventsExecutor fails on raw subscriptions whose
    # callback also takes the message info ("SystemError: null argument to internal
    # routine"), so log and publish time are both the time of receipt, time.time_ns().
    def record(self, topic):
        def write(data):
            now = time.time_ns()
            self.bag.write(topic, data, now, now)
            self.count += 1
        return write

    def on_step(self, data):
        now = time.time_ns()
        self.bag.write(P.STEP_TOPIC, data, now, now)
        self.count += 1
        # 'done' is field 12 of the step record; peek without deserializing the message
        if self.exit_when_done and _step_done(data) and not self.finished.done():
            # the learners' last snapshots may still be in flight: take them in first
            self.create_timer(1.0, lambda: self.finished.done() or self.finished.set_result(0))

    def destroy_node(self):
        self.bag.close()  # idempotent; writes the MCAP summary and metadata.yaml
        self.get_logger().info(f"closed bag: {self.count} messages")
        super().destroy_node()


def recorder_factory(values: dict):
    """A RecorderNode maker for ``run_team_in_process(extra_nodes=...)``."""
    def make(context):
        from rclpy.parameter import Parameter
        return RecorderNode(context=context,
                            parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
    return make


_DONE = P.STEP_FIELDS.index("done")


def _step_done(data: bytes) -> bool:
    """The step record's 'done' field, read from the CDR bytes (no deserialisation)."""
    values = cdr.float64_array_values(data)
    return values is not None and len(values) > _DONE and values[_DONE] == 1.0


def main(argv=None) -> int:
    # Ctrl-C / SIGTERM is the recorder's normal stop (as ros2 bag record): exit 0
    return spin_node(RecorderNode, argv, "recorder", DESCRIPTION, finite=False)
