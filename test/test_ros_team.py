"""Launch-free integration tests: world_sim + learners over real DDS.

Each test gets its own context and ROS domain (nodes/launch.py leases one), discovery
stays on localhost (conftest), and nodes are destroyed before their context.
"""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import TwistStamped
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from boxpush_ros.core.algorithms import get_spec
from boxpush_ros.core.params import ALGORITHMS, ModelParams
from boxpush_ros.core.trials import run_comparison
from boxpush_ros.nodes import qos
from boxpush_ros.nodes.launch import DomainLease, executable_path, run_team_in_process, \
    run_team_processes
from boxpush_ros.team import protocol as P

SHORT = ModelParams().with_overrides(dict(episodes=3, max_iterations=250))
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def assert_matches_engine(run, params, algorithm, trials):
    ref = run_comparison(params, [algorithm], trials, 0)
    got = sorted(run.episodes, key=lambda e: (e["trial"], e["episode"]))
    iterations = np.array([e["iterations"] for e in got]).reshape(trials, -1)
    returns = np.array([e["return"] for e in got]).reshape(trials, -1)
    assert np.array_equal(iterations, ref.episodes["iterations"])
    assert np.array_equal(returns, ref.episodes["return"])
    spec = get_spec(algorithm)
    for i in range(spec.n_robots):
        header, table = run.tables[i]
        assert header["trial"] == trials - 1
        assert np.array_equal(table, ref.q_tables[trials - 1, spec.table_of_robot[i]])


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_in_process_team_equals_headless(algorithm):
    run = run_team_in_process(SHORT, algorithm, trials=2, timeout=120)
    assert_matches_engine(run, SHORT, algorithm, 2)
    assert all(not d for d in run.dropped.values())


@pytest.mark.ros
def test_in_process_team_stops_at_its_timeout():
    """The in-process launcher's wait ends at ``timeout`` even while the team is busy
    (EventsExecutor's own timed wait did not: a 12 s timeout ran 400 episodes to the end)."""
    long_run = ModelParams().with_overrides({"episodes": 400, "max_iterations": 50})
    with pytest.raises(TimeoutError, match="did not finish within 2.0 s"):
        run_team_in_process(long_run, "cooperative", timeout=2.0)


@pytest.mark.ros
@pytest.mark.slow
def test_single_threaded_executor_gives_the_same(tmp_path):
    run = run_team_in_process(SHORT, "shared", trials=1, timeout=120, executor="single")
    assert_matches_engine(run, SHORT, "shared", 1)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("algorithm,spawn", [("cooperative", "fork"), ("shared", "exec")])
def test_separate_processes_equal_headless(algorithm, spawn, tmp_path):
    """Nodes forked from the warm forkserver or started as executables: same results."""
    run = run_team_processes(SHORT, algorithm, trials=1, timeout=180, log_dir=str(tmp_path),
                             spawn=spawn)
    assert_matches_engine(run, SHORT, algorithm, 1)
    # every episode's 384 KiB snapshot crossed the process boundary (default Fast DDS)
    assert run.snapshots == {i: len(run.episodes) for i in range(3)}
    # every member's final dropped-message counts arrived on /boxpush/status: none dropped
    assert run.dropped == {"world_sim": {}, "learner_0": {}, "learner_1": {}, "learner_2": {}}


class Rogue(Node):
    """Sends stale, duplicate, foreign and malformed messages into a running team."""

    def __init__(self, context):
        super().__init__("rogue", context=context)
        self.cmd = self.create_publisher(TwistStamped, P.robot_topic(0, "cmd"), qos.STEP_QOS)
        self.delta = self.create_publisher(Float64MultiArray, P.robot_topic(1, "q_delta"), qos.STEP_QOS)
        self.table = self.create_publisher(Float64MultiArray, P.robot_topic(2, "q_table"),
                                           qos.LATCHED_QOS)
        self.create_subscription(Float64MultiArray, P.STEP_TOPIC, self.on_step, qos.STEP_QOS)
        self.create_subscription(TwistStamped, P.robot_topic(0, "cmd"), self.on_cmd, qos.STEP_QOS)
        self.sent = 0

    def on_cmd(self, msg):
        if self.sent < 40 and msg.header.frame_id == "robot_0":
            dup = TwistStamped()
            dup.header, dup.twist = msg.header, msg.twist
            self.cmd.publish(dup)                   # duplicate of robot 0's command
            self.sent += 1

    def on_step(self, msg):
        f = dict(zip(P.STEP_FIELDS, msg.data))
        if f["tick"] % 25 or f["done"]:
            return
        old = TwistStamped()
        old.header.frame_id = "robot_0"
        old.twist.linear.x = 10.0                   # a stale command (tick 0)
        self.cmd.publish(old)
        foreign = TwistStamped()
        foreign.header.frame_id = "robot_2"         # robot 2 on robot 0's topic
        foreign.header.stamp.sec, foreign.header.stamp.nanosec = int(f["stamp_sec"]), int(f["stamp_nanosec"])
        self.cmd.publish(foreign)
        bad = Float64MultiArray(data=[0.0] * len(P.DELTA_FIELDS))
        bad.data[P.DELTA_FIELDS.index("robot")] = 9.0   # unknown robot id
        self.delta.publish(bad)
        self.delta.publish(Float64MultiArray(data=[1.0, 2.0]))  # wrong size
        self.table.publish(Float64MultiArray(data=[0.0, 0.0, 2.0, 0.0, 1.0] + [0.0] * 10))
        nan_table = Float64MultiArray(data=[0.0, 0.0, 2.0, 0.0, 1.0] + [float("nan")] * (8192 * 6))
        self.table.publish(nan_table)


