"""Tests for boxpush_ros.bag: rosbag2-compatible MCAP writing and robust reading.

Run: AMENT_PREFIX_PATH=<venv prefix> python -m pytest test/test_bag_io.py
"""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import yaml

from boxpush_ros.bag import (
    MSG_SEPARATOR,
    BagError,
    BagExistsError,
    BagReader,
    BagWriter,
    deserialize,
    message_definition,
    qos_profiles_yaml,
)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def msgs():
    """A few messages of three types, with their CDR bytes (rclpy, no node)."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

    out = []
    for i in range(5):
        s = String(data=f"hello {i} \u00e9")
        p = PoseStamped()
        p.header.frame_id = "world"
        p.header.stamp.sec = 100 + i
        p.header.stamp.nanosec = 500 + i
        p.pose.position.x = 1.5 * i
        p.pose.orientation.z = 0.25
        a = Float64MultiArray()
        a.layout.dim = [MultiArrayDimension(label="x", size=3, stride=3)]
        a.data = [float(i), -2.0 * i, 3.25]
        t = 1_700_000_000_000_000_000 + i * 1_000_000
        out.append(("/chatter", "std_msgs/msg/String", s, t + 1))
        out.append(("/pose", "geometry_msgs/msg/PoseStamped", p, t + 2))
        out.append(("/array", "std_msgs/msg/Float64MultiArray", a, t + 3))
    return [(topic, typ, m, serialize_message(m), ts) for topic, typ, m, ts in out]


@pytest.fixture()
def bag(tmp_path, msgs):
    path = tmp_path / "run1"
    with BagWriter(path, compression="zstd", chunk_size=256) as w:
        for topic, typ, *_ in msgs[:3]:
            w.add_topic(topic, typ)
        # write out of order on purpose: the reader must return log-time order
        for topic, _typ, _m, data, ts in reversed(msgs):
            w.write(topic, data, ts)
    return path


def test_roundtrip_topics_counts_order_and_values(bag, msgs):
    with BagReader(bag) as r:
        topics = {t.name: (t.type, t.count) for t in r.topics}
        assert topics == {
            "/chatter": ("std_msgs/msg/String", 5),
            "/pose": ("geometry_msgs/msg/PoseStamped", 5),
            "/array": ("std_msgs/msg/Float64MultiArray", 5),
        }
        assert r.message_count == 15
        assert not r.recovered and not r.truncated
        got = list(r.messages())
    assert [m.log_time_ns for m in got] == sorted(ts for *_, ts in msgs)
    assert [(m.topic, m.data) for m in got] == [(t, d) for t, _ty, _m, d, _ts in msgs]
    for (topic, typ, original, _d, ts), m in zip(msgs, got):
        assert m.type_name == typ
        assert deserialize(m.type_name, m.data) == original


def test_topic_filter_and_bare_mcap(bag, msgs):
    with BagReader(bag) as r:
        poses = list(r.messages(topics=["/pose"]))
    assert len(poses) == 5 and {m.topic for m in poses} == {"/pose"}
    assert deserialize("geometry_msgs/msg/PoseStamped", poses[3].data).pose.position.x == 4.5
    mcap_file = bag / "run1_0.mcap"
    assert mcap_file.is_file()
    with BagReader(mcap_file) as r:
        assert r.metadata is None
        assert sum(t.count for t in r.topics) == 15
        assert [m.data for m in r.messages("/chatter")] == [d for t, _, _, d, _ in msgs
                                                              if t == "/chatter"]


def test_schema_text_matches_rosbag2_layout():
    text = message_definition("geometry_msgs/msg/PoseStamped")
    sep = "\n" + MSG_SEPARATOR + "\n"
    assert len(MSG_SEPARATOR) == 80 and set(MSG_SEPARATOR) == {"="}
    assert sep + "MSG: std_msgs/Header\n" in text
    assert sep + "MSG: builtin_interfaces/Time\n" in text
    # root text first, unmodified, then dependencies depth-first in sorted order
    from ament_index_python.packages import get_package_share_directory

    root = open(os.path.join(get_package_share_directory("geometry_msgs"), "msg",
                             "PoseStamped.msg"), encoding="utf-8").read()
    assert text.startswith(root + "\n" + MSG_SEPARATOR)
    names = [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]
    assert names == ["geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
                     "std_msgs/Header", "builtin_interfaces/Time"]
    # arrays of messages: MultiArrayLayout -> MultiArrayDimension[] dim
    arr = message_definition("std_msgs/msg/Float64MultiArray")
    assert [n[5:] for n in arr.splitlines() if n.startswith("MSG: ")] == [
        "std_msgs/MultiArrayLayout", "std_msgs/MultiArrayDimension"]
    assert message_definition("std_msgs/String") == message_definition("std_msgs/msg/String")


def test_schema_unknown_type_raises_value_error():
    with pytest.raises(ValueError, match="nonexistent_pkg/msg/Nope"):
        message_definition("nonexistent_pkg/msg/Nope")
    with pytest.raises(ValueError, match="std_msgs/msg/NoSuchType"):
        message_definition("std_msgs/msg/NoSuchType")
    with pytest.raises(ValueError):
        message_definition("not a type")


def test_metadata_yaml_v9(bag):
    doc = yaml.safe_load((bag / "metadata.yaml").read_text())
    info = doc["rosbag2_bagfile_information"]
    assert info["version"] == 9
    assert info["storage_identifier"] == "mcap"
    assert info["message_count"] == 15
    assert info["relative_file_paths"] == ["run1_0.mcap"]
    assert info["files"][0]["path"] == "run1_0.mcap"
    assert info["files"][0]["message_count"] == 15
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    assert info["ros_distro"] == "jazzy"
    start = info["starting_time"]["nanoseconds_since_epoch"]
    assert start == 1_700_000_000_000_000_001
    assert info["duration"]["nanoseconds"] == 4_000_002
    counts = {t["topic_metadata"]["name"]: t["message_count"]
              for t in info["topics_with_message_count"]}
    assert counts == {"/chatter": 5, "/pose": 5, "/array": 5}
    for t in info["topics_with_message_count"]:
        md = t["topic_metadata"]
        assert md["serialization_format"] == "cdr"
        assert md["type_description_hash"].startswith("RIHS01_")
        qos = md["offered_qos_profiles"]
        assert isinstance(qos, list) and qos[0]["reliability"] == "reliable"
        assert qos[0]["deadline"] == {"sec": 9223372036, "nsec": 854775807}


def test_mcap_records_match_rosbag2(bag):
    from mcap.reader import make_reader

    with open(bag / "run1_0.mcap", "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        metas = list(reader.iter_metadata())
    assert header.profile == "ros2"
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {"std_msgs/msg/String", "geometry_msgs/msg/PoseStamped",
                            "std_msgs/msg/Float64MultiArray"}
    assert all(s.encoding == "ros2msg" for s in schemas.values())
    assert schemas["geometry_msgs/msg/PoseStamped"].data.decode() == message_definition(
        "geometry_msgs/msg/PoseStamped")
    for ch in summary.channels.values():
        assert ch.message_encoding == "cdr"
        qos = yaml.safe_load(ch.metadata["offered_qos_profiles"])
        assert qos[0]["history"] == "unknown" and qos[0]["durability"] == "volatile"
        assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
    assert summary.statistics.message_count == 15
    assert summary.statistics.chunk_count > 1  # chunk_size=256 forces several chunks
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    rosbag2_meta = [m for m in metas if m.name == "rosbag2"]
    assert len(rosbag2_meta) == 1
    inner = yaml.safe_load(rosbag2_meta[0].metadata["serialized_metadata"])
    assert inner["version"] == 9 and inner["message_count"] == 15


def test_rosbags_reads_and_decodes_identically(bag, msgs):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    # an empty typestore filled only from the definitions stored in the bag:
    # proves the ros2msg schema text is complete and parseable by another tool
    store = get_typestore(Stores.EMPTY)
    with Reader(bag) as r:
        assert {c.topic: c.msgcount for c in r.connections} == {
            "/chatter": 5, "/pose": 5, "/array": 5}
        for c in r.connections:
            store.register(get_types_from_msg(c.msgdef.data, c.msgtype))
        got = [(c.topic, t, bytes(raw)) for c, t, raw in r.messages()]
    assert [(t, ts) for t, ts, _ in got] == [(t, ts) for t, _, _, _, ts in msgs]
    pose_raw = next(raw for t, _, raw in got if t == "/pose")
    p = store.deserialize_cdr(pose_raw, "geometry_msgs/msg/PoseStamped")
    ref = msgs[1][2]
    assert p.header.frame_id == ref.header.frame_id == "world"
    assert (p.header.stamp.sec, p.header.stamp.nanosec) == (100, 500)
    assert p.pose.orientation.z == ref.pose.orientation.z == 0.25
    arr = store.deserialize_cdr(got[-1][2], "std_msgs/msg/Float64MultiArray")
    assert list(arr.data) == list(msgs[-1][2].data)
    assert arr.layout.dim[0].label == "x"
    s = store.deserialize_cdr(got[0][2], "std_msgs/msg/String")
    assert s.data == "hello 0 \u00e9"
    # rosbags' own serializer gives CDR that rclpy decodes to the original message
    # (bytes differ only in padding, which rclpy/Fast-CDR leaves uninitialised)
    again = bytes(store.serialize_cdr(p, "geometry_msgs/msg/PoseStamped"))
    assert len(again) == len(pose_raw)
    assert deserialize("geometry_msgs/msg/PoseStamped", again) == ref


def test_rosbags_metadata_requirements(bag):
    """rosbags needs version <= 9, existing relative_file_paths, storage mcap and
    serialization_format cdr; show it rejects a bag violating one of them."""
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    meta = bag / "metadata.yaml"
    doc = yaml.safe_load(meta.read_text())
    doc["rosbag2_bagfile_information"]["relative_file_paths"] = ["missing_0.mcap"]
    meta.write_text(yaml.safe_dump(doc))
    with pytest.raises(ReaderError, match="missing"):
        Reader(bag).open()
    with pytest.raises(BagError, match="missing_0.mcap"):
        BagReader(bag)


def test_mcap_ros2_decoder(bag, msgs):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(bag / "run1_0.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = [(ch.topic, m.log_time, d)
                   for _s, ch, m, d in reader.iter_decoded_messages(log_time_order=True)]
    assert [(t, ts) for t, ts, _ in decoded] == [(t, ts) for t, _, _, _, ts in msgs]
    pose = decoded[1][2]
    assert pose.header.frame_id == "world" and pose.pose.position.x == 0.0
    assert decoded[4][2].pose.position.x == 1.5
    assert list(decoded[-1][2].data) == [4.0, -8.0, 3.25]
    assert decoded[0][2].data == "hello 0 \u00e9"


def test_writer_refuses_existing_dir(tmp_path, bag):
    with pytest.raises(BagExistsError) as ei:
        BagWriter(bag)
    assert str(bag) in str(ei.value) and "\n" not in str(ei.value)
    (tmp_path / "plainfile").write_text("x")
    with pytest.raises(FileExistsError):
        BagWriter(tmp_path / "plainfile")


def test_writer_rejects_unknown_type_and_topic(tmp_path):
    with BagWriter(tmp_path / "b") as w:
        with pytest.raises(ValueError, match="no_pkg/msg/X"):
            w.add_topic("/x", "no_pkg/msg/X")
        with pytest.raises(KeyError):
            w.write("/never_added", b"\x00\x01\x00\x00", 1)
    with BagReader(tmp_path / "b") as r:
        assert r.topics == [] and list(r.messages()) == []


def test_qos_profile_yaml_from_rclpy_profile():
    from rclpy.duration import Duration
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,
                           ReliabilityPolicy)

    prof = QoSProfile(depth=7, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL,
                      deadline=Duration(seconds=1, nanoseconds=5))
    text = qos_profiles_yaml(prof)
    assert text.startswith("- history: keep_last\n  depth: 7\n  reliability: best_effort\n"
                           "  durability: transient_local\n  deadline:\n    sec: 1\n"
                           "    nsec: 5\n")
    assert text.endswith("avoid_ros_namespace_conventions: false")
    parsed = yaml.safe_load(text)
    assert parsed[0]["liveliness"] in ("system_default", "automatic")
    assert qos_profiles_yaml([]) == "[]"


def _write_2000(tmp_path, name):
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    path = tmp_path / name
    with BagWriter(path, chunk_size=2000) as w:
        w.add_topic("/n", "std_msgs/msg/String")
        for i in range(2000):
            w.write("/n", serialize_message(String(data=f"{i:06d}")), 10 + i)
    return path, path / f"{name}_0.mcap"


def _chunk_layout(mcap_file):
    from mcap.reader import make_reader

    with open(mcap_file, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    per_chunk = []
    with open(mcap_file, "rb") as f:
        reader = make_reader(f)
        for c in chunks:
            per_chunk.append(sum(1 for _ in reader.iter_messages(
                start_time=c.message_start_time, end_time=c.message_end_time + 1)))
    return chunks, per_chunk


# -- why a reader of our own (boxpush_ros/bag/reader.py's docstring) ---------------------

def test_reason_recovery_a_killed_recorders_bag_reads_only_here(tmp_path):
    """A writer killed mid-chunk, before its summary and metadata.yaml: rosbags refuses
    the directory, mcap's reader stops at the cut record; BagReader returns every
    complete chunk."""
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    path, f = _write_2000(tmp_path, "killed")
    chunks, per_chunk = _chunk_layout(f)
    k = len(chunks) // 2
    with open(f, "r+b") as fh:
        fh.truncate(chunks[k].chunk_start_offset + chunks[k].chunk_length // 2)
    (path / "metadata.yaml").unlink()
    with pytest.raises(Exception):
        with Reader(path) as r:
            list(r.messages())
    try:
        with open(f, "rb") as fh:
            by_mcap = sum(1 for _ in make_reader(fh).iter_messages())
    except Exception:  # noqa: BLE001 - the record cut off by the kill
        by_mcap = None
    with BagReader(path) as r:
        got = list(r.messages())
        assert r.recovered and r.truncated
    assert len(got) == sum(per_chunk[:k])
    assert by_mcap is None or by_mcap < len(got)


def test_reason_speed_compares_like_for_like(bag, tmp_path):
    """bench/bench_bag_readers.py times the same work: BagReader yields exactly what
    mcap's reader does (topic, log time, bytes, in log-time order), here on two bags."""
    from mcap.reader import make_reader

    many_chunks, _ = _write_2000(tmp_path, "many")
    for b in (bag, many_chunks):
        f = next(b.glob("*.mcap"))
        with open(f, "rb") as fh:
            ref = [(c.topic, m.log_time, bytes(m.data))
                   for _s, c, m in make_reader(fh).iter_messages(log_time_order=True)]
        with BagReader(b) as r:
            assert [(m.topic, m.log_time_ns, bytes(m.data)) for m in r.messages()] == ref
        assert len(ref) >= 15


