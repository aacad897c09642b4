"""Property-based tests (hypothesis): random and mutated input to every decoder.

Step records, commands, Q-deltas, snapshots, the bag reader and parameter parsing must
answer bad input with their documented rejection (None, MessageError, BagError,
ValueError, a count) -- never another exception, never a hang.  Each test runs a
bounded number of examples, so the file takes seconds (no per-example deadline: that is
a wall-clock assertion, and a 500 ms one failed on the shared machine under load).
Big-endian CDR (which rosbags can write) decodes like little-endian.
"""
import json
import math
import os
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from boxpush_ros.bag import BagError, BagReader, BagWriter
from boxpush_ros.core.params import ModelParams
from boxpush_ros.team import cdr
from boxpush_ros.team import protocol as P
from boxpush_ros.team.learner import LearnerCore
from boxpush_ros.team.world_sim import WorldSim

FAST = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
SHORT = ModelParams().with_overrides(dict(episodes=2, max_iterations=20))


def _warm_up():
    """The first world and learner compile/load numba code: not inside a deadline."""
    WorldSim(SHORT, "cooperative", trials=1).observation()
    for alg in ("single", "cooperative"):
        LearnerCore(SHORT, alg, 0, 0).poll()

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
# values a hostile or broken sender could put in a record: special floats, huge and
# fractional numbers, and the small integers the fields really hold
field_values = st.one_of(floats, st.integers(-3, 10).map(float),
                         st.sampled_from([0.5, -0.0, 1e300, -1e300, 2.0**63, 2.0**64]))


def _valid_step_bytes(n_robots=3):
    enc = cdr.Float64ArrayEncoder(P.step_layout(n_robots), P.step_length(n_robots))
    return enc.encode([1.0] * P.step_length(n_robots))


def _valid_delta_bytes():
    return cdr.Float64ArrayEncoder(P.DELTA_LAYOUT, len(P.DELTA_FIELDS)).encode(
        [float(k) for k in range(len(P.DELTA_FIELDS))])


def _twist_bytes(order="<", frame=b"robot_0\x00", values=(1.0, 2.0, 0.0, 0.0, 0.0, 3.0)):
    head = (b"\x00\x01" if order == "<" else b"\x00\x00") + b"\x00\x00"
    body = struct.pack(order + "iII", 7, 9, len(frame)) + frame
    body += b"\x00" * ((-len(body)) % 8)
    return head + body + struct.pack(order + "6d", *values)


def _mutate(data: bytes, edits) -> bytes:
    b = bytearray(data)
    for pos, value, op in edits:
        if op == 0 and b:
            b[pos % len(b)] = value            # overwrite a byte
        elif op == 1:
            b.insert(pos % (len(b) + 1), value)  # insert one
        elif op == 2 and b:
            del b[pos % len(b)]                # delete one
        else:
            b = b[: pos % (len(b) + 1)]        # truncate
    return bytes(b)


_warm_up()
edits = st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255), st.integers(0, 3)),
                 min_size=1, max_size=6)
SEEDS = [_valid_step_bytes(), _valid_step_bytes(1), _valid_delta_bytes(), _twist_bytes(),
         _twist_bytes(">")]


def _check_cdr(data: bytes):
    values = cdr.float64_array_values(data)
    assert values is None or all(isinstance(v, float) for v in values)
    layout = cdr.float64_array_layout(data)
    assert layout is None or layout[1] + 8 * layout[2] == len(data)
    pads = cdr.float64_array_padding(data)
    assert pads is None or all(0 <= a < b <= len(data) for a, b in pads)
    twist = cdr.twist_stamped_fields(data)
    assert twist is None or len(twist) == 7    # with the identity (linear.z)


@FAST
@given(st.binary(max_size=400))
def test_cdr_decoders_take_random_bytes(data):
    _check_cdr(data)
    _check_cdr(b"\x00\x01\x00\x00" + data)      # past the encapsulation check
    _check_cdr(b"\x00\x00\x00\x00" + data)


@FAST
@given(st.sampled_from(SEEDS), edits)
def test_cdr_decoders_take_mutated_messages(seed, changes):
    _check_cdr(_mutate(seed, changes))


