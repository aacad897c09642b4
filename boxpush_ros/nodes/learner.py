"""``learner``: one robot's Q-learning, exchanging Q-values with its peers over topics.

    ros2 run boxpush_ros learner --ros-args -p robot_id:=1 -p algorithm:=cooperative \
        --params-file config/paper.yaml

Subscribes to the world's step record (which carries the box pose and the robots'
sector ranges: one message per observation); publishes its push command, a Q-delta
after each update and a Q-table snapshot at each episode end (transient local, so a
restarted learner catches up).  The logic is :class:`boxpush_ros.team.learner.LearnerCore`;
this node only moves messages.
"""

from __future__ import annotations

import contextlib
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import TwistStamped
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension

from ..core.params import ModelParams
from ..core.state import N_STATES
from ..core.world import N_ACTIONS
from ..team import cdr
from ..team import integrity
from ..team import protocol as P
from ..team.learner import Command, Delta, LearnerCore, Snapshot
from ..util import atomic_path
from . import qos
from .handshake import NOT_READY_LOG_S, announce_ready, endpoints_matched, learner_graph_text, \
    not_ready_line
from .ros_params import (NodeParam, output_file_parameter, read_config, read_team_key,
                         team_parameters)
from .runner import spin_node
from .status import DropReport, dropped_text

DESCRIPTION = "One robot's Q-learning node (single, separate, shared or cooperative)."
WAITING_LOG_S = 10.0    # without an observation processed this long: what it waits for


def snapshot_message(header: dict, tables: np.ndarray) -> Float64MultiArray:
    msg = Float64MultiArray()
    n_head = len(P.SNAPSHOT_HEADER)
    msg.layout.data_offset = n_head
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride)
                      for label, size, stride in P.snapshot_layout(tables.shape[0])]
    msg.data = P.pack_snapshot(tables, header)
    return msg


def save_checkpoint(path: str, header: dict, table: np.ndarray) -> None:
    """Atomically: a crash while saving leaves the previous checkpoint intact."""
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, table=table, **{k: np.float64(v) for k, v in header.items()})


def load_checkpoint(path: str):
    try:
        with np.load(path) as f:
            header = {k: float(f[k]) for k in P.SNAPSHOT_HEADER}
            table = np.array(f["table"], dtype=np.float64)
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"parameter 'checkpoint': cannot load '{path}' ({e})") from None
    if table.shape != (N_STATES, N_ACTIONS) or not np.isfinite(table).all():
        raise ValueError(f"parameter 'checkpoint': '{path}' is not a finite {N_STATES} x "
                         f"{N_ACTIONS} table")
    return header, table


def default_checkpoint(node, cfg, suffix: str = ".npz") -> str:
    """Where a learner keeps its state when ``checkpoint`` is '' (msg_docs/recovery.md):
    ``$ROS_HOME/boxpush/checkpoints/<key>/robot_<i>.npz`` (``ROS_HOME`` defaults to
    ``~/.ros``), ``<key>`` a digest of what makes the run: the ROS domain, the node's
    name, the algorithm, the seed, the robot and every model parameter.  The same
    command in the same domain finds it again; another run (another domain, name,
    parameter) does not, and a learner that finishes its run removes it."""
    import hashlib
    import json
    what = {"domain": os.environ.get("ROS_DOMAIN_ID", "0"),
            "node": node.get_fully_qualified_name(), "algorithm": cfg.algorithm,
            "seed": cfg.seed, "robot": cfg.robot_id,
            "params": {k: list(v) if isinstance(v, tuple) else v
                       for k, v in cfg.params.to_dict().items()}}
    if getattr(cfg, "trials", None) is not None:    # a batched learner's K trials
        what["trials"] = cfg.trials
    key = hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]
    home = os.environ.get("ROS_HOME") or os.path.join(os.path.expanduser("~"), ".ros")
    return os.path.join(home, "boxpush", "checkpoints", key, f"robot_{cfg.robot_id}{suffix}")


def checkpoint_path(node, cfg, suffix: str = ".npz") -> str:
    """The file a learner keeps its state in: ``checkpoint``, or the default location
    (:func:`default_checkpoint`, its folder created here); ValueError (one line) when
    that folder cannot be made.  The K = 1 and the batched learner's one rule."""
    if cfg.checkpoint:
        return cfg.checkpoint
    path = default_checkpoint(node, cfg, suffix)
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
    except OSError as e:
        raise ValueError(f"parameter 'checkpoint' = '': cannot create the default "
                         f"folder {os.path.dirname(path)} ({e.strerror}); "
                         f"set ROS_HOME or checkpoint") from None
    return path


