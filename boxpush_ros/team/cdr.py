"""The CDR bytes of the team's messages, without rclpy.

A learner or the world handles several messages per tick; converting each one to an
rclpy message object (and back) costs more than the logic it feeds.  So the nodes
subscribe raw and read the few fields they need straight from the serialized bytes,
and publish records as bytes built from a fixed prefix.  They write little-endian CDR
(encapsulation ``00 01``) as Fast DDS does, and read both byte orders: a big-endian
message (``00 00``, which e.g. rosbags can write) is decoded like any other.
Alignment is relative to the end of the 4-byte encapsulation header.  Anything that
does not parse returns None, and the caller counts the message as malformed.
"""

from __future__ import annotations

import struct
from typing import Optional, Tuple

import numpy as np

_HEADER = b"\x00\x01\x00\x00"   # CDR little endian, no options
_STAMP = struct.Struct("<iI")    # builtin_interfaces/Time: sec, nanosec


_ENDIAN = {b"\x00\x01": "<", b"\x00\x00": ">"}   # CDR_LE, CDR_BE encapsulation ids
# a team key's MAC in a Float64MultiArray: the label of a trailing layout dim (size 0,
# stride 0), this prefix and 32 hex digits (team/integrity.py, msg_docs/recovery.md)
MAC_LABEL = "hmac_sha256_128:"
MAC_LABEL_BYTES = MAC_LABEL.encode()


def byte_order(buf: bytes) -> Optional[str]:
    """'<' (little-endian CDR), '>' (big-endian CDR), or None (not plain CDR)."""
    return _ENDIAN.get(bytes(buf[0:2]))


