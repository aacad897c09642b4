"""Foxglove: the live bridge (WebSocket protocol), /tf in the bags, the shipped layout.

The Foxglove app cannot run here: the layout's topics and panel settings are checked
against a world-recorded bag and against what the bridge advertises.
"""

import asyncio
import json
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from boxpush_ros.cli.foxglove_layout import build_layout, layout_text, layout_topics
from boxpush_ros.core.params import ModelParams
from boxpush_ros.team import protocol as P

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAYOUT = os.path.join(ROOT, "docs", "foxglove", "layout.json")
SHORT = ModelParams().with_overrides(dict(episodes=2, max_iterations=60))
TYPES = {P.SCENE_TOPIC: "visualization_msgs/msg/MarkerArray",
         P.BOX_POSE_TOPIC: "geometry_msgs/msg/PoseStamped",
         P.STEP_TOPIC: "std_msgs/msg/Float64MultiArray",
         P.EPISODE_TOPIC: "std_msgs/msg/Float64MultiArray",
         **{P.robot_topic(i, "scan"): "sensor_msgs/msg/LaserScan" for i in range(3)}}


def _store():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def check_layout_against(topic_types: dict, labels: dict):
    """The layout's topics exist with the types its panels need, and each plot's
    ``data[k]`` is the field its label names in the record's layout.dim[0].label."""
    layout = json.load(open(LAYOUT))
    missing = layout_topics(layout) - set(topic_types)
    assert not missing, f"layout topics not served: {missing}"
    three_d = layout["configById"]["3D!boxpush"]
    assert three_d["followTf"] == P.WORLD_FRAME
    for topic in three_d["topics"]:
        assert topic_types[topic] == TYPES[topic], topic
    wanted = {"Plot!iterations": (P.EPISODE_TOPIC, "iterations"),
              "Plot!reward": (P.STEP_TOPIC, "reward")}
    for panel, (topic, name) in wanted.items():
        (series,) = layout["configById"][panel]["paths"]
        index = int(re.fullmatch(re.escape(topic) + r"\.data\[(\d+)\]", series["value"]).group(1))
        assert labels[topic].split(",")[index] == name


def test_layout_file_is_the_generated_one():
    assert open(LAYOUT).read() == layout_text(), \
        "docs/foxglove/layout.json is stale: python -m boxpush_ros.cli.foxglove_layout " \
        "docs/foxglove/layout.json"
    assert set(build_layout()["configById"]) == {"3D!boxpush", "Plot!iterations", "Plot!reward"}


# --- the bag: /tf and one time base ---------------------------------------------------------

@pytest.fixture(scope="module")
def world_bag(tmp_path_factory):
    from boxpush_ros.nodes.launch import run_team_in_process
    bag = str(tmp_path_factory.mktemp("tf") / "coop")
    run = run_team_in_process(SHORT, "cooperative", trials=2, timeout=180,
                              world_extra={"record": bag, "record_metadata": "{}"})
    return bag, run


@pytest.mark.ros
@pytest.mark.slow
def test_world_bag_has_tf_world_box_robots(world_bag):
    """rosbags reads /tf (tf2_msgs/msg/TFMessage, written without tf2_msgs installed):
    world -> box at the box pose of the tick, box -> robot_i at contact point i."""
    from rosbags.rosbag2 import Reader
    bag, _run = world_bag
    store = _store()
    poses, tfs = {}, []
    with Reader(bag) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        assert types[P.TF_TOPIC] == "tf2_msgs/msg/TFMessage"
        wanted = [c for c in r.connections if c.topic in (P.TF_TOPIC, P.BOX_POSE_TOPIC)]
        for conn, t_ns, raw in r.messages(connections=wanted):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == P.BOX_POSE_TOPIC:
                s = msg.header.stamp
                poses[s.sec * 10**9 + s.nanosec] = msg.pose
            else:
                tfs.append((t_ns, msg))
    assert len(tfs) == len(poses) > 0
    contacts = SHORT.team_contacts
    for t_ns, msg in tfs:
        pairs = [(t.header.frame_id, t.child_frame_id) for t in msg.transforms]
        assert pairs == [("world", "box"), ("box", "robot_0"), ("box", "robot_1"),
                         ("box", "robot_2")]
        stamps = {t.header.stamp.sec * 10**9 + t.header.stamp.nanosec for t in msg.transforms}
        assert stamps == {t_ns}                        # log time = stamp = simulated time
        pose, box = poses[t_ns], msg.transforms[0].transform
        assert (box.translation.x, box.translation.y, box.rotation.z, box.rotation.w) == (
            pose.position.x, pose.position.y, pose.orientation.z, pose.orientation.w)
        for t, (cx, cy) in zip(msg.transforms[1:], contacts):
            assert (t.transform.translation.x, t.transform.translation.y,
                    t.transform.rotation.w) == (cx, cy, 1.0)