def test_metadata_records_and_bag_info_of_a_bare_mcap(tmp_path):
    """Public metadata access: the rosbag2 record the writer embeds, and the bag info a
    bare .mcap carries without its metadata.yaml."""
    import shutil

    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    with BagWriter(tmp_path / "b", custom_data={"algorithm": "shared"}) as w:
        w.add_topic("/n", "std_msgs/msg/String")
        w.write("/n", serialize_message(String(data="x")), 10)
    alone = tmp_path / "alone.mcap"
    shutil.copy(next((tmp_path / "b").glob("*.mcap")), alone)
    with BagReader(tmp_path / "b") as d, BagReader(alone) as r:
        assert r.metadata is None and d.metadata is not None
        assert [name for name, _v in r.iter_metadata()] == ["rosbag2"]
        assert r.bag_info["relative_file_paths"] == d.metadata["relative_file_paths"]
        assert r.custom_data == d.custom_data == {"algorithm": "shared"}


@pytest.mark.parametrize("where", ["last_chunk", "middle_chunk", "summary"])
def test_truncated_file_recovers_complete_chunks(tmp_path, where):
    path, f = _write_2000(tmp_path, f"cut_{where}")
    chunks, per_chunk = _chunk_layout(f)
    assert len(chunks) > 5
    if where == "summary":
        import struct

        tail = f.read_bytes()[-37:]
        summary_start = struct.unpack_from("<Q", tail, 9)[0]
        assert summary_start > chunks[-1].chunk_start_offset
        cut = summary_start + 10  # data section (up to DataEnd) intact, summary cut
        expected = 2000
    else:
        k = len(chunks) - 1 if where == "last_chunk" else len(chunks) // 2
        cut = chunks[k].chunk_start_offset + chunks[k].chunk_length // 2
        expected = sum(per_chunk[:k])
    with open(f, "r+b") as fh:
        fh.truncate(cut)
    (path / "metadata.yaml").unlink()
    with BagReader(path) as r:
        assert r.recovered
        assert r.truncated == (where != "summary")
        got = list(r.messages())
        assert r.message_count == len(got) == expected > 100
    values = [int(deserialize("std_msgs/msg/String", m.data).data) for m in got]
    assert values == list(range(expected))  # every complete chunk, in order


