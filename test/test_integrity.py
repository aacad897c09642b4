"""The team key (team/integrity.py, msg_docs/recovery.md "Team key"): sign and verify
every message type, refuse a flipped bit, another topic, another key, a missing MAC;
the verifier never raises (hypothesis); a signed bag record reads as an unsigned one."""

import os
import stat
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from boxpush_ros.team import cdr
from boxpush_ros.team import integrity as I
from boxpush_ros.team import protocol as P

KEY = b"0123456789abcdef0123456789abcdef"
OTHER_KEY = b"fedcba9876543210fedcba9876543210"
STEP = P.STEP_TOPIC
DELTA_0, DELTA_1 = P.robot_topic(0, "q_delta"), P.robot_topic(1, "q_delta")


def step_values(n_robots=3, tick=7):
    v = [float(x) for x in range(P.step_length(n_robots))]
    v[2] = float(tick)
    return v


def signed_step(values=None, key=KEY, topic=STEP):
    enc = I.array_codec(key, topic, P.step_layout(3), P.step_length(3))
    return enc.encode(values or step_values())


def test_the_mac_is_hmac_sha256_of_topic_and_payload_truncated():
    import hmac
    for key in (KEY, b"k" * 16, b"long" * 40):        # (a key longer than a block: hashed)
        for payload in (b"", b"x", bytes(range(256)) * 3):
            assert I.mac(key, STEP, payload) == hmac.digest(
                key, STEP.encode() + b"\0" + payload, "sha256")[:16]


def test_read_is_check_and_values_in_one_pass():
    enc = I.array_codec(KEY, STEP, P.step_layout(3), P.step_length(3))
    data = signed_step()
    assert enc.read(data) == (None, enc.values(data))
    flipped = bytearray(data)
    flipped[-1] ^= 1                                    # a bit of the data: the MAC is wrong
    assert enc.read(bytes(flipped)) == (I.FORGED, None) and enc.check(bytes(flipped)) == I.FORGED
    assert enc.read(signed_step(key=OTHER_KEY)) == (I.FORGED, None)
    assert enc.read(signed_step(topic=DELTA_0)) == (I.FORGED, None)
    assert enc.read(b"\x00\x01\x00\x00junk") == (I.MALFORMED, None)
    # another layout of the same topic, validly signed: the slow path takes it
    other = I.array_codec(KEY, STEP, P.step_layout(2), P.step_length(2)).encode(
        step_values(n_robots=2))
    assert enc.read(other) == (None, tuple(step_values(n_robots=2)))
    plain = I.array_codec(None, STEP, P.step_layout(3), P.step_length(3))
    assert plain.read(data) == (None, enc.values(data))     # no key: nothing checked
    assert plain.read(b"junk") == (I.MALFORMED, None)


def test_signed_array_round_trip_and_readers_see_the_same_record():
    data = signed_step()
    enc = I.array_codec(KEY, STEP, P.step_layout(3), P.step_length(3))
    assert enc.check(data) is None and I.check_array(KEY, STEP, data) is None
    # readers without the key: the same values, the same first dims (the MAC is a trailing dim)
    assert list(cdr.float64_array_values(data)) == step_values()
    assert list(enc.view(data)) == step_values()
    plain_values = cdr.float64_array_values(data)
    assert enc.values(data) == plain_values and type(enc.values(data)) is tuple
    other_key = I.array_codec(b"o" * 32, STEP, P.step_layout(3), P.step_length(3))
    assert other_key.values(data) == plain_values      # (the reader's check refuses it)
    plain = cdr.Float64ArrayEncoder(P.step_layout(3), P.step_length(3)).encode(step_values())
    assert cdr.float64_array_values(plain) == cdr.float64_array_values(data)
    assert I.sign_array(KEY, STEP, plain) == data       # the generic signer: the same bytes
    assert I.array_codec(None, STEP, P.step_layout(3), P.step_length(3)).encode(
        step_values()) == plain                         # no key: today's bytes


@pytest.mark.parametrize("case", ["flipped data bit", "flipped mac digit", "other topic",
                                  "other key", "missing mac", "mac not last"])
