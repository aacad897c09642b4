"""Recorder, replay and bag readers on real team runs."""

import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray

from boxpush_ros.bag import BagReader
from boxpush_ros.core.params import ModelParams
from boxpush_ros.core.trials import run_comparison
from boxpush_ros.nodes import qos
from boxpush_ros.nodes.launch import executable_path, ros_args, run_team_in_process, \
    run_team_processes
from boxpush_ros.nodes.recorder import recorder_factory
from boxpush_ros.team import protocol as P

pytestmark = pytest.mark.ros   # every test here starts ROS 2 nodes or executables

SHORT = ModelParams().with_overrides(dict(episodes=3, max_iterations=200))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    bag = str(tmp_path_factory.mktemp("rec") / "coop")
    # the EventsExecutor, as the recorder executable spins (one-argument raw callbacks)
    run = run_team_in_process(SHORT, "cooperative", trials=1, timeout=180, observers=1,
                              extra_nodes=[recorder_factory({"output": bag, "robots": 3,
                                                                "metadata": '{"algorithm": "cooperative"}'})])
    return bag, run


def _assert_tool_topics_match_steps(bag, n_robots, every_clock):
    """/clock, box_pose and every scan repeat the step record of their stamp.

    /clock is best effort with depth 1 (CLOCK_QOS, as ROS tools expect), so a subscriber
    may miss a tick; recorded by the world itself, none is missing."""
    from geometry_msgs.msg import PoseStamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import LaserScan
    reader = BagReader(bag)
    steps = {}
    for m in reader.messages(topics=[P.STEP_TOPIC]):
        d = deserialize_message(m.data, Float64MultiArray).data
        steps[(int(d[0]), int(d[1]))] = d
    clocks = [deserialize_message(m.data, Clock).clock for m in reader.messages(topics=[P.CLOCK_TOPIC])]
    stamps = [(c.sec, c.nanosec) for c in clocks]
    assert stamps == sorted(steps) if every_clock else set(stamps) <= set(steps)
    assert stamps == sorted(stamps) and len(stamps) > len(steps) // 2
    f = P.STEP_FIELDS
    for m in reader.messages(topics=[P.BOX_POSE_TOPIC]):
        pose = deserialize_message(m.data, PoseStamped)
        d = steps[(pose.header.stamp.sec, pose.header.stamp.nanosec)]
        assert pose.header.frame_id == P.WORLD_FRAME
        p, q = pose.pose.position, pose.pose.orientation
        assert (p.x, p.y, p.z, q.x, q.y, q.z, q.w) == (
            d[f.index("x")], d[f.index("y")], 0.0, 0.0, 0.0, d[f.index("qz")], d[f.index("qw")])
    finite = 0
    for i in range(n_robots):
        scans = [deserialize_message(m.data, LaserScan)
                 for m in reader.messages(topics=[P.robot_topic(i, "scan")])]
        assert len(scans) == len(steps)
        for scan in scans:
            d = steps[(scan.header.stamp.sec, scan.header.stamp.nanosec)]
            mine = np.asarray(d[len(f) + 8 * i:len(f) + 8 * i + 8], dtype=np.float32)
            assert scan.header.frame_id == P.robot_frame(i)
            assert np.array_equal(np.asarray(scan.ranges, dtype=np.float32), mine)
            assert scan.range_max == SHORT.sensing_radius and len(scan.intensities) == 0
            finite += int(np.isfinite(mine).sum())
    assert finite > 0          # the run passed obstacles: the comparison saw real ranges


def test_tool_topics_repeat_the_step_record(recorded):
    """Published to a subscriber (the recorder), the tool topics match the step records."""
    _assert_tool_topics_match_steps(recorded[0], 3, every_clock=False)


def test_recording_does_not_change_results(recorded):
    _, run = recorded
    ref = run_comparison(SHORT, ["cooperative"], 1, 0)
    its = [e["iterations"] for e in sorted(run.episodes, key=lambda e: e["episode"])]
    assert its == ref.episodes["iterations"][0].tolist()


