"""Test bags without DDS: run the transport-free team and write what the nodes would publish.

``record_team_bag`` drives a :class:`WorldSim` and its :class:`LearnerCore` robots
with the in-memory team driver :class:`boxpush_ros.team.loopback.Loopback` (in-order
delivery) and writes each published message to a rosbag2 MCAP bag, with the topics,
types and layouts of the real nodes (``nodes.world_sim``, ``nodes.learner``,
``nodes.scene``).  Tests and ``bench/bench_bag_read.py`` use it until/besides the
``recorder`` node.
"""

from __future__ import annotations

import array
import json

from ..bag.writer import BagWriter
from ..team import protocol as P
from ..team.loopback import Loopback

__all__ = ["record_team_bag"]


def record_team_bag(path, params, algorithm, trials=1, base_seed=0, *, max_ticks=None,
                    robot_topics=True, custom_data=True, compression="zstd",
                    legacy_step=False):
    """Run a team and record it to the bag directory ``path``.

    ``max_ticks`` stops after that many observations (a recording cut short);
    ``robot_topics=False`` leaves out scan/cmd/q_delta (q_table is always written);
    ``custom_data`` writes {"algorithm", "params"} into the bag metadata;
    ``legacy_step`` writes 13-field step records (pose only on box_pose).
    Returns (world, learners, {robot: last snapshot table})."""
    cd = None
    if custom_data:
        cd = {"algorithm": algorithm,
              "params": json.dumps({k: (list(v) if isinstance(v, tuple) else v)
                                    for k, v in params.to_dict().items()})}
    with BagWriter(path, compression=compression, custom_data=cd) as bag:
        team = _BagTeam(bag, params, algorithm, trials, base_seed, robot_topics, legacy_step)
        return team.run(max_ticks)


class _BagTeam(Loopback):
    """The in-memory team, writing every published message to ``bag``."""

    def __init__(self, bag, params, algorithm, trials, base_seed, robot_topics, legacy_step):
        from geometry_msgs.msg import PoseStamped, TwistStamped
        from sensor_msgs.msg import LaserScan

        from ..nodes.world_sim import step_message

        super().__init__(params, algorithm, trials, base_seed)
        self.bag, self.robot_topics, self.legacy_step = bag, robot_topics, legacy_step
        self.clock = 1_700_000_000_000_000_000
        n = self.world.spec.n_robots
        self.step_fields = P.STEP_FIELDS[:13] if legacy_step else P.STEP_FIELDS
        bag.add_topic(P.CLOCK_TOPIC, "rosgraph_msgs/msg/Clock")
        bag.add_topic(P.STEP_TOPIC, "std_msgs/msg/Float64MultiArray")
        bag.add_topic(P.BOX_POSE_TOPIC, "geometry_msgs/msg/PoseStamped")
        bag.add_topic(P.EPISODE_TOPIC, "std_msgs/msg/Float64MultiArray")
        bag.add_topic(P.SCENE_TOPIC, "visualization_msgs/msg/MarkerArray")
        for i in range(n):
            bag.add_topic(P.robot_topic(i, "q_table"), "std_msgs/msg/Float64MultiArray")
            if robot_topics:
                bag.add_topic(P.robot_topic(i, "scan"), "sensor_msgs/msg/LaserScan")
                bag.add_topic(P.robot_topic(i, "cmd"), "geometry_msgs/msg/TwistStamped")
                bag.add_topic(P.robot_topic(i, "q_delta"), "std_msgs/msg/Float64MultiArray")
        self.pose = PoseStamped()
        self.pose.header.frame_id = P.WORLD_FRAME
        self.scans = []
        for i in range(n):
            s = LaserScan()
            s.header.frame_id = P.robot_frame(i)
            s.angle_increment = 2.0 * 3.141592653589793 / 8
            s.angle_max = 7 * s.angle_increment
            s.range_max = float(params.sensing_radius)
            self.scans.append(s)
        self.step_msg = _labelled(",".join(self.step_fields), [0.0] * len(self.step_fields)) \
            if legacy_step else step_message(n)
        self.cmd = TwistStamped()

    def put(self, topic, msg):
        from rclpy.serialization import serialize_message

        self.clock += 1000
        self.bag.write(topic, serialize_message(msg), self.clock)

    def publish_observation(self, o):
        from rosgraph_msgs.msg import Clock

        sec, nsec = P.split_stamp(o.stamp_ns)
        clk = Clock()
        clk.clock.sec, clk.clock.nanosec = sec, nsec
        self.put(P.CLOCK_TOPIC, clk)
        pose = self.pose
        pose.header.stamp.sec, pose.header.stamp.nanosec = sec, nsec
        pose.pose.position.x, pose.pose.position.y = o.pose[0], o.pose[1]
        pose.pose.orientation.z, pose.pose.orientation.w = o.pose[2], o.pose[3]
        self.put(P.BOX_POSE_TOPIC, pose)
        if self.robot_topics:
            for i, scan in enumerate(self.scans):
                scan.header.stamp.sec, scan.header.stamp.nanosec = sec, nsec
                scan.ranges = array.array("f", o.ranges[i].tolist())
                self.put(P.robot_topic(i, "scan"), scan)
        self.step_msg.data = array.array("d", P.pack(self.step_fields, o.step) if self.legacy_step
                                         else P.pack_step(o.step, o.ranges))
        self.put(P.STEP_TOPIC, self.step_msg)
        super().publish_observation(o)

    def publish_episode(self, summary):
        self.put(P.EPISODE_TOPIC, _labelled(",".join(P.EPISODE_FIELDS),
                                            P.pack(P.EPISODE_FIELDS, summary)))

    def publish_scene(self):
        from builtin_interfaces.msg import Time

        from ..nodes.scene import scene_markers

        self.put(P.SCENE_TOPIC, scene_markers(self.world, Time(sec=1_700_000_000)))

    def on_command(self, robot, cmd):
        if self.robot_topics:
            m = self.cmd
            m.header.frame_id = P.robot_frame(robot)
            m.header.stamp.sec, m.header.stamp.nanosec = P.split_stamp(cmd.stamp_ns)
            m.twist.linear.x, m.twist.linear.y, m.twist.angular.z = cmd.effect
            m.twist.linear.z = float(self.learners[robot].identity)   # cmd.md
            self.put(P.robot_topic(robot, "cmd"), m)
        super().on_command(robot, cmd)

    def on_delta(self, robot, delta):
        if self.robot_topics:
            self.put(P.robot_topic(robot, "q_delta"),
                     _labelled(",".join(P.DELTA_FIELDS), [delta.fields[f] for f in P.DELTA_FIELDS]))
        super().on_delta(robot, delta)

    def on_snapshot(self, robot, snapshot):
        from ..nodes.learner import snapshot_message

        super().on_snapshot(robot, snapshot)
        self.put(P.robot_topic(robot, "q_table"), snapshot_message(snapshot.header,
                                                                   snapshot.tables))


def _labelled(label, values):
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=len(values))]
    msg.data = array.array("d", values)
    return msg
