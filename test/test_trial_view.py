"""One trial of a trial-batched bag as a single-trial bag (analysis/trial_view.py, the
``extract`` verb, ``replay --trial``): the view of trial 0 holds what a single-trial
world's recording of that trial holds, and ``analyze``'s reading of an extracted trial
equals its reading of that trial in the batched bag."""

import subprocess
import sys

import numpy as np
import pytest

from boxpush_ros.analysis.bagdata import load_bag
from boxpush_ros.analysis.trial_view import TrialViewError, open_trial_view
from boxpush_ros.bag import BagReader
from boxpush_ros.cli.experiment import bag_metadata
from boxpush_ros.core.params import ModelParams
from boxpush_ros.team import cdr
from boxpush_ros.team import protocol as P

SHORT = ModelParams().with_overrides(dict(episodes=3, max_iterations=60))
ALG = "cooperative"


@pytest.fixture(scope="module")
def batched(tmp_path_factory):
    from boxpush_ros.testing.batch_bag import record_batch_bag
    path = tmp_path_factory.mktemp("tv") / "batched"
    record_batch_bag(path, SHORT, ALG, 3, 0, metadata=bag_metadata(SHORT, ALG, 3, 0))
    return str(path)


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """Trial 0 recorded by a single-trial team (the loopback world_sim's messages)."""
    from boxpush_ros.testing.team_bag import record_team_bag
    path = tmp_path_factory.mktemp("tv") / "single"
    record_team_bag(path, SHORT, ALG, trials=1)
    return str(path)


def _by_topic(messages):
    out = {}
    for topic, _t, data in messages:
        out.setdefault(topic, []).append(bytes(data))
    return out


def test_the_view_of_trial_0_is_what_a_single_trial_world_records(batched, single):
    from rclpy.serialization import deserialize_message
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import LaserScan

    view = _by_topic(open_trial_view(batched, 0).messages())
    ref = {}
    for m in BagReader(single).messages():
        ref.setdefault(m.topic, []).append(bytes(m.data))
    # step records: the same values (CDR padding bytes differ between encoders)
    values = lambda blobs: [cdr.float64_array_values(d) for d in blobs]   # noqa: E731
    steps = values(view[P.STEP_TOPIC])
    assert steps == values(ref[P.STEP_TOPIC])
    assert all(cdr.float64_array_layout(d) == cdr.float64_array_layout(ref[P.STEP_TOPIC][0])
               for d in view[P.STEP_TOPIC])
    assert values(view[P.EPISODE_TOPIC]) == values(ref[P.EPISODE_TOPIC])
    for topic, cls, fields in ((P.BOX_POSE_TOPIC, PoseStamped,
                                lambda m: (m.header.stamp.sec, m.header.stamp.nanosec,
                                           m.header.frame_id, m.pose.position.x,
                                           m.pose.position.y, m.pose.orientation.z,
                                           m.pose.orientation.w)),
                               (P.robot_topic(2, "scan"), LaserScan,
                                lambda m: (m.header.stamp.sec, m.header.frame_id,
                                           list(m.ranges), m.range_max, m.angle_increment))):
        got = [fields(deserialize_message(d, cls)) for d in view[topic]]
        assert got == [fields(deserialize_message(d, cls)) for d in ref[topic]], topic
    assert len(view[P.TF_TOPIC]) == len(steps)
    # the final snapshots of trial 0, as recorded
    for i in range(3):
        topic = P.robot_topic(i, "q_table")
        assert values(view[topic]) == values(ref[topic][-1:])


@pytest.mark.slow
def test_an_extracted_trial_reads_as_that_trial_of_the_batched_bag(batched, tmp_path):
    out = tmp_path / "trial1"
    r = subprocess.run([sys.executable, "-m", "boxpush_ros", "extract", batched, "--trial", "1",
                        "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    whole, one = load_bag(batched), load_bag(str(out))
    assert one.algorithm == ALG and one.trials_per_tick == 1 and one.trials() == [1]
    rows = np.flatnonzero(np.asarray(whole.table["trial"]) == 1)
    for column in ("episode", "iterations", "reached_goal", "return", "collisions"):
        np.testing.assert_array_equal(np.asarray(one.table[column]),
                                      np.asarray(whole.table[column])[rows], err_msg=column)
    for robot in range(3):
        np.testing.assert_array_equal(one.q_tables[robot], whole.trial_q_tables[(robot, 1)])
    for episode in range(SHORT.episodes + 1):
        np.testing.assert_array_equal(one.paths[(1, episode)], whole.paths[(1, episode)])
    np.testing.assert_array_equal(one.obstacles[1], whole.obstacles[1])
    reader = BagReader(str(out))
    assert reader.topic_types[P.SCENE_TOPIC] == "visualization_msgs/msg/MarkerArray"
    assert '"trial": 1' in reader.custom_data["view_of"]


@pytest.mark.slow
@pytest.mark.parametrize("args, needle", [
    (["--trial", "7"], "no trial 7 (it holds trials 0..2)"),
    (["--trial", "0", "--out", "EXISTING"], "already exists"),
])
def test_extract_bad_input_is_one_line_and_exit_2(batched, tmp_path, args, needle):
    args = [a.replace("EXISTING", batched) for a in args]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "x")]
    r = subprocess.run([sys.executable, "-m", "boxpush_ros", "extract", batched, *args],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.splitlines()) == 1, r.stderr
    assert not (tmp_path / "x").exists()


def test_a_single_trial_bag_has_no_view(single):
    with pytest.raises(TrialViewError, match="not trial-batched"):
        open_trial_view(single, 0)


@pytest.mark.ros
@pytest.mark.slow
def test_replay_plays_a_trial_of_a_batched_bag(batched, ros_env):
    """``replay BAG --trial 2 --fast``: a subscriber to the box pose gets one per tick
    of trial 2, the poses of its step rows."""
    from geometry_msgs.msg import PoseStamped

    from test_recording import receive_replay
    expected = [cdr.float64_array_values(d) for t, _, d in open_trial_view(batched, 2).messages()
                if t == P.STEP_TOPIC]
    x, y = P.STEP_FIELDS.index("x"), P.STEP_FIELDS.index("y")
    got, code, err = receive_replay(ros_env, PoseStamped, P.BOX_POSE_TOPIC,
                                    lambda m: (m.pose.position.x, m.pose.position.y),
                                    len(expected), [batched, "--trial", "2", "--fast"])
    assert code == 0, err
    assert got == [(v[x], v[y]) for v in expected]
