"""``foxglove_bridge``: the ROS graph live in Foxglove, over the Foxglove WebSocket protocol.

    ros2 run boxpush_ros foxglove_bridge                       # ws://localhost:8765
    python -m boxpush_ros foxglove_bridge --ros-args -p port:=8766 -p host:=0.0.0.0

Foxglove: Open connection -> Foxglove WebSocket -> ``ws://localhost:8765`` (the server
speaks the SDK's subprotocol ``foxglove.sdk.v1``; foxglove-sdk on PyPI).  Every ROS
topic whose message type is installed is advertised as a channel with its ``ros2msg``
definition and forwarded as the CDR bytes it was published with, as the ROS
foxglove_bridge does.  A ROS topic is subscribed only while a Foxglove client
subscribes to its channel, so world_sim builds its tool topics (``/clock``,
``box_pose``, the scans) only then.  While any client subscribes to anything, the
bridge also reads ``/boxpush/step``: it gives the time base (simulated time: each
message's log time is the current tick's stamp, also sent as the server time) and the
box pose for ``/tf``, the transforms world -> box -> robot_<i> as
``foxglove.FrameTransforms`` (team/frames.py; the contact points are the model
parameters ``single_contact`` / ``team_contacts``, so pass the team's params file).
"""

from __future__ import annotations

import queue
import struct
from dataclasses import dataclass

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future

from ..bag import get_message_class
from ..bag.schema import full_message_definition
from ..core.params import ModelParams
from ..team import cdr, frames
from ..team import protocol as P
from .ros_params import NodeParam, model_parameters, read_config
from .runner import spin_node

DESCRIPTION = ("Serve the ROS topics (and /tf: world -> box -> robot_<i>) to Foxglove over "
               "its WebSocket protocol (foxglove.sdk.v1).")
SUBPROTOCOL = "foxglove.sdk.v1"
# Types whose CDR starts with a builtin_interfaces/Time that is the tick's simulated time
STAMPED_PER_TICK = {"rosgraph_msgs/msg/Clock", "geometry_msgs/msg/PoseStamped",
                    "sensor_msgs/msg/LaserScan", "geometry_msgs/msg/TwistStamped"}
_STAMP = struct.Struct("<iI")
UNADVERTISE_AFTER = 5
_STEP_POSE = slice(P.STEP_FIELDS.index("x"), P.STEP_FIELDS.index("qw") + 1)


class _Listener:
    """foxglove.websocket.ServerListener: hands (un)subscriptions to the node's thread."""

    def __init__(self, events: queue.SimpleQueue):
        self.events = events

    def on_subscribe(self, client, channel):
        self.events.put((+1, channel.topic))

    def on_unsubscribe(self, client, channel):
        self.events.put((-1, channel.topic))


def reader_qos(publishers) -> QoSProfile:
    """A subscription that matches every publisher: reliable only if all are,
    transient local (latched values) if any is."""
    reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers)
    latched = any(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                  for p in publishers)
    return QoSProfile(depth=1000 if latched else 100, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE if reliable
                      else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                      else DurabilityPolicy.VOLATILE)


PARAMETERS = (
    NodeParam("port", 8765, "WebSocket port (0: any free port, logged)", 0, 65535),
    NodeParam("host", "127.0.0.1", "address to listen on (0.0.0.0: every interface)"),
    NodeParam("discovery_period", 1.0,
              "seconds between looks at the ROS graph for new or gone topics", 0.05, 60.0),
) + model_parameters()      # single_contact / team_contacts for /tf


@dataclass(frozen=True)
class BridgeConfig:
    """The bridge's parameters, read once (``PARAMETERS`` documents each)."""
    port: int
    host: str
    discovery_period: float
    params: ModelParams