def _align(pos: int, n: int) -> int:
    return 4 + (-(-(pos - 4) // n)) * n


def _walk_float64_array(buf: bytes, dims: list | None = None):
    """(end of the layout and length fields, offset of data[0], len(data), alignment
    padding spans [(start, end), ...] inside the layout, byte order '<' or '>') or None.
    ``dims``: a list that gets each layout dim as (label bytes, size, stride, offset of
    the label's first byte), then data_offset."""
    try:
        order = byte_order(buf)
        if len(buf) < 16 or order is None:
            return None
        u32 = order + "I"
        pads = []

        def align(pos, n):
            aligned = _align(pos, n)
            if aligned > pos:
                pads.append((pos, aligned))
            return aligned

        pos = 4
        (n_dims,) = struct.unpack_from(u32, buf, pos)
        pos += 4
        if n_dims > 64:
            return None
        for _ in range(n_dims):
            pos = align(pos, 4)
            (n,) = struct.unpack_from(u32, buf, pos)
            label_at = pos + 4
            pos += 4 + n
            pos = align(pos, 4)
            if dims is not None:
                if n < 1 or pos + 8 > len(buf) or buf[label_at + n - 1] != 0:
                    return None
                dims.append((bytes(buf[label_at:label_at + n - 1]),
                             *struct.unpack_from(order + "II", buf, pos), label_at))
            pos += 8                  # size, stride
        pos = align(pos, 4)
        if dims is not None:
            dims.append(struct.unpack_from(u32, buf, pos)[0])
        pos += 4                      # data_offset
        pos = align(pos, 4)
        (count,) = struct.unpack_from(u32, buf, pos)
        pos += 4
        prefix = pos
        if count == 0 and prefix == len(buf):   # no data: writers may omit the padding
            return prefix, prefix, 0, pads, order
        pos = _align(pos, 8)
        if pos + 8 * count != len(buf):
            return None
        return prefix, pos, count, pads, order
    except struct.error:
        return None


def float64_array_layout(buf: bytes) -> Optional[Tuple[int, int, int]]:
    """(end of the layout and length fields, byte offset of data[0], len(data)) of a
    little-endian ``std_msgs/Float64MultiArray`` whose serialized size is exactly that;
    None when it is not one (a big-endian one included: the callers view the data as
    '<f8', so those go through :func:`float64_array_values` or rclpy).  The alignment
    padding between the two offsets is not initialised by the serializer: it is never
    compared."""
    walked = _walk_float64_array(buf)
    return None if walked is None or walked[4] != "<" else walked[:3]


def float64_array_padding(buf: bytes) -> Optional[list]:
    """The spans [(start, end), ...] inside the layout of a serialized Float64MultiArray
    in which two messages of one layout may differ, or None: the alignment padding
    after label strings (rclpy leaves these bytes uninitialised) and the hex digits of
    a team key's MAC (the label of a trailing dim ``MAC_LABEL``<32 hex digits>,
    team/integrity.py)."""
    dims = []
    walked = _walk_float64_array(buf, dims)
    if walked is None:
        return None
    macs = [(at + len(MAC_LABEL_BYTES), at + len(label)) for label, _s, _t, at in dims[:-1]
            if label.startswith(MAC_LABEL_BYTES)]
    return walked[3] + macs


def float64_array_values(buf: bytes) -> Optional[tuple]:
    """``data`` of a serialized Float64MultiArray as a tuple of floats, or None."""
    walked = _walk_float64_array(buf)
    if walked is None:
        return None
    _, start, count, _, order = walked
    return struct.unpack_from(f"{order}{count}d", buf, start)


def float64_array_head(buf: bytes, n: int) -> Optional[tuple]:
    """The first ``n`` values (fewer if it has fewer) of a serialized Float64MultiArray,
    or None: a snapshot's header without decoding its tables."""
    walked = _walk_float64_array(buf)
    if walked is None:
        return None
    _, start, count, _, order = walked
    return struct.unpack_from(f"{order}{min(n, count)}d", buf, start)


def float64_array_view(buf: bytes):
    """``data`` of a serialized Float64MultiArray as a read-only float64 numpy array (a
    view of the bytes when little-endian), or None: the trial-batched nodes' reader."""
    walked = _walk_float64_array(buf)
    if walked is None:
        return None
    _, start, count, _, order = walked
    return np.frombuffer(buf, dtype=order + "f8", count=count, offset=start)


def float64_array_prefix(dims, count: int, data_offset: int = 0) -> bytes:
    """The bytes before ``data[0]`` of a Float64MultiArray with layout ``dims``
    ((label, size, stride), ...), ``data_offset`` and ``count`` values."""
    out = bytearray(_HEADER)
    out += struct.pack("<I", len(dims))
    for label, size, stride in dims:
        text = label.encode() + b"\x00"
        out += struct.pack("<I", len(text)) + text
        out += b"\x00" * (_align(len(out), 4) - len(out))
        out += struct.pack("<II", size, stride)
    out += struct.pack("<II", data_offset, count)  # data_offset, len(data)
    out += b"\x00" * (_align(len(out), 8) - len(out))  # as Fast CDR aligns, even for 0
    return bytes(out)


class Float64ArrayEncoder:
    """Serialized Float64MultiArray records of one fixed layout and length."""

    def __init__(self, dims, count: int, data_offset: int = 0):
        self.count = count
        self.prefix = float64_array_prefix(dims, count, data_offset)
        self._pack = struct.Struct(f"<{count}d").pack
        self._unpack_from = struct.Struct(f"<{count}d").unpack_from
        self._size = len(self.prefix) + 8 * count

    def view(self, buf):
        """``data`` of a serialized Float64MultiArray as :func:`float64_array_view` gives
        it, found without walking the layout when ``buf`` is a record of this encoder
        (its prefix, its length: what a writer of the same layout sends); any other
        bytes take the walk.  A reader of a fixed-layout topic saves ~30 us a message."""
        if self._own(buf):
            return np.frombuffer(buf, dtype="<f8", count=self.count, offset=len(self.prefix))
        return float64_array_view(buf)

    def values(self, buf):
        """``data`` as :func:`float64_array_values` gives it (a tuple of floats, or
        None), found without walking the layout when ``buf`` is a record of this
        encoder; any other bytes take the walk (the single-trial learner's reader)."""
        if self._own(buf):
            return self._unpack_from(buf, len(self.prefix))
        return float64_array_values(buf)

    def read(self, buf):
        """(None, :meth:`values`) or ("malformed", None): the signed encoder's
        ``read`` without a key (nothing to check)."""
        values = self.values(buf)
        return (None, values) if values is not None else ("malformed", None)

    def _own(self, buf) -> bool:
        """Whether ``buf`` is a record this encoder writes (its prefix, its length)."""
        return type(buf) is bytes and len(buf) == self._size and buf.startswith(self.prefix)

    def encode(self, values) -> bytes:
        """The record of ``values``: a sequence of ``count`` floats, or a float64 numpy
        array of that size (any shape, row-major: one copy, no per-value packing)."""
        return self.prefix + self.data(values)

    def data(self, values) -> bytes:
        """The bytes of ``data`` in a record of ``values`` (what follows the prefix)."""
        if isinstance(values, np.ndarray):
            if values.size != self.count:
                raise ValueError(f"expected {self.count} values, got {values.size}")
            return np.ascontiguousarray(values, dtype="<f8").tobytes()
        return self._pack(*values)


def twist_stamped_fields(buf: bytes) -> Optional[tuple]:
    """(stamp sec, stamp nanosec, frame_id, linear.x, linear.y, angular.z, linear.z) of a
    serialized ``geometry_msgs/TwistStamped``, or None (a boxpush command carries the
    sender's identity in linear.z)."""
    try:
        order = byte_order(buf)
        if order is None:
            return None
        sec, nanosec, n = struct.unpack_from(order + "iII", buf, 4)
        pos = 16 + n
        if n < 1 or pos > len(buf) or buf[pos - 1] != 0:
            return None
        frame = buf[16:pos - 1].decode()
        pos = _align(pos, 8)
        if pos + 48 != len(buf):
            return None
        lx, ly, lz, _ax, _ay, az = struct.unpack_from(order + "6d", buf, pos)
        return sec, nanosec, frame, lx, ly, az, lz
    except (struct.error, UnicodeDecodeError, IndexError):
        return None


_TWIST = struct.Struct("<6d")


def twist_stamped_bytes(sec: int, nanosec: int, frame_id: str, linear, angular) -> bytes:
    """A serialized ``geometry_msgs/TwistStamped`` (``linear``, ``angular``: 3 floats
    each): a command, on the critical path of every tick, packed in two calls (rclpy's
    publish of a message object converts it field by field, about twice a raw publish)."""
    frame, end = _header_prefix(frame_id)
    return (_HEADER + _STAMP.pack(sec, nanosec) + frame + b"\x00" * (_align(end, 8) - end)
            + _TWIST.pack(*linear, *angular))


def _header_prefix(frame_id: str) -> Tuple[bytes, int]:
    """(bytes of std_msgs/Header's frame_id after the stamp, end offset): the stamp
    (8 bytes) goes between the encapsulation header and these."""
    text = frame_id.encode() + b"\x00"
    return struct.pack("<I", len(text)) + text, 4 + 8 + 4 + len(text)


def clock_bytes(sec: int, nanosec: int) -> bytes:
    """A serialized ``rosgraph_msgs/Clock``."""
    return _HEADER + _STAMP.pack(sec, nanosec)


class PoseStampedEncoder:
    """Serialized ``geometry_msgs/PoseStamped`` of one frame: a planar pose (x, y, and
    the heading as the quaternion (0, 0, qz, qw)); z and the other components are 0."""

    def __init__(self, frame_id: str):
        frame, end = _header_prefix(frame_id)
        self._frame = frame + b"\x00" * (_align(end, 8) - end)
        self._pose = struct.Struct("<7d").pack

    def encode(self, sec: int, nanosec: int, x: float, y: float, qz: float, qw: float) -> bytes:
        return (_HEADER + _STAMP.pack(sec, nanosec) + self._frame
                + self._pose(x, y, 0.0, 0.0, 0.0, qz, qw))


class LaserScanEncoder:
    """Serialized ``sensor_msgs/LaserScan`` of one frame and fixed beam geometry, with
    ``n`` ranges (float32), no intensities, time_increment and scan_time 0."""

    def __init__(self, frame_id: str, n: int, angle_min: float, angle_max: float,
                 angle_increment: float, range_min: float, range_max: float):
        frame, end = _header_prefix(frame_id)
        pad = _align(end, 4) - end
        self._middle = (frame + b"\x00" * pad
                        + struct.pack("<7fI", angle_min, angle_max, angle_increment, 0.0, 0.0,
                                      range_min, range_max, n))
        self._ranges = struct.Struct(f"<{n}fI").pack   # the ranges, then len(intensities) = 0

    def encode(self, sec: int, nanosec: int, ranges) -> bytes:
        return _HEADER + _STAMP.pack(sec, nanosec) + self._middle + self._ranges(*ranges, 0)


class TFMessageEncoder:
    """Serialized ``tf2_msgs/msg/TFMessage`` of fixed (parent, child) frame pairs, all
    with one stamp: ``encode(sec, nanosec, transforms)`` with ``transforms`` a list of
    ((x, y, z), (qx, qy, qz, qw)), one per pair.  tf2_msgs cannot be installed from the
    ROS wheels, so its bytes are built here (geometry_msgs/TransformStamped[]: Header,
    child_frame_id, Transform): a template with the frame ids, stamps and values
    packed into their fixed offsets."""

    def __init__(self, pairs):
        out = bytearray(_HEADER) + struct.pack("<I", len(pairs))
        self._offsets = []                        # (stamp offset, values offset) per pair
        for parent, child in pairs:
            stamp = len(out)
            out += b"\x00" * 8
            for text in (parent, child):
                out += b"\x00" * (_align(len(out), 4) - len(out))
                raw = text.encode() + b"\x00"
                out += struct.pack("<I", len(raw)) + raw
            out += b"\x00" * (_align(len(out), 8) - len(out))
            self._offsets.append((stamp, len(out)))
            out += b"\x00" * 56                  # translation (3 doubles), rotation (4)
        self._template = bytes(out)
        self._stamp = _STAMP.pack_into
        self._values = struct.Struct("<7d").pack_into

    def encode(self, sec: int, nanosec: int, transforms) -> bytes:
        buf = bytearray(self._template)
        for (at_stamp, at_values), (t, r) in zip(self._offsets, transforms):
            self._stamp(buf, at_stamp, sec, nanosec)
            self._values(buf, at_values, t[0], t[1], t[2], r[0], r[1], r[2], r[3])
        return bytes(buf)