def test_sigkill_mid_write_is_readable(tmp_path):
    bag_dir = tmp_path / "killed"
    script = tmp_path / "writer_child.py"
    script.write_text(textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {REPO!r})
        from rclpy.serialization import serialize_message
        from std_msgs.msg import Int64
        from boxpush_ros.bag import BagWriter
        w = BagWriter({str(bag_dir)!r}, compression="zstd", chunk_size=4096)
        w.add_topic("/count", "std_msgs/msg/Int64")
        def write(i):
            w.write("/count", serialize_message(Int64(data=i)), 1_000_000 + i * 1000)
        for i in range(1000):
            write(i)
            if (i + 1) % 250 == 0:
                w.flush()
                print("FLUSHED", i + 1, flush=True)
        sys.stdin.readline()   # the parent watches the file from now on
        i, deadline = 1000, time.monotonic() + 120
        while time.monotonic() < deadline:   # automatic chunks until killed
            write(i)
            i += 1
        print("TIMEOUT", flush=True)
    """))
    env = dict(os.environ)
    proc = subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    mcap = bag_dir / "killed_0.mcap"
    flushed = 0
    try:
        for line in proc.stdout:
            if line.startswith("FLUSHED"):
                flushed = int(line.split()[1])
                if flushed >= 1000:
                    break
        assert flushed >= 1000, proc.stderr.read()
        grown = mcap.stat().st_size + 4096     # a few more automatic chunks, then kill mid-write
        proc.stdin.write("go\n")
        proc.stdin.flush()
        end = time.monotonic() + 60
        while mcap.stat().st_size < grown and proc.poll() is None and time.monotonic() < end:
            time.sleep(0.001)
        assert mcap.stat().st_size >= grown, "the writer wrote no automatic chunk"
        assert proc.poll() is None, "writer must still be running when killed"
        proc.send_signal(signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
        proc.stdin.close()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    assert not (bag_dir / "metadata.yaml").exists()

    with BagReader(bag_dir) as r:
        assert r.recovered
        assert r.topics[0].name == "/count" and r.topics[0].type == "std_msgs/msg/Int64"
        got = list(r.messages())
        assert r.message_count == len(got)
    assert len(got) >= flushed >= 1000
    values = [deserialize("std_msgs/msg/Int64", m.data).data for m in got]
    assert values == list(range(len(values)))
    assert [m.log_time_ns for m in got] == [1_000_000 + i * 1000 for i in range(len(got))]


@pytest.mark.parametrize("kind", ["missing", "empty_dir", "text_file", "empty_file",
                                  "garbage_mcap", "bad_magic_dir", "corrupt_chunk",
                                  "bad_yaml_only", "header_only"])
def test_bad_inputs_raise_bag_error(tmp_path, bag, kind):
    if kind == "missing":
        target = tmp_path / "nope"
    elif kind == "empty_dir":
        target = tmp_path / "emptydir"
        target.mkdir()
    elif kind == "text_file":
        target = tmp_path / "notes.txt"
        target.write_text("just some text\n" * 10)
    elif kind == "empty_file":
        target = tmp_path / "empty.mcap"
        target.write_bytes(b"")
    elif kind == "garbage_mcap":
        target = tmp_path / "garbage.mcap"
        target.write_bytes(os.urandom(5000))
    elif kind == "bad_magic_dir":
        target = tmp_path / "baddir"
        target.mkdir()
        (target / "baddir_0.mcap").write_bytes(b"NOTMCAP!" + os.urandom(100))
    elif kind == "corrupt_chunk":
        target = tmp_path / "corrupt.mcap"
        data = bytearray((bag / "run1_0.mcap").read_bytes())
        # damage the compressed payload of one chunk in the middle of the file
        chunk = _chunk_layout(bag / "run1_0.mcap")[0][1]
        mid = chunk.chunk_start_offset + chunk.chunk_length - 8
        for k in range(mid, mid + 6):
            data[k] ^= 0xFF
        target.write_bytes(bytes(data))
    elif kind == "bad_yaml_only":
        target = tmp_path / "yamlonly"
        target.mkdir()
        (target / "metadata.yaml").write_text(": : : [unbalanced")
    elif kind == "header_only":
        target = tmp_path / "short.mcap"
        target.write_bytes(b"\x89MCAP0\r\n\x01")
    with pytest.raises(BagError) as ei:
        r = BagReader(target)
        list(r.messages())  # corruption inside chunks may only show when reading
    msg = str(ei.value)
    assert str(target) in msg, msg
    assert "\n" not in msg
    assert isinstance(ei.value, ValueError)


def test_module_does_not_import_rclpy_at_import_time():
    code = ("import sys; import boxpush_ros.bag as b; "
            "b.BagReader; assert 'rclpy' not in sys.modules, 'rclpy imported'; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr


@pytest.mark.parametrize("compression", ["zstd", "lz4", ""])
def test_chunked_writer_is_byte_identical_to_mcap_writer(compression):
    """The fast writer produces exactly mcap.writer.Writer's file (defaults), including
    out-of-order log times, an explicit flush, two channels and a metadata record."""
    import io

    from mcap.writer import CompressionType, Writer

    from boxpush_ros.bag.mcap_writer import ChunkedMcapWriter

    def feed(w):
        w.start(profile="ros2", library="test")
        schema = w.register_schema("a/msg/B", "ros2msg", b"int32 x")
        one = w.register_channel("/one", "cdr", schema, {"k": "v"})
        two = w.register_channel("/two", "cdr", schema, {})
        for i in range(3000):
            w.add_message(channel_id=two if i % 3 == 0 else one,
                          log_time=1000 + i - (5 if i % 7 == 0 else 0),
                          data=bytes([i % 256]) * (i % 50), publish_time=2000 + i, sequence=i)
            if i == 1500:
                w.flush()
        w.add_metadata("rosbag2", {"serialized_metadata": "abc"})
        w.finish()

    kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": CompressionType.NONE}
    theirs, mine = io.BytesIO(), io.BytesIO()
    feed(Writer(theirs, chunk_size=4096, compression=kind[compression]))
    feed(ChunkedMcapWriter(mine, 4096, compression))
    assert len(mine.getvalue()) > 50_000
    assert mine.getvalue() == theirs.getvalue()


def test_appended_file_numbers_its_channels_afresh(tmp_path):
    """A restarted writer (append=True) registers its topics in its own order, so channel
    id 1 names a different topic in each storage file; every message keeps its topic."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    path = tmp_path / "run"
    with BagWriter(path) as w:
        w.add_topic("/a", "std_msgs/msg/String")
        w.add_topic("/b", "std_msgs/msg/String")
        w.write("/a", serialize_message(String(data="a0")), 10)
        w.write("/b", serialize_message(String(data="b0")), 20)
    with BagWriter(path, append=True) as w:
        w.add_topic("/b", "std_msgs/msg/String")     # channel 1 is /b in this file
        w.add_topic("/a", "std_msgs/msg/String")
        w.write("/b", serialize_message(String(data="b1")), 30)
        w.write("/a", serialize_message(String(data="a1")), 40)
    with BagReader(path) as r:
        assert len(r.files) == 2
        got = [(m.topic, deserialize(m.type_name, m.data).data) for m in r.messages()]
        assert got == [("/a", "a0"), ("/b", "b0"), ("/b", "b1"), ("/a", "a1")]
        assert [m.topic for m in r.messages(topics="/a")] == ["/a", "/a"]