@pytest.mark.ros
@pytest.mark.slow
def test_world_bag_has_one_time_base(world_bag):
    """Every message's log time is simulated time: per-tick messages at their stamp
    (that of the tick's /clock), the others at the tick during which they were written."""
    from rosbags.rosbag2 import Reader
    bag, run = world_bag
    store = _store()
    clocks, last_clock = set(), -1
    with Reader(bag) as r:
        for conn, t_ns, raw in r.messages():
            if conn.topic == P.CLOCK_TOPIC:
                c = store.deserialize_cdr(raw, conn.msgtype).clock
                assert c.sec * 10**9 + c.nanosec == t_ns
                clocks.add(t_ns)
                last_clock = max(last_clock, t_ns)
            elif conn.msgtype in ("geometry_msgs/msg/PoseStamped", "sensor_msgs/msg/LaserScan",
                                  "geometry_msgs/msg/TwistStamped"):
                s = store.deserialize_cdr(raw, conn.msgtype).header.stamp
                assert s.sec * 10**9 + s.nanosec == t_ns, conn.topic
            assert t_ns % (10**8) == 0           # a multiple of tick_period (0.1 s)
    assert len(clocks) == run.ticks + 1
    assert max(clocks) == run.ticks * 10**8


@pytest.mark.ros
@pytest.mark.slow
def test_mcap_ros2_decodes_tf_from_the_bag_schema(world_bag):
    """A decoder that knows no ROS types (mcap-ros2-support) decodes /tf from the
    definition stored in the bag: the bundled TFMessage.msg and its dependencies."""
    import glob

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    bag, _run = world_bag
    (path,) = glob.glob(os.path.join(bag, "*.mcap"))
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, _channel, _message, msg in reader.iter_decoded_messages(topics=[P.TF_TOPIC]):
            assert schema.name == "tf2_msgs/msg/TFMessage" and schema.encoding == "ros2msg"
            assert [t.child_frame_id for t in msg.transforms] == ["box", "robot_0", "robot_1",
                                                                  "robot_2"]
            break
        else:
            pytest.fail("no /tf message")


@pytest.mark.ros
@pytest.mark.slow
def test_world_bag_scene_places_box_and_robots_by_tf(world_bag):
    """The scene's box and robot markers are frame-locked in frames that /tf provides;
    analysis still finds each trial's obstacles (its own trial, by log time)."""
    from boxpush_ros.analysis.bagdata import load_bag
    from rosbags.rosbag2 import Reader
    bag, _run = world_bag
    store = _store()
    with Reader(bag) as r:
        conns = [c for c in r.connections if c.topic == P.SCENE_TOPIC]
        scenes = [store.deserialize_cdr(raw, c.msgtype) for c, _t, raw in r.messages(conns)]
    assert len(scenes) == 2                                # one per trial
    frames = {m.id: (m.header.frame_id, m.frame_locked) for m in scenes[0].markers}
    assert frames[3] == ("box", True)
    assert [frames[4 + i] for i in range(3)] == [(f"robot_{i}", True) for i in range(3)]
    data = load_bag(bag)
    for trial, scene in enumerate(scenes):
        obs = sorted((m.id, m.pose.position.x, m.pose.position.y) for m in scene.markers
                     if m.id >= 10)
        assert np.array_equal(data.obstacles[trial], np.array([(x, y) for _i, x, y in obs]))


@pytest.mark.ros
@pytest.mark.slow
def test_layout_matches_the_bag(world_bag):
    from boxpush_ros.bag import BagReader
    from rosbags.rosbag2 import Reader
    bag, _run = world_bag
    store = _store()
    labels = {}
    with Reader(bag) as r:
        for topic in (P.STEP_TOPIC, P.EPISODE_TOPIC):
            conns = [c for c in r.connections if c.topic == topic]
            for c, _t, raw in r.messages(conns):
                labels[topic] = store.deserialize_cdr(raw, c.msgtype).layout.dim[0].label
                break
    check_layout_against(BagReader(bag).topic_types, labels)


# --- the live bridge ------------------------------------------------------------------------

