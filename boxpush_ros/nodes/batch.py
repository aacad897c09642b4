"""Trial-batched team nodes: K trials per lockstep tick over DDS (team/batch.py).

``BatchWorldSimNode`` publishes one batched step record per tick (layout dim[0]
``trials``) on ``/boxpush/step`` and reads each robot's batched command from
``/boxpush/robot_<i>/cmd_batch``; ``BatchLearnerNode`` is one robot holding its K trials'
learners, publishing batched Q-deltas on its ``q_delta`` topic and the per-trial
snapshots on ``q_table``.  Episode summaries go to ``/boxpush/episode`` as in a K = 1
team, so the monitor and ``experiment`` read them unchanged.

Scope (msg_docs/step_protocol.md section 11): dropped-message counts on /boxpush/status
as the K = 1 nodes; no recording, no tool topics (/clock, box pose, scans, scene), no
checkpoints or catch-up, no timeout rule but the warning; the
launcher starts these nodes in one process (``run_team_in_process(batch=True)``) or
forked from the warm forkserver (``run_team_processes(batch=True)``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import Float64MultiArray, Header

from ..core.params import ModelParams
from ..team import cdr
from ..team import protocol as P
from ..team.batch import BatchCommand, BatchDelta, BatchLearnerCore, BatchWorldSim
from ..team.learner import Snapshot
from . import qos
from .learner import snapshot_message
from .ros_params import NodeParam, read_config, team_parameters
from .runner import spin_node
from .status import DropReport
from .world_sim import labelled_array

CMD_LEAF = "cmd_batch"


@dataclass(frozen=True)
class BatchConfig:
    trials: int
    robot_id: int
    observers: int
    step_timeout: float
    algorithm: str
    seed: int
    params: ModelParams


PARAMETERS = (
    NodeParam("trials", 2, "trials stepped together (K)", 1, 100000),
    NodeParam("robot_id", 0, "this robot's index (learner)", 0, 2),
    NodeParam("observers", 0, "readers to wait for: the world's episode topic, a learner's "
              "q_table besides itself", 0, 1000),
    NodeParam("step_timeout", 5.0, "seconds without a tick before a warning", 0.001, 1e6),
) + team_parameters("base seed: trial k's layout and learning seeds derive from it")


class BatchWorldSimNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__("world_sim", **node_kwargs)
        self.cfg = cfg = read_config(self, BatchConfig, PARAMETERS)
        self.world = BatchWorldSim(cfg.params, cfg.algorithm, cfg.trials, base_seed=cfg.seed)
        self.n_robots = self.world.spec.n_robots
        self.finished = Future()
        self.started = False
        self.ready_robots = set()
        self.dropped = {}
        self.last_publish = time.monotonic()
        self.step_pub = self.create_publisher(Float64MultiArray, P.STEP_TOPIC, qos.STEP_QOS)
        self.episode_pub = self.create_publisher(Float64MultiArray, P.EPISODE_TOPIC,
                                                 qos.EPISODE_QOS)
        self.step_encoder = cdr.Float64ArrayEncoder(self.world.layout,
                                                    cfg.trials * self.world.row_length)
        n_cmd = len(P.BATCH_COMMAND_FIELDS)
        for i in range(self.n_robots):
            self.create_subscription(Float64MultiArray, P.robot_topic(i, CMD_LEAF),
                                     lambda data, i=i: self.on_cmd(i, data), qos.STEP_QOS,
                                     raw=True)
            self.create_subscription(Header, P.robot_topic(i, "ready"),
                                     lambda msg, i=i: self.on_ready(i, msg), qos.LATCHED_QOS)
        self.n_cmd = n_cmd
        self.timer = self.create_timer(0.05, self.on_timer)
        self.drop_report = DropReport(self, self.dropped)
        self.get_logger().info(f"{cfg.algorithm}: {self.n_robots} robot(s), {cfg.trials} trials "
                               "per tick, waiting for learners")

    def on_ready(self, robot, msg):
        if P.parse_robot_frame(msg.frame_id) == robot:
            self.ready_robots.add(robot)
        self.try_start()

    def try_start(self):
        if self.started or len(self.ready_robots) < self.n_robots:
            return
        if (self.step_pub.get_subscription_count() < self.n_robots
                or self.episode_pub.get_subscription_count() < self.cfg.observers):
            return
        self.started = True
        self.get_logger().info("all learners ready: starting")
        self.publish_record(self.world.record())

    def _count(self, what):
        self.dropped[what] = self.dropped.get(what, 0) + 1

    def on_cmd(self, robot, data: bytes):
        values = cdr.float64_array_values(data)
        if values is None or not self.started or self.world.done:
            self._count("malformed" if values is None else "stale")
            return
        try:
            rows = P.batch_rows(values, self.world.k, self.n_cmd, "batched command")
        except P.MessageError:
            self._count("malformed")
            return
        for status in self.world.submit(robot, rows):
            if status not in ("ok", "idle"):
                self._count(status)
        if self.world.ready():
            self.world.step(self)
            if self.world.done:
                self.get_logger().info(f"done: {self.world.k} trials"
                                       f"; dropped: {self.drop_report.close()}")
                for pub in (self.episode_pub, self.step_pub):
                    pub.wait_for_all_acked(Duration(seconds=5))
                self.finished.set_result(0)

    def on_timer(self):
        if not self.started:
            self.try_start()
        elif not self.world.done and time.monotonic() - self.last_publish > self.cfg.step_timeout:
            self.get_logger().warn(f"tick {self.world.tick}: still waiting for commands",
                                   throttle_duration_sec=self.cfg.step_timeout)

    # --- the sink of BatchWorldSim.step ----------------------------------------------
    def publish_record(self, data):
        self.step_pub.publish(self.step_encoder.encode(data))
        self.last_publish = time.monotonic()

    def publish_episode(self, summary):
        self.episode_pub.publish(labelled_array(",".join(P.EPISODE_FIELDS),
                                                P.pack(P.EPISODE_FIELDS, summary)))

    def publish_scene(self, k):
        pass


class BatchLearnerNode(Node):
    def __init__(self, name: str = "learner", **node_kwargs):
        super().__init__(name, **node_kwargs)
        self.cfg = cfg = read_config(self, BatchConfig, PARAMETERS)
        self.robot_id = me = cfg.robot_id
        self.core = BatchLearnerCore(cfg.params, cfg.algorithm, me, cfg.trials, cfg.seed)
        spec = self.core.spec
        self.finished = Future()
        self.ready_sent = False
        shared = spec.table_of_robot.count(0) > 1
        self.peers = [j for j in range(spec.n_robots) if j != me] \
            if (shared or spec.cooperative) else []
        self.cmd_pub = self.create_publisher(Float64MultiArray, P.robot_topic(me, CMD_LEAF),
                                             qos.STEP_QOS)
        self.delta_pub = self.create_publisher(Float64MultiArray, P.robot_topic(me, "q_delta"),
                                               qos.STEP_QOS)
        self.table_pub = self.create_publisher(Float64MultiArray, P.robot_topic(me, "q_table"),
                                               qos.LATCHED_QOS)
        self.ready_pub = self.create_publisher(Header, P.robot_topic(me, "ready"),
                                               qos.LATCHED_QOS)
        self.step_sub = self.create_subscription(Float64MultiArray, P.STEP_TOPIC, self.on_step,
                                                 qos.STEP_QOS, raw=True)
        self.peer_subs = [self.create_subscription(
            Float64MultiArray, P.robot_topic(j, "q_delta"),
            lambda data, j=j: self.on_delta(j, data), qos.STEP_QOS, raw=True) for j in self.peers]
        # identities (msg_docs/recovery.md): a peer's deltas count only with the identity it
        # announced on its latched progress topic; one identity for a robot's K learners
        self.progress_pub = self.create_publisher(Float64MultiArray, P.robot_topic(me, "progress"),
                                                  qos.LATCHED_QOS)
        for j in self.peers:
            self.create_subscription(Float64MultiArray, P.robot_topic(j, "progress"),
                                     lambda msg, j=j: self.on_progress(j, msg), qos.LATCHED_QOS)
        self.progress_pub.publish(labelled_array(",".join(P.PROGRESS_FIELDS), P.pack(
            P.PROGRESS_FIELDS, {"identity": self.core.identity, "trial": -1, "episode": -1,
                                "tick": -1})))
        self.known_peers = set()
        n_cmd, n_delta = len(P.BATCH_COMMAND_FIELDS), len(P.DELTA_FIELDS)
        self.cmd_encoder = cdr.Float64ArrayEncoder(
            P.batched_layout(P.BATCH_COMMAND_LAYOUT, cfg.trials), cfg.trials * n_cmd)
        self.delta_encoder = cdr.Float64ArrayEncoder(
            P.batched_layout(P.DELTA_LAYOUT, cfg.trials), cfg.trials * n_delta)
        self.ready_timer = self.create_timer(0.02, self.check_ready)
        self.drop_report = DropReport(self, self.core.dropped)
        self.get_logger().info(f"robot {me} ({cfg.algorithm}, {cfg.trials} trials per tick) "
                               "waiting for the world and its peers")

    def check_ready(self):
        if self.ready_sent:
            return
        if (self.step_sub.get_publisher_count() >= 1
                and self.cmd_pub.get_subscription_count() >= 1
                and self.delta_pub.get_subscription_count() >= len(self.peers)
                and all(s.get_publisher_count() >= 1 for s in self.peer_subs)
                and self.known_peers >= set(self.peers)
                and self.table_pub.get_subscription_count() >= self.cfg.observers):
            msg = Header(frame_id=P.robot_frame(self.robot_id))
            msg.stamp = self.get_clock().now().to_msg()
            self.ready_pub.publish(msg)
            self.ready_sent = True
            self.ready_timer.cancel()
            self.get_logger().info(f"robot {self.robot_id} ready")

    def on_progress(self, robot, msg):
        try:
            identity = P.unpack(P.PROGRESS_FIELDS, msg.data, "progress")["identity"]
        except P.MessageError:
            return
        self.core.set_peer_identity(robot, identity)
        self.known_peers.add(robot)

    def on_step(self, data: bytes):
        values = cdr.float64_array_values(data)
        if values is not None:
            self.core.on_step(values)
        self.pump()

    def on_delta(self, robot, data: bytes):
        values = cdr.float64_array_values(data)
        if values is not None:
            self.core.on_delta(robot, values)
        self.pump()

    def pump(self):
        for out in self.core.poll():
            if isinstance(out, BatchCommand):
                self.cmd_pub.publish(self.cmd_encoder.encode(
                    [v for row in out.rows for v in row]))
            elif isinstance(out, BatchDelta):
                self.delta_pub.publish(self.delta_encoder.encode(
                    [v for row in out.rows for v in row]))
            elif isinstance(out, Snapshot):
                self.table_pub.publish(snapshot_message(out.header, out.tables))
        if self.core.done and not self.finished.done():
            self.table_pub.wait_for_all_acked(Duration(seconds=5))
            self.get_logger().info(f"robot {self.robot_id} done; "
                                   f"dropped: {self.drop_report.close()}")
            self.finished.set_result(0)


def world_main(argv=None) -> int:
    return spin_node(BatchWorldSimNode, argv, "batch_world_sim",
                     "Trial-batched simulation authority (K trials per tick).", params=PARAMETERS)


def learner_main(argv=None) -> int:
    return spin_node(BatchLearnerNode, argv, "batch_learner",
                     "One robot's K trials' Q-learning in a trial-batched team.", params=PARAMETERS)