def test_verifier_refuses(case):
    data = signed_step()
    enc = I.array_codec(KEY, STEP, P.step_layout(3), P.step_length(3))
    topic, key = STEP, KEY
    if case == "flipped data bit":
        b = bytearray(data)
        b[-8 * 20] ^= 0x01
        data = bytes(b)
    elif case == "flipped mac digit":
        at = data.index(cdr.MAC_LABEL_BYTES) + len(cdr.MAC_LABEL_BYTES)
        b = bytearray(data)
        b[at] = ord("0") if b[at] != ord("0") else ord("1")
        data = bytes(b)
    elif case == "other topic":
        topic = P.robot_topic(0, "step")
    elif case == "other key":
        key = OTHER_KEY
    elif case == "missing mac":
        data = cdr.Float64ArrayEncoder(P.step_layout(3), P.step_length(3)).encode(step_values())
    elif case == "mac not last":
        tag = I.mac(KEY, STEP, I.array_payload(P.step_layout(3), 0, P.step_length(3),
                                               struct.pack(f"<{P.step_length(3)}d",
                                                           *step_values()))).hex()
        data = cdr.float64_array_prefix([P.step_layout(3)[0], (cdr.MAC_LABEL + tag, 0, 0),
                                         P.step_layout(3)[1]], P.step_length(3)) \
            + struct.pack(f"<{P.step_length(3)}d", *step_values())
    assert I.check_array(key, topic, data) == "forged"
    if key == KEY and topic == STEP:
        assert enc.check(data) == "forged"      # the fast path agrees
    assert I.check_array(key, topic, b"\x00\x01\x00\x00junk") == "malformed"
    assert I.check_array(None, topic, data) is None    # no key: nothing checked


def test_a_snapshot_resigned_for_restore_is_valid_there_only():
    table = np.arange(P.N_STATES * 6, dtype=np.float64).reshape(1, P.N_STATES, 6)
    header = dict(trial=0, episode=2, robot=1, decisions=40, n_tables=1)
    q_table, restore = P.robot_topic(1, "q_table"), P.robot_topic(1, "restore")
    enc = I.array_codec(KEY, q_table, P.snapshot_layout(1), 5 + table.size, data_offset=5)
    data = enc.encode(P.pack_snapshot(table, header))
    assert I.check_array(KEY, q_table, data) is None
    assert I.check_array(KEY, restore, data) == "forged"
    handed = I.sign_array(KEY, restore, data)
    assert I.check_array(KEY, restore, handed) is None
    assert I.check_array(KEY, q_table, handed) == "forged"
    got_header, got = P.unpack_snapshot(cdr.float64_array_values(handed), 1)
    assert got_header == {k: float(v) for k, v in header.items()} and np.array_equal(got, table)


def test_a_big_endian_record_verifies_as_its_values():
    values = step_values()
    data = signed_step(values)
    dims = P.step_layout(3)
    # the same record in big-endian CDR: the MAC covers values, not byte order
    tag = data[data.index(cdr.MAC_LABEL_BYTES):].split(b"\0")[0].decode()
    be = bytearray(b"\x00\x00\x00\x00")
    all_dims = dims + [(tag, 0, 0)]
    be += struct.pack(">I", len(all_dims))
    for label, size, stride in all_dims:
        text = label.encode() + b"\0"
        be += struct.pack(">I", len(text)) + text
        be += b"\0" * ((-(len(be) - 4)) % 4)
        be += struct.pack(">II", size, stride)
    be += struct.pack(">II", 0, len(values))
    be += b"\0" * ((-(len(be) - 4)) % 8)
    be += struct.pack(f">{len(values)}d", *values)
    assert cdr.float64_array_values(bytes(be)) == tuple(values)
    assert I.check_array(KEY, STEP, bytes(be)) is None


