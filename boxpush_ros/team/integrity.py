"""Message integrity with a team key (issue 9 s3; msg_docs/recovery.md, "Team key").

A learner's identity stops a stray participant, not a forger: it is on the wire, and
anybody in the domain can copy it.  A **team key** is a secret that the team's
processes share and never send.  When a team has one, every lockstep message a member
sends carries a MAC, HMAC-SHA256 truncated to 128 bits, over the topic it is sent on
and its payload, and a member with the key drops (``forged``) every message whose MAC
is missing or wrong.  The message types stay what they are; the MAC sits where readers
without the key do not look:

* ``std_msgs/Float64MultiArray`` (step records, commands of a batched team, deltas,
  snapshots, restore, progress, episode summaries): a trailing ``layout.dim`` entry
  whose label is ``MAC_LABEL`` and the 32 hex digits of the MAC, size 0, stride 0.
  The payload (:func:`array_payload`) is the other dims (label, size, stride), the
  data_offset and the data as little-endian doubles.
* ``geometry_msgs/TwistStamped`` (commands) and ``std_msgs/Header`` (``ready``):
  ``header.frame_id`` is ``robot_<i>`` + ``FRAME_MARK`` + the 32 hex digits; the
  payload is the stamp, the fields the receiver acts on (:func:`twist_payload`,
  :func:`header_payload`) and ``robot_<i>``.

:func:`mac` signs and :func:`mac_ok` verifies, for every message type; the rest builds
payloads.  Without a key (``key`` None) everything is as before: nothing is signed or
checked.  Pure: no rclpy.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import os
import secrets
import struct

import numpy as np

from .cdr import MAC_LABEL, MAC_LABEL_BYTES, Float64ArrayEncoder, _walk_float64_array, \
    float64_array_prefix

KEY_ENV = "BOXPUSH_TEAM_KEY_FILE"   # a file holding the key (the nodes' team_key_file)
KEY_PARAMETER = "team_key_file"
MIN_KEY_BYTES = 16
TAG_BYTES = 16                      # HMAC-SHA256 truncated to 128 bits
TAG_HEX = 2 * TAG_BYTES
FRAME_MARK = ";mac="                # frame_id = robot_<i> + FRAME_MARK + 32 hex digits
FORGED = "forged"                   # the drop counter of a missing or wrong MAC
MALFORMED = "malformed"
_U32 = struct.Struct("<I")
_II = struct.Struct("<II")


# --- the key ------------------------------------------------------------------------

def load_key(path: str) -> bytes:
    """The key in a key file: its bytes without surrounding white space, at least
    MIN_KEY_BYTES of them; ValueError (one line) otherwise."""
    try:
        with open(path, "rb") as f:
            key = f.read().strip()
    except OSError as e:
        raise ValueError(f"team key file '{path}': {e.strerror or e}") from None
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(f"team key file '{path}': the key has {len(key)} byte(s), at least "
                         f"{MIN_KEY_BYTES} are needed")
    return key


def key_from(parameter: str = "", environ=None) -> bytes | None:
    """A node's team key: the file named by its ``team_key_file`` parameter, else by
    ``BOXPUSH_TEAM_KEY_FILE``; None when neither is set (no key: nothing signed)."""
    path = parameter or (os.environ if environ is None else environ).get(KEY_ENV, "")
    return load_key(path) if path else None


def new_key_file(folder: str) -> str:
    """A fresh random key (256 bits, hex) in ``folder/team.key``, mode 0600, created
    exclusively; its path."""
    path = os.path.join(folder, "team.key")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32) + "\n")
    return path


# --- sign, verify ---------------------------------------------------------------------

def mac(key: bytes, topic: str, payload: bytes) -> bytes:
    """The MAC of ``payload`` sent on ``topic``: HMAC-SHA256(key, topic NUL payload),
    its first 16 bytes.  The one signing rule of every message type."""
    return _hmac_of(key, topic).digest(payload)


class _Hmac:
    """HMAC-SHA256(key, prefix + data)[:16] with the two SHA-256 states after the
    padded key (and ``prefix``) computed once: the RFC 2104 construction that
    ``hmac.digest`` computes, at half its cost per message (test_integrity checks they
    agree)."""

    def __init__(self, key: bytes, prefix: bytes):
        block = hashlib.sha256().block_size
        key = hashlib.sha256(key).digest() if len(key) > block else key
        key = key.ljust(block, b"\0")
        self._inner = hashlib.sha256(bytes(b ^ 0x36 for b in key) + prefix)
        self._outer = hashlib.sha256(bytes(b ^ 0x5C for b in key))

    def digest(self, data) -> bytes:
        inner, outer = self._inner.copy(), self._outer.copy()
        inner.update(data)
        outer.update(inner.digest())
        return outer.digest()[:TAG_BYTES]


@functools.lru_cache(maxsize=1024)
def _hmac_of(key: bytes, topic: str) -> _Hmac:
    return _Hmac(key, topic.encode() + b"\0")


def mac_ok(key: bytes, topic: str, payload: bytes, tag) -> bool:
    """Whether ``tag`` (32 hex digits, str or bytes) is the MAC of ``payload`` on
    ``topic``; never raises."""
    try:
        if isinstance(tag, str):
            tag = tag.encode("ascii")
        return len(tag) == TAG_HEX and hmac.compare_digest(
            mac(key, topic, payload).hex().encode(), bytes(tag))
    except (TypeError, ValueError, UnicodeError):
        return False


# --- Float64MultiArray ----------------------------------------------------------------

def array_payload(dims, data_offset: int, count: int, data_le: bytes) -> bytes:
    """What a Float64MultiArray's MAC covers: its dims but the MAC's ((label bytes or
    str, size, stride), ...), data_offset, len(data) and the data as little-endian
    doubles."""
    return _array_head(dims, data_offset, count) + data_le


def _array_head(dims, data_offset: int, count: int) -> bytes:
    out = [_U32.pack(len(dims))]
    for label, size, stride in dims:
        text = label.encode() if isinstance(label, str) else bytes(label)
        out += [_U32.pack(len(text)), text, _II.pack(size, stride)]
    out.append(_II.pack(data_offset, count))
    return b"".join(out)


def _parse_array(buf):
    """(dims but a trailing MAC dim [(label bytes, size, stride)], data_offset, count,
    data as little-endian bytes, the MAC's hex digits or None) of a serialized
    Float64MultiArray, or None when it is not one."""
    dims = []
    walked = _walk_float64_array(buf, dims)
    if walked is None:
        return None
    _, start, count, _, order = walked
    data_offset = dims.pop()
    data = bytes(buf[start:start + 8 * count])
    if order != "<":
        data = struct.pack(f"<{count}d", *struct.unpack(f">{count}d", data))
    tag = None
    if dims and dims[-1][0].startswith(MAC_LABEL_BYTES):
        label, size, stride, _at = dims.pop()
        tag = label[len(MAC_LABEL_BYTES):] if size == 0 and stride == 0 else b""
    if any(d[0].startswith(MAC_LABEL_BYTES) for d in dims):
        tag = b""                   # a MAC dim that is not the last: no valid MAC
    return [d[:3] for d in dims], data_offset, count, data, tag


def check_array(key: bytes | None, topic: str, buf) -> str | None:
    """None when ``buf`` may be taken (no key, or a valid MAC for ``topic``); else the
    drop counter: ``malformed`` (not a Float64MultiArray), ``forged`` (MAC missing or
    wrong).  Never raises."""
    if key is None:
        return None
    parsed = _parse_array(buf)
    if parsed is None:
        return MALFORMED
    dims, data_offset, count, data, tag = parsed
    if tag is None or not mac_ok(key, topic, array_payload(dims, data_offset, count, data), tag):
        return FORGED
    return None


def sign_array(key: bytes | None, topic: str, buf) -> bytes:
    """``buf`` (a serialized Float64MultiArray, signed for another topic or not) signed
    for ``topic`` (a snapshot kept from ``q_table`` handed back on ``restore``);
    unchanged without a key.  ValueError when it is no Float64MultiArray."""
    if key is None:
        return buf
    parsed = _parse_array(buf)
    if parsed is None:
        raise ValueError("not a serialized Float64MultiArray")
    dims, data_offset, count, data, _tag = parsed
    tag = mac(key, topic, array_payload(dims, data_offset, count, data)).hex()
    labelled = [(label.decode("utf-8", "replace"), size, stride) for label, size, stride in dims]
    return float64_array_prefix(labelled + [(MAC_LABEL + tag, 0, 0)], count,
                                data_offset) + data


class SignedArrayEncoder(Float64ArrayEncoder):
    """:class:`cdr.Float64ArrayEncoder` of one topic whose records carry the team key's
    MAC (a trailing dim); ``check(buf)`` is the receiver's test of a record of this
    layout (fast for the writer's own prefix, else :func:`check_array`)."""

    def __init__(self, key: bytes, topic: str, dims, count: int, data_offset: int = 0):
        super().__init__(list(dims) + [(MAC_LABEL + "0" * TAG_HEX, 0, 0)], count, data_offset)
        self.key, self.topic = key, topic
        label = MAC_LABEL_BYTES + b"0" * TAG_HEX
        self._at = self.prefix.index(label) + len(MAC_LABEL_BYTES)   # the hex digits
        self._before, self._after = self.prefix[:self._at], self.prefix[self._at + TAG_HEX:]
        self._mac = _Hmac(key, topic.encode() + b"\0" + _array_head(dims, data_offset, count))
        self._n = len(self.prefix)

    def _tag(self, data: bytes) -> bytes:
        return self._mac.digest(data).hex().encode()

    def encode(self, values) -> bytes:
        data = self.data(values)
        return self._before + self._tag(data) + self._after + data

    def check(self, buf) -> str | None:
        """None (a valid MAC for this topic), ``forged`` or ``malformed``."""
        at, n = self._at, len(self.prefix)
        if self._own(buf):
            return None if hmac.compare_digest(self._tag(memoryview(buf)[n:]),
                                               buf[at:at + TAG_HEX]) else FORGED
        return check_array(self.key, self.topic, buf)

    def read(self, buf):
        """(None, ``data`` as :meth:`values` gives it) for a record with a valid MAC,
        else (``forged`` or ``malformed``, None): :meth:`check` and :meth:`values` in
        one pass (a record of this layout is recognised once)."""
        if self._own(buf):
            at, n = self._at, self._n
            if not hmac.compare_digest(self._tag(memoryview(buf)[n:]), buf[at:at + TAG_HEX]):
                return FORGED, None
            return None, self._unpack_from(buf, n)
        bad = check_array(self.key, self.topic, buf)
        if bad:
            return bad, None
        values = super().values(buf)
        return (MALFORMED, None) if values is None else (None, values)

    def _own(self, buf) -> bool:
        """A record of this layout, whatever its MAC's digits (``view``, ``values`` and
        ``check`` read it without a layout walk)."""
        return type(buf) is bytes and len(buf) == self._size and buf.startswith(self._before) \
            and buf[self._at + TAG_HEX:len(self.prefix)] == self._after


def _accept(_buf) -> None:
    return None


def array_codec(key: bytes | None, topic: str, dims, count: int, data_offset: int = 0):
    """The encoder of ``topic``'s records: signed with a key, else the plain one (the
    bytes of a team without a key are what they always were)."""
    if key is None:
        return Float64ArrayEncoder(dims, count, data_offset)
    return SignedArrayEncoder(key, topic, dims, count, data_offset)


def array_check(key: bytes | None, topic: str, dims=None, count: int = 0,
                data_offset: int = 0):
    """A receiver's test of ``topic``'s records, ``check(buf)`` -> None (take it),
    ``forged`` or ``malformed``: always None without a key; fast for records of layout
    ``dims`` and ``count`` values when given."""
    if key is None:
        return _accept
    if dims is None:
        return lambda buf: check_array(key, topic, buf)
    return SignedArrayEncoder(key, topic, dims, count, data_offset).check


# --- frame_id: TwistStamped, Header ----------------------------------------------------

def twist_payload(sec: int, nanosec: int, linear_x: float, linear_y: float, angular_z: float,
                  linear_z: float) -> bytes:
    """What a command's MAC covers besides its frame: the stamp, the effect and the
    identity (``linear.z``); angular.x and .y are ignored by the world and not covered."""
    return struct.pack("<iI4d", sec, nanosec, linear_x, linear_y, angular_z, linear_z)


def header_payload(sec: int, nanosec: int) -> bytes:
    """What a ``ready``'s MAC covers besides its frame: the stamp (the identity)."""
    return struct.pack("<iI", sec, nanosec)


def signed_frame(key: bytes | None, topic: str, frame: str, payload: bytes) -> str:
    """``frame`` with the MAC of ``payload`` and ``frame`` on ``topic`` (``frame``
    itself without a key)."""
    if key is None:
        return frame
    return frame + FRAME_MARK + mac(key, topic, payload + b"\0" + frame.encode()).hex()


def open_frame(key: bytes | None, topic: str, frame_id: str, payload: bytes):
    """(the frame without its MAC, None) when the message may be taken, else
    (frame_id, ``forged``); without a key (frame_id, None).  Never raises."""
    if key is None:
        return frame_id, None
    frame, mark, tag = frame_id.rpartition(FRAME_MARK)
    try:
        ok = bool(mark) and mac_ok(key, topic, payload + b"\0" + frame.encode(), tag)
    except UnicodeError:
        ok = False
    return (frame, None) if ok else (frame_id, FORGED)
