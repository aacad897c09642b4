"""``BagReader``: read a rosbag2 MCAP bag (directory or bare ``.mcap``), robustly and fast.

    with BagReader("runs/ros/bags/cooperative") as bag:      # or a bare .mcap file
        bag.topics                        # [TopicInfo(name, type, count)]
        bag.bag_info["custom_data"]       # metadata.yaml's (or the .mcap's own) bag info
        for name, values in bag.iter_metadata(): ...       # MCAP metadata records
        for m in bag.messages(["/boxpush/step"]):          # BagMessage, log-time order
            msg = deserialize(m.type_name, m.data)

Why not the ``mcap`` package's reader or ``rosbags`` (both produce the same messages,
test_bag_io checks it):

* **recovery** -- a recorder killed before it closed the bag (SIGKILL, power loss) leaves
  an MCAP file without summary and no ``metadata.yaml``.  ``rosbags`` refuses such a
  directory and ``mcap``'s reader stops with an exception at the cut-off record; this
  reader returns every chunk written completely before the kill (:mod:`.mcap_recovery`),
  and tells truncation (``truncated``) from corruption (:class:`BagError`, one line).
* **speed** -- the analysis reads whole bags: one pass over the chunks with ``struct``
  and no record objects is 2-5x faster than either (BENCHMARKS.md, bench/bench_bag_readers.py).

The parts: :mod:`.bag_dir` (which files), :mod:`.mcap_file` (one file, in log-time order),
:mod:`.mcap_index` / :mod:`.mcap_recovery` (its index from the summary / from a scan),
:mod:`.mcap_format` (the record layout), :mod:`.messages` (deserialisation).
"""

from __future__ import annotations

import heapq
import os
from typing import Any, Dict, Iterable, Iterator, List, NamedTuple, Optional, Tuple

import numpy as np

from .bag_dir import bag_files, parse_metadata_yaml, read_metadata_yaml
from .errors import BagError
from .mcap_file import Block, McapFile

__all__ = ["BagMessage", "BagReader", "TopicInfo"]


class TopicInfo(NamedTuple):
    name: str
    type: str
    count: int


class BagMessage(NamedTuple):
    topic: str
    type_name: str
    data: bytes
    log_time_ns: int


def _with_topics(raw, cmap):
    """(log_time, (topic, type) or None, data) of one file's raw messages."""
    for log_time, _k, cid, data in raw:
        yield log_time, cmap.get(cid), data