def test_bag_holds_every_topic_and_step(recorded):
    bag, run = recorded
    reader = BagReader(bag)
    counts = {t.name: t.count for t in reader.topics}
    assert counts[P.STEP_TOPIC] == run.ticks + 1          # every observation, 'done' included
    assert counts[P.BOX_POSE_TOPIC] == run.ticks + 1
    assert counts[P.EPISODE_TOPIC] == len(run.episodes) == 4
    for i in range(3):
        assert counts[P.robot_topic(i, "scan")] == run.ticks + 1
        assert counts[P.robot_topic(i, "q_table")] >= 1
        assert counts[P.robot_topic(i, "cmd")] > 0
    assert reader.topic_types[P.STEP_TOPIC] == "std_msgs/msg/Float64MultiArray"
    assert os.path.exists(os.path.join(bag, "metadata.yaml"))


def test_bag_analysis_equals_the_run(recorded):
    from boxpush_ros.analysis.bagdata import load_bag
    bag, run = recorded
    data = load_bag(bag)
    assert data.algorithm == "cooperative"
    got = sorted(run.episodes, key=lambda e: e["episode"])
    assert data.table["iterations"].tolist() == [int(e["iterations"]) for e in got]
    assert data.table["return"].tolist() == [e["return"] for e in got]
    header, table = run.tables[0]
    assert np.array_equal(data.q_tables[0], table)