@FAST
@given(st.lists(floats, max_size=40), st.sampled_from(["<", ">"]))
def test_big_endian_float64_arrays_decode_like_little_endian(values, order):
    ts = _typestore()
    M, L, D = (ts.types[f"std_msgs/msg/{t}"] for t in
               ("Float64MultiArray", "MultiArrayLayout", "MultiArrayDimension"))
    msg = M(layout=L(dim=[D(label="v", size=len(values), stride=len(values))], data_offset=0),
            data=np.array(values, dtype=np.float64))
    data = bytes(ts.serialize_cdr(msg, "std_msgs/msg/Float64MultiArray",
                                  little_endian=order == "<"))
    got = cdr.float64_array_values(data)
    assert got is not None and np.array_equal(np.array(got), np.array(values), equal_nan=True)
    # the analysis decoder: numpy fast path for little-endian, rclpy for big-endian
    decoded = decode_float64_arrays([data] * 9)
    assert all(d is not None and np.array_equal(d, np.array(values), equal_nan=True)
               for d in decoded)


def _typestore():
    return _TYPESTORE


from rosbags.typesys import Stores, get_typestore  # noqa: E402  (loaded once, not per example)

from boxpush_ros.analysis.bagdata import decode_float64_arrays  # noqa: E402

_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
decode_float64_arrays([b"\x00\x00\x00\x00" + bytes(12)])   # load rclpy's deserializer once


@FAST
@given(floats, floats, floats, st.sampled_from(["<", ">"]))
def test_big_endian_commands_decode_like_little_endian(x, y, z, order):
    got = cdr.twist_stamped_fields(_twist_bytes(order, values=(x, y, 0.0, 0.0, 0.0, z)))
    assert got is not None and got[:3] == (7, 9, "robot_0")
    assert np.array_equal(np.array(got[3:]), np.array([x, y, z, 0.0]), equal_nan=True)


@FAST
@given(st.lists(field_values, min_size=0, max_size=P.step_length(3) + 3))
def test_step_record_unpacking_raises_only_message_error(data):
    try:
        fields, ranges = P.unpack_step(data, 3, 1)
    except P.MessageError:
        return
    assert len(ranges) == 8 and all(math.isfinite(v) for v in fields.values())


@FAST
@given(st.lists(field_values, min_size=0, max_size=16), st.sampled_from(
    [P.DELTA_FIELDS, P.EPISODE_FIELDS, P.STEP_FIELDS]))
def test_flat_records_raise_only_message_error(data, fields):
    try:
        out = P.unpack(fields, data, "record")
    except P.MessageError:
        return
    assert set(out) == set(fields)


@FAST
@given(st.lists(field_values, min_size=0, max_size=12), st.integers(0, 2))
def test_snapshot_unpacking_raises_only_message_error(head, extra):
    data = np.array(head + [0.0] * (extra * 7), dtype=np.float64)
    try:
        P.unpack_snapshot(data)
    except P.MessageError:
        pass


def _step_like(values):
    """A step record of the right length whose fields are hypothesis' values."""
    data = [1.0] * P.step_length(3)
    data[:len(values)] = values[:len(data)]
    return tuple(data)


@settings(FAST, max_examples=60)
@given(st.lists(st.lists(field_values, min_size=0, max_size=len(P.STEP_FIELDS)), max_size=6),
       st.lists(st.lists(field_values, min_size=len(P.DELTA_FIELDS),
                         max_size=len(P.DELTA_FIELDS)), max_size=6),
       st.sampled_from(["single", "separate", "shared", "cooperative"]))
def test_learner_core_survives_hostile_steps_and_deltas(steps, deltas, algorithm):
    """Well-formed but hostile records: counted or used, no exception from poll()."""
    n = 1 if algorithm == "single" else 3
    core = LearnerCore(SHORT, algorithm, 0, 0)
    for values in steps:
        core.on_step(_step_like(values) if n == 3 else _step_like(values)[:P.step_length(1)])
        for values in deltas:
            core.on_delta(1, tuple(values))
        try:
            core.poll()
        except P.MessageError:
            pytest.fail("a step record's field broke the learner's processing")
    assert all(v >= 0 for v in core.dropped.values())