class BagReader:
    """Read a rosbag2 MCAP bag directory or a bare ``.mcap`` file.

    Attributes: ``path``, ``metadata`` (the ``rosbag2_bagfile_information`` mapping from
    metadata.yaml, or ``None``), ``files`` (paths read), ``recovered`` (True if some file
    had no usable summary), ``truncated`` (True if some file ended in a cut-off record),
    ``warnings`` (list of one-line strings)."""

    def __init__(self, path: "os.PathLike[str] | str", *, validate_crc: bool = True):
        self.path, paths, self.metadata, self.warnings = bag_files(os.fspath(path))
        self._files: List[McapFile] = []
        try:
            for fp in paths:
                self._files.append(McapFile(fp, validate_crc=validate_crc))
        except BagError:
            self.close()
            raise
        self.files = [f.path for f in self._files]
        self._build_topics()

    def _build_topics(self) -> None:
        topics: Dict[str, List[Any]] = {}
        self._chan_maps: List[Dict[int, Tuple[str, str]]] = []
        for f in self._files:
            idx = f.index
            cmap: Dict[int, Tuple[str, str]] = {}
            for cid, ch in idx.channels.items():
                schema = idx.schemas.get(ch.schema_id)
                type_name = schema.name if schema else ""
                cmap[cid] = (ch.topic, type_name)
                entry = topics.setdefault(ch.topic, [type_name, 0])
                if not entry[0]:
                    entry[0] = type_name
                entry[1] += idx.counts.get(cid, 0)
            self._chan_maps.append(cmap)
        self._topics = topics
        if self.recovered:
            which = ", ".join(os.path.basename(f.path) for f in self._files if not f.index.indexed)
            self.warnings.append(f"{self.path}: no usable MCAP summary in {which}; "
                                 "recovered by scanning the data")
        for f in self._files:
            at = f.index.truncated_at
            if f.index.truncated and at is not None and at < f.size:
                self.warnings.append(f"{f.path}: truncated record at offset {at} "
                                     "(data after the last complete record ignored)")

    # -- info -------------------------------------------------------------------
    @property
    def topics(self) -> List[TopicInfo]:
        return [TopicInfo(n, t, c) for n, (t, c) in self._topics.items()]

    @property
    def topic_types(self) -> Dict[str, str]:
        return {n: t for n, (t, _c) in self._topics.items()}

    @property
    def message_count(self) -> int:
        return sum(c for _t, c in self._topics.values())

    @property
    def recovered(self) -> bool:
        return any(not f.index.indexed for f in self._files)

    @property
    def truncated(self) -> bool:
        return any(f.index.truncated for f in self._files)

    @property
    def start_time_ns(self) -> Optional[int]:
        ts = [f.index.start_time for f in self._files if f.index.start_time is not None]
        return min(ts) if ts else None

    @property
    def end_time_ns(self) -> Optional[int]:
        ts = [f.index.end_time for f in self._files if f.index.end_time is not None]
        return max(ts) if ts else None

    def message_definition(self, topic: str) -> Tuple[str, str]:
        """(schema encoding, schema text) stored for ``topic``."""
        for f in self._files:
            for ch in f.index.channels.values():
                if ch.topic == topic and ch.schema_id in f.index.schemas:
                    schema = f.index.schemas[ch.schema_id]
                    return schema.encoding, schema.data.decode("utf-8", "replace")
        raise KeyError(topic)

    def iter_metadata(self) -> Iterator[Tuple[str, Dict[str, str]]]:
        """(name, values) of every MCAP metadata record, file by file (as
        ``mcap.reader.McapReader.iter_metadata``)."""
        for f in self._files:
            yield from f.metadata().items()

    @property
    def bag_info(self) -> Optional[Dict[str, Any]]:
        """The bag's ``rosbag2_bagfile_information``: metadata.yaml's; for a bare .mcap
        the copy rosbag2 writers embed in it, else its directory's metadata.yaml if that
        lists the file; None when there is none (e.g. a killed recorder's bag)."""
        if self.metadata is not None or not os.path.isfile(self.path):
            return self.metadata
        for name, values in self.iter_metadata():
            text = values.get("serialized_metadata") if name == "rosbag2" else None
            if text:
                try:
                    return parse_metadata_yaml(text, wrapped=False)
                except Exception:  # noqa: BLE001 - an unusable copy is no bag info
                    pass
        meta = os.path.join(os.path.dirname(os.path.abspath(self.path)), "metadata.yaml")
        try:
            info = read_metadata_yaml(meta)
            names = [os.path.basename(str(r)) for r in info.get("relative_file_paths") or []]
        except Exception:  # noqa: BLE001 - no (usable) metadata.yaml beside the file
            return None
        return info if os.path.basename(self.path) in names else None

    @property
    def custom_data(self) -> Dict[str, Any]:
        """``bag_info``'s custom_data mapping (keys as strings), {} when there is none."""
        info = self.bag_info
        cd = info.get("custom_data") if isinstance(info, dict) else None
        return {str(k): v for k, v in cd.items()} if isinstance(cd, dict) else {}

    def channel_metadata(self, topic: str) -> Dict[str, str]:
        """The MCAP channel metadata stored for ``topic`` (offered_qos_profiles, hash);
        BagWriter copies it when it finishes a file a crash left open."""
        for f in self._files:
            for ch in f.index.channels.values():
                if ch.topic == topic:
                    return dict(ch.metadata)
        raise KeyError(topic)

    # -- messages -----------------------------------------------------------------
    def messages(self, topics: Optional[Iterable[str]] = None, *,
                 start_ns: Optional[int] = None,
                 end_ns: Optional[int] = None) -> Iterator[BagMessage]:
        """Yield :class:`BagMessage` ``(topic, type_name, data, log_time_ns)`` in
        log-time order; ``topics`` filters by topic name, ``start_ns``/``end_ns``
        bound log time (inclusive / exclusive)."""
        want = None if topics is None else ({topics} if isinstance(topics, str) else set(topics))
        # Channel ids are per file (a restarted writer numbers its channels afresh), so
        # each message is looked up in the map of the file it came from.
        iters = []
        for f, cmap in zip(self._files, self._chan_maps):
            wanted = None if want is None else {c for c, (t, _ty) in cmap.items() if t in want}
            iters.append(_with_topics(f.iter_raw(wanted), cmap))
        stream = iters[0] if len(iters) == 1 else heapq.merge(*iters, key=lambda m: m[0])
        for log_time, info, data in stream:
            if start_ns is not None and log_time < start_ns:
                continue
            if end_ns is not None and log_time >= end_ns:
                break
            if info is None:
                # message on a channel never declared: unusable, skip it
                continue
            yield BagMessage(info[0], info[1], data, log_time)

    def message_blocks(self, topics: List[str]) -> Optional[Iterator[Tuple[int, Block]]]:
        """The messages of ``topics`` chunk by chunk, as arrays (:class:`~.mcap_file.Block`,
        for decoding many messages at once): (file number, block) pairs, file by file,
        each file's chunks in start-time order, with ``block.cid`` replaced by the topic's
        position in ``topics``.  Not in log-time order: sort by (time, file number,
        ``chunk_offset``, ``rec``) for the order of :meth:`messages`.  None when a file
        has messages outside chunks (then use :meth:`messages`)."""
        if any(f.index.loose_messages for f in self._files):
            return None
        pos = {t: k for k, t in enumerate(topics)}
        return self._blocks(pos)

    def _blocks(self, pos: Dict[str, int]) -> Iterator[Tuple[int, Block]]:
        for n, (f, cmap) in enumerate(zip(self._files, self._chan_maps)):
            wanted = {c: pos[t] for c, (t, _ty) in cmap.items() if t in pos}
            if not wanted:
                continue
            lut = np.full(max(wanted) + 1, -1, dtype=np.int64)
            for c, k in wanted.items():
                lut[c] = k
            for b in f.iter_blocks(set(wanted)):
                yield n, b._replace(cid=lut[b.cid])

    def __iter__(self) -> Iterator[BagMessage]:
        return self.messages()

    def close(self) -> None:
        for f in self._files:
            f.close()

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
