"""Trial-batched team nodes: K trials per lockstep tick over DDS (team/batch.py).

    ros2 run boxpush_ros batch_learner --ros-args -p robot_id:=0 -p trials:=30 \
        -p algorithm:=cooperative --params-file config/paper.yaml -r __node:=learner_0
    ros2 run boxpush_ros batch_world_sim --ros-args -p trials:=30 -p algorithm:=cooperative \
        --params-file config/paper.yaml -p record:=runs/bag

``BatchWorldSimNode`` publishes one batched step record per tick (layout dim[0]
``trials``) on ``/boxpush/step`` and reads each robot's batched command from
``/boxpush/robot_<i>/cmd_batch``; ``BatchLearnerNode`` is one robot holding its K trials'
learners, publishing batched Q-deltas on its ``q_delta`` topic and the per-trial
snapshots on ``q_table``.  Episode summaries go to ``/boxpush/episode`` as in a K = 1
team, so the monitor and ``experiment`` read them unchanged.

Scope (msg_docs/step_protocol.md section 11): dropped-message counts on /boxpush/status
and ``record:=`` (one bag: the batched records, the summaries, the per-trial snapshots,
the batched deltas and commands with ``record_deltas`` / ``record_commands``) as the
K = 1 nodes; a learner restarted with the same
command gets its last snapshot of each trial back from the world and every world
replays its own episode; a world restarted with the same command resumes each world at
its own current episode from the learners' progress rows, its bag continued in a second
storage file (msg_docs/recovery.md); a batched learner keeps its rows' snapshots in a
checkpoint journal (``checkpoint``, or the K = 1 learner's default location;
team/batch_checkpoint.py), so a world and learners lost together restart with the same
commands; liveness (``give_up_after``, ``world_timeout``).  No tool topics (/clock, box
pose, /tf, scans, scene).  The start handshake is the K = 1 nodes' (nodes/handshake.py).
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.task import Future
from std_msgs.msg import Float64MultiArray, Header

from ..core.params import ModelParams
from ..core.schedule import n_episodes
from ..core.state import N_STATES
from ..core.world import N_ACTIONS
from ..team import batch_kernel as K
from ..team import cdr
from ..team import integrity
from ..team import protocol as P
from ..team.batch import (BatchCommand, BatchDelta, BatchLearnerCore, BatchWorldSim,
                          HeldSnapshots, pack_progress, progress_layout, trial_finished,
                          unpack_progress)
from ..team import batch_checkpoint
from ..team.learner import Snapshot
from . import qos
from . import world_sim as single_world
from .handshake import (NOT_READY_LOG_S, announce_ready, endpoints_matched, handed_back_text,
                        learner_graph_text, learners_matched, not_ready_line, ready_identity,
                        take_restarted, waiting_line, world_graph_text)
from . import learner as single_learner
from .recording import listen_for_bag, open_world_bag, write_record
from .ros_params import NodeParam, output_file_parameter, read_config, read_team_key, \
    team_parameters
from .runner import spin_node
from .status import DropReport
from .world_sim import labelled_array

CMD_LEAF = "cmd_batch"
REJOIN_RESEND_S = 0.5      # a replay's first record again, until a command comes
_SINGLE = {p.name: p for p in single_world.PARAMETERS}
_TRIALS = NodeParam("trials", 2, "trials stepped together (K): world k runs trial k", 1, 100000)


def table_qos(k: int) -> QoSProfile:
    """The q_table writer QoS of a batched learner: latched, K deep (one tick may end K
    trials' episodes: a depth of 1 would let a newer snapshot replace one not yet
    delivered); readers take ``qos.LATCHED_READER_QOS`` as for every team topic."""
    return QoSProfile(depth=max(1, k), history=qos.LATCHED_QOS.history,
                      reliability=qos.LATCHED_QOS.reliability,
                      durability=qos.LATCHED_QOS.durability)


def restore_qos(k: int) -> QoSProfile:
    """The restore writer QoS of a batched world: as RESTORE_QOS, K deep (it hands a
    restarted learner up to K snapshots at once, one per trial)."""
    return QoSProfile(depth=max(1, k), history=qos.RESTORE_QOS.history,
                      reliability=qos.RESTORE_QOS.reliability,
                      durability=qos.RESTORE_QOS.durability)


def records_commands(record_commands: bool, trials: int) -> bool:
    """Whether a recording batched world writes the learners' batched commands: with
    ``record_commands``, and always at K = 1, whose step records carry no actions
    (msg_docs/step.md); at K > 1 every step record row holds each robot's action in the
    move that led to it, so the commands repeat what the bag has (the analysis and the
    viewers read neither)."""
    return bool(record_commands) or trials == 1


def batch_topics(n_robots: int, deltas: bool = False, commands: bool = True) -> dict:
    """name -> (type, QoS name) of what a recording batched world writes (``deltas``:
    with the learners' batched Q-deltas, its ``record_deltas``; ``commands``: with their
    batched commands, :func:`records_commands`)."""
    team = P.team_topics(n_robots)
    topics = {t: team[t] for t in (P.STEP_TOPIC, P.EPISODE_TOPIC)}
    for i in range(n_robots):
        if commands:
            topics[P.robot_topic(i, CMD_LEAF)] = ("std_msgs/msg/Float64MultiArray", "STEP_QOS")
        for leaf in ("q_delta", "q_table", "ready") if deltas else ("q_table", "ready"):
            topics[P.robot_topic(i, leaf)] = team[P.robot_topic(i, leaf)]
    return topics


@dataclass(frozen=True)
class BatchWorldConfig:
    trials: int
    tick_period: float
    step_timeout: float
    give_up_after: float
    observers: int
    record: str
    record_metadata: str
    record_tables: str
    record_deltas: bool
    record_commands: bool
    algorithm: str
    seed: int
    params: ModelParams


WORLD_PARAMETERS = (
    _TRIALS, _SINGLE["tick_period"],
    NodeParam("step_timeout", 5.0, "seconds without a tick before a warning and the last "
              "step record re-sent", 0.001, 1e6),
    _SINGLE["give_up_after"], _SINGLE["observers"], _SINGLE["record"], _SINGLE["record_metadata"],
    NodeParam("record_tables", "last", "Q-table snapshots a recording world writes: all (every "
              "trial's at each of its episode ends; costs more than 10% of the step rate, "
              "BENCHMARKS.md), last (each trial's final one, what the analysis reads), none",
              choices=P.RECORD_TABLES),
    NodeParam("record_deltas", False, "a recording world also subscribes to the learners' "
              "batched Q-deltas and writes them (robot_<i>/q_delta): one more delivery per "
              "delta and tick, ~15% of a K = 30 separate team's CPU (BENCHMARKS.md); the "
              "analysis does not read them"),
    NodeParam("record_commands", False, "a recording world also writes the learners' "
              "batched commands (robot_<i>/cmd_batch): at K > 1 every step record row "
              "carries each robot's action already (msg_docs/step.md); the analysis does not "
              "read them; at K = 1 they are always written (its records carry no actions)"),
) + team_parameters("base seed: trial k's layout and learning seeds derive from it")


class BatchWorldSimNode(Node):
    # what a rejoin (nodes/runner.py: a new DDS participant after a stall) carries over
    CARRIED = ("world", "started", "ready_robots", "dropped", "identity", "progress",
               "snapshots", "restarted", "handed_back", "recent_records", "bag", "unflushed",
               "finals_recorded", "last_episode")

    def __init__(self, carry: dict | None = None, **node_kwargs):
        super().__init__("world_sim", **node_kwargs)
        self.cfg = cfg = read_config(self, BatchWorldConfig, WORLD_PARAMETERS)
        self.key = key = read_team_key(self)    # None: no team key, nothing signed
        self.handed_over = False
        if carry is None:
            self.world = BatchWorldSim(cfg.params, cfg.algorithm, cfg.trials,
                                       base_seed=cfg.seed,
                                       tick_ns=max(int(round(cfg.tick_period * 1e9)), 1))
            self.started = False
            self.ready_robots = set()
            self.dropped = {}
            # recovery (msg_docs/recovery.md, "A batched learner restarts"): each learner's
            # identity (its ready stamp) and its last snapshot of each trial (bytes)
            self.identity = {}
            self.progress = {}      # robot -> its K progress rows (a restarted world resumes)
            self.snapshots = HeldSnapshots()    # each robot's last two per trial (bytes)
            self.restarted = set()
            self.handed_back = {}   # robot -> {trial: snapshot bytes sent on its restore}
            # the last step records, re-sent in order while the world waits (as world_sim:
            # a learner that lost the record of a tick in which it did not act, e.g. an
            # episode's end, waits for it, and the world would not know)
            self.recent_records = deque(maxlen=P.resend_window(self.world.spec.n_robots))
            self.bag = None
            self.unflushed = False  # episode summaries recorded since the last flush
        else:
            self.__dict__.update(carry)
        self.n_robots = self.world.spec.n_robots
        self.finished = Future()
        self.last_publish = self.last_progress = time.monotonic()
        self.rejoining = carry is not None     # after a rejoin: fast re-sends
        self.step_pub = self.create_publisher(Float64MultiArray, P.STEP_TOPIC, qos.STEP_QOS)
        self.episode_pub = self.create_publisher(Float64MultiArray, P.EPISODE_TOPIC,
                                                 qos.EPISODE_QOS)
        self.step_encoder = integrity.array_codec(key, P.STEP_TOPIC, self.world.layout,
                                                  cfg.trials * self.world.row_length)
        self.n_cmd = len(P.BATCH_COMMAND_FIELDS)
        self.cmd_topics = [P.robot_topic(i, CMD_LEAF) for i in range(self.n_robots)]
        # the learners' command records, read without a layout walk (cdr view)
        # (with a team key: a reader of signed records, and each robot's topic's test)
        cmd_layout = P.batched_layout(P.BATCH_COMMAND_LAYOUT, cfg.trials)
        self.cmd_reader = integrity.array_codec(key, P.robot_topic(0, CMD_LEAF), cmd_layout,
                                                cfg.trials * self.n_cmd)
        self.check_cmd = [integrity.array_check(key, P.robot_topic(i, CMD_LEAF), cmd_layout,
                                                cfg.trials * self.n_cmd)
                          for i in range(self.world.spec.n_robots)]
        # episode summaries as raw bytes (an rclpy message and its data setter's checks
        # cost ~1 ms a summary); their log line at most once a second
        self.episode_encoder = integrity.array_codec(
            key, P.EPISODE_TOPIC,
            [(",".join(P.EPISODE_FIELDS), len(P.EPISODE_FIELDS), len(P.EPISODE_FIELDS))],
            len(P.EPISODE_FIELDS))
        self.next_episode_log = 0.0
        for i in range(self.n_robots):
            self.create_subscription(Float64MultiArray, P.robot_topic(i, CMD_LEAF),
                                     lambda data, i=i: self.on_cmd(i, data), qos.STEP_READER_QOS,
                                     raw=True)
            self.create_subscription(Header, P.robot_topic(i, "ready"),
                                     lambda msg, i=i: self.on_ready(i, msg),
                                     qos.LATCHED_READER_QOS)
            self.create_subscription(Float64MultiArray, P.robot_topic(i, "q_table"),
                                     lambda data, i=i: self.on_table(i, data),
                                     qos.LATCHED_READER_QOS, raw=True)
            self.create_subscription(Float64MultiArray, P.robot_topic(i, "progress"),
                                     lambda data, i=i: self.on_progress(i, data),
                                     qos.LATCHED_READER_QOS, raw=True)
        self.restore_pubs = [self.create_publisher(Float64MultiArray, P.robot_topic(i, "restore"),
                                                   restore_qos(cfg.trials))
                             for i in range(self.n_robots)]
        if cfg.record and carry is None:
            self._open_bag()
        elif cfg.record:       # the bag stays open: only its subscriptions are new
            listen_for_bag(self, self._bag_listen(), self._record)
        # the bag that takes the learners' commands (record_commands), else None
        self.cmd_bag = self.bag if records_commands(cfg.record_commands, cfg.trials) else None
        self.timer = self.create_timer(0.05, self.on_timer)
        self.drop_report = DropReport(self, self.dropped)
        self.get_logger().info(f"{cfg.algorithm}: {self.n_robots} robot(s), {cfg.trials} trials "
                               "per tick, waiting for learners")

    def on_ready(self, robot, msg):
        self._record(P.robot_topic(robot, "ready"), msg)
        identity, bad = ready_identity(robot, msg, self.key)
        if bad:
            self._count(bad)
            return
        known = self.identity.get(robot)
        self.identity[robot] = identity
        self.ready_robots.add(robot)
        self.last_progress = time.monotonic()
        if self.started and known is not None and known != identity \
                and not self.world.done:
            self.restarted.add(robot)
            self.replay_for_restarted()
        elif self.started and known == identity:
            self.rejoining = True   # it rejoined (a new DDS participant): fast re-sends
        self.try_start()

    def on_progress(self, robot, data: bytes):
        """A learner's K progress rows (latched): where a restarted world resumes."""
        bad = integrity.check_array(self.key, P.robot_topic(robot, "progress"), data)
        if bad:
            self._count(bad)
            return
        values = cdr.float64_array_values(data)
        try:
            if values is None:
                raise P.MessageError("not a Float64MultiArray")
            self.progress[robot] = unpack_progress(values, self.world.k)
        except P.MessageError:
            self._count("malformed")
            return
        self.try_start()

    def replay_for_restarted(self):
        """Learners came back (new identities): once their readers are matched here,
        replay every active world's episode from its start for all of them together,
        handing back the snapshots BatchWorldSim.replay_for_restarted names (to those
        robots, and to any other robot that cannot return to that start by itself)."""
        taken = take_restarted(self)
        if taken is None:
            return
        robots, who = taken
        targets, hand, reason = self.world.replay_for_restarted(robots, self.snapshots)
        if reason:
            self.stop(f"{who}: {reason}")
            return
        for robot, trial, data in hand:
            data = integrity.sign_array(self.key, P.robot_topic(robot, "restore"), data)
            self.restore_pubs[robot].publish(data)
            self.handed_back.setdefault(robot, {})[trial] = data
        self.get_logger().warn(
            f"{who}: replaying {len(targets)} trial(s) from the start of their episodes "
            f"({handed_back_text(hand, robots)}), tick {self.world.tick}")
        self.rejoining = True
        self.recent_records.clear()         # the abandoned attempt's records
        self.publish_record(self.world.record())

    def stop(self, reason):
        """Exit 1 with one line: the reason, where, what is complete."""
        if self.finished.done():
            return
        done = sum(len(w.episodes_done) for w in self.world.worlds)
        self.get_logger().error(f"giving up at tick {self.world.tick}: {reason}; {done} "
                                f"episodes completed; dropped: {self.drop_report.close()}")
        self.finished.set_result(1)

    def try_start(self):
        """Start once every learner is ready, its progress is in and every world
        publisher sees its readers; a restarted world resumes where the learners are
        (BatchWorldSim.resume, msg_docs/recovery.md)."""
        if self.started or len(self.progress) < self.n_robots \
                or not learners_matched(self, self.cfg.observers):
            return
        self.started = True
        try:
            plan = self.world.resume([self.progress[i] for i in range(self.n_robots)])
        except ValueError as e:
            self.stop(f"cannot resume: {e}")
            return
        if plan is None:
            self.get_logger().info("all learners ready: starting")
        else:
            finished = [k for k, e in plan.items() if e is None]
            if self.bag is not None:     # their final snapshots are in the bag already
                for trials in self.finals_recorded.values():
                    trials.update(self.world.first_trial + k for k in finished)
            at = ", ".join(f"{self.world.worlds[k].trial}:{e}" for k, e in plan.items()
                           if e is not None)
            self.get_logger().warn(
                f"the learners are at (trial:episode) {at or 'none'}"
                f"{f' ({len(finished)} trial(s) finished)' if finished else ''}: resuming "
                f"there (tick {self.world.tick})")
            self.rejoining = True
        self.publish_record(self.world.record())
        if self.world.done:
            # killed after its learners had finished every trial: nothing is left to
            # step, and no command will come (before, it waited for one forever)
            self._all_done()

    def _count(self, what, n=1):
        self.dropped[what] = self.dropped.get(what, 0) + n

    def on_cmd(self, robot, data: bytes):
        # (the lockstep's hot path, once per command: no call it does not need)
        world = self.world
        if self.cmd_bag is not None:
            self.cmd_bag.write(self.cmd_topics[robot], data, world.tick * world.tick_ns)
        bad = self.check_cmd[robot](data)
        if bad:
            self._count(bad)
            return
        values = self.cmd_reader.view(data)
        if values is None or not self.started or world.done:
            self._count("malformed" if values is None else "stale")
            return
        if values.size != world.k * self.n_cmd:
            self._count("malformed")
            return
        got = world.submit_ready(robot, values.reshape(world.k, self.n_cmd))
        if got is None:
            self._count("malformed")
            return
        counts, ready = got
        ok, idle = counts[:2].tolist()      # K.SUB_OK, K.SUB_IDLE
        if ok:
            self.rejoining = False
            self.last_progress = time.monotonic()
        if ok + idle < world.k:     # rows dropped
            for code in np.flatnonzero(counts[K.SUB_IDLE + 1:]) + K.SUB_IDLE + 1:
                self._count(K.SUBMIT_STATUS[code], int(counts[code]))
        if ready:
            world.step(self)
            if world.done:
                self._all_done()

    def _all_done(self):
        """Every trial is over (the last tick, or a restarted world whose learners had
        finished them all): the run ends, once the bag has the final snapshots."""
        self.get_logger().info(f"done: {self.world.k} trials"
                               f"; dropped: {self.drop_report.close()}")
        if self.bag is None:
            self._finish()
        else:       # the learners' last snapshots into the bag first
            self._finish_deadline = time.monotonic() + 5.0
            self.create_timer(0.05, self._finish_recording)

    def _finish(self):
        if not self.finished.done():
            for pub in (self.episode_pub, self.step_pub):
                pub.wait_for_all_acked(Duration(seconds=5))
            self.finished.set_result(0)

    def on_timer(self):
        self.replay_for_restarted()
        if self.finished.done() or self.world.done:
            return
        stalled = time.monotonic() - self.last_progress
        if stalled >= self.cfg.give_up_after:
            missing = self.world.missing() if self.started else \
                sorted(set(range(self.n_robots)) - (self.ready_robots & set(self.progress)))
            self.stop(f"no progress for {stalled:.0f} s (give_up_after), waiting for "
                      f"robot(s) {missing}")
        elif not self.started:
            self.try_start()
        elif self.rejoining and time.monotonic() - self.last_publish > REJOIN_RESEND_S:
            if stalled >= self.cfg.step_timeout:    # what it waits for, and its DDS
                self.get_logger().warn(
                    waiting_line(self.world.tick, self.world.missing(), stalled,
                                 REJOIN_RESEND_S, self.graph_text()),
                    throttle_duration_sec=self.cfg.step_timeout)
            self.resend()
        elif time.monotonic() - self.last_publish > self.cfg.step_timeout:
            self._count("timeouts")
            self.get_logger().warn(waiting_line(self.world.tick, self.world.missing(),
                                                stalled, None, self.graph_text()),
                                   throttle_duration_sec=self.cfg.step_timeout)
            self.resend()

    def graph_text(self) -> str:
        """Which learners' lockstep endpoints this world's DDS sees now."""
        return world_graph_text(self, self.step_pub, self.cmd_topics)

    # --- the sink of BatchWorldSim.step ----------------------------------------------
    def resend(self):
        """The last 2N + 2 step records again, in order (``protocol.resend_window``, as
        world_sim: a learner may have lost one of a tick in which it did not act), and
        the snapshots handed back to a restarted learner (its replay's first record may
        precede the match of its reader here).  Receivers drop what they have
        (duplicate; a row already started ignores a restore)."""
        for data in self.recent_records:
            self.step_pub.publish(data)
        for robot, sent in self.handed_back.items():
            for data in sent.values():
                self.restore_pubs[robot].publish(data)
        self.last_publish = time.monotonic()

    def publish_record(self, data):
        if self.unflushed:
            # the ended episodes on disk before any learner can start the next one: a
            # killed world loses no completed episode, and a restarted one resumes each
            # world at an episode start its learners kept (recovery.md)
            self.bag.flush()
            self.unflushed = False
        data = self.step_encoder.encode(data)
        self.recent_records.append(data)
        self.step_pub.publish(data)
        self._record(P.STEP_TOPIC, data)
        self.last_publish = time.monotonic()

    def publish_episode(self, summary):
        now = time.monotonic()
        if now >= self.next_episode_log:    # as rclpy's throttle_duration_sec=1.0
            self.next_episode_log = now + 1.0
            self.get_logger().info(
                f"trial {summary['trial']} episode {summary['episode']}: "
                f"{summary['iterations']} iterations, goal "
                f"{'reached' if summary['reached_goal'] else 'not reached'}")
        data = self.episode_encoder.encode(P.pack(P.EPISODE_FIELDS, summary))
        self.episode_pub.publish(data)
        if self.bag is not None:
            self._record(P.EPISODE_TOPIC, data)
            self.unflushed = True

    def publish_scene(self, k):
        pass

    # --- recording (nodes/recording.py) ----------------------------------------------
    def _open_bag(self):
        cfg = self.cfg
        self.last_episode = n_episodes(cfg.params) - 1
        # chunks compressed off the lockstep's thread: ~0.1 ms a tick at K = 30
        self.bag = open_world_bag(self, cfg.record, cfg.record_metadata,
                                  batch_topics(self.n_robots, cfg.record_deltas,
                                               records_commands(cfg.record_commands,
                                                                cfg.trials)),
                                  self._bag_listen(),
                                  self._record, background_chunks=True)
        self.finals_recorded = {i: set() for i in range(self.n_robots)}   # their trials

    def _bag_listen(self) -> dict:
        """The topics only the bag takes (the learners' deltas when ``record_deltas``),
        and their QoS."""
        return {P.robot_topic(i, "q_delta"): qos.STEP_READER_QOS
                for i in range(self.n_robots)} if self.cfg.record_deltas else {}

    def handover(self) -> dict | None:
        """What a rejoin carries over (nodes/runner.py); from here this node's
        destroy_node leaves the bag open for the new node.  None once the run is done."""
        if self.finished.done() or self.world.done:
            return None
        self.handed_over = True
        return {name: getattr(self, name, None) for name in self.CARRIED}

    def on_table(self, robot, data: bytes):
        """A learner's per-trial snapshot: into the bag as ``record_tables`` says."""
        bad = integrity.check_array(self.key, P.robot_topic(robot, "q_table"), data)
        if bad:
            self._count(bad)
            return
        values = cdr.float64_array_head(data, len(P.SNAPSHOT_HEADER))
        if values is None or len(values) < len(P.SNAPSHOT_HEADER):
            self._count("bad_table")
            return
        header = dict(zip(P.SNAPSHOT_HEADER, (float(v) for v in values)))
        if header["robot"] != robot or not math.isfinite(header["trial"] + header["episode"]):
            self._count("bad_table")
            return
        old = self.snapshots.newest(robot, int(header["trial"]))
        if old is not None and old[1] == data:
            return      # the same one again (latched: re-delivered after a rejoin)
        self.snapshots.add(robot, header, bytes(data))
        if self.bag is None:
            return
        final = header["episode"] == self.last_episode
        if self.cfg.record_tables == "all" or (final and self.cfg.record_tables == "last"):
            self._record(P.robot_topic(robot, "q_table"), data)
        if final:
            self.finals_recorded[robot].add(int(header["trial"]))
            if self.cfg.record_tables != "none":
                self.bag.flush()        # a trial's result on disk (a killed world keeps it)

    def _finish_recording(self):
        """Exit once every trial's final snapshot is in (or after 5 s)."""
        if all(len(t) >= self.world.k for t in self.finals_recorded.values()) \
                or time.monotonic() > self._finish_deadline:
            self._finish()

    def _record(self, topic, data):
        if self.bag is not None:
            write_record(self.bag, topic, data, self.world.tick * self.world.tick_ns)

    def destroy_node(self):
        if self.bag is not None and not self.handed_over:
            self.bag.close()
        super().destroy_node()


