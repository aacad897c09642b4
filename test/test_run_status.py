"""A run that fails or is interrupted keeps what it finished and says so (issue 9 s2).

``experiment`` writes episodes.csv (every episode completed) and run.json with
``status``/``reason``, and exits non-zero: 2 on failure, 143 on SIGTERM.  The episodes
it kept are exactly the headless engine's first episodes.
"""
import json
import re
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from boxpush_ros.core.params import ModelParams
from boxpush_ros.core.trials import run_comparison
from boxpush_ros.results import read_episodes_csv

pytestmark = [pytest.mark.slow]
# long enough not to finish within the failure test's 40 s --timeout on a quiet machine
# (400 episodes did, once the batched/K = 1 speed-ups landed)
N_EPISODES = 3000
LONG = ["--algorithm", "single", "--episodes", str(N_EPISODES), "--max-iterations", "400",
        "--quiet"]


def assert_prefix_of_train(table, n):
    ref = run_comparison(ModelParams().with_overrides(dict(episodes=N_EPISODES,
                                                           max_iterations=400)),
                         ["single"], 1, 0)
    got = table["iterations"][np.argsort(table["episode"], kind="stable")]
    assert np.array_equal(table["episode"][np.argsort(table["episode"])], np.arange(n))
    assert np.array_equal(got, ref.episodes["iterations"][0, :n])


def test_failed_experiment_keeps_completed_episodes(tmp_path, ros_env):
    out = tmp_path / "ros"
    r = subprocess.run([sys.executable, "-m", "boxpush_ros", "experiment", *LONG,
                        "--timeout", "40", "--out", str(out)], env=ros_env, capture_output=True,
                       text=True, timeout=240)
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [l for l in r.stderr.splitlines() if "error" in l]
    assert len(lines) == 1 and "did not finish" in lines[0] and "kept in" in lines[0]
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "failed" and "did not finish within 40" in run["reason"]
    # the members' dropped-message counts so far (/boxpush/status), none here
    assert run["dropped"]["single"] == {"world_sim": {}, "learner_0": {}}
    table = read_episodes_csv(out / "episodes.csv")
    n = run["episodes_completed"]
    assert 0 < n < N_EPISODES + 1 and len(table["episode"]) == n
    assert_prefix_of_train(table, n)