def test_background_chunks_write_the_same_file(tmp_path):
    """ChunkedMcapWriter(background=True) (the batched world's recording: chunks
    compressed and written by a worker thread) writes the same bytes as the synchronous
    writer, with chunk groups, an explicit flush and metadata; the bag reads back."""
    import io

    from boxpush_ros.bag.mcap_writer import ChunkedMcapWriter

    def feed(w):
        w.start(profile="ros2", library="test")
        schema = w.register_schema("a/msg/B", "ros2msg", b"int32 x")
        one = w.register_channel("/one", "cdr", schema, {"k": "v"})
        two = w.register_channel("/two", "cdr", schema, {}, group=1)
        for i in range(20000):
            w.add_message(two if i % 3 == 0 else one, 1000 + i, bytes([i % 256]) * (i % 90),
                          2000 + i)
            if i == 7000:
                w.flush(wait=True)
        assert w.time_range() == (1000, 1000 + 19999)
        w.add_metadata("rosbag2", {"serialized_metadata": "abc"})
        w.finish()

    sync, background = io.BytesIO(), io.BytesIO()
    feed(ChunkedMcapWriter(sync, 4096, "zstd"))
    writer = ChunkedMcapWriter(background, 4096, "zstd", background=True)
    feed(writer)
    assert writer._pool is None                 # finish() stopped its worker
    assert len(sync.getvalue()) > 100_000
    assert background.getvalue() == sync.getvalue()
    path = tmp_path / "bg"
    with BagWriter(str(path), background_chunks=True) as bag:
        bag.add_topic("/one", "std_msgs/msg/String")
        for i in range(3000):
            bag.write("/one", b"\x00\x01\x00\x00" + bytes(8 * (i % 40)), 10 + i)
    with BagReader(str(path)) as reader:
        assert sum(1 for _ in reader.messages()) == 3000
