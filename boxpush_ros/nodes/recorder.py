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
from dataclasses import dataclass

from rclpy.node import Node
from rclpy.task import Future

from ..bag import BagError, BagWriter, get_message_class
from ..team import cdr
from ..team import protocol as P
from . import qos
from .ros_params import NodeParam, read_config
from .runner import spin_node

DESCRIPTION = "Record the boxpush topics of a team run into a rosbag2-compatible MCAP bag."


PARAMETERS = (
    NodeParam("output", "", "bag directory to create (required)"),
    NodeParam("robots", 3, "robots of the team", 1, 3),
    NodeParam("topics", [""], "topics to record (default: every boxpush topic of the team)"),
    NodeParam("compression", "zstd", "MCAP chunk compression: zstd, lz4 or none"),
    NodeParam("chunk_size", 768 * 1024, "MCAP chunk size in bytes (smaller: less lost if the "
              "recorder is killed)", 1024, 64 * 1024 * 1024),
    NodeParam("metadata", "{}", "JSON object stored in the bag's custom_data (e.g. algorithm, "
              "parameters)"),
    NodeParam("exit_when_done", True, "close the bag and exit after the world's 'done' record"),
)


@dataclass(frozen=True)
class RecorderConfig:
    """The recorder's parameters, read once (``PARAMETERS`` documents each)."""
    output: str
    robots: int
    topics: list
    compression: str
    chunk_size: int
    metadata: str
    exit_when_done: bool

    def wanted_topics(self) -> dict:
        """topic -> (type, QoS profile name) of the topics to record."""
        available = P.team_topics(self.robots)
        wanted = [t for t in self.topics if t] or list(available)
        unknown = [t for t in wanted if t not in available]
        if unknown:
            raise ValueError(f"parameter 'topics': not a boxpush topic: {', '.join(unknown)}")
        return {t: available[t] for t in wanted}

    def custom_data(self) -> dict:
        try:
            custom = json.loads(self.metadata)
            if not isinstance(custom, dict):
                raise ValueError
        except ValueError:
            raise ValueError("parameter 'metadata' must be a JSON object") from None
        return {k: v if isinstance(v, str) else json.dumps(v) for k, v in custom.items()}


class RecorderNode(Node):
    def __init__(self, name: str = "recorder", **node_kwargs):
        super().__init__(name, **node_kwargs)
        self.config = cfg = read_config(self, RecorderConfig, PARAMETERS)
        if not cfg.output:
            raise ValueError("parameter 'output' (the bag directory) is required")
        wanted = cfg.wanted_topics()
        self.bag = self._open_bag(cfg)
        self.exit_when_done = cfg.exit_when_done
        self.finished = Future()
        self.count = 0
        self.subs = []
        self.deferred = []
        self._create_subscriptions(wanted)
        self.ready_timer = self.create_timer(0.02, self.subscribe_deferred)
        self.get_logger().info(f"recording {len(wanted)} topics to {cfg.output}")

    @staticmethod
    def _open_bag(cfg) -> BagWriter:
        try:
            return BagWriter(cfg.output, compression=cfg.compression, chunk_size=cfg.chunk_size,
                             custom_data=cfg.custom_data())
        except (BagError, OSError) as e:
            raise ValueError(f"parameter 'output': {e}") from None

    def _create_subscriptions(self, wanted: dict):
        for topic, (type_name, qos_name) in wanted.items():
            profile = getattr(qos, qos_name)
            self.bag.add_topic(topic, type_name, profile)
            if topic == P.EPISODE_TOPIC:
                self.deferred.append((topic, type_name, profile))
            else:
                self._subscribe(topic, type_name, profile)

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
    return spin_node(RecorderNode, argv, "recorder", DESCRIPTION, params=PARAMETERS, finite=False)
