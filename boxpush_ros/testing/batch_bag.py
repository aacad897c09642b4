"""A trial-batched team's bag without DDS: what a recording ``batch_world_sim`` writes.

``record_batch_bag`` runs :class:`boxpush_ros.team.batch.BatchLoopback` (the in-memory
batched team, messages in order) and writes what the batched world node records
(``nodes/batch.py`` ``BatchWorldSimNode``, ``record:=``): the robots' ``ready``, the
batched step records, the episode summaries, each robot's batched commands
(``record_commands``, or K = 1) and deltas (``record_deltas``) and the snapshots ``record_tables`` keeps, each topic's messages the same bytes in the
same order with the same log time (the world's tick times ``tick_ns``).  The MCAP file
itself may chunk differently (over DDS the topics interleave as they arrive).

The report's reading benchmark (``bench/bench_report_bags.py --build``) makes the
default run's bags this way in minutes instead of an hour of ROS 2.
"""

from __future__ import annotations

import numpy as np

from ..bag.writer import BagWriter
from ..core.schedule import n_episodes
from ..team import cdr
from ..team import protocol as P
from ..team.batch import BatchCommand, BatchDelta, BatchLoopback
from ..team.learner import Snapshot

__all__ = ["record_batch_bag"]


def record_batch_bag(path, params, algorithm, trials, base_seed=0, *, metadata="{}",
                     record_tables="last", record_deltas=False, record_commands=False):
    """Run a K = ``trials`` batched team and record it to the bag directory ``path`` as
    the batched world does with ``record:=path record_metadata:=metadata
    record_tables:=... record_deltas:=... record_commands:=...``.  Returns (world,
    learners, {(robot, trial): final table})."""
    from std_msgs.msg import Float64MultiArray  # noqa: F401 - rclpy's types for the bag

    from ..nodes.batch import CMD_LEAF, batch_topics, records_commands
    from ..nodes.recording import open_world_bag

    team = _RecordingBatchTeam(params, algorithm, trials, base_seed, record_tables,
                               record_deltas)
    team.record_commands = records_commands(record_commands, trials)
    team.bag = open_world_bag(_NoNode(), str(path), metadata,
                              batch_topics(team.n, record_deltas, team.record_commands), {},
                              team.write)
    try:
        team.cmd_leaf = CMD_LEAF
        team.announce()
        return team.run()
    finally:
        team.bag.close()


class _NoNode:
    """open_world_bag subscribes on its node only for ``listen`` topics: none here."""

    def create_subscription(self, *a, **k):     # pragma: no cover - never called
        raise AssertionError("no subscriptions without DDS")


class _RecordingBatchTeam(BatchLoopback):
    def __init__(self, params, algorithm, trials, base_seed, record_tables, record_deltas):
        super().__init__(params, algorithm, trials, base_seed)
        self.n = self.world.spec.n_robots
        self.record_tables = record_tables
        self.record_deltas = record_deltas
        self.last_episode = n_episodes(params) - 1
        self.step_encoder = cdr.Float64ArrayEncoder(self.world.layout,
                                                    trials * self.world.row_length)
        n_cmd, n_delta = len(P.BATCH_COMMAND_FIELDS), len(P.DELTA_FIELDS)
        self.cmd_encoder = cdr.Float64ArrayEncoder(
            P.batched_layout(P.BATCH_COMMAND_LAYOUT, trials), trials * n_cmd)
        self.delta_encoder = cdr.Float64ArrayEncoder(
            P.batched_layout(P.DELTA_LAYOUT, trials), trials * n_delta)
        for i, learner in enumerate(self.learners):
            learner.poll = self._recorded_poll(i, learner.poll)

    def write(self, topic, data):
        self.bag.write(topic, data, self.world.tick * self.world.worlds[0].tick_ns,
                       self.world.tick * self.world.worlds[0].tick_ns)

    def announce(self):
        """Each learner's ``ready`` (nodes/handshake.py announce_ready), before the start."""
        from rclpy.serialization import serialize_message
        from std_msgs.msg import Header

        for i, learner in enumerate(self.learners):
            msg = Header(frame_id=P.robot_frame(i))
            msg.stamp.sec, msg.stamp.nanosec = P.split_stamp(learner.identity)
            self.write(P.robot_topic(i, "ready"), serialize_message(msg))

    # -- what the world publishes (BatchWorldSimNode.publish_record / publish_episode)
    def publish_record(self, data):
        self.write(P.STEP_TOPIC, self.step_encoder.encode(np.ravel(data).tolist()))
        super().publish_record(data)

    def publish_episode(self, summary):
        from rclpy.serialization import serialize_message

        from ..nodes.world_sim import labelled_array

        self.write(P.EPISODE_TOPIC, serialize_message(labelled_array(
            ",".join(P.EPISODE_FIELDS), P.pack(P.EPISODE_FIELDS, summary))))
        super().publish_episode(summary)

    # -- what the world receives from the learners (BatchLearnerNode.pump's bytes), each
    # recorded as the loopback delivers it: before the world acts on it
    def _recorded_poll(self, robot, poll):
        def recorded():     # a generator: each message is written as the loop takes it
            for msg in poll():
                self._record_out(robot, msg)
                yield msg
        return recorded

    def _record_out(self, robot, msg):
        if isinstance(msg, BatchCommand):
            if self.record_commands:
                self.write(P.robot_topic(robot, self.cmd_leaf),
                           self.cmd_encoder.encode(np.ravel(msg.rows).tolist()))
        elif isinstance(msg, BatchDelta) and self.record_deltas:
            self.write(P.robot_topic(robot, "q_delta"),
                       self.delta_encoder.encode(np.ravel(msg.rows).tolist()))
        elif isinstance(msg, Snapshot):
            final = msg.header["episode"] == self.last_episode
            if self.record_tables == "all" or (final and self.record_tables == "last"):
                from rclpy.serialization import serialize_message

                from ..nodes.learner import snapshot_message

                self.write(P.robot_topic(robot, "q_table"),
                           serialize_message(snapshot_message(msg.header, msg.tables)))
