"""The bulk read path of the report (issue 13 s4): chunks as arrays
(``BagReader.message_blocks``) and ``load_bag``'s one-pass decoding of the step records
give exactly what message-by-message reading gives; the batched team's bag built without
DDS (``testing.batch_bag``) is the engine's run."""

import numpy as np
import pytest

from boxpush_ros.analysis import bagdata
from boxpush_ros.analysis.bagdata import load_bag
from boxpush_ros.bag import BagReader, BagWriter
from boxpush_ros.core.params import ModelParams
from boxpush_ros.team import protocol as P

SHORT = ModelParams().with_overrides(dict(episodes=3, max_iterations=60))


def _messages_of_blocks(reader, topics):
    """(topic, data, log time) of message_blocks, in the order messages() gives."""
    out = []
    for n, b in reader.message_blocks(topics):
        for k in range(b.cid.size):
            s, length = int(b.start[k]), int(b.length[k])
            out.append((int(b.time[k]), n, b.chunk_offset, int(b.rec[k]), topics[int(b.cid[k])],
                        b.buf[s:s + length]))
    out.sort(key=lambda m: m[:4])
    return [(m[4], m[5], m[0]) for m in out]


def _write_mixed(path, n=400, chunk_size=3000):
    """A bag of three topics of varied sizes over many chunks, one time tie per step."""
    with BagWriter(path, chunk_size=chunk_size) as w:
        for topic in ("/a", "/b", "/c"):
            w.add_topic(topic, "std_msgs/msg/Float64MultiArray")
        for i in range(n):
            w.write("/a", bytes([i % 251]) * (8 + i % 37), 1000 + i)
            w.write("/b", bytes([7]) * 120, 1000 + i)          # same time as /a
            if i % 3 == 0:
                w.write("/c", i.to_bytes(4, "little") * 50, 999 + i)   # earlier than /a
    return path


@pytest.mark.parametrize("topics", [["/a"], ["/a", "/c"], ["/c", "/b", "/a"]])
def test_message_blocks_hold_what_messages_gives(tmp_path, topics):
    bag = _write_mixed(tmp_path / "b")
    with BagReader(bag) as r:
        want = [(m.topic, m.data, m.log_time_ns) for m in r.messages(topics)]
        assert len(r._files[0].index.chunks) > 20
        assert all(c.index_offsets for c in r._files[0].index.chunks)
        assert _messages_of_blocks(r, topics) == want


def test_message_blocks_of_a_recovered_and_an_appended_bag(tmp_path):
    """Without a summary (a killed writer: the records are walked) and over two storage
    files (each numbering its channels afresh), the blocks still equal messages()."""
    bag = _write_mixed(tmp_path / "b")
    mcap = bag / "b_0.mcap"
    data = mcap.read_bytes()
    with BagReader(bag) as r:
        cut = r._files[0].index.chunks[-3].offset      # drop the last chunks and the summary
    mcap.write_bytes(data[:cut])
    (bag / "metadata.yaml").unlink()
    with BagReader(bag) as r:
        assert r.recovered
        assert _messages_of_blocks(r, ["/b", "/a"]) == \
            [(m.topic, m.data, m.log_time_ns) for m in r.messages(["/b", "/a"])]
    two = tmp_path / "two"
    with BagWriter(two) as w:
        w.add_topic("/a", "std_msgs/msg/Float64MultiArray")
        w.write("/a", b"x" * 16, 5)
    with BagWriter(two, append=True) as w:
        w.add_topic("/z", "std_msgs/msg/Float64MultiArray")    # /a gets another channel id
        w.add_topic("/a", "std_msgs/msg/Float64MultiArray")
        w.write("/a", b"y" * 16, 7)
        w.write("/z", b"z" * 16, 6)
    with BagReader(two) as r:
        assert _messages_of_blocks(r, ["/a"]) == [("/a", b"x" * 16, 5), ("/a", b"y" * 16, 7)]


def test_a_wrong_message_index_falls_back_to_walking_the_chunk(tmp_path, monkeypatch):
    from boxpush_ros.bag import mcap_file
    bag = _write_mixed(tmp_path / "b")
    monkeypatch.setattr(mcap_file, "_indexed_block", lambda *a: None)  # as if entries lied
    with BagReader(bag) as r:
        assert _messages_of_blocks(r, ["/a"]) == \
            [(m.topic, m.data, m.log_time_ns) for m in r.messages(["/a"])]