@FAST
@given(st.integers(-5, 5), st.integers(-2**40, 2**40), floats, floats, floats)
def test_world_rejects_hostile_commands_with_a_reason(robot, stamp, tx, ty, rot):
    world = WorldSim(SHORT, "cooperative", trials=1)
    status = world.submit(robot, stamp, world.action_of_effect(tx, ty, rot))
    assert status in ("ok", "unknown_robot", "stale", "future", "not_acting", "duplicate",
                      "bad_action")


# -- the bag reader -----------------------------------------------------------------

def _small_bag(path):
    from boxpush_ros.nodes import qos
    with BagWriter(str(path), compression="none", chunk_size=1024) as bag:
        bag.add_topic(P.STEP_TOPIC, "std_msgs/msg/Float64MultiArray", qos.STEP_QOS)
        for k in range(20):
            bag.write(P.STEP_TOPIC, _valid_step_bytes(), 1000 + k, 1000 + k)
    return [os.path.join(str(path), f) for f in os.listdir(str(path)) if f.endswith(".mcap")][0]


@pytest.fixture(scope="module")
def mcap_bytes(tmp_path_factory):
    with open(_small_bag(tmp_path_factory.mktemp("bag") / "b"), "rb") as f:
        return f.read()


def _read_all(path):
    try:
        reader = BagReader(path)
        list(reader.messages())
        reader.close()
    except BagError:
        pass


@settings(FAST, max_examples=60)
@given(edits)
def test_bag_reader_takes_mutated_files(tmp_path_factory, mcap_bytes, changes):
    path = tmp_path_factory.mktemp("m") / "x.mcap"
    path.write_bytes(_mutate(mcap_bytes, changes))
    _read_all(str(path))


@settings(FAST, max_examples=40)
@given(st.binary(max_size=600))
def test_bag_reader_takes_random_files(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("r") / "x.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + data)
    _read_all(str(path))


@settings(FAST, max_examples=40)
@given(st.text(max_size=300))
def test_bag_reader_takes_random_metadata(tmp_path_factory, mcap_bytes, text):
    d = tmp_path_factory.mktemp("d")
    (d / "x.mcap").write_bytes(mcap_bytes)
    (d / "metadata.yaml").write_text(text)
    _read_all(str(d))


@FAST
@given(st.one_of(st.text(max_size=120), st.dictionaries(
    st.sampled_from(["node", "dropped", "final", "x"]),
    st.one_of(st.text(max_size=8), st.integers(), st.booleans(), st.none(),
              st.dictionaries(st.text(max_size=6), st.one_of(st.integers(), st.text(max_size=3)),
                              max_size=3)), max_size=4).map(json.dumps)))
def test_status_messages_parse_or_are_rejected(text):
    from boxpush_ros.nodes.status import parse_status, status_json
    got = parse_status(text)
    assert got is None or status_json(*got) == status_json(got[0], got[1], got[2])
    assert parse_status(status_json("learner_1", {"stale": 3}, True)) == \
        ("learner_1", {"stale": 3}, True)


# -- parameter parsing ----------------------------------------------------------------

PARAM_NAMES = sorted(ModelParams().to_dict())


@FAST
@given(st.dictionaries(st.sampled_from(PARAM_NAMES + ["bogus"]),
                       st.one_of(st.text(max_size=20), floats, st.integers(), st.booleans()),
                       max_size=4))
def test_model_parameters_raise_only_value_error(overrides):
    try:
        ModelParams().with_overrides(overrides)
    except ValueError:
        pass


@FAST
@given(st.text(max_size=200))
def test_params_file_check_answers_any_yaml(tmp_path_factory, text):
    from boxpush_ros.nodes.runner import params_file_error
    path = tmp_path_factory.mktemp("p") / "p.yaml"
    path.write_text(text)
    problem = params_file_error(["--ros-args", "--params-file", str(path)])
    assert problem is None or ("\n" not in problem and str(path) in problem)


@FAST
@given(st.lists(st.text(max_size=12), max_size=6))
def test_cli_arguments_fail_with_one_line(argv):
    """Random words to train's parser: a usage error (exit 2) or a parsed namespace."""
    from boxpush_ros.cli.common import CliError, params_from_args, parse_algorithms
    from boxpush_ros.cli.train import build_parser
    try:
        args = build_parser().parse_args(argv)
        parse_algorithms(args.algorithm)
        params_from_args(args)
    except SystemExit as e:
        assert e.code in (0, 2)
    except CliError:
        pass