def test_frames_sign_commands_and_ready():
    cmd = P.robot_topic(0, "cmd")
    payload = I.twist_payload(1, 500, 10.0, 0.0, 0.0, 12345.0)
    frame = I.signed_frame(KEY, cmd, "robot_0", payload)
    assert frame.startswith("robot_0" + I.FRAME_MARK) and len(frame) == 7 + 5 + 32
    assert I.open_frame(KEY, cmd, frame, payload) == ("robot_0", None)
    assert I.open_frame(KEY, P.robot_topic(1, "cmd"), frame, payload)[1] == "forged"
    assert I.open_frame(OTHER_KEY, cmd, frame, payload)[1] == "forged"
    assert I.open_frame(KEY, cmd, frame, I.twist_payload(1, 500, -10.0, 0.0, 0.0,
                                                         12345.0))[1] == "forged"
    assert I.open_frame(KEY, cmd, frame, I.twist_payload(1, 501, 10.0, 0.0, 0.0,
                                                         12345.0))[1] == "forged"
    assert I.open_frame(KEY, cmd, "robot_0", payload) == ("robot_0", "forged")   # no MAC
    forged_frame = "robot_1" + frame[len("robot_0"):]       # the MAC covers the frame
    assert I.open_frame(KEY, cmd, forged_frame, payload)[1] == "forged"
    assert I.open_frame(None, cmd, "robot_0", payload) == ("robot_0", None)
    assert I.signed_frame(None, cmd, "robot_0", payload) == "robot_0"
    ready = P.robot_topic(2, "ready")
    f = I.signed_frame(KEY, ready, "robot_2", I.header_payload(3, 4))
    assert I.open_frame(KEY, ready, f, I.header_payload(3, 4)) == ("robot_2", None)
    assert I.open_frame(KEY, ready, f, I.header_payload(3, 5))[1] == "forged"


def test_key_files(tmp_path):
    path = I.new_key_file(str(tmp_path))
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    key = I.load_key(path)
    assert len(key) == 64 and I.key_from(path) == key
    assert I.key_from("", {I.KEY_ENV: path}) == key and I.key_from("", {}) is None
    with pytest.raises(FileExistsError):
        I.new_key_file(str(tmp_path))           # never overwrites a key
    short = tmp_path / "short.key"
    short.write_text("abc\n")
    for bad, words in ((str(tmp_path / "none.key"), "No such file"), (str(short), "3 byte"),
                       (str(tmp_path), "Is a directory")):
        with pytest.raises(ValueError, match=words) as e:
            I.key_from("", {I.KEY_ENV: bad})
        assert "\n" not in str(e.value)


def test_signed_records_decode_in_bulk_from_a_bag():
    """The MAC digits differ per record; the bag reader's bulk decoder treats them like
    padding (cdr.float64_array_padding), so signed step records stay one group."""
    from boxpush_ros.analysis.bagdata import _decode_groups
    blobs = [signed_step(step_values(tick=t)) for t in range(20)]
    fast, slow = _decode_groups(blobs)
    assert not slow and len(fast) == 1 and len(fast[0][0]) == 20
    assert [int(row[2]) for row in fast[0][1]] == list(range(20))


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=700))
def test_verifier_never_raises_on_bytes(blob):
    enc = I.array_codec(KEY, STEP, P.step_layout(3), P.step_length(3))
    assert I.check_array(KEY, STEP, blob) in ("forged", "malformed")
    assert enc.check(blob) in ("forged", "malformed")


@settings(max_examples=400, deadline=None)
@given(st.data())
def test_a_mutated_signed_record_is_refused_unless_its_content_is_unchanged(data):
    blob = bytearray(signed_step())
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(blob) - 1))
        blob[at] = data.draw(st.integers(0, 255))
    got = I.check_array(KEY, STEP, bytes(blob))
    assert got in (None, "forged", "malformed")
    if got is None:     # only padding bytes changed
        assert list(cdr.float64_array_values(bytes(blob))) == step_values()
    enc = I.array_codec(KEY, STEP, P.step_layout(3), P.step_length(3))
    assert enc.check(bytes(blob)) == got


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=80), st.binary(max_size=40))
def test_open_frame_never_raises(frame, payload):
    got = I.open_frame(KEY, P.robot_topic(0, "cmd"), frame, payload)
    assert got[1] in (None, "forged")
    assert I.mac_ok(KEY, "t", payload, frame) in (True, False)