def _loaded(path):
    run = load_bag(path)
    return dict(table=run.table, paths=run.paths, obstacles=run.obstacles, goal=run.goal,
                tables=run.trial_q_tables, headers=run.trial_q_table_headers,
                n=run.n_steps, k=run.trials_per_tick, warnings=run.warnings,
                algorithm=(run.algorithm, run.algorithm_source))


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for key in a:
        x, y = a[key], b[key]
        if isinstance(x, dict):
            assert x.keys() == y.keys(), key
            for k in x:
                if isinstance(x[k], np.ndarray):
                    assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), (key, k)
                else:
                    assert x[k] == y[k], (key, k)
        else:
            assert x == y, key


@pytest.fixture(scope="module")
def batch_bags(tmp_path_factory):
    """K = 3 batched bags of two algorithms (testing.batch_bag) and the engine's runs:
    cooperative's with the Q-deltas and the commands (record_deltas, record_commands),
    single's as by default, without."""
    from boxpush_ros.cli.experiment import bag_metadata
    from boxpush_ros.core.trials import run_comparison
    from boxpush_ros.testing.batch_bag import record_batch_bag
    root = tmp_path_factory.mktemp("batch_bags")
    out = {}
    for alg in ("single", "cooperative"):
        record_batch_bag(root / alg, SHORT, alg, 3, 0, metadata=bag_metadata(SHORT, alg, 3, 0),
                         record_tables="last", record_deltas=alg == "cooperative",
                         record_commands=alg == "cooperative")
        out[alg] = (root / alg, run_comparison(SHORT, [alg], 3, 0, record_paths=True))
    return out


@pytest.mark.parametrize("alg", ["single", "cooperative"])
@pytest.mark.parametrize("capacity", [None, 7])
def test_bulk_decoding_equals_message_by_message(batch_bags, alg, capacity, monkeypatch):
    """Into the matrix of the bag's count, or (fewer expected than found: ``capacity``)
    chunk by chunk: the step records, table, paths and tables are the one-by-one path's."""
    path, _ref = batch_bags[alg]
    if capacity is not None:
        init = bagdata._StepGather.__init__
        monkeypatch.setattr(bagdata._StepGather, "__init__",
                            lambda self, _n=0: init(self, capacity))
    fast = _loaded(path)
    assert fast["k"] == 3 and fast["warnings"] == []
    monkeypatch.setattr(BagReader, "message_blocks", lambda self, topics: None)
    _assert_same(fast, _loaded(path))


def test_records_of_another_layout_are_decoded_one_by_one(tmp_path, batch_bags, monkeypatch):
    """A step record whose layout differs from the first's: the bulk pass gives up and the
    message-by-message path counts it, exactly as before."""
    path, _ref = batch_bags["single"]
    odd = tmp_path / "odd"
    with BagReader(path) as r, BagWriter(odd, custom_data=r.custom_data) as w:
        for t in r.topics:
            w.add_topic(t.name, t.type)
        steps = 0
        for m in r.messages():
            data = m.data
            if m.topic == P.STEP_TOPIC:
                steps += 1
                if steps == 40:
                    data = data[:-8]                   # one value short: malformed
            w.write(m.topic, data, m.log_time_ns)
    got = _loaded(odd)
    assert any("wrong length" in w for w in got["warnings"])
    monkeypatch.setattr(BagReader, "message_blocks", lambda self, topics: None)
    _assert_same(got, _loaded(odd))


