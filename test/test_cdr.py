"""The hand-rolled CDR of the team's records equals rclpy's serializer, both ways."""
import array
import math

import pytest

from boxpush_ros.team import cdr
from boxpush_ros.team import protocol as P

rclpy = pytest.importorskip("rclpy")
from geometry_msgs.msg import TwistStamped  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402


def _array(dims, values):
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=l, size=s, stride=t) for l, s, t in dims]
    msg.data = array.array("d", values)
    return msg


@pytest.mark.parametrize("dims,count", [
    ([(",".join(P.STEP_FIELDS), 17, 17), (P.RANGES_LABEL, 3, 8)], P.step_length(3)),
    ([(",".join(P.DELTA_FIELDS), 12, 12)], 12),
    ([("a", 1, 1)], 1),              # label length 2: padding after the string
    ([("abc", 5, 5)], 5),            # label length 4: none
    ([], 3),                         # no dims at all
    ([("x", 0, 0)], 0),              # no data
])
def test_encoder_is_byte_identical_to_rclpy(dims, count):
    values = [k * 0.5 - 3.0 for k in range(count)]
    if count > 2:
        values[1] = math.inf
    mine = cdr.Float64ArrayEncoder(dims, count).encode(values)
    theirs = serialize_message(_array(dims, values))
    # Byte-equal but for alignment padding (after strings, before data[0]), which rclpy
    # leaves uninitialised: so equal lengths, equal data bytes and equal decoded messages.
    end_of_count, start, n = cdr.float64_array_layout(theirs)
    assert (n, len(mine)) == (count, len(theirs))
    assert mine[start:] == theirs[start:]
    assert cdr.float64_array_layout(mine) == (end_of_count, start, n)
    back = deserialize_message(mine, Float64MultiArray)
    assert [(d.label, d.size, d.stride) for d in back.layout.dim] == [tuple(d) for d in dims]
    assert back.layout.data_offset == 0
    assert cdr.float64_array_values(theirs) == tuple(values)
    assert list(deserialize_message(mine, Float64MultiArray).data) == values


def test_malformed_arrays_are_none():
    good = serialize_message(_array([("ab", 2, 2)], [1.0, 2.0]))
    assert cdr.float64_array_values(good[:-1]) is None        # truncated
    assert cdr.float64_array_values(good + b"\0" * 8) is None  # trailing bytes
    assert cdr.float64_array_values(b"\x01\x00" + good[2:]) is None  # big endian / not CDR LE
    assert cdr.float64_array_values(b"") is None
    assert cdr.float64_array_values(serialize_message(TwistStamped())) is None


@pytest.mark.parametrize("frame", ["robot_0", "robot_12", "", "abc"])
def test_twist_stamped_fields(frame):
    msg = TwistStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 7, 123456789
    msg.header.frame_id = frame
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.angular.z = -10.0, 2.5, 0.1745
    msg.twist.linear.z, msg.twist.angular.x = 99.0, 98.0          # identity, unused
    buf = serialize_message(msg)
    assert cdr.twist_stamped_fields(buf) == (7, 123456789, frame, -10.0, 2.5, 0.1745, 99.0)
    assert cdr.twist_stamped_fields(buf[:-8]) is None
    assert cdr.twist_stamped_fields(serialize_message(_array([], [1.0] * 3))) is None


@pytest.mark.parametrize("frame", ["robot_0", "robot_12;mac=" + "0a" * 16, "abc", "", "abcd"])
def test_twist_stamped_bytes_are_rclpys_message(frame):
    msg = TwistStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = -3, 123456789
    msg.header.frame_id = frame
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = -10.0, 2.5, 1234.5
    msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z = 0.25, -0.5, 0.1745
    mine = cdr.twist_stamped_bytes(-3, 123456789, frame, (-10.0, 2.5, 1234.5), (0.25, -0.5, 0.1745))
    theirs = serialize_message(msg)
    assert len(mine) == len(theirs) and mine[-48:] == theirs[-48:]   # the 6 doubles
    head = 16 + len(frame) + 1          # up to the frame's NUL (rclpy leaves the padding as is)
    assert mine[:head] == theirs[:head] and set(mine[head:-48]) <= {0}
    assert deserialize_message(mine, TwistStamped) == msg
    assert cdr.twist_stamped_fields(mine) == (-3, 123456789, frame, -10.0, 2.5, 0.1745, 1234.5)


