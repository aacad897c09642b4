"""``world_sim``: the simulation authority of a team run (see msg_docs/).

    ros2 run boxpush_ros world_sim --ros-args -p algorithm:=cooperative \
        --params-file config/paper.yaml

Waits for every learner's ``ready``, then runs lockstep: publish the step's
observation (the step record, which is all a learner needs, then /clock, box pose and
one scan per robot for tools), collect the acting robots' commands, apply them,
repeat; an episode summary at each episode end.
"""

from __future__ import annotations

import array
import math
import time
from collections import Counter, deque
from dataclasses import dataclass

from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.serialization import serialize_message
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension
from visualization_msgs.msg import MarkerArray

from ..core.params import ModelParams
from ..team import cdr
from ..team import integrity
from ..team import protocol as P
from ..team.tool_topics import ToolEncoders
from ..team.world_sim import HeldSnapshots, WorldSim, resume_gap
from . import qos, scene
from .recording import listen_for_bag, open_world_bag, write_record
from .handshake import (handed_back_text, learners_matched, ready_identity, take_restarted,
                        waiting_line, world_graph_text)
from .ros_params import NodeParam, read_config, read_team_key, team_parameters
from .runner import spin_node
from .status import DropReport, dropped_text

DESCRIPTION = "Simulation authority: box, obstacles, goal, lockstep episodes for the learners."
# on_timeout: only "wait". "skip" (apply a step without the missing robots) was removed:
# its results silently differed from the reference results (issue 9 s2).
TIMEOUT_RULES = ("wait",)
# In a replayed or resumed episode, a step that waits this long is re-sent (not only
# after step_timeout): a restarted member's endpoints may not be matched everywhere yet
# (a dead member's reader still counts until its DDS lease ends, and its peers may
# learn its new identity after its first delta).
REJOIN_RESEND_S = 0.5


def labelled_array(label: str, values) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=len(values))]
    msg.data = values
    return msg


def step_message(n_robots: int) -> Float64MultiArray:
    """An all-zero step record as an rclpy message."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride)
                      for label, size, stride in P.step_layout(n_robots)]
    msg.data = array.array("d", [0.0] * P.step_length(n_robots))
    return msg


PARAMETERS = (
    NodeParam("trials", 1, "trials to run", 1, 100000),
    NodeParam("first_trial", 0, "index of the first trial", 0, 10**6),
    NodeParam("tick_period", 0.1, "simulated seconds per tick (one observation)", 1e-6, 3600.0),
    NodeParam("step_timeout", 5.0,
              "seconds to wait for a step's commands before the timeout rule", 0.001, 1e6),
    NodeParam("on_timeout", "wait", "wait: keep waiting for a step's commands (and warn every "
              "step_timeout)", choices=TIMEOUT_RULES,
              removed=(("skip", "a step without the missing robots' commands gives results "
                        "that are not the reference results; use 'wait'"),)),
    NodeParam("give_up_after", 120.0, "seconds without progress (no command accepted, no "
              "learner ready) after which the world gives up: it closes its bag and exits "
              "with code 1 naming the missing robots", 0.1, 1e6),
    NodeParam("exit_when_done", True, "exit after the last trial"),
    NodeParam("observers", 0, "subscribers of the episode topic (monitors, recorders) to wait "
              "for before starting", 0, 1000),
    NodeParam("record", "", "bag directory: the world records the run itself (its own topics "
              "as published, the learners' through subscriptions); '' = off"),
    NodeParam("record_metadata", "{}", "JSON object stored in the bag's custom_data"),
) + team_parameters("base seed: trial k's layout and learning seeds derive from it")


@dataclass(frozen=True)
class WorldConfig:
    """world_sim's parameters, read once (``PARAMETERS`` documents each)."""
    trials: int
    first_trial: int
    tick_period: float
    step_timeout: float
    on_timeout: str
    give_up_after: float
    exit_when_done: bool
    observers: int
    record: str
    record_metadata: str
    algorithm: str
    seed: int
    params: ModelParams

    @property
    def tick_ns(self) -> int:
        return max(int(round(self.tick_period * 1e9)), 1)