@pytest.mark.parametrize("alg", ["single", "cooperative"])
def test_batch_bag_is_the_engines_run(batch_bags, alg, tmp_path):
    """testing.batch_bag's bag (the batched world's recording without DDS): the table is
    train's episodes.csv byte for byte, every path and each trial's final tables are the
    engine's; the topics are the batched world's."""
    from boxpush_ros.core.algorithms import get_spec
    from boxpush_ros.nodes.batch import batch_topics
    from boxpush_ros.results import table_from_batch, write_episodes_csv
    path, ref = batch_bags[alg]
    data = load_bag(path)
    write_episodes_csv(tmp_path / "bag.csv", data.table)
    write_episodes_csv(tmp_path / "train.csv", table_from_batch(ref, list(range(3))))
    assert (tmp_path / "bag.csv").read_bytes() == (tmp_path / "train.csv").read_bytes()
    for (t, e), p in data.paths.items():
        assert p.shape[0] == ref.episodes["iterations"][t, e] + 1
        assert np.array_equal(p[:, :2], ref.paths[t, e, :p.shape[0], :2])
    assert len(data.paths) == 3 * (SHORT.episodes + 1)
    spec = get_spec(alg)
    for t in range(3):
        for i in range(spec.n_robots):
            assert np.array_equal(data.trial_q_tables[(i, t)],
                                  ref.q_tables[t, spec.table_of_robot[i]])
    with BagReader(path) as r:
        assert set(r.topic_types) == set(batch_topics(spec.n_robots, alg == "cooperative",
                                                      alg == "cooperative"))
        counts = {t.name: t.count for t in r.topics}
    assert counts[P.EPISODE_TOPIC] == 3 * (SHORT.episodes + 1)
    assert all(counts[P.robot_topic(i, "q_table")] == 3 for i in range(spec.n_robots))


@pytest.mark.ros
@pytest.mark.slow
def test_batch_bag_holds_the_bytes_the_batched_world_records(tmp_path, batch_bags):
    """Per topic, the same messages byte for byte as a recording batch_world_sim's bag
    (over DDS; less the padding rclpy's serializer leaves unset), the world's own records
    at the same log times; the learners' ready messages and the deltas' sender column
    differ only in the learners' random identities."""
    from boxpush_ros.cli.experiment import bag_metadata
    from boxpush_ros.nodes.launch import run_team_in_process
    from boxpush_ros.team import cdr
    alg = "cooperative"
    bag = tmp_path / "node"
    # no team key: the synthetic bag's messages carry no MAC (team/integrity.py)
    run_team_in_process(SHORT, alg, trials=3, timeout=180, batch=True, team_key=False,
                        world_extra={"record": str(bag),
                                     "record_metadata": bag_metadata(SHORT, alg, 3, 0),
                                     "record_tables": "last", "record_deltas": True,
                                     "record_commands": True})

    def per_topic(path):
        out = {}
        with BagReader(path) as r:
            custom = r.custom_data
            for m in r.messages():
                out.setdefault(m.topic, []).append((m.data, m.log_time_ns))
        return out, custom
    node, node_custom = per_topic(bag)
    ours, our_custom = per_topic(batch_bags[alg][0])
    assert node_custom == our_custom
    assert set(node) == set(ours)
    def unpadded(data):
        """The bytes less the alignment padding rclpy's serializer leaves unset."""
        out = bytearray(data)
        for a, b in cdr.float64_array_padding(data) or ():
            out[a:b] = bytes(b - a)
        return bytes(out)

    sender = P.DELTA_FIELDS.index("sender")
    for topic in node:
        if topic.endswith("/ready"):
            assert len(node[topic]) == len(ours[topic]) == 1
            continue
        if topic.endswith("/q_delta"):
            # the same layout and rows, each row naming its sender by its random identity
            a, b = ([np.asarray(cdr.float64_array_values(d)).reshape(3, -1) for d, _t in x]
                    for x in (node[topic], ours[topic]))
            assert len(a) == len(b) and all(
                np.array_equal(np.delete(u, sender, 1), np.delete(v, sender, 1), equal_nan=True)
                for u, v in zip(a, b)), topic
            prefix = cdr.float64_array_layout(node[topic][0][0])[0]
            assert {d[:prefix] for d, _t in node[topic] + ours[topic]} == \
                {node[topic][0][0][:prefix]}
            continue
        assert [unpadded(d) for d, _t in node[topic]] == \
            [unpadded(d) for d, _t in ours[topic]], topic
        if topic in (P.STEP_TOPIC, P.EPISODE_TOPIC):
            assert [t for _d, t in node[topic]] == [t for _d, t in ours[topic]], topic