@pytest.mark.ros
@pytest.mark.slow
def test_bad_messages_are_dropped_counted_and_learning_continues():
    # no team key: the checks behind it are what this tests (with one: 'forged')
    run = run_team_in_process(SHORT, "cooperative", trials=1, timeout=180,
                              extra_nodes=[Rogue], team_key=False)
    assert_matches_engine(run, SHORT, "cooperative", 1)
    world = run.dropped["world_sim"]
    # A duplicate of robot 0's command (its identity copied) arrives after the world has
    # already stepped (robot 0 acts alone in its turn), so it counts as stale; the rogue's
    # own commands carry no identity of robot 0's learner: foreign.
    assert world.get("stale", 0) > 10 and world.get("foreign", 0) > 40
    learners = run.dropped
    assert learners["learner_0"].get("unknown_robot", 0) > 0 or learners["learner_2"].get("unknown_robot", 0) > 0
    assert learners["learner_0"].get("malformed", 0) > 0
    assert learners["learner_2"].get("bad_table", 0) > 0


def run_exe(name, *args, env, timeout=60):
    return subprocess.run([executable_path(name), *args], env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("args, needle", [
    (["-p", "alpha:=2.0"], "alpha"), (["-p", "algorithm:=bogus"], "algorithm"),
    (["-p", "team_contacts:=1,2"], "team_contacts"), (["-p", "on_timeout:=never"], "on_timeout"),
    (["-p", "on_timeout:=skip"], "was removed"),
    (["-p", "step_length:=abc"], "step_length"),
])
def test_world_sim_rejects_bad_parameters(args, needle, ros_env):
    r = run_exe("world_sim", "--ros-args", *args, env=ros_env)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr


def test_learner_rejects_unknown_robot_id(ros_env):
    r = run_exe("learner", "--ros-args", "-p", "robot_id:=2", "-p", "algorithm:=single", env=ros_env)
    assert r.returncode == 2 and "robot_id" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.ros
@pytest.mark.slow
def test_params_file_runs_a_team(ros_env, tmp_path):
    """config/paper.yaml loads with --params-file, overridden by -p; the team finishes."""
    paper = os.path.join(ROOT, "config", "paper.yaml")
    common = ["--params-file", paper, "-p", "episodes:=2", "-p", "max_iterations:=40",
              "-p", "algorithm:=single"]
    learner = subprocess.Popen([executable_path("learner"), "--ros-args", *common], env=ros_env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    world = run_exe("world_sim", "--ros-args", *common, env=ros_env, timeout=120)
    out, _ = learner.communicate(timeout=60)
    assert world.returncode == 0, world.stderr
    assert "done: 3 episodes" in world.stderr
    assert learner.returncode == 0, out


@pytest.mark.ros
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_stop_nodes_cleanly(sig, ros_env):
    procs = [subprocess.Popen([executable_path(exe), "--ros-args", "-p", "algorithm:=separate"],
                              env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for exe in ("world_sim", "learner")]
    for p in procs:   # signal only once the node is up (its handlers are installed then)
        line = ""
        end = time.monotonic() + 60
        while "waiting for" not in line and time.monotonic() < end and p.poll() is None:
            line = p.stderr.readline()
        assert "waiting for" in line
    for p in procs:
        assert p.poll() is None
        p.send_signal(sig)
    for p in procs:
        _, err = p.communicate(timeout=20)
        # a finite run stopped before its end: 128 + the signal, after the clean close
        assert p.returncode == 128 + sig, err
        assert "Traceback" not in err


def test_domain_leases_are_exclusive():
    with DomainLease() as a, DomainLease() as b:
        assert a.domain_id != b.domain_id


@pytest.mark.ros
@pytest.mark.slow
def test_experiment_cli_writes_the_same_csv_as_train(tmp_path, ros_env):
    env = dict(ros_env)
    base = ["--algorithm", "single,cooperative", "--episodes", "2", "--max-iterations", "120",
            "--seeds", "2", "--quiet"]
    exp = subprocess.run([sys.executable, "-m", "boxpush_ros", "experiment", *base, "--in-process",
                          "--out", str(tmp_path / "ros")], env=env, capture_output=True, text=True,
                         timeout=300)
    assert exp.returncode == 0, exp.stderr[-2000:]
    tr = subprocess.run([sys.executable, "-m", "boxpush_ros", "train", *base, "--out",
                         str(tmp_path / "headless")], env=env, capture_output=True, text=True, timeout=120)
    assert tr.returncode == 0, tr.stderr
    assert (tmp_path / "ros" / "episodes.csv").read_text() == (tmp_path / "headless" / "episodes.csv").read_text()


def test_learners_count_the_recording_world_among_their_readers():
    """When world_sim records it reads every q_delta: the learners must wait for that
    reader too, or it stands in for a peer not yet matched. (The world always reads every
    q_table, to hand a restarted learner its snapshot: the learner counts it itself.)"""
    from boxpush_ros.nodes.launch import node_parameters
    _, plain = node_parameters(SHORT, "shared", 1, 0, 5.0)
    world, recording = node_parameters(SHORT, "shared", 1, 0, 5.0, {"record": "/tmp/x"})
    assert (plain["observers"], plain["delta_observers"]) == (1, 0)
    assert (recording["observers"], recording["delta_observers"]) == (1, 1)
    assert world["record"] == "/tmp/x" and "record" not in recording