def _decode_protobuf(buf: bytes) -> dict:
    """Protocol Buffers wire format -> {field: [values]} (nested messages stay bytes)."""
    out, pos = {}, 0

    def varint():
        nonlocal pos
        value = shift = 0
        while True:
            b = buf[pos]
            pos += 1
            value |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return value
    while pos < len(buf):
        key = varint()
        field, wire = key >> 3, key & 7
        if wire == 0:
            value = varint()
        elif wire == 1:
            (value,) = struct.unpack_from("<d", buf, pos)
            pos += 8
        elif wire == 2:
            n = varint()
            value = buf[pos:pos + n]
            pos += n
        elif wire == 5:
            pos += 4
            continue
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(field, []).append(value)
    return out


def _frame_transforms(payload: bytes) -> list:
    """foxglove.FrameTransforms -> [(parent, child, (x, y), (qz, qw), stamp_ns)]."""
    out = []
    for raw in _decode_protobuf(payload).get(1, []):
        t = _decode_protobuf(raw)
        ts = _decode_protobuf(t[1][0]) if 1 in t else {}
        tr = _decode_protobuf(t[4][0]) if 4 in t else {}
        ro = _decode_protobuf(t[5][0]) if 5 in t else {}
        out.append((t[2][0].decode(), t[3][0].decode(),
                    (tr.get(1, [0.0])[0], tr.get(2, [0.0])[0]),
                    (ro.get(3, [0.0])[0], ro.get(4, [0.0])[0]),
                    ts.get(1, [0])[0] * 10**9 + ts.get(2, [0])[0]))
    return out


class Bridge:
    """The foxglove_bridge executable in a subprocess; its port read from its log."""

    def __init__(self, env):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "boxpush_ros", "foxglove_bridge", "--ros-args",
             "-p", "port:=0", "-p", "discovery_period:=0.2"],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines, self.port = [], None
        self.ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line)
            m = re.search(r"ws://[\d.]+:(\d+)", line)
            if m and self.port is None:
                self.port = int(m.group(1))
                self.ready.set()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            return -9


async def _watch(port, wanted, done: threading.Event, timeout=90.0):
    """Connect, subscribe to ``wanted`` once advertised, collect messages per topic
    until ``done`` is set (the run is over) and every wanted topic delivered."""
    import websockets
    channels, got, gone = {}, {}, {}
    async with websockets.connect(f"ws://127.0.0.1:{port}",
                                  subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                  max_size=None) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        end = time.monotonic() + timeout
        subscribed = False
        while time.monotonic() < end:
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.5)
            except asyncio.TimeoutError:
                frame = None
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    new = {c["id"]: c for c in msg["channels"]}
                    channels.update(new)
                    again = [c for c in new.values() if subscribed and c["topic"] in wanted]
                    if again:       # re-advertised (a topic that had vanished): follow it
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": c["id"], "channelId": c["id"]} for c in again]}))
                elif msg["op"] == "status" and "Unknown channel ID" in msg.get("message", ""):
                    # foxglove-sdk 0.30 can send a channel's advertisement before its
                    # server accepts subscriptions to it: subscribe again a moment later
                    cid = int(msg["message"].rsplit(":", 1)[1])
                    await asyncio.sleep(0.2)
                    if cid in channels:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": cid, "channelId": cid}]}))
                elif msg["op"] == "unadvertise":
                    for cid in msg["channelIds"]:
                        gone.update({cid: channels.pop(cid)} if cid in channels else {})
            elif isinstance(frame, bytes) and frame[0] == 1:     # message data
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                got.setdefault(sub_id, []).append((log_time, frame[13:]))
            topics = {c["topic"]: c for c in channels.values()}
            if not subscribed and set(wanted) <= set(topics):
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": topics[t]["id"], "channelId": topics[t]["id"]} for t in wanted]}))
                subscribed = True
            if done.is_set() and subscribed and all(topics[t]["id"] in got for t in wanted):
                break
        by_topic = {c["topic"]: c for c in channels.values()}
        received = {}
        for cid, c in [*gone.items(), *channels.items()]:
            received.setdefault(c["topic"], []).extend(got.get(cid, []))
        return by_topic, received