def test_chunk_groups_keep_a_readers_topics_apart(tmp_path, monkeypatch):
    """Topics of chunk group 1 in chunks of their own: every reader gets all messages in
    log-time order, and a reader of group-0 topics decompresses no group-1 chunk."""
    from boxpush_ros.bag import mcap_file
    from boxpush_ros.nodes.recording import chunk_group
    assert [chunk_group(t) for t in (P.STEP_TOPIC, P.EPISODE_TOPIC, P.robot_topic(0, "q_table"),
                                     P.robot_topic(1, "cmd_batch"), P.robot_topic(2, "q_delta"),
                                     P.robot_topic(0, "cmd"))] == [0, 0, 0, 1, 1, 1]
    path = tmp_path / "g"
    with BagWriter(path, chunk_size=2000) as w:
        w.add_topic("/a", "std_msgs/msg/Float64MultiArray")
        w.add_topic("/t", "std_msgs/msg/Float64MultiArray", chunk_group=1)
        for i in range(300):
            w.write("/a", bytes([i % 200]) * 40, 10 * i)
            w.write("/t", bytes([i % 100]) * 90, 10 * i + 5)
    with BagReader(path) as r:
        every = [(m.topic, m.data, m.log_time_ns) for m in r.messages()]
        assert [t for _p, _d, t in every] == sorted(t for _p, _d, t in every)
        assert len(every) == 600
        chunks = r._files[0].index.chunks
        cids = [set(c.index_offsets) for c in chunks]
        assert {1} in cids and {2} in cids and {1, 2} not in cids   # never mixed
        read = []
        real = mcap_file.chunk_records
        monkeypatch.setattr(mcap_file, "chunk_records",
                            lambda body, off, crc=True: read.append(off) or real(body, off, crc))
        assert _messages_of_blocks(r, ["/a"]) == [m for m in every if m[0] == "/a"]
        assert sorted(read) == sorted(c.offset for c, ids in zip(chunks, cids) if 1 in ids)
    import mcap.reader
    with open(path / "g_0.mcap", "rb") as f:       # the mcap package reads it too
        got = [(ch.topic, m.data, m.log_time) for _s, ch, m in
               mcap.reader.make_reader(f).iter_messages(log_time_order=True)]
    assert got == every


def test_recorded_commands_repeat_the_step_records_actions(batch_bags, tmp_path):
    """What makes a K > 1 world's commands optional (record_commands): each accepted
    command row's action is the action of that robot in the next record of its trial's
    row; by default (record_commands false) a K > 1 bag has no cmd_batch topic, a K = 1
    batched bag (records without actions) always has it."""
    from boxpush_ros.cli.experiment import bag_metadata
    from boxpush_ros.team import cdr
    from boxpush_ros.testing.batch_bag import record_batch_bag
    path, _ref = batch_bags["cooperative"]
    n, k = 3, 3
    row = P.batched_step_row(n, k)
    actions_at = P.step_length(n)
    # (trial, stamp) -> that row's actions in the record after the one of that stamp
    after, last = {}, {}
    commands = []
    with BagReader(path) as r:
        for m in r.messages():
            values = np.asarray(cdr.float64_array_values(m.data))
            if m.topic == P.STEP_TOPIC:
                for t, rec in enumerate(values.reshape(k, row)):
                    stamp = (rec[0], rec[1])
                    if last.get(t) is not None and last[t] != stamp:
                        after.setdefault((t, last[t]), rec[actions_at:actions_at + n])
                    last[t] = stamp
            elif m.topic.endswith("/cmd_batch"):
                robot = int(m.topic.split("robot_")[1].split("/")[0])
                commands += [(robot, c) for c in values.reshape(k, 4)]
    acted = [(robot, c) for robot, c in commands if c[3] != P.NO_ACTION]
    assert acted and len({robot for robot, _c in acted}) == n
    for robot, (sec, nsec, trial, action) in acted:
        assert after[(int(trial), (sec, nsec))][robot] == action
    for trials, flag, has in ((2, False, False), (2, True, True), (1, False, True)):
        bag = tmp_path / f"k{trials}_{flag}"
        record_batch_bag(bag, SHORT, "single", trials, 0, record_commands=flag,
                         metadata=bag_metadata(SHORT, "single", trials, 0))
        with BagReader(bag) as r:
            assert (P.robot_topic(0, "cmd_batch") in {t.name for t in r.topics}) == has