class FoxgloveBridgeNode(Node):
    def __init__(self, **node_kwargs):
        super().__init__("foxglove_bridge", **node_kwargs)
        self.config = read_config(self, BridgeConfig, PARAMETERS)
        self.params = self.config.params
        import foxglove
        from foxglove.channels import FrameTransformsChannel
        from foxglove.websocket import Capability
        self.foxglove = foxglove
        self.fg_context = foxglove.Context()
        self.events = queue.SimpleQueue()
        host, port = self.config.host, self.config.port
        try:
            self.server = foxglove.start_server(
                name="boxpush_ros", host=host, port=port, context=self.fg_context,
                server_listener=_Listener(self.events), capabilities=[Capability.Time])
        except Exception as e:   # the SDK raises a plain RuntimeError (e.g. port in use)
            raise ValueError(f"parameters 'host'/'port': cannot listen on {host}:{port}: "
                             f"{e}") from None
        self.finished = Future()
        self.channels = {}          # ROS topic -> (foxglove.Channel, type name)
        self.missing = {}           # ROS topic -> discovery passes it was not in the graph
        self.subscribers = {}       # channel topic -> Foxglove client subscriptions
        self.ros_subs = {}     # ROS topic -> rclpy subscription
        self.sim_ns = 0             # the current tick's stamp (from /boxpush/step)
        self.sent_time = -1
        self.n_robots = None
        self.tf_channel = FrameTransformsChannel(P.TF_TOPIC, context=self.fg_context)
        self.create_timer(self.config.discovery_period, self.discover)
        self.create_timer(0.05, self.on_timer)
        self.discover()
        self.get_logger().info(f"Foxglove WebSocket server on ws://{host}:{self.server.port} "
                               f"({SUBPROTOCOL}); Foxglove: Open connection -> Foxglove "
                               f"WebSocket")

    # --- the ROS graph -> channels -----------------------------------------------------
    def discover(self):
        """Advertise new topics (with an installed type), unadvertise vanished ones
        (missing from the graph for UNADVERTISE_AFTER looks in a row: discovery is not
        instantaneous, and a node restarting keeps its channels)."""
        seen = set()
        for topic, types in self.get_topic_names_and_types():
            if topic == P.TF_TOPIC or len(types) != 1:
                continue    # the bridge serves /tf itself; a topic of two types is ambiguous
            seen.add(topic)
            self.missing.pop(topic, None)
            if topic not in self.channels:
                self._advertise(topic, types[0])
        for topic in [t for t in self.channels if t not in seen]:
            self.missing[topic] = self.missing.get(topic, 0) + 1
            if self.missing[topic] >= UNADVERTISE_AFTER:
                del self.missing[topic]
                self._unsubscribe_ros(topic)
                channel = self.channels.pop(topic)[0]
                if channel is not None:
                    channel.close()
                    self.get_logger().info(f"{topic}: no longer in the graph, unadvertised")

    def _advertise(self, topic, type_name):
        try:
            encoding, text = full_message_definition(type_name)
        except ValueError:
            self.get_logger().debug(f"{topic}: type {type_name} unknown, not advertised")
            self.channels[topic] = (None, type_name)
            return
        schema = self.foxglove.Schema(name=type_name, encoding=encoding,
                                      data=text.encode("utf-8"))
        channel = self.foxglove.Channel(topic, schema=schema, message_encoding="cdr",
                                        context=self.fg_context)
        self.channels[topic] = (channel, type_name)

    # --- Foxglove subscriptions -> ROS subscriptions -----------------------------------
    def on_timer(self):
        while True:
            try:
                delta, topic = self.events.get_nowait()
            except queue.Empty:
                break
            self.subscribers[topic] = max(0, self.subscribers.get(topic, 0) + delta)
        active = any(self.subscribers.values())
        for topic in self.channels:
            needed = self.subscribers.get(topic, 0) > 0 or (active and topic == P.STEP_TOPIC)
            if needed and topic not in self.ros_subs:
                self._subscribe_ros(topic)
            elif not needed and topic in self.ros_subs:
                self._unsubscribe_ros(topic)
        if self.sim_ns != self.sent_time:
            self.sent_time = self.sim_ns
            self.server.broadcast_time(self.sim_ns)

    def _subscribe_ros(self, topic):
        channel, type_name = self.channels[topic]
        if channel is None and topic != P.STEP_TOPIC:
            return
        publishers = self.get_publishers_info_by_topic(topic)
        if not publishers:
            return          # try again on the next timer
        try:
            kind = get_message_class(type_name)
        except ValueError:          # not installed: advertised, but cannot be subscribed
            return
        if topic == P.STEP_TOPIC:
            callback = self.on_step
        elif type_name in STAMPED_PER_TICK:
            callback = (lambda data, ch=channel: self.forward(ch, data, self._stamp(data)))
        else:
            callback = (lambda data, ch=channel: self.forward(ch, data, self.sim_ns))
        self.ros_subs[topic] = self.create_subscription(
            kind, topic, callback, reader_qos(publishers), raw=True)

    def _unsubscribe_ros(self, topic):
        sub = self.ros_subs.pop(topic, None)
        if sub is not None:
            self.destroy_subscription(sub)

    # --- messages ----------------------------------------------------------------------
    @staticmethod
    def _stamp(data: bytes) -> int:
        try:
            sec, nsec = _STAMP.unpack_from(data, 4)
        except struct.error:
            return 0
        return max(0, P.stamp_ns(sec, nsec))

    def forward(self, channel, data: bytes, log_time: int):
        if channel is not None:
            channel.log(bytes(data), log_time=log_time)

    def on_step(self, data: bytes):
        layout = cdr.float64_array_layout(data)
        if layout is None:
            return
        _, start, count = layout
        values = struct.unpack_from(f"<{count}d", data, start)
        n_fields = len(P.STEP_FIELDS)
        n_robots, extra = divmod(count - n_fields, 8)
        if count < n_fields or extra:
            return
        self.sim_ns = max(0, P.stamp_ns(values[0], values[1]))
        channel = self.channels.get(P.STEP_TOPIC, (None,))[0]
        if self.subscribers.get(P.STEP_TOPIC):
            self.forward(channel, data, self.sim_ns)
        if self.subscribers.get(P.TF_TOPIC):
            self.publish_tf(values[_STEP_POSE], n_robots)

    def publish_tf(self, pose, n_robots: int):
        from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, \
            Timestamp, Vector3
        if n_robots != self.n_robots:
            self.n_robots = n_robots
            self.pairs = frames.frame_pairs(n_robots)
            self.contacts = self.params.contacts("single" if n_robots == 1 else "separate")
        sec, nsec = P.split_stamp(self.sim_ns)
        stamp = Timestamp(sec, nsec)
        transforms = [
            FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                           translation=Vector3(x=t[0], y=t[1], z=t[2]),
                           rotation=Quaternion(x=r[0], y=r[1], z=r[2], w=r[3]))
            for (parent, child), (t, r) in zip(
                self.pairs, frames.frame_transforms(pose, self.contacts[:n_robots]))]
        self.tf_channel.log(FrameTransforms(transforms=transforms), log_time=self.sim_ns)

    def destroy_node(self):
        """Close the WebSocket server (clients see a clean close), then the node."""
        server, self.server = getattr(self, "server", None), None
        if server is not None:
            server.stop()
        super().destroy_node()


def main(argv=None) -> int:
    # Ctrl-C / SIGTERM is the bridge's normal stop: exit 0 (as the recorder)
    return spin_node(FoxgloveBridgeNode, argv, "foxglove_bridge", DESCRIPTION,
                     params=PARAMETERS, finite=False)