def remove_default_checkpoint(path: str) -> None:
    """The run is done: its default checkpoint and that folder (this run's) go, so the
    same command starts afresh next time."""
    os.unlink(path)
    with contextlib.suppress(OSError):
        os.rmdir(os.path.dirname(path))


PARAMETERS = (
    NodeParam("robot_id", 0, "this robot's index (0-based)", 0, 2),
    NodeParam("checkpoint", "", "file for the Q-table (.npz): loaded at start if it exists, "
              "saved at each episode end; '' = a default file of this run under $ROS_HOME "
              "(~/.ros)/boxpush/checkpoints/, removed when the run is done"),
    NodeParam("exit_when_done", True, "exit when the world is done"),
    NodeParam("observers", 0, "subscribers of this robot's q_table (monitors, recorders) to "
              "wait for before ready", 0, 1000),
    NodeParam("delta_observers", 0, "subscribers of this robot's q_delta besides its peers "
              "(recorders) to wait for before ready", 0, 1000),
    NodeParam("world_timeout", 120.0, "seconds without a step record from the world (while it "
              "waits, the world re-sends one every step_timeout) after which this learner "
              "gives up and exits with code 1", 0.1, 1e6),
) + team_parameters("base seed, as given to world_sim")


@dataclass(frozen=True)
class LearnerConfig:
    """The learner's parameters, read once (``PARAMETERS`` documents each)."""
    robot_id: int
    checkpoint: str
    exit_when_done: bool
    observers: int
    delta_observers: int
    world_timeout: float
    algorithm: str
    seed: int
    params: ModelParams