@pytest.mark.ros
@pytest.mark.slow
def test_bridge_serves_a_live_run(ros_env):
    """A WebSocket client (subprotocol foxglove.sdk.v1) sees the team's channels
    advertised with their ros2msg schemas and receives scene, box pose, step and /tf
    messages, on simulated time; the bridge exits 0 on Ctrl-C after closing cleanly."""
    import websockets

    from boxpush_ros.nodes.launch import run_team_in_process
    bridge = Bridge(ros_env)
    try:
        assert bridge.ready.wait(60), "".join(bridge.lines)
        wanted = [P.SCENE_TOPIC, P.BOX_POSE_TOPIC, P.STEP_TOPIC, P.EPISODE_TOPIC, P.TF_TOPIC,
                  *(P.robot_topic(i, "scan") for i in range(3))]
        done, result = threading.Event(), {}

        def team():
            try:
                # the world waits for a second episode reader besides the monitor: the
                # bridge, subscribed once the client subscribes (observers=1)
                result["run"] = run_team_in_process(
                    SHORT, "cooperative", trials=1, timeout=120,
                    domain_id=int(ros_env["ROS_DOMAIN_ID"]), observers=1)
            except Exception as e:  # noqa: BLE001 (reported below)
                result["error"] = e
            finally:
                done.set()
        thread = threading.Thread(target=team, daemon=True)
        thread.start()
        channels, messages = asyncio.run(_watch(bridge.port, wanted, done))
        thread.join(150)
        assert "error" not in result, result.get("error")
        run = result["run"]
        for t in wanted:
            assert messages[t], f"no message on {t}: {''.join(bridge.lines[-20:])}"
        for topic, type_name in TYPES.items():
            c = channels[topic]
            assert (c["schemaName"], c["encoding"], c["schemaEncoding"]) == (
                type_name, "cdr", "ros2msg")
        assert channels[P.TF_TOPIC]["schemaName"] == "foxglove.FrameTransforms"
        store = _store()
        poses = {}
        for log_time, payload in messages[P.BOX_POSE_TOPIC]:
            msg = store.deserialize_cdr(payload, TYPES[P.BOX_POSE_TOPIC])
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert msg.header.frame_id == "world" and log_time == stamp
            poses[stamp] = (msg.pose.position.x, msg.pose.position.y)
        for log_time, payload in messages[P.STEP_TOPIC]:
            d = store.deserialize_cdr(payload, TYPES[P.STEP_TOPIC])
            assert log_time == int(d.data[0]) * 10**9 + int(d.data[1])
            assert d.layout.dim[0].label.split(",") == list(P.STEP_FIELDS)
        (scene,) = [store.deserialize_cdr(p, TYPES[P.SCENE_TOPIC])
                    for _t, p in messages[P.SCENE_TOPIC]]
        assert {m.header.frame_id for m in scene.markers} == {"world", "box", "robot_0",
                                                              "robot_1", "robot_2"}
        episodes = [store.deserialize_cdr(p, TYPES[P.EPISODE_TOPIC]).data
                    for _t, p in messages[P.EPISODE_TOPIC]]
        assert [int(e[P.EPISODE_FIELDS.index("iterations")]) for e in episodes] == \
            [int(e["iterations"]) for e in run.episodes]
        matched = 0
        for log_time, payload in messages[P.TF_TOPIC]:
            tf = _frame_transforms(payload)
            assert [(p, c) for p, c, *_ in tf] == [("world", "box"), ("box", "robot_0"),
                                                   ("box", "robot_1"), ("box", "robot_2")]
            assert {s for *_, s in tf} == {log_time}
            assert [xy for _p, _c, xy, _q, _s in tf[1:]] == list(SHORT.team_contacts)
            if log_time in poses:
                assert tf[0][2] == poses[log_time]
                matched += 1
        assert matched > 0
        labels = {P.STEP_TOPIC: ",".join(P.STEP_FIELDS),
                  P.EPISODE_TOPIC: ",".join(P.EPISODE_FIELDS)}
        check_layout_against({t: c["schemaName"] for t, c in channels.items()}, labels)
        rc, closed = asyncio.run(_stop_while_connected(bridge))
        assert rc == 0, "".join(bridge.lines[-20:])
        # Ctrl-C: the server sent a close frame (not a dropped TCP connection)
        assert isinstance(closed, websockets.ConnectionClosedOK), repr(closed)
    finally:
        bridge.stop()


async def _stop_while_connected(bridge):
    """SIGINT the bridge while a client is connected: (exit code, how the client saw
    the connection end)."""
    import websockets
    async with websockets.connect(f"ws://127.0.0.1:{bridge.port}",
                                  subprotocols=["foxglove.sdk.v1"]) as ws:
        await asyncio.wait_for(ws.recv(), 10)            # serverInfo: connected
        stopping = asyncio.get_running_loop().run_in_executor(None, bridge.stop)
        closed = None
        try:
            while True:
                await asyncio.wait_for(ws.recv(), 30)
        except websockets.ConnectionClosed as e:
            closed = e
        return await stopping, closed


@pytest.mark.ros
def test_bridge_bad_port_is_one_line_exit_2(ros_env):
    proc = subprocess.run([sys.executable, "-m", "boxpush_ros", "foxglove_bridge", "--ros-args",
                           "-p", "port:=70000"], env=ros_env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert "port" in proc.stderr and "Traceback" not in proc.stderr