@dataclass(frozen=True)
class BatchLearnerConfig:
    trials: int
    robot_id: int
    checkpoint: str
    observers: int
    delta_observers: int
    world_timeout: float
    algorithm: str
    seed: int
    params: ModelParams


_LEARNER = {p.name: p for p in single_learner.PARAMETERS}
CHECKPOINT_SUFFIX = ".journal"     # the default file: robot_<i>.journal
LEARNER_PARAMETERS = (
    _TRIALS, _LEARNER["robot_id"],
    NodeParam("checkpoint", "", "file for the K rows' snapshots (a journal of the changed "
              "entries, team/batch_checkpoint.py): loaded at start if it exists, appended at "
              "each episode end; '' = a default file of this run under $ROS_HOME "
              "(~/.ros)/boxpush/checkpoints/, removed when the run is done"),
    NodeParam("observers", 0, "subscribers of this robot's q_table to wait for before ready "
              "(monitors, and the world, which keeps the snapshots for a restarted learner)",
              0, 1000),
    _LEARNER["delta_observers"], _LEARNER["world_timeout"],
) + team_parameters("base seed, as given to batch_world_sim")


class BatchLearnerNode(Node):
    # what a rejoin (nodes/runner.py: a new DDS participant after a stall) carries over:
    # its identity and memory (the core), what it knows of its peers, what it last sent,
    # its checkpoint journal (and the thread writing it)
    CARRIED = ("core", "known_peers", "last_step", "recent", "checkpoint", "journal")

    def __init__(self, name: str = "learner", carry: dict | None = None, **node_kwargs):
        super().__init__(name, **node_kwargs)
        self.cfg = cfg = read_config(self, BatchLearnerConfig, LEARNER_PARAMETERS)
        self.robot_id = me = cfg.robot_id
        self.key = key = read_team_key(self)    # None: no team key, nothing signed
        self.handed_over = False
        if carry:
            self.core, self.checkpoint, self.journal = \
                carry["core"], carry["checkpoint"], carry["journal"]
        else:
            self.core = BatchLearnerCore(cfg.params, cfg.algorithm, me, cfg.trials, cfg.seed)
            self._start_checkpoint(cfg)
        spec = self.core.spec
        self.finished = Future()
        self.ready_sent = False
        # the peers whose deltas it reads (none for a K > 1 shared replica: it takes
        # every robot's transition from the step records, BatchLearnerCore.peers)
        self.peers = self.core.peers
        self.cmd_pub = self.create_publisher(Float64MultiArray, P.robot_topic(me, CMD_LEAF),
                                             qos.STEP_QOS)
        self.delta_pub = self.create_publisher(Float64MultiArray, P.robot_topic(me, "q_delta"),
                                               qos.STEP_QOS)
        self.table_pub = self.create_publisher(Float64MultiArray, P.robot_topic(me, "q_table"),
                                               table_qos(cfg.trials))
        self.ready_pub = self.create_publisher(Header, P.robot_topic(me, "ready"),
                                               qos.LATCHED_QOS)
        self.step_sub = self.create_subscription(Float64MultiArray, P.STEP_TOPIC, self.on_step,
                                                 qos.STEP_READER_QOS, raw=True)
        # a restarted learner's snapshots, handed back by the world (msg_docs/recovery.md)
        self.restore_sub = self.create_subscription(
            Float64MultiArray, P.robot_topic(me, "restore"), self.on_restore,
            qos.RESTORE_READER_QOS, raw=True)
        self.peer_subs = [self.create_subscription(
            Float64MultiArray, P.robot_topic(j, "q_delta"),
            lambda data, j=j: self.on_delta(j, data), qos.STEP_READER_QOS, raw=True)
            for j in self.peers]
        # identities (msg_docs/recovery.md): a peer's deltas count only with the identity it
        # announced on its latched progress topic; one identity for a robot's K learners
        self.progress_pub = self.create_publisher(Float64MultiArray, P.robot_topic(me, "progress"),
                                                  qos.LATCHED_QOS)
        # (and every other robot's, peer or not: a learner that finished its trials stays
        # until the others report theirs finished too, finish_when_all_are)
        self.others = [j for j in range(spec.n_robots) if j != me]
        self.others_finished = set()
        for j in self.others:     # (raw: a team key's MAC is checked on the bytes)
            self.create_subscription(Float64MultiArray, P.robot_topic(j, "progress"),
                                     lambda data, j=j: self.on_progress(j, data),
                                     qos.LATCHED_READER_QOS, raw=True)
        # the rows' progress (msg_docs/recovery.md): at start-up and whenever it changes
        self.progress_encoder = integrity.array_codec(
            key, P.robot_topic(me, "progress"), progress_layout(cfg.trials),
            cfg.trials * len(P.PROGRESS_FIELDS))
        self.known_peers = set()
        self.last_step = None       # the newest step record's bytes (a repeat: re-send)
        self.recent = deque(maxlen=P.resend_window(spec.n_robots))   # (publisher, bytes) sent last
        if carry:
            self.known_peers, self.last_step = carry["known_peers"], carry["last_step"]
            new_pub = {id(carry["cmd_pub"]): self.cmd_pub, id(carry["delta_pub"]): self.delta_pub}
            self.recent.extend((new_pub[id(pub)], data) for pub, data in carry["recent"])
            self.core.progress_changed = True   # its latched progress, on the new writer
        self.publish_progress()
        n_cmd, n_delta = len(P.BATCH_COMMAND_FIELDS), len(P.DELTA_FIELDS)
        self.cmd_encoder = integrity.array_codec(
            key, P.robot_topic(me, CMD_LEAF), P.batched_layout(P.BATCH_COMMAND_LAYOUT, cfg.trials),
            cfg.trials * n_cmd)
        delta_layout = P.batched_layout(P.DELTA_LAYOUT, cfg.trials)
        self.delta_encoder = integrity.array_codec(key, P.robot_topic(me, "q_delta"),
                                                   delta_layout, cfg.trials * n_delta)
        self.check_delta = {j: integrity.array_check(key, P.robot_topic(j, "q_delta"),
                                                     delta_layout, cfg.trials * n_delta)
                            for j in self.peers}
        self.snapshot_encoder = integrity.array_codec(
            key, P.robot_topic(me, "q_table"), P.snapshot_layout(1),
            len(P.SNAPSHOT_HEADER) + N_STATES * N_ACTIONS, data_offset=len(P.SNAPSHOT_HEADER))
        # the world's batched step records, read without a layout walk (cdr view)
        self.step_reader = integrity.array_codec(
            key, P.STEP_TOPIC, P.batched_step_layout(spec.n_robots, cfg.trials),
            cfg.trials * self.core.row_length)
        self.check_step = self.step_reader.check if key else integrity.array_check(None, "")
        self.ready_timer = self.create_timer(0.02, self.check_ready)
        self.started_at = self.last_step_time = self.last_new_time = self.last_waiting_log = \
            time.monotonic()
        self.watchdog = self.create_timer(min(1.0, cfg.world_timeout / 4), self.check_world)
        self.drop_report = DropReport(self, self.core.dropped)
        self.get_logger().info(f"robot {me} ({cfg.algorithm}, {cfg.trials} trials per tick) "
                               "waiting for the world and its peers")

    def _start_checkpoint(self, cfg):
        """The rows' checkpoint journal (msg_docs/recovery.md, "The batched learner's
        checkpoint"): ``checkpoint`` or the K = 1 learner's default location
        (nodes/learner.py ``checkpoint_path``); a file left by an unfinished run is
        taken up (each row restored from its kept snapshots) and rewritten afresh."""
        output_file_parameter(self, "checkpoint")   # its folder exists and is writable
        self.checkpoint = single_learner.checkpoint_path(self, cfg, CHECKPOINT_SUFFIX)
        rows = {}
        if os.path.exists(self.checkpoint):
            rows, torn = batch_checkpoint.load(self.checkpoint, cfg.trials, cfg.robot_id)
            restored = batch_checkpoint.restore_rows(self.core, rows)
            at = ", ".join(f"{k}:{e}" for k, e in restored.items())
            self.get_logger().warn(
                f"restored {len(restored)} trial(s) from {self.checkpoint} (trial:episode "
                f"of the snapshot {at or 'none'}"
                + ("" if cfg.checkpoint else "; left by an unfinished run of this command")
                + (f"; a torn last record of {torn} bytes ignored" if torn else "") + ")")
        self.journal = batch_checkpoint.CheckpointJournal(self.checkpoint, cfg.trials,
                                                          cfg.robot_id, rows)

    def handover(self) -> dict | None:
        """What a rejoin carries over (nodes/runner.py); from here this node's
        destroy_node leaves the checkpoint journal open for the new node."""
        if self.finished.done():
            return None
        self.handed_over = True
        return {name: getattr(self, name) for name in (*self.CARRIED, "cmd_pub", "delta_pub")}

    def ready_endpoints(self) -> dict:
        """The endpoints readiness waits for (handshake.endpoints_matched's arguments)."""
        return dict(readers=[(self.cmd_pub, 1),
                             (self.delta_pub, len(self.peers) + self.cfg.delta_observers),
                             (self.table_pub, self.cfg.observers)],
                    writers=[(s, 1) for s in (self.step_sub, self.restore_sub,
                                              *self.peer_subs)])

    def check_ready(self):
        if self.ready_sent:
            return
        if endpoints_matched(**self.ready_endpoints()) and self.known_peers >= set(self.peers):
            announce_ready(self, self.ready_pub, self.robot_id, self.core.identity,
                           self.ready_timer, f"robot {self.robot_id} ({self.cfg.trials} trials)",
                           self.key)
            self.ready_sent = True

    def _forged(self, bad) -> bool:
        """Count a message the team key refuses (``bad``: check's verdict)."""
        if bad:
            self.core.dropped.add(bad)
        return bool(bad)

    def on_progress(self, robot, data: bytes):
        if self._forged(integrity.check_array(self.key, P.robot_topic(robot, "progress"), data)):
            return
        try:
            values = cdr.float64_array_values(data)
            if values is None:
                raise P.MessageError("not a Float64MultiArray")
            rows = unpack_progress(values, self.cfg.trials)
        except P.MessageError:
            self.core.dropped.add("malformed")
            return
        identity = rows[0]["identity"]
        n_eps = self.core.cfg.n_episodes
        if all(trial_finished(r, k, n_eps) for k, r in enumerate(rows)):
            self.others_finished.add(robot)
        else:
            self.others_finished.discard(robot)
        self.core.set_peer_identity(robot, identity)
        self.known_peers.add(robot)
        if self.core.done:
            self.pump()         # it may wait for this one to finish

    def _send(self, pub, data: bytes):
        pub.publish(data)
        self.recent.append((pub, data))

    def publish_progress(self):
        progress = self.core.take_progress()
        if progress is not None:
            self.progress_pub.publish(self.progress_encoder.encode(pack_progress(progress)))

    def check_world(self):
        """Liveness: a learner whose world is gone gives up (its rows' snapshots are in
        its checkpoint journal, where the same command finds them)."""
        now = time.monotonic()
        waited = now - self.last_step_time
        if self.finished.done():
            return
        if waited < self.cfg.world_timeout:
            stuck = now - self.last_new_time
            if not self.ready_sent:
                if now - self.last_waiting_log >= NOT_READY_LOG_S:
                    self.get_logger().warn(self.not_ready_text(now - self.started_at))
                    self.last_waiting_log = now
                return
            if stuck >= single_learner.WAITING_LOG_S \
                    and now - self.last_waiting_log >= single_learner.WAITING_LOG_S:
                # (as the K = 1 learner's line) its rows, the ticks they processed last
                # and the stages they are at (batch_kernel: 0 idle ... 7 done), and what
                # its DDS sees, while it waits (re-sent records may keep coming)
                rows = self.core.rows.ints
                ticks = ", ".join(f"{int(t)}/{int(g)}"
                                  for t, g in rows[:, [K.LAST_TICK, K.STAGE]])
                self.get_logger().warn(
                    f"robot {self.robot_id}: no new step record taken for {stuck:.0f} s (last "
                    f"step record {waited:.0f} s ago); its trials at (trial:episode) "
                    f"{self._rows_at()}, last tick/stage {ticks}; {self.graph_text()}")
                self.last_waiting_log = now
            return
        self.journal.wait()
        # (not ready: what it still waited for, too)
        graph = self.graph_text() if self.ready_sent else self.not_ready_text(now - self.started_at)
        self.get_logger().error(
            f"robot {self.robot_id}: no step record from batch_world_sim for {waited:.0f} s "
            f"(world_timeout), giving up with its trials at (trial:episode) "
            f"{self._rows_at()}; state saved in {self.checkpoint}; {graph}; dropped: "
            f"{self.drop_report.close()}")
        self.finished.set_result(1)

    def not_ready_text(self, waited: float) -> str:
        """Its line while it is not ready (handshake.not_ready_line)."""
        return not_ready_line(f"robot {self.robot_id} ({self.cfg.trials} trials)", waited,
                              self.ready_endpoints(), set(self.peers) - self.known_peers,
                              self.graph_text())

    def _rows_at(self) -> str:
        """Its rows' (trial:episode), for its waiting and giving-up lines."""
        rows = self.core.rows.ints
        return ", ".join(f"{int(t)}:{int(e)}" for t, e in rows[:, [K.TRIAL, K.EPISODE]])

    def graph_text(self) -> str:
        """Which of its lockstep peers' endpoints this learner's DDS sees now."""
        return learner_graph_text(self.step_sub, self.cmd_pub, self.delta_pub, self.peers,
                                  self.peer_subs)

    def on_step(self, data: bytes):
        # (the lockstep's hot path, once per tick: no call it does not need)
        self.last_step_time = time.monotonic()
        bad = self.check_step(data)
        if bad:
            self.core.dropped.add(bad)
            return
        core = self.core
        values = self.step_reader.view(data)
        new = values is not None and core.on_step(values)
        while core.took_before:
            k, episode = core.took_before.pop(0)
            self.get_logger().info(f"restored trial {k} after episode {episode} from the "
                                   "journal's snapshot before (handed the episode its newest "
                                   "one ended)")
        if data == self.last_step:
            # the waiting world re-sent its newest record: what it or a peer waits for
            # may be lost (msg_docs/recovery.md, "Stalls"): my recent commands and deltas
            # again (receivers drop what they have: stale, duplicate)
            for pub, msg in self.recent:
                pub.publish(msg)
        if new:     # (the world re-sends its last records in order: the older ones not)
            self.last_step, self.last_new_time = data, self.last_step_time
        self.pump()

    def on_restore(self, data: bytes):
        if self._forged(integrity.check_array(self.key, P.robot_topic(self.robot_id, "restore"),
                                              data)):
            return
        values = cdr.float64_array_values(data)
        try:
            if values is None:
                raise P.MessageError("not a Float64MultiArray")
            header, tables = P.unpack_snapshot(values, 1)
        except P.MessageError:
            self.core.dropped.add("malformed")
            return
        if header["robot"] != self.robot_id \
                or not self.core.restore(header, tables[0], handed_back=True):
            self.core.dropped.add("stale")
            return
        self.get_logger().info(f"restored trial {int(header['trial'])} after episode "
                               f"{int(header['episode'])} from the world's snapshot")
        self.pump()

    def on_delta(self, robot, data: bytes):
        if self._forged(self.check_delta[robot](data)):
            return
        values = self.delta_encoder.view(data)    # a peer's: the same layout as mine
        if values is not None:
            self.core.on_delta(robot, values)
        self.pump()

    def pump(self):
        core = self.core
        for out in core.poll():
            kind = type(out)
            if kind is BatchCommand:
                # the snapshots of the records before this one are in the file first
                # (msg_docs/recovery.md: a row's file never lags its newest episode end
                # when it acts in the next episode); usually written long since
                self.journal.wait()
                data = self.cmd_encoder.encode(out.rows)    # (K, 4) array
                self.cmd_pub.publish(data)
                self.recent.append((self.cmd_pub, data))
            elif kind is BatchDelta:
                # only to readers: a robot without peers (single, separate, a K > 1
                # shared replica) has none unless a world records them (record_deltas)
                # or a tool listens
                if self.peers or self.delta_pub.get_subscription_count():
                    self._send(self.delta_pub, self.delta_encoder.encode(out.rows))
            elif kind is Snapshot:   # raw: rclpy's data setter checks each value
                self.table_pub.publish(self.snapshot_encoder.encode(
                    P.pack_snapshot(out.tables, out.header)))
                self.journal.submit(out.header, out.tables[0])     # its own copy
        if core.progress_changed:
            self.publish_progress()
        if core.done and not self.finished.done() and self.finish_when_all_are():
            self.finish_checkpoint()
            self.table_pub.wait_for_all_acked(Duration(seconds=5))
            self.get_logger().info(f"robot {self.robot_id} done; "
                                   f"dropped: {self.drop_report.close()}")
            self.finished.set_result(0)

    def finish_when_all_are(self) -> bool:
        """A learner that finished its trials stays (its rows can still replay a trial's
        last episode) until every other robot's progress reports all its trials
        finished: a world lost before the others took a trial's end resumes with it
        (msg_docs/recovery.md).  Its checkpoint stays until then too."""
        return self.others_finished >= set(self.others)

    def finish_checkpoint(self):
        """The run is done: the journal written and closed; the default one removed (the
        same command starts afresh), as the K = 1 learner's."""
        j = self.journal
        j.close()
        self.get_logger().info(
            f"checkpoint journal: {j.records} snapshot(s) in {j.bytes_written} bytes written "
            f"({j.compactions} fresh copies), {j.waits} wait(s) of the lockstep for it, "
            f"{j.wait_s * 1e3:.1f} ms in all")
        if not self.cfg.checkpoint and os.path.exists(self.checkpoint):
            single_learner.remove_default_checkpoint(self.checkpoint)

    def destroy_node(self):
        if not self.handed_over:
            self.journal.close()            # what is queued is written
        super().destroy_node()


def world_main(argv=None) -> int:
    return spin_node(BatchWorldSimNode, argv, "batch_world_sim",
                     "Trial-batched simulation authority: K trials (worlds) per lockstep tick.",
                     params=WORLD_PARAMETERS)


def learner_main(argv=None) -> int:
    return spin_node(BatchLearnerNode, argv, "batch_learner",
                     "One robot's Q-learning for the K trials of a trial-batched team.",
                     params=LEARNER_PARAMETERS)