class LearnerNode(Node):
    # what a rejoin (nodes/runner.py: a new DDS participant after a stall) carries over:
    # its identity and memory (the core), its checkpoint and the thread writing it
    CARRIED = ("core", "checkpoint", "saver", "last_save", "last_snapshot", "last_table")

    def __init__(self, name: str = "learner", carry: dict | None = None, **node_kwargs):
        super().__init__(name, **node_kwargs)
        self.config = cfg = read_config(self, LearnerConfig, PARAMETERS)
        self.robot_id = cfg.robot_id
        self.key = read_team_key(self)      # None: no team key, nothing signed
        self.handed_over = False
        output_file_parameter(self, "checkpoint")   # its folder exists and is writable
        if carry is None:
            self._start_state(cfg)
        else:
            self.__dict__.update(carry)
        self.last_step_time = time.monotonic()
        self.finished = Future()
        self.ready_sent = False
        self.published_progress = None
        n = self.core.spec.n_robots
        self.peers = [j for j in range(n) if j != self.robot_id] \
            if (self.core.shared or self.core.spec.cooperative) else []
        self._create_publishers()
        self._create_subscriptions()
        self.cmd_frame = P.robot_frame(self.robot_id)
        me, key = self.robot_id, self.key
        self.delta_encoder = integrity.array_codec(key, P.robot_topic(me, "q_delta"),
                                                   P.DELTA_LAYOUT, len(P.DELTA_FIELDS))
        self.progress_encoder = integrity.array_codec(
            key, P.robot_topic(me, "progress"),
            [(",".join(P.PROGRESS_FIELDS), len(P.PROGRESS_FIELDS), len(P.PROGRESS_FIELDS))],
            len(P.PROGRESS_FIELDS))
        self.snapshot_encoder = integrity.array_codec(
            key, P.robot_topic(me, "q_table"), P.snapshot_layout(1),
            len(P.SNAPSHOT_HEADER) + N_STATES * N_ACTIONS, data_offset=len(P.SNAPSHOT_HEADER))
        # the readers of the lockstep records: ``read`` checks the team key's MAC (none
        # without a key) and takes the values, a writer's own layout without a layout walk
        self.step_reader = integrity.array_codec(key, P.STEP_TOPIC, P.step_layout(n),
                                                 P.step_length(n))
        self.delta_readers = {j: integrity.array_codec(key, P.robot_topic(j, "q_delta"),
                                                       P.DELTA_LAYOUT, len(P.DELTA_FIELDS))
                              for j in self.peers}
        self.ready_timer = self.create_timer(0.02, self.check_ready)
        self.drop_report = DropReport(self, self.core.dropped)
        self.last_waiting_log = self.last_advance = self.started_at = time.monotonic()
        self.advanced_to = None     # the last tick processed, as last seen
        self.watchdog = self.create_timer(min(1.0, cfg.world_timeout / 4), self.check_world)
        self.publish_progress()
        if carry is not None and self.last_table is not None:
            # its latched last snapshot, on the new writer (the old one's went with it)
            self.table_pub.publish(self.last_table)
        self.get_logger().info(f"robot {self.robot_id} ({cfg.algorithm}) waiting for the world "
                               "and its peers")

    def _start_state(self, cfg):
        """The state a rejoin carries over (``CARRIED``), at the process's start."""
        self.core = LearnerCore(cfg.params, cfg.algorithm, cfg.robot_id, cfg.seed)
        self.checkpoint = checkpoint_path(self, cfg)
        if os.path.exists(self.checkpoint):
            header, table = load_checkpoint(self.checkpoint)
            if not self.core.restore(header, table):
                raise ValueError(f"parameter 'checkpoint': '{self.checkpoint}' holds robot "
                                 f"{int(header['robot'])}'s table, not robot {self.robot_id}'s")
            self.get_logger().warn(f"restored Q-table from {self.checkpoint} (trial "
                                   f"{self.core.trial}, episode {self.core.episode}"
                                   + ("" if cfg.checkpoint else "; left by an unfinished run "
                                      "of this command") + ")")
        self.saver = ThreadPoolExecutor(max_workers=1, thread_name_prefix="checkpoint")
        self.last_save = None
        self.last_snapshot = None
        self.last_table = None      # the last snapshot message (a rejoin publishes it again)

    def handover(self) -> dict | None:
        """What a rejoin carries over (nodes/runner.py); from here this node's
        destroy_node leaves the checkpoint thread running for the new node."""
        if self.finished.done():
            return None
        self.handed_over = True
        return {name: getattr(self, name) for name in self.CARRIED}

    def _create_publishers(self):
        me = self.robot_id
        self.cmd_topic = P.robot_topic(me, "cmd")
        self.cmd_pub = self.create_publisher(TwistStamped, P.robot_topic(me, "cmd"), qos.STEP_QOS)
        self.delta_pub = self.create_publisher(Float64MultiArray, P.robot_topic(me, "q_delta"),
                                               qos.STEP_QOS)
        self.table_pub = self.create_publisher(Float64MultiArray, P.robot_topic(me, "q_table"),
                                               qos.LATCHED_QOS)
        self.ready_pub = self.create_publisher(Header, P.robot_topic(me, "ready"), qos.LATCHED_QOS)
        self.progress_pub = self.create_publisher(Float64MultiArray, P.robot_topic(me, "progress"),
                                                  qos.LATCHED_QOS)

    def _create_subscriptions(self):
        # Step records and peers' deltas arrive raw (CDR bytes) and are read with
        # team.cdr: an rclpy message object per delivery would cost more than the logic.
        self.world_subs = [self.create_subscription(
            Float64MultiArray, P.STEP_TOPIC, self.on_step, qos.STEP_READER_QOS, raw=True)]
        self.peer_subs = [self.create_subscription(
            Float64MultiArray, P.robot_topic(j, "q_delta"),
            lambda data, j=j: self.on_delta(j, data), qos.STEP_READER_QOS, raw=True)
            for j in self.peers]
        # Peers' identities (their deltas count only with them), the world's hand-back of
        # this robot's episode-start snapshot after a restart (msg_docs/recovery.md).
        # (raw: a team key's MAC is checked on the bytes)
        for j in self.peers:
            self.create_subscription(Float64MultiArray, P.robot_topic(j, "progress"),
                                     lambda data, j=j: self.on_progress(j, data),
                                     qos.LATCHED_READER_QOS, raw=True)
        restore = P.robot_topic(self.robot_id, "restore")
        self.restore_sub = self.create_subscription(
            Float64MultiArray, restore, lambda data: self.on_table(self.robot_id, data, restore),
            qos.RESTORE_READER_QOS, raw=True)
        # Its own last snapshot (a restart, while another publisher of it lives); a shared
        # replica also reads its peers' (to compare replicas).
        for j in ([self.robot_id] + (self.peers if self.core.shared else [])):
            self.create_subscription(Float64MultiArray, P.robot_topic(j, "q_table"),
                                     lambda data, j=j: self.on_table(j, data),
                                     qos.LATCHED_READER_QOS, raw=True)

    # --- readiness: every endpoint matched, so no lockstep message is lost ----------
    def ready_endpoints(self) -> dict:
        """The endpoints that must be matched before ``ready`` (endpoints_matched's
        arguments)."""
        # q_table readers: this learner itself, the world (it keeps the snapshot for a
        # restart), shared peers, and the observers.
        table_readers = 2 + (len(self.peers) if self.core.shared else 0) \
            + self.config.observers
        return {"readers": [(self.cmd_pub, 1),
                            (self.delta_pub, len(self.peers) + self.config.delta_observers),
                            (self.table_pub, table_readers)],
                "writers": [(s, 1) for s in (*self.world_subs, *self.peer_subs,
                                             self.restore_sub)]}

    def not_ready_text(self, waited: float) -> str:
        """Its line while it is not ready (handshake.not_ready_line, as the batched
        learner's)."""
        return not_ready_line(f"robot {self.robot_id} ({self.core.algorithm})", waited,
                              self.ready_endpoints(),
                              set(self.peers) - set(self.core.peer_identity), self.graph_text())

    def check_ready(self):
        if self.ready_sent:
            return
        matched = endpoints_matched(**self.ready_endpoints())
        if matched and all(j in self.core.peer_identity for j in self.peers):
            announce_ready(self, self.ready_pub, self.robot_id, self.core.identity,
                           self.ready_timer, f"robot {self.robot_id} ({self.core.algorithm})",
                           self.key)
            self.ready_sent = True

    # --- inputs -----------------------------------------------------------------------
    def _values(self, data: bytes):
        """A raw Float64MultiArray's data, or None (counted malformed) if it is not one."""
        values = cdr.float64_array_values(data)
        if values is None:
            self.core.dropped["malformed"] += 1
        return values

    def _forged(self, bad) -> bool:
        """Count a message the team key refuses (``bad``: check's verdict)."""
        if bad:
            self.core.dropped[bad] += 1
        return bool(bad)

    def on_step(self, data: bytes):
        self.last_step_time = time.monotonic()
        bad, values = self.step_reader.read(data)
        if self._forged(bad):
            return
        self.core.on_step(values)   # a record again: poll sends my answers again
        self.pump()

    def on_progress(self, robot, data: bytes):
        if self._forged(integrity.check_array(self.key, P.robot_topic(robot, "progress"), data)):
            return
        try:
            values = cdr.float64_array_values(data)
            if values is None:
                raise P.MessageError("not a Float64MultiArray")
            identity = P.unpack(P.PROGRESS_FIELDS, values, "progress")["identity"]
        except P.MessageError:
            self.core.dropped["malformed"] += 1
            return
        self.core.set_peer_identity(robot, identity)

    def publish_progress(self):
        key = self.core.progress_key()
        if key != self.published_progress:
            self.progress_pub.publish(self.progress_encoder.encode(
                P.pack(P.PROGRESS_FIELDS, self.core.progress())))
            self.published_progress = key

    def check_world(self):
        """Liveness: a learner whose world is gone gives up (its state is saved)."""
        waited = time.monotonic() - self.last_step_time
        if self.finished.done():
            return
        if waited < self.config.world_timeout:
            now = time.monotonic()
            if not self.ready_sent:
                if now - self.last_waiting_log >= NOT_READY_LOG_S:
                    self.get_logger().warn(self.not_ready_text(now - self.started_at))
                    self.last_waiting_log = now
                return
            stuck = now - self.last_advance
            if stuck >= WAITING_LOG_S and now - self.last_waiting_log >= WAITING_LOG_S:
                # what it waits for, and what its DDS sees, while it waits (step records
                # may keep coming: the world re-sends them while it waits too)
                self.get_logger().warn(
                    f"robot {self.robot_id}: no observation processed for {stuck:.0f} s "
                    f"(last step record {waited:.0f} s ago); waiting for "
                    f"{self.core.waiting_for()}; {self.graph_text()}")
                self.last_waiting_log = now
            return
        self.saved()
        if self.last_snapshot is not None:
            where = f"; state saved in {self.checkpoint}"
        elif os.path.exists(self.checkpoint):
            where = f"; state (the one it started from) in {self.checkpoint}"
        else:
            where = "; no episode finished, nothing to save"
        # (not ready: what it still waited for, too)
        graph = self.graph_text() if self.ready_sent \
            else self.not_ready_text(time.monotonic() - self.started_at)
        self.get_logger().error(
            f"robot {self.robot_id}: no step record from world_sim for {waited:.0f} s "
            f"(world_timeout), giving up at trial {self.core.trial} episode {self.core.episode}"
            f"{where}; it waited for {self.core.waiting_for()}; {graph}; dropped: "
            f"{self.drop_report.close()}")
        self.finished.set_result(1)

    def graph_text(self) -> str:
        """Which of its lockstep peers' endpoints this learner's DDS sees now."""
        return learner_graph_text(self.world_subs[0], self.cmd_pub, self.delta_pub,
                                  self.peers, self.peer_subs)

    def on_delta(self, robot, data: bytes):
        bad, values = self.delta_readers[robot].read(data)
        if self._forged(bad):
            return
        self.core.on_delta(robot, values)
        self.pump()

    def on_table(self, robot, data: bytes, topic: str | None = None):
        """A snapshot on robot's q_table (or, ``topic``, this robot's restore)."""
        if self._forged(integrity.check_array(self.key, topic or P.robot_topic(robot, "q_table"),
                                              data)):
            return
        values = self._values(data)
        got = None if values is None else self.core.on_snapshot(values)
        if got is None:
            self.get_logger().warn(f"dropped a malformed Q-table on robot {robot}'s topic "
                                   f"(dropped so far: {dropped_text(self.core.dropped)})",
                                   throttle_duration_sec=5.0)
            return
        header, tables = got
        # A restarted learner continues from its own snapshot (the world's hand-back on
        # restore, or its own q_table while another publisher of it lives), never from a
        # peer's: the team replays the episode after this robot's own last snapshot.
        # (LearnerCore.restore: only before it has processed an observation; a hand-back
        # that comes later is kept for the replay it announces)
        if header["robot"] == self.robot_id \
                and self.core.restore(header, tables[0], handed_back=topic is not None):
            self.get_logger().info(f"caught up from robot {int(header['robot'])}'s snapshot "
                                   f"(trial {self.core.trial}, episode {self.core.episode})")
            self.pump()
        elif robot != self.robot_id and self.last_snapshot is not None \
                and (header["trial"], header["episode"]) == self.last_snapshot[:2] \
                and not np.array_equal(tables[0], self.last_snapshot[2]):
            self.core.dropped["replica_mismatch"] += 1
            self.get_logger().error(f"shared replica differs from robot {robot}'s after episode "
                                    f"{int(header['episode'])}")

    # --- outputs ----------------------------------------------------------------------
    def send(self, out):
        if isinstance(out, Command):
            sec, nsec = P.split_stamp(out.stamp_ns)
            (tx, ty, rot), identity = out.effect, float(self.core.identity)   # cmd.md
            frame = self.cmd_frame
            if self.key is not None:    # the team key's MAC in the frame (cmd.md)
                frame = integrity.signed_frame(self.key, self.cmd_topic, frame,
                                               integrity.twist_payload(sec, nsec, tx, ty, rot,
                                                                       identity))
            # serialized here: a TwistStamped object costs twice the raw publish
            self.cmd_pub.publish(cdr.twist_stamped_bytes(sec, nsec, frame, (tx, ty, identity),
                                                         (0.0, 0.0, rot)))
        else:
            self.delta_pub.publish(self.delta_encoder.encode(P.pack(P.DELTA_FIELDS, out.fields)))

    def pump(self):
        # Commands first: the world waits for them, nobody waits for a delta as long.
        outs = self.core.poll()
        for out in sorted(outs, key=lambda m: not isinstance(m, Command)) if outs else ():
            if isinstance(out, (Command, Delta)):
                self.send(out)
            elif isinstance(out, Snapshot):
                self.last_table = self.snapshot_encoder.encode(
                    P.pack_snapshot(out.tables, out.header))
                self.table_pub.publish(self.last_table)
                self.last_snapshot = (float(out.header["trial"]), float(out.header["episode"]),
                                      out.tables[0])
                # written by a thread of its own, in order: the lockstep does not wait
                # for the disk (a kill loses at most this one; the previous stays whole)
                self.last_save = self.saver.submit(save_checkpoint, self.checkpoint,
                                                   out.header, out.tables[0])
        self.publish_progress()
        if self.core.last_tick != self.advanced_to:     # (the waiting log's clock)
            self.advanced_to, self.last_advance = self.core.last_tick, time.monotonic()
        if self.core.done:
            self._finish()

    def _finish(self):
        """What a learner does once its core is done (each step once)."""
        if not self.config.checkpoint and os.path.exists(self.checkpoint):
            self.saved()
            remove_default_checkpoint(self.checkpoint)
        if not self.drop_report.closed:
            self.get_logger().info(f"robot {self.robot_id} done; dropped: "
                                   f"{self.drop_report.close()}")
        if not self.finished.done():
            if self.config.exit_when_done:
                self.table_pub.wait_for_all_acked(Duration(seconds=5))
                self.finished.set_result(0)

    def saved(self):
        """Wait until the last checkpoint is on disk (an error saving it is raised)."""
        if self.last_save is not None:
            self.last_save.result()

    def destroy_node(self):
        if not self.handed_over:
            self.saver.shutdown(wait=True)      # the last checkpoint is on disk
        super().destroy_node()


def main(argv=None) -> int:
    return spin_node(LearnerNode, argv, "learner", DESCRIPTION, params=PARAMETERS)