@pytest.mark.parametrize("frame", ["world", "robot_0", "abc", ""])
def test_pose_stamped_encoder(frame):
    from geometry_msgs.msg import PoseStamped
    mine = cdr.PoseStampedEncoder(frame).encode(3, 400000000, 318.5, -88.25, -0.17, 0.98)
    msg = PoseStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 3, 400000000
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.y = 318.5, -88.25
    msg.pose.orientation.z, msg.pose.orientation.w = -0.17, 0.98
    theirs = serialize_message(msg)
    assert len(mine) == len(theirs)
    assert mine[-56:] == theirs[-56:]                 # the 7 doubles, after any padding
    back = deserialize_message(mine, PoseStamped)
    assert back == msg


@pytest.mark.parametrize("frame", ["robot_0", "robot_12", "ab", ""])
def test_laser_scan_encoder(frame):
    from sensor_msgs.msg import LaserScan
    ranges = [1.5, math.inf, 0.0, 96.484375, math.inf, 3.25, math.inf, 7.0]
    inc = 2.0 * math.pi / 8
    mine = cdr.LaserScanEncoder(frame, 8, 0.0, 7 * inc, inc, 0.0, 100.0).encode(13, 5, ranges)
    msg = LaserScan()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 13, 5
    msg.header.frame_id = frame
    msg.angle_min, msg.angle_increment, msg.angle_max = 0.0, inc, 7 * inc
    msg.range_min, msg.range_max = 0.0, 100.0
    msg.ranges = array.array("f", ranges)
    theirs = serialize_message(msg)
    assert len(mine) == len(theirs)
    assert mine[-40:] == theirs[-40:]                 # 8 floats and len(intensities)
    # float32 fields: compare with what rclpy's own bytes decode to, not the float64 set
    assert deserialize_message(mine, LaserScan) == deserialize_message(theirs, LaserScan)


def test_clock_bytes():
    from rosgraph_msgs.msg import Clock
    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = 12, 999999999
    assert cdr.clock_bytes(12, 999999999) == serialize_message(msg)
    assert deserialize_message(cdr.clock_bytes(-1, 0), Clock).clock.sec == -1


def test_padding_spans_and_fast_decoding_ignore_unset_padding(monkeypatch):
    """rclpy leaves the padding after labels uninitialised; the bag decoder's fast path
    must not send such messages to the (25x slower) rclpy deserializer."""
    from boxpush_ros.analysis import bagdata
    dims = [(",".join(P.STEP_FIELDS), 17, 17), (P.RANGES_LABEL, 3, 8)]
    enc = cdr.Float64ArrayEncoder(dims, P.step_length(3))
    pads = cdr.float64_array_padding(enc.prefix + bytes(8 * P.step_length(3)))
    # "sector_ranges" + NUL is 14 bytes: 2 bytes of padding follow it
    assert any(b - a == 2 for a, b in pads)
    assert all(a < b <= len(enc.prefix) for a, b in pads)
    blobs = []
    for k in range(20):
        buf = bytearray(enc.encode([float(k)] * P.step_length(3)))
        for a, b in pads:
            buf[a:b] = bytes([(k * 37 + 1) % 256]) * (b - a)   # garbage, as rclpy leaves it
        blobs.append(bytes(buf))
    assert len(set(b[:len(enc.prefix)] for b in blobs)) == 20
    monkeypatch.setattr(bagdata, "deserialize", lambda *a: pytest.fail("slow path used"))
    out = bagdata.decode_float64_arrays(blobs)
    assert [a[0] for a in out] == [float(k) for k in range(20)]
    # a real layout difference (another label of the same length) is not masked
    other = cdr.Float64ArrayEncoder([(",".join(P.STEP_FIELDS), 17, 17), ("sector_rangez", 3, 8)],
                                    P.step_length(3)).encode([1.0] * P.step_length(3))
    monkeypatch.setattr(bagdata, "deserialize", lambda *a: type("M", (), {"data": [9.0]})())
    assert bagdata.decode_float64_arrays(blobs[:10] + [other])[10][0] == 9.0