def test_sigterm_stops_experiment_with_143_and_keeps_episodes(tmp_path, ros_env):
    out = tmp_path / "ros"
    p = subprocess.Popen([sys.executable, "-m", "boxpush_ros", "experiment", *LONG,
                          "--out", str(out)], env=ros_env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    log_dir = out / "logs" / "single"
    end = time.monotonic() + 180
    # wait until world_sim has logged its 5th finished episode (episode index 4), then
    # stop the whole run: the launcher's monitor receives the summaries over DDS a little
    # later than the world logs them, and the test needs at least 2 of them there
    while time.monotonic() < end and p.poll() is None:
        logs = list(log_dir.glob("world_sim_*.log")) if log_dir.exists() else []
        if logs and re.search(r"episode ([4-9]|[1-9]\d+):", logs[0].read_text(errors="replace")):
            break
        time.sleep(0.2)
    assert p.poll() is None, p.communicate()[1][-2000:]
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143, err[-2000:]
    assert "Traceback" not in err and "ROS domain" in err
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "interrupted" and "SIGTERM" in run["reason"]
    table = read_episodes_csv(out / "episodes.csv")
    assert len(table["episode"]) == run["episodes_completed"] >= 2
    assert_prefix_of_train(table, run["episodes_completed"])
    # the children were stopped too (SIGINT from the launcher) and reported it
    for log in log_dir.glob("*.log"):
        assert "Traceback" not in log.read_text(errors="replace"), log


def _as_a_terminal_starts_it():
    """In the child before exec: SIGINT and SIGTERM at their defaults and unblocked, as a
    shell starts a foreground command.  An ignored SIGINT survives exec (and Python then
    keeps it ignored), and so does a blocked one: a test worker whose SIGINT another test
    left ignored or blocked would start a ``train`` that Ctrl-C cannot stop (once in CI:
    train ran to its end and exited 0)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})


def _stop_after(cmd, env, sig, wait_for=None, delay=0.0):
    """Start ``cmd``, wait for ``wait_for`` on stderr (or ``delay`` s), send ``sig``."""
    p = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True,
                         preexec_fn=_as_a_terminal_starts_it)
    if wait_for:
        line, end = "", time.monotonic() + 120
        while wait_for not in line and time.monotonic() < end and p.poll() is None:
            line = p.stderr.readline()
        assert wait_for in line
    time.sleep(delay)
    assert p.poll() is None
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    return p.returncode, err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_train_interrupted_exits_128_plus_signal(sig, tmp_path, ros_env):
    # its first progress line, printed at the first chunk (no start delay); 200 trials
    # take several seconds (about 1 GB of tables) even on a quiet machine with warm numba caches (60 trials
    # could end in under the default 2 s delay, before any progress line)
    env = dict(ros_env, BOXPUSH_PROGRESS_DELAY="0")
    rc, err = _stop_after([sys.executable, "-m", "boxpush_ros", "train", "--algorithm", "all",
                           "--trials", "200", "--out", str(tmp_path / "t")], env, sig,
                          wait_for="episodes")
    assert rc == 128 + sig and "interrupted" in err and "Traceback" not in err, err[-1500:]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_replay_stopped_by_a_signal_exits_0(sig, tmp_path, ros_env):
    """Ctrl-C is replay's normal stop (as for the recorder and the bridge)."""
    from boxpush_ros.bag import BagWriter
    from boxpush_ros.nodes import qos
    from boxpush_ros.team import cdr
    from boxpush_ros.team import protocol as P
    enc = cdr.Float64ArrayEncoder(P.step_layout(1), P.step_length(1))
    with BagWriter(str(tmp_path / "bag")) as bag:
        bag.add_topic(P.STEP_TOPIC, "std_msgs/msg/Float64MultiArray", qos.STEP_QOS)
        for k in range(60):       # one message a second: a minute of replay
            bag.write(P.STEP_TOPIC, enc.encode([0.0] * P.step_length(1)), k * 10**9, k * 10**9)
    rc, err = _stop_after([sys.executable, "-m", "boxpush_ros", "replay", str(tmp_path / "bag")],
                          ros_env, sig, delay=8.0)
    assert rc == 0 and "Traceback" not in err, err[-1500:]


ROGUE = """
import time, rclpy
from std_msgs.msg import Float64MultiArray
from boxpush_ros.nodes import qos
rclpy.init()
node = rclpy.create_node("rogue")
pub = node.create_publisher(Float64MultiArray, "/boxpush/robot_0/q_delta", qos.STEP_QOS)
end = time.monotonic() + 60
while pub.get_subscription_count() < 2 and time.monotonic() < end:   # robot 0's peers
    time.sleep(0.05)
for _ in range(20):
    pub.publish(Float64MultiArray(data=[1.0, 2.0]))     # wrong size: malformed
    time.sleep(0.05)
time.sleep(1.0)
node.destroy_node()
rclpy.try_shutdown()
"""


def test_dropped_counts_cross_processes_into_the_team_run(tmp_path, ros_env, monkeypatch):
    """A separate process sends malformed deltas: robot 0's peers count them, the counts
    reach the launcher over /boxpush/status, and the results still equal train's."""
    from boxpush_ros.nodes.launch import run_team_processes

    from test_ros_team import assert_matches_engine
    monkeypatch.setenv("ROS_DOMAIN_ID", ros_env["ROS_DOMAIN_ID"])
    params = ModelParams().with_overrides(dict(episodes=40, max_iterations=400))
    run = run_team_processes(params, "cooperative", trials=1, timeout=240, log_dir=str(tmp_path),
                             domain_id=int(ros_env["ROS_DOMAIN_ID"]),
                             extra_commands=[[sys.executable, "-c", ROGUE]],
                             team_key=False)     # (with a key its deltas are 'forged')
    assert_matches_engine(run, params, "cooperative", 1)
    got = [run.dropped[f"learner_{i}"].get("malformed", 0) for i in (1, 2)]
    assert min(got) > 0, run.dropped
    assert run.dropped["world_sim"] == {} and run.dropped["learner_0"] == {}
    assert "dropped so far: malformed" in (tmp_path / "learner_1.log").read_text()
