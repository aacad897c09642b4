"""Test bags without DDS: run the transport-free team and write what the nodes would publish.

``record_team_bag`` drives a :class:`WorldSim` and its :class:`LearnerCore` robots
exactly as :func:`boxpush_ros.team.loopback.run_loopback` does (in-order delivery) and
writes each published message to a rosbag2 MCAP bag, with the topics, types and
layouts of the real nodes (``nodes.world_sim``, ``nodes.learner``, ``nodes.scene``).
Tests and ``bench/bench_bag_read.py`` use it until/besides the ``recorder`` node.
"""

from __future__ import annotations

import array
import json

from .writer import BagWriter
from ..team import protocol as P
from ..team.learner import Command, Delta, LearnerCore, Snapshot
from ..team.world_sim import WorldSim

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
    from geometry_msgs.msg import PoseStamped, TwistStamped
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import LaserScan
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    from ..nodes.learner import snapshot_message
    from ..nodes.scene import scene_markers
    from ..nodes.world_sim import step_message

    def labelled(label, values):
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=len(values))]
        msg.data = array.array("d", values)
        return msg

    world = WorldSim(params, algorithm, trials=trials, base_seed=base_seed)
    n = world.spec.n_robots
    learners = [LearnerCore(params, algorithm, i, base_seed) for i in range(n)]
    finals = {}
    cd = None
    if custom_data:
        cd = {"algorithm": algorithm,
              "params": json.dumps({k: (list(v) if isinstance(v, tuple) else v)
                                    for k, v in params.to_dict().items()})}
    step_fields = P.STEP_FIELDS[:13] if legacy_step else P.STEP_FIELDS
    clock = [1_700_000_000_000_000_000]

    with BagWriter(path, compression=compression, custom_data=cd) as bag:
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

        def put(topic, msg):
            clock[0] += 1000
            bag.write(topic, serialize_message(msg), clock[0])

        pose = PoseStamped()
        pose.header.frame_id = P.WORLD_FRAME
        scans = []
        for i in range(n):
            s = LaserScan()
            s.header.frame_id = P.robot_frame(i)
            s.angle_increment = 2.0 * 3.141592653589793 / 8
            s.angle_max = 7 * s.angle_increment
            s.range_max = float(params.sensing_radius)
            scans.append(s)
        step_msg = labelled(",".join(step_fields), [0.0] * len(step_fields)) if legacy_step \
            else step_message(n)
        cmd = TwistStamped()
        queue = []

        def publish_observation():
            o = world.observation()
            sec, nsec = P.split_stamp(o.stamp_ns)
            clk = Clock()
            clk.clock.sec, clk.clock.nanosec = sec, nsec
            put(P.CLOCK_TOPIC, clk)
            pose.header.stamp.sec, pose.header.stamp.nanosec = sec, nsec
            pose.pose.position.x, pose.pose.position.y = o.pose[0], o.pose[1]
            pose.pose.orientation.z, pose.pose.orientation.w = o.pose[2], o.pose[3]
            put(P.BOX_POSE_TOPIC, pose)
            if robot_topics:
                for i in range(n):
                    scans[i].header.stamp.sec, scans[i].header.stamp.nanosec = sec, nsec
                    scans[i].ranges = array.array("f", o.ranges[i].tolist())
                    put(P.robot_topic(i, "scan"), scans[i])
            step_msg.data = array.array("d", P.pack(step_fields, o.step) if legacy_step
                                        else P.pack_step(o.step, o.ranges))
            put(P.STEP_TOPIC, step_msg)
            for i in range(n):
                queue.append((i, "step", (o.stamp_ns, P.pack_step(o.step, o.ranges))))

        def publish_scene():
            from builtin_interfaces.msg import Time

            put(P.SCENE_TOPIC, scene_markers(world, Time(sec=1_700_000_000)))

        publish_scene()
        publish_observation()
        while queue:
            if max_ticks is not None and world.tick >= max_ticks:
                break
            dest, kind, (key, value) = queue.pop(0)
            learner = learners[dest]
            if kind == "step":
                learner.on_step(value)
            else:
                learner.on_delta(key, value)
            for msg in learner.poll():
                if isinstance(msg, Command):
                    if robot_topics:
                        cmd.header.frame_id = P.robot_frame(learner.robot_id)
                        cmd.header.stamp.sec, cmd.header.stamp.nanosec = P.split_stamp(msg.stamp_ns)
                        cmd.twist.linear.x, cmd.twist.linear.y, cmd.twist.angular.z = msg.effect
                        put(P.robot_topic(learner.robot_id, "cmd"), cmd)
                    status = world.submit(learner.robot_id, msg.stamp_ns,
                                          world.action_of_effect(*msg.effect))
                    if status != "ok":
                        raise RuntimeError(f"world rejected robot {learner.robot_id}: {status}")
                    if world.ready():
                        summary = world.advance()
                        publish_observation()
                        if summary is not None:
                            put(P.EPISODE_TOPIC, labelled(",".join(P.EPISODE_FIELDS),
                                                          P.pack(P.EPISODE_FIELDS, summary)))
                        if world.over:
                            world.advance()
                            if world.episode == 0 and not world.done:
                                publish_scene()
                            publish_observation()
                elif isinstance(msg, Delta):
                    record = [msg.fields[f] for f in P.DELTA_FIELDS]
                    if robot_topics:
                        put(P.robot_topic(learner.robot_id, "q_delta"),
                            labelled(",".join(P.DELTA_FIELDS), record))
                    for j in range(n):
                        if j != learner.robot_id:
                            queue.append((j, "delta", (learner.robot_id, record)))
                elif isinstance(msg, Snapshot):
                    finals[learner.robot_id] = msg.tables[0]
                    put(P.robot_topic(learner.robot_id, "q_table"),
                        snapshot_message(msg.header, msg.tables))
    return world, learners, finals