def test_rosbags_reads_the_bag(recorded):
    """An independent reader (its own MCAP and CDR code) opens the bag."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    bag, run = recorded
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as r:
        topics = {c.topic: c.msgtype for c in r.connections}
        assert topics[P.BOX_POSE_TOPIC] == "geometry_msgs/msg/PoseStamped"
        assert topics[P.robot_topic(0, "scan")] == "sensor_msgs/msg/LaserScan"
        assert sum(1 for c in r.connections if c.topic == P.STEP_TOPIC) == 1
        first = None
        n = 0
        for conn, _, raw in r.messages(connections=[c for c in r.connections if c.topic == P.STEP_TOPIC]):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            first = first or msg
            n += 1
        assert n == run.ticks + 1
        assert len(first.data) == P.step_length(3)          # fields + 3 robots' ranges
        # the team had a key (the launcher's default): the MAC is one more dim, last
        assert [d.label for d in first.layout.dim][:2] == [lab for lab, *_ in P.step_layout(3)]
        assert first.layout.dim[-1].label.startswith("hmac_sha256_128:")
        assert first.data[P.STEP_FIELDS.index("tick")] == 0.0
        assert first.data[P.STEP_FIELDS.index("x")] == SHORT.start_x


def receive_replay(ros_env, msg_type, topic, convert, count, replay_args):
    """Run ``replay`` with ``replay_args`` (its --topics ``topic``, waiting for one
    subscriber) while a keep-all reliable subscriber takes up to ``count`` messages of
    ``topic``: (the ``convert``ed messages, replay's exit code, its stderr)."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    got = []
    node = Node("replay_sink", context=ctx)
    keep_all = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(msg_type, topic, lambda m: got.append(convert(m)), keep_all)
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    proc = subprocess.Popen([executable_path("replay"), *replay_args, "--topics", topic,
                             "--wait-subscribers", "1"], env=ros_env, stderr=subprocess.PIPE,
                            text=True)
    try:
        end = time.monotonic() + 60
        while len(got) < count and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        _out, err = proc.communicate(timeout=30)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    return got, proc.returncode, err


def test_replay_publishes_what_the_bag_holds(recorded, ros_env, monkeypatch):
    bag, _ = recorded
    expected = [m.data for m in BagReader(bag).messages(topics=[P.STEP_TOPIC])]
    got, code, err = receive_replay(ros_env, Float64MultiArray, P.STEP_TOPIC,
                                    lambda m: list(m.data), len(expected), [bag, "--fast"])
    assert code == 0, err
    # compare decoded values: CDR padding bytes are not initialised by the serializer
    assert got == [list(deserialize_message(e, Float64MultiArray).data) for e in expected]


@pytest.mark.parametrize("args, needle", [(["/nonexistent/bag"], "nonexistent"),
                                          (["--rate", "0", "x"], "rate")])
def test_replay_bad_input(args, needle, ros_env):
    r = subprocess.run([executable_path("replay"), *args], env=ros_env, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr


def test_recorder_closes_the_bag_on_sigterm(tmp_path, ros_env):
    bag = str(tmp_path / "b")
    p = subprocess.Popen([executable_path("recorder"), *ros_args({"output": bag, "robots": 1})],
                         env=ros_env, stderr=subprocess.PIPE, text=True)
    line = ""   # signal only once the node is up (its handlers are installed then)
    end = time.monotonic() + 60
    while "recording" not in line and time.monotonic() < end and p.poll() is None:
        line = p.stderr.readline()
    assert "recording" in line and p.poll() is None, line
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    assert os.path.exists(os.path.join(bag, "metadata.yaml"))
    assert P.STEP_TOPIC in BagReader(bag).topic_types


def test_recorder_refuses_an_existing_bag(tmp_path, ros_env):
    (tmp_path / "b").mkdir()
    r = subprocess.run([executable_path("recorder"), *ros_args({"output": str(tmp_path / "b")})],
                       env=ros_env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "exists" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_sigkilled_recorder_leaves_a_readable_bag(tmp_path):
    """Kill -9 the recorder mid-run: every chunk written before the kill reads back."""
    bag = str(tmp_path / "killed")
    params = ModelParams().with_overrides(dict(episodes=6, max_iterations=400))
    pid_file = tmp_path / "recorder.pid"
    # the shell writes its PID and exec's the recorder, which keeps that PID
    cmd = ["sh", "-c", f'echo $$ > "{pid_file}" && exec "$0" "$@"', executable_path("recorder"),
           *ros_args({"output": bag, "robots": 1, "chunk_size": 16384})]

    def kill_when_recording():
        end = time.monotonic() + 120
        mcap = os.path.join(bag, "killed_0.mcap")
        while time.monotonic() < end:
            if os.path.exists(mcap) and os.path.getsize(mcap) > 200_000:
                break
            time.sleep(0.05)
        try:
            os.kill(int(pid_file.read_text()), signal.SIGKILL)
            killed.append(True)
        except (OSError, ValueError):
            killed.append(False)

    killed = []
    t = threading.Thread(target=kill_when_recording)
    t.start()
    run = run_team_processes(params, "single", trials=1, timeout=180, log_dir=str(tmp_path),
                             extra_commands=[cmd], observers=1, extras_required=False)
    t.join()
    assert killed == [True]
    assert len(run.episodes) == 7          # the team is unaffected
    reader = BagReader(bag)
    assert reader.truncated or reader.recovered
    steps = [m for m in reader.messages(topics=[P.STEP_TOPIC])]
    assert len(steps) > 500
    ticks = [np.frombuffer(bytes(m.data)[-8 * P.step_length(1):], dtype="<f8")[2] for m in steps]
    assert ticks == sorted(ticks) and ticks[0] == 0.0


@pytest.mark.slow
def test_world_sim_records_the_run_itself(tmp_path):
    """record:= on world_sim (what experiment --record uses): a complete bag, same results."""
    from boxpush_ros.analysis.bagdata import load_bag
    bag = str(tmp_path / "wbag")
    run = run_team_processes(SHORT, "shared", trials=1, timeout=180, log_dir=str(tmp_path),
                             world_extra={"record": bag,
                                          "record_metadata": '{"algorithm": "shared"}'})
    ref = run_comparison(SHORT, ["shared"], 1, 0)
    got = sorted(run.episodes, key=lambda e: e["episode"])
    assert [e["iterations"] for e in got] == ref.episodes["iterations"][0].tolist()
    reader = BagReader(bag)
    counts = {t.name: t.count for t in reader.topics}
    moves = sum(int(e["iterations"]) for e in got)
    # an episode of N moves has N + 1 observations; then the 'done' record
    assert counts[P.STEP_TOPIC] == moves + len(got) + 1
    assert counts[P.EPISODE_TOPIC] == len(got)
    for i in range(3):
        assert counts[P.robot_topic(i, "q_table")] == len(got)
        assert counts[P.robot_topic(i, "cmd")] == moves
        # one transition per training move (the greedy evaluation does not learn)
        assert counts[P.robot_topic(i, "q_delta")] == sum(
            int(e["iterations"]) for e in got if e["phase"] == 0)
    data = load_bag(bag)
    assert data.algorithm == "shared"
    assert data.table["iterations"].tolist() == [int(e["iterations"]) for e in got]
    assert np.array_equal(data.q_tables[1], run.tables[1][1])
    _assert_tool_topics_match_steps(bag, 3, every_clock=True)  # recorded, not published


def test_experiment_record_refuses_an_existing_bag(tmp_path):
    import sys
    (tmp_path / "bags" / "single").mkdir(parents=True)
    r = subprocess.run([sys.executable, "-m", "boxpush_ros", "experiment", "--algorithm", "single",
                        "--record", "--out", str(tmp_path), "--episodes", "1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "exists" in r.stderr and "Traceback" not in r.stderr