@pytest.mark.parametrize("n_robots", [1, 3])
def test_tf_message_bytes_are_what_a_cdr_serializer_writes(n_robots):
    """tf2_msgs is not installed: the hand-built TFMessage equals rosbags' serialization
    of the same message (its own CDR code and type store) byte for byte."""
    from rosbags.typesys import Stores, get_typestore

    from boxpush_ros.team import frames
    store = get_typestore(Stores.ROS2_JAZZY)
    pairs = frames.frame_pairs(n_robots)
    contacts = [(-60.0, 0.0), (0.0, -40.0), (0.0, 40.0)][:n_robots]
    values = frames.frame_transforms((412.5, 133.25, -0.2588, 0.9659), contacts)
    data = cdr.TFMessageEncoder(pairs).encode(123, 456000000, values)
    T = store.types
    msg = T["tf2_msgs/msg/TFMessage"](transforms=[
        T["geometry_msgs/msg/TransformStamped"](
            header=T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](sec=123, nanosec=456000000),
                frame_id=parent),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=r[0], y=r[1], z=r[2], w=r[3])))
        for (parent, child), (t, r) in zip(pairs, values)])
    assert bytes(store.serialize_cdr(msg, "tf2_msgs/msg/TFMessage")) == data
    back = store.deserialize_cdr(data, "tf2_msgs/msg/TFMessage")
    assert [t.child_frame_id for t in back.transforms] == ["box"] + [
        f"robot_{i}" for i in range(n_robots)]


def test_snapshot_and_array_encoding_equal_rclpys():
    """A batch learner's raw snapshot (data_offset = the header) decodes as the K = 1
    node's snapshot_message, and an array encodes as its values; the numpy view reads
    the values back."""
    import numpy as np

    from boxpush_ros.nodes.learner import snapshot_message
    tables = np.arange(P.N_STATES * 6, dtype=np.float64).reshape(1, P.N_STATES, 6) * 0.25
    header = {"trial": 3, "episode": 2, "robot": 1, "decisions": 77, "n_tables": 1}
    n_head = len(P.SNAPSHOT_HEADER)
    enc = cdr.Float64ArrayEncoder(P.snapshot_layout(1), n_head + tables.size, data_offset=n_head)
    mine = enc.encode(P.pack_snapshot(tables, header))
    theirs = serialize_message(snapshot_message(header, tables))
    assert len(mine) == len(theirs)
    start = cdr.float64_array_layout(theirs)[1]
    assert mine[start:] == theirs[start:]
    back = deserialize_message(mine, Float64MultiArray)
    assert back.layout.data_offset == n_head
    assert [(d.label, d.size, d.stride) for d in back.layout.dim] == P.snapshot_layout(1)
    h, t = P.unpack_snapshot(cdr.float64_array_view(mine), expected_tables=1)
    assert h == {k: float(v) for k, v in header.items()} and np.array_equal(t, tables)
    rows = np.arange(12.0).reshape(3, 4)
    flat = cdr.Float64ArrayEncoder([("x", 12, 12)], 12)
    assert flat.encode(rows) == flat.encode(rows.ravel().tolist())
    with pytest.raises(ValueError):
        flat.encode(np.zeros(5))


@pytest.mark.parametrize("dims,count", [
    (P.batched_layout(P.step_layout(3), 4), 4 * P.step_length(3)),
    (P.batched_layout(P.DELTA_LAYOUT, 5), 5 * len(P.DELTA_FIELDS)),
    ([("a", 1, 1)], 1),
])
def test_encoder_view_reads_what_the_walk_reads(dims, count):
    """Encoder.view (the batched nodes' reader) gives float64_array_view's values for
    its own records, for rclpy's serialization of the same message (other padding
    bytes), and for records of another layout or length, without their walk or with
    it; what does not parse is None."""
    import numpy as np

    enc = cdr.Float64ArrayEncoder(dims, count)
    values = [k * 0.25 - 1.0 for k in range(count)]
    for buf in (enc.encode(values), serialize_message(_array(dims, values)),
                bytearray(enc.encode(values))):
        got = enc.view(bytes(buf) if isinstance(buf, bytearray) else buf)
        assert got.dtype == np.float64 and not got.flags.writeable
        assert got.tolist() == values
    other = cdr.Float64ArrayEncoder([("other", count + 1, count + 1)], count + 1)
    longer = other.encode(values + [7.0])
    assert enc.view(longer).tolist() == values + [7.0]          # another layout: walked
    assert enc.view(enc.encode(values)[:-1]) is None            # truncated
    assert enc.view(enc.encode(values) + b"\0" * 8) is None     # trailing bytes
    assert enc.view(b"") is None
    # values (the single-trial learner's reader): float64_array_values' tuple
    for buf in (enc.encode(values), serialize_message(_array(dims, values)), longer,
                enc.encode(values)[:-1], b""):
        assert enc.values(buf) == cdr.float64_array_values(buf)
    assert type(enc.values(enc.encode(values))) is tuple