class WorldSimNode(Node):
    # what a rejoin (nodes/runner.py: a new DDS participant after a stall) carries over:
    # the world, the team's identities, progress records and snapshots, the open bag
    CARRIED = ("world", "dropped", "started", "ready_robots", "identity", "progress",
               "snapshots", "last_table", "restarted", "handed_back", "recent_steps", "bag",
               "tables_recorded")

    def __init__(self, carry: dict | None = None, **node_kwargs):
        super().__init__("world_sim", **node_kwargs)
        self.config = cfg = read_config(self, WorldConfig, PARAMETERS)
        self.key = read_team_key(self)      # None: no team key, nothing signed
        self.handed_over = False
        if carry is None:
            self.world = WorldSim(cfg.params, cfg.algorithm, trials=cfg.trials,
                                  first_trial=cfg.first_trial, base_seed=cfg.seed,
                                  tick_ns=cfg.tick_ns)
            self.dropped = Counter()
            self.started = False
            self.ready_robots = set()
            # Recovery (msg_docs/recovery.md): each learner's identity (its ready stamp),
            # its progress record, and its last Q-table snapshots (bytes), handed back on
            # restart.
            self.identity = {}
            self.progress = {}
            self.snapshots = HeldSnapshots()    # each robot's last two per trial (bytes)
            self.last_table = {}                # robot -> the last one received (bytes)
            self.restarted = set()  # robots restarted whose replay waits for their readers
            self.handed_back = {}   # robot -> snapshot bytes sent on its restore topic
            # the last step records, re-sent in order when the world waits: a learner
            # that lost the record of a tick in which it did not act waits for it, and
            # only an acting robot's answer would tell the world (msg_docs/recovery.md)
            self.recent_steps = deque(maxlen=P.resend_window(self.world.spec.n_robots))
            self.bag = None
            self.tables_recorded = {}
        else:
            self.__dict__.update(carry)
        self.n_robots = self.world.spec.n_robots
        self.finished = Future()
        self.last_publish = self.last_progress = time.monotonic()
        # in a replayed or resumed episode, or after a rejoin: fast re-sends
        self.rejoining = carry is not None
        self._create_publishers()
        self._create_subscriptions()
        if cfg.record and carry is None:
            self._open_bag(cfg.record, cfg.record_metadata)
        elif cfg.record:       # the bag stays open: only its subscriptions are new
            listen_for_bag(self, self._bag_listen(), self._record)
        self._make_encoders()
        self.drop_report = DropReport(self, self.dropped)
        # the tools' topics' readers, looked up by the timer, not each tick (a lookup
        # per topic and tick cost ~15 us a tick; a new reader waits one timer period)
        self.tool_readers = {}
        self.count_tool_readers()
        self.timer = self.create_timer(min(0.05, cfg.step_timeout / 4), self.on_timer)
        self.publish_scene()
        self.get_logger().info(
            f"{cfg.algorithm}: {self.n_robots} robot(s), trials {cfg.first_trial}.."
            f"{cfg.first_trial + cfg.trials - 1}, waiting for learners")

    def _create_publishers(self):
        self.clock_pub = self.create_publisher(Clock, P.CLOCK_TOPIC, qos.CLOCK_QOS)
        self.pose_pub = self.create_publisher(PoseStamped, P.BOX_POSE_TOPIC, qos.STEP_QOS)
        self.step_pub = self.create_publisher(Float64MultiArray, P.STEP_TOPIC, qos.STEP_QOS)
        self.episode_pub = self.create_publisher(Float64MultiArray, P.EPISODE_TOPIC,
                                                 qos.EPISODE_QOS)
        self.scene_pub = self.create_publisher(MarkerArray, P.SCENE_TOPIC, qos.LATCHED_QOS)
        self.scan_pubs = [self.create_publisher(LaserScan, P.robot_topic(i, "scan"), qos.STEP_QOS)
                          for i in range(self.n_robots)]
        self.restore_pubs = [self.create_publisher(Float64MultiArray, P.robot_topic(i, "restore"),
                                                   qos.RESTORE_QOS) for i in range(self.n_robots)]

    def _create_subscriptions(self):
        for i in range(self.n_robots):
            # raw: the command's four fields are read from its CDR bytes (team.cdr)
            self.create_subscription(TwistStamped, P.robot_topic(i, "cmd"),
                                     lambda data, i=i: self.on_cmd(i, data), qos.STEP_READER_QOS,
                                     raw=True)
            self.create_subscription(Header, P.robot_topic(i, "ready"),
                                     lambda msg, i=i: self.on_ready(i, msg), qos.LATCHED_READER_QOS)
            self.create_subscription(Float64MultiArray, P.robot_topic(i, "progress"),
                                     lambda data, i=i: self.on_progress(i, data),
                                     qos.LATCHED_READER_QOS, raw=True)
            self.create_subscription(Float64MultiArray, P.robot_topic(i, "q_table"),
                                     lambda data, i=i: self.on_table(i, data),
                                     qos.LATCHED_READER_QOS, raw=True)

    # --- callbacks ----------------------------------------------------------------
    def on_ready(self, robot: int, msg: Header):
        self._record(P.robot_topic(robot, "ready"), msg)
        identity, bad = ready_identity(robot, msg, self.key)
        if bad:
            self.dropped[bad] += 1
            return
        known = self.identity.get(robot)
        self.identity[robot] = identity
        self.ready_robots.add(robot)
        self.last_progress = time.monotonic()
        if self.started and known is not None and known != identity:
            self.restarted.add(robot)
            self.replay_for_restarted()
        elif self.started and known == identity:
            self.rejoining = True   # it rejoined (a new DDS participant): fast re-sends
        self.try_start()

    def on_progress(self, robot: int, data: bytes):
        topic = P.robot_topic(robot, "progress")
        self._record(topic, data)
        bad = integrity.check_array(self.key, topic, data)
        if bad:
            self.dropped[bad] += 1
            return
        values = cdr.float64_array_values(data)
        try:
            if values is None:
                raise P.MessageError("not a Float64MultiArray")
            record = P.unpack(P.PROGRESS_FIELDS, values, "progress")
        except P.MessageError:
            self.dropped["malformed"] += 1
            return
        if not P.valid_identity(record["identity"]):
            self.dropped["foreign"] += 1
            return
        self.progress[robot] = record
        self.try_start()

    def on_table(self, robot: int, data: bytes):
        """Keep each robot's last two snapshots of a trial (HeldSnapshots): a restarted
        learner, or one that cannot return to a replay's start, gets one back."""
        if self.last_table.get(robot) == data:
            return      # the same one again (latched: re-delivered after a rejoin)
        bad = integrity.check_array(self.key, P.robot_topic(robot, "q_table"), data)
        if bad:         # (not recorded: the bag's snapshots are the analysis's)
            self.dropped[bad] += 1
            return
        self._record(P.robot_topic(robot, "q_table"), data)
        if self.bag is not None:
            self.tables_recorded[robot] = self.tables_recorded.get(robot, 0) + 1
        values = cdr.float64_array_values(data)
        if values is None or len(values) < len(P.SNAPSHOT_HEADER):
            self.dropped["bad_table"] += 1
            return
        header = dict(zip(P.SNAPSHOT_HEADER, (float(v) for v in values[:len(P.SNAPSHOT_HEADER)])))
        if header["robot"] != robot or not math.isfinite(header["trial"] + header["episode"]):
            self.dropped["bad_table"] += 1
            return
        self.snapshots.add(robot, header, data)
        self.snapshots.forget_before(self.world.trial - 1)  # (what a replay can need)
        self.last_table[robot] = data

    def replay_for_restarted(self):
        """Learners came back (new identities): once their readers are matched here too
        (``take_restarted``), replay, for the whole team and all of them together, the
        episode WorldSim.replay_for_restarted plans, handing back the snapshots it names
        (to those robots, and to any other robot that cannot return to that start by
        itself)."""
        taken = take_restarted(self)
        if taken is None:
            return
        robots, who = taken
        target, hand, reason = self.world.replay_for_restarted(robots, self.snapshots)
        if reason:
            self.stop(f"{who}: {reason}")
            return
        if target is None:      # the run is done: nothing to replay
            return
        for robot, _trial, data in hand:    # signed for its restore topic (team key)
            data = integrity.sign_array(self.key, P.robot_topic(robot, "restore"), data)
            self.restore_pubs[robot].publish(data)
            self.handed_back[robot] = data
        self.get_logger().warn(
            f"{who}: replaying trial {target[0]} episode {target[1]} from its start "
            f"({handed_back_text(hand, robots)}), tick {self.world.tick}")
        self.rejoining = True
        self.recent_steps.clear()           # the abandoned attempt's records
        self.publish_observation(self.world.observation())

    def try_start(self):
        """Start once every learner is ready and every world publisher sees its readers."""
        if self.started or len(self.progress) < self.n_robots \
                or not learners_matched(self, self.config.observers):
            return
        self.started = True
        try:
            resume = self.world.resume_point(list(self.progress.values()))
        except ValueError as e:
            self.stop(f"cannot resume: {e}")
            return
        if resume is None:
            self.get_logger().info("all learners ready: starting")
        else:       # a restarted world: continue where the learners are
            gap = self.resume_gap(resume[:2])
            if gap:
                self.stop(f"cannot resume at trial {resume[0]} episode {resume[1]} exactly: "
                          f"{gap}")
                return
            self.get_logger().warn(f"the learners are at trial {resume[0]} episode "
                                   f"{resume[1]}: resuming there (tick {resume[2]})")
            self.world.rewind_to(*resume)
            self.rejoining = True
        self.publish_observation(self.world.observation())

    def resume_gap(self, target) -> str | None:
        """Why a learner cannot take a restarted world's team to ``target`` exactly
        (team/world_sim.py ``resume_gap``)."""
        return resume_gap(self.world.params, self.world.algorithm, self.progress, target[1])

    def on_cmd(self, robot: int, data: bytes):
        self._record(P.robot_topic(robot, "cmd"), data)
        fields = cdr.twist_stamped_fields(data)
        if fields is None:
            self.dropped["malformed"] += 1
            return
        sec, nanosec, frame, tx, ty, rot, identity = fields
        if self.key is not None:    # the team key's MAC in the frame (cmd.md)
            frame, bad = integrity.open_frame(self.key, self.cmd_topics[robot], frame,
                                              integrity.twist_payload(sec, nanosec, tx, ty, rot,
                                                                      identity))
            if bad:
                self.dropped[bad] += 1
                return
        if P.parse_robot_frame(frame) != robot or identity != self.identity.get(robot):
            self.dropped["foreign"] += 1
            return
        if not self.started or self.world.done:
            self.dropped["stale"] += 1
            return
        action = self.world.action_of_effect(tx, ty, rot)
        status = self.world.submit(robot, P.stamp_ns(sec, nanosec), action)
        if status != "ok":
            self.dropped[status] += 1
            self.get_logger().warn(f"dropped robot {robot}'s command: {status} "
                                   f"(dropped so far: {dict(self.dropped)})",
                                   throttle_duration_sec=5.0)
            return
        self.last_progress = time.monotonic()
        self.handed_back.pop(robot, None)   # it is running: no more hand-backs
        if self.world.ready():
            self.step_world()

    def give_up(self, missing, waited):
        """Liveness: everything completed is written, the bag is closed (on destroy)."""
        self.stop(f"no progress for {waited:.0f} s (give_up_after), waiting for robot(s) "
                  f"{missing}")

    def stop(self, reason):
        """Exit 1 with one line: the reason, where, what is complete."""
        if self.finished.done():
            return
        self.get_logger().error(
            f"giving up at tick {self.world.tick} (trial {self.world.trial} episode "
            f"{self.world.episode}): {reason}; {len(self.world.episodes_done)} episodes "
            f"completed; dropped: {self.drop_report.close()}")
        self.finished.set_result(1)

    def count_tool_readers(self):
        for pub in (self.clock_pub, self.pose_pub, *self.scan_pubs):
            self.tool_readers[pub] = pub.get_subscription_count()

    def on_timer(self):
        self.count_tool_readers()
        self.replay_for_restarted()
        stalled = time.monotonic() - self.last_progress
        if not self.started:
            if stalled >= self.config.give_up_after:
                self.give_up(sorted(set(range(self.n_robots))
                                    - (self.ready_robots & set(self.progress))), stalled)
            self.try_start()
            return
        if self.world.done or self.world.over:
            return
        if stalled >= self.config.give_up_after:
            self.give_up(self.world.missing(), stalled)
            return
        waited = time.monotonic() - self.last_publish
        if self.rejoining and waited >= REJOIN_RESEND_S:
            missing = self.world.missing()
            if stalled >= self.config.step_timeout:     # what it waits for, and its DDS
                self.get_logger().warn(
                    waiting_line(self.world.tick, missing, stalled, REJOIN_RESEND_S,
                                 self.graph_text()),
                    throttle_duration_sec=self.config.step_timeout)
            self.resend(missing)    # a replay's first record may precede
            return                  # the match of a new reader here
        if waited < self.config.step_timeout:
            return
        missing = self.world.missing()
        self.dropped["timeouts"] += 1
        self.get_logger().warn(waiting_line(self.world.tick, missing, stalled, None,
                                            self.graph_text())
                               + f"; dropped so far: {dropped_text(self.dropped)}",
                               throttle_duration_sec=self.config.step_timeout)
        self.resend(missing)

    def graph_text(self) -> str:
        """Which learners' lockstep endpoints this world's DDS sees now."""
        return world_graph_text(self, self.step_pub,
                                [P.robot_topic(r, "cmd") for r in range(self.n_robots)])

    def resend(self, missing):
        """Lost messages never deadlock: the last step records again, in order (a learner
        takes a lost one, drops the others as duplicate or stale), and the learners answer
        the newest by sending their commands and recent deltas again (idempotent by
        stamp)."""
        for data in self.recent_steps:
            self.step_pub.publish(data)
        for robot in missing:       # a restarted learner may still wait for its snapshot
            if robot in self.handed_back:
                self.restore_pubs[robot].publish(self.handed_back[robot])
        self.last_publish = time.monotonic()

    # --- stepping -----------------------------------------------------------------
    def step_world(self):
        self.world.step(self)   # publishes through the WorldSink methods
        if self.world.done:
            self.get_logger().info(f"done: {len(self.world.episodes_done)} episodes; dropped: "
                                   f"{self.drop_report.close()}")
            if self.config.exit_when_done and self.bag is not None:
                self.create_timer(0.05, self._finish_recording)
                self._finish_deadline = time.monotonic() + 5.0
            elif self.config.exit_when_done:
                # Reliable delivery completes after publish() returns: let the last
                # summaries and the 'done' record reach every reader before exiting.
                for pub in (self.episode_pub, self.step_pub):
                    pub.wait_for_all_acked(Duration(seconds=5))
                self.finished.set_result(0)

    def _make_encoders(self):
        """Encoders of the per-tick messages: building rclpy messages costs more than
        sending them, so the world publishes serialized bytes (boxpush_ros.team.cdr)."""
        self.tools = ToolEncoders(self.n_robots, self.world.params.sensing_radius,
                                  self.world.contacts)
        self.step_encoder = integrity.array_codec(self.key, P.STEP_TOPIC,
                                                  P.step_layout(self.n_robots),
                                                  P.step_length(self.n_robots))
        n = len(P.EPISODE_FIELDS)
        self.episode_encoder = integrity.array_codec(
            self.key, P.EPISODE_TOPIC, [(",".join(P.EPISODE_FIELDS), n, n)], n)
        self.cmd_topics = [P.robot_topic(i, "cmd") for i in range(self.n_robots)]

    def _finish_recording(self):
        """Exit once the learners' last snapshots are in the bag (or after 5 s)."""
        last = sum(1 for e in self.world.episodes_done)
        if (all(self.tables_recorded.get(i, 0) >= last for i in range(self.n_robots))
                or time.monotonic() > self._finish_deadline) and not self.finished.done():
            for pub in (self.episode_pub, self.step_pub):
                pub.wait_for_all_acked(Duration(seconds=5))
            self.finished.set_result(0)

    # --- the WorldSink: what team.world_sim.WorldSim.step publishes ---------------------
    def publish_episode(self, summary: dict):
        data = self.episode_encoder.encode(P.pack(P.EPISODE_FIELDS, summary))
        self.episode_pub.publish(data)
        self._record(P.EPISODE_TOPIC, data)
        self.rejoining = False
        if self.bag is not None:
            # the episode's records on disk now: a killed world loses no completed
            # episode, and its restart (which resumes at the learners' episode) needs none
            self.bag.flush()
        self.get_logger().info(
            f"trial {summary['trial']} episode {summary['episode']}: {summary['iterations']} "
            f"iterations, goal {'reached' if summary['reached_goal'] else 'not reached'}",
            throttle_duration_sec=1.0)

    def publish_observation(self, o):
        # The step record first: it is what the learners wait for.
        data = self.step_encoder.encode(P.pack_step(o.step, o.ranges))
        self.step_pub.publish(data)
        self.recent_steps.append(data)
        self._record(P.STEP_TOPIC, data)
        self.last_publish = time.monotonic()
        sec, nsec = P.split_stamp(o.stamp_ns)
        tools = self.tools
        self._send_to_tools(self.clock_pub, P.CLOCK_TOPIC, tools.clock, sec, nsec)
        self._send_to_tools(self.pose_pub, P.BOX_POSE_TOPIC, tools.box_pose, sec, nsec, o.pose)
        for i, pub in enumerate(self.scan_pubs):
            self._send_to_tools(pub, tools.scan_topics[i], tools.scan, i, sec, nsec,
                                o.ranges[i].tolist())
        if self.bag is not None:   # /tf has no live publisher (no tf2_msgs): bags only
            self._record(P.TF_TOPIC, tools.transforms(sec, nsec, o.pose))

    def publish_scene(self):
        self._send(self.scene_pub, P.SCENE_TOPIC,
                   scene.scene_markers(self.world, self.get_clock().now().to_msg()))

    # --- recording: serialise once, publish the bytes, write the same bytes ------------
    def _open_bag(self, path, metadata):
        topics = {**P.team_topics(self.n_robots), P.TF_TOPIC: ("tf2_msgs/msg/TFMessage",
                                                                "STEP_QOS")}
        # (q_table: on_table records it)
        self.bag = open_world_bag(self, path, metadata, topics, self._bag_listen(),
                                  self._record)

    def _bag_listen(self) -> dict:
        """The topics only the bag takes (the learners' deltas), and their QoS."""
        return {P.robot_topic(i, "q_delta"): qos.STEP_READER_QOS for i in range(self.n_robots)}

    def handover(self) -> dict | None:
        """What a rejoin carries over (nodes/runner.py); from here this node's
        destroy_node leaves the bag open for the new node.  None once the run is done
        (the node is finishing)."""
        if self.finished.done() or self.world.done:
            return None
        self.handed_over = True
        return {name: getattr(self, name) for name in self.CARRIED}

    def _record(self, topic, data):
        """Serialized bytes (received or sent) into the bag.  One time base: log and
        publish time are the simulated time of the current tick (the stamp of its
        /clock), for the world's own messages and for those it receives."""
        if self.bag is not None:
            write_record(self.bag, topic, data, self.world.tick * self.world.tick_ns)

    def _send(self, pub, topic, msg):
        if self.bag is None:
            pub.publish(msg)
            return
        data = serialize_message(msg)
        pub.publish(data)
        self._record(topic, data)

    def _send_to_tools(self, pub, topic, encode, *fields):
        """A topic no learner needs: built, published and recorded only when somebody
        listens (as of the last timer period) or the world records (a publish costs ~30
        us even without a reader)."""
        listened = self.tool_readers[pub] > 0
        if self.bag is None and not listened:
            return
        data = encode(*fields)
        self._record(topic, data)
        if listened:
            pub.publish(data)

    def destroy_node(self):
        if self.bag is not None and not self.handed_over:
            self.bag.close()
        super().destroy_node()


def main(argv=None) -> int:
    return spin_node(WorldSimNode, argv, "world_sim", DESCRIPTION, params=PARAMETERS)
