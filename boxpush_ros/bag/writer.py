"""rosbag2-compatible (Jazzy, MCAP storage) bag writer, pure Python.

Layout produced, as ``ros2 bag record -s mcap`` does::

    <path>/<name>_0.mcap      MCAP, profile "ros2", chunked, zstd/lz4 chunks
    <path>/metadata.yaml      rosbag2 metadata version 9 (written on close)

MCAP content mirrors ``rosbag2_storage_mcap/src/mcap_storage.cpp``:
schema name ``pkg/msg/Type``, schema encoding ``ros2msg`` (full definition from
:mod:`.schema`), channel message encoding ``cdr``, channel metadata
``offered_qos_profiles`` (YAML string) and ``topic_type_hash`` (RIHS01),
log_time = receive time, publish_time = send time (ns) as the caller gives them
(the boxpush recorder and world_sim give their time of receipt or of sending for
both), and on close a Metadata record ``rosbag2`` with key ``serialized_metadata``
(the bag metadata YAML, what ``update_metadata`` writes in Jazzy).

Crash safety: the MCAP writer's (:mod:`.mcap_writer`) output goes straight to the
file descriptor (no user-space buffering), one ``write()`` per finished chunk, so
when the process dies (even SIGKILL) every chunk completed before is in the file and
:class:`~boxpush_ros.bag.reader.BagReader` recovers it without footer/summary.
"""

from __future__ import annotations

import os
import time
from typing import Any, Dict, Optional

from ..util import write_text
from .errors import BagError, BagExistsError
from .metadata import build_bag_metadata, dump_metadata_yaml, qos_profiles_yaml as _qos_yaml
from .schema import full_message_definition, normalize_type_name, type_description_hash

__all__ = ["BagWriter", "DEFAULT_CHUNK_SIZE"]

# rosbag2's MCAP default (mcap::McapWriterOptions::chunkSize = 768 KiB)
DEFAULT_CHUNK_SIZE = 768 * 1024


class _DirectSink:
    """Minimal binary sink for the MCAP writer: unbuffered writes to an fd."""

    def __init__(self, path: str, fsync: bool = False):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._pos = 0
        self._fsync = fsync
        self.closed = False

    def write(self, data) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self._pos += total
        if self._fsync and total:
            os.fsync(self._fd)
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        if self._fsync and not self.closed:
            os.fsync(self._fd)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            os.close(self._fd)


def _finish_previous(path: str, name: str) -> list:
    """The storage files already in bag directory ``path`` (``<name>_<k>.mcap``, k = 0, 1,
    ...), each one finished (summary and footer written) if a crash left it open; returns
    their metadata entries (path, times, counts, per-topic counts)."""
    from .mcap_writer import ChunkedMcapWriter, chunk_compression
    from .reader import BagReader

    out = []
    while os.path.exists(os.path.join(path, f"{name}_{len(out)}.mcap")):
        file_name = f"{name}_{len(out)}.mcap"
        full = os.path.join(path, file_name)
        reader = BagReader(full)
        try:
            topics = {t.name: t.count for t in reader.topics}
            if reader.recovered or reader.truncated:
                tmp = full + ".finishing"
                sink = _DirectSink(tmp)
                writer = ChunkedMcapWriter(sink, DEFAULT_CHUNK_SIZE, chunk_compression("zstd"))
                writer.start(profile="ros2", library=_library_string())
                channels, schemas = {}, {}
                for t in reader.topics:
                    if t.type not in schemas:
                        encoding, text = reader.message_definition(t.name)
                        schemas[t.type] = writer.register_schema(
                            name=t.type, encoding=encoding, data=text.encode("utf-8"))
                    sid = schemas[t.type]
                    channels[t.name] = writer.register_channel(
                        topic=t.name, message_encoding="cdr", schema_id=sid,
                        metadata=reader.channel_metadata(t.name))
                for m in reader.messages():
                    writer.add_message(channels[m.topic], m.log_time_ns, m.data, m.log_time_ns)
                writer.finish()
                sink.close()
                os.replace(tmp, full)
            start, end = reader.start_time_ns, reader.end_time_ns
        finally:
            reader.close()
        out.append({"path": file_name, "starting_time_ns": start or 0,
                    "duration_ns": (end or 0) - (start or 0),
                    "message_count": sum(topics.values()), "topics": topics})
    return out


def _library_string() -> str:
    try:
        from importlib.metadata import version

        mcap_version = version("mcap")
    except Exception:  # pragma: no cover - metadata missing
        mcap_version = "unknown"
    return f"boxpush_ros.bag (mcap-python {mcap_version})"


class BagWriter:
    """Write a rosbag2 MCAP bag directory.

    >>> with BagWriter("/tmp/run1") as bag:
    ...     bag.add_topic("/chatter", "std_msgs/msg/String")
    ...     bag.write("/chatter", cdr_bytes, log_time_ns)
    """

    def __init__(
        self,
        path: "os.PathLike[str] | str",
        compression: Optional[str] = "zstd",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        *,
        custom_data: Optional[Dict[str, str]] = None,
        fsync: bool = False,
        append: bool = False,
        background_chunks: bool = False,
    ):
        from .mcap_writer import ChunkedMcapWriter, chunk_compression  # lazy: keep import light

        self.path = os.fspath(path)
        comp = chunk_compression(compression)   # checked before anything is created
        if chunk_size <= 0:
            raise ValueError("chunk_size must be positive")
        name = os.path.basename(os.path.normpath(self.path)) or "bag"
        # append: a restarted recorder continues the bag in a further storage file
        # <name>_<k>.mcap; earlier files left unfinished by a crash are finished first.
        self._previous = _finish_previous(self.path, name) \
            if append and os.path.isdir(self.path) else []
        if not self._previous:
            if os.path.lexists(self.path) and not (append and os.path.isdir(self.path)):
                raise BagExistsError(f"{self.path}: already exists; refusing to overwrite a bag")
            parent = os.path.dirname(os.path.abspath(self.path))
            if not os.path.isdir(parent):
                raise BagError(f"{self.path}: parent directory {parent} does not exist")
            try:
                os.makedirs(self.path, exist_ok=append)
            except FileExistsError:
                raise BagExistsError(
                    f"{self.path}: already exists; refusing to overwrite a bag") from None
            except OSError as exc:
                raise BagError(f"{self.path}: cannot create bag directory: {exc.strerror}") from None

        self.file_name = f"{name}_{len(self._previous)}.mcap"
        self.mcap_path = os.path.join(self.path, self.file_name)
        self._sink = _DirectSink(self.mcap_path, fsync=fsync)
        # background_chunks: full chunks compressed and written by a worker thread
        # (ChunkedMcapWriter's ``background``), off the writing thread
        self._writer = ChunkedMcapWriter(self._sink, int(chunk_size), comp,
                                         background=background_chunks)
        self._writer.start(profile="ros2", library=_library_string())
        self._custom_data = dict(custom_data or {})
        self._schemas: Dict[str, int] = {}
        self._topics: Dict[str, Dict[str, Any]] = {}
        self._closed = False

    # -- topics --------------------------------------------------------------
    def add_topic(self, name: str, type_name: str, qos_profiles_yaml: Any = None,
                  chunk_group: int = 0) -> int:
        """Register a topic; returns its MCAP channel id.

        ``chunk_group``: topics of another group go into chunks of their own, written
        beside the group-0 chunks at each flush (a reader of some topics then skips the
        other groups' chunks; rosbag2 and mcap readers read both).

        ``qos_profiles_yaml``: rosbag2 offered_qos_profiles YAML string, or QoS
        profile object(s)/mapping(s) (see :func:`.metadata.qos_profiles_yaml`);
        ``None`` stores what ``ros2 bag record`` stores for a default publisher.
        Adding the same topic again with the same type returns the same id."""
        self._check_open()
        if not isinstance(name, str) or not name:
            raise ValueError("topic name must be a non-empty string")
        full_type = normalize_type_name(type_name)
        if name in self._topics:
            existing = self._topics[name]
            if existing["type"] != full_type:
                raise ValueError(
                    f"topic {name!r} already added with type {existing['type']}, not {full_type}")
            return existing["channel_id"]
        qos = _qos_yaml(qos_profiles_yaml)  # validates / normalises
        if isinstance(qos_profiles_yaml, str):
            qos = qos_profiles_yaml  # keep the caller's exact string in the channel
        if full_type not in self._schemas:
            encoding, text = full_message_definition(full_type)  # ValueError if unknown
            self._schemas[full_type] = self._writer.register_schema(
                name=full_type, encoding=encoding, data=text.encode("utf-8"))
        type_hash = type_description_hash(full_type) or ""
        channel_id = self._writer.register_channel(
            topic=name,
            message_encoding="cdr",
            schema_id=self._schemas[full_type],
            metadata={"offered_qos_profiles": qos, "topic_type_hash": type_hash},
            group=int(chunk_group),
        )
        self._topics[name] = {
            "channel_id": channel_id, "type": full_type, "qos": qos, "hash": type_hash,
        }
        return channel_id

    @property
    def topics(self) -> Dict[str, str]:
        return {k: v["type"] for k, v in self._topics.items()}

    @property
    def message_count(self) -> int:
        return self._writer.message_count

    # -- messages ------------------------------------------------------------
    def write(self, topic: str, cdr_bytes, log_time_ns: int,
              publish_time_ns: Optional[int] = None) -> None:
        """Append one CDR-serialised message (bytes-like) at ``log_time_ns``.

        Called once per recorded message on the lockstep's critical path: kept lean."""
        if self._closed:
            raise BagError(f"{self.path}: bag writer is closed")
        info = self._topics.get(topic)
        if info is None:
            raise KeyError(f"topic {topic!r} was not added (call add_topic first)")
        if log_time_ns < 0:
            raise ValueError("log_time_ns must be >= 0")
        self._writer.add_message(info["channel_id"], log_time_ns, cdr_bytes,
                                 log_time_ns if publish_time_ns is None else publish_time_ns)

    def write_message(self, topic: str, msg: Any, log_time_ns: Optional[int] = None,
                      publish_time_ns: Optional[int] = None) -> None:
        """Serialise an rclpy message object (lazy rclpy import) and write it."""
        from rclpy.serialization import serialize_message

        if log_time_ns is None:
            log_time_ns = time.time_ns()
        self.write(topic, serialize_message(msg), log_time_ns, publish_time_ns)

    def flush(self) -> None:
        """Close the current chunk and push it to the file (also a crash checkpoint)."""
        self._check_open()
        self._writer.flush(wait=True)

    # -- closing -------------------------------------------------------------
    def _metadata(self) -> Dict[str, Any]:
        span = self._writer.time_range()
        first, last = span or (0, 0)
        files = [*self._previous, {"path": self.file_name, "starting_time_ns": first,
                                   "duration_ns": last - first,
                                   "message_count": self._writer.message_count,
                                   "topics": {}}]
        spans = [(f["starting_time_ns"], f["starting_time_ns"] + f["duration_ns"])
                 for f in files if f["message_count"]]
        start = min(a for a, _ in spans) if spans else 0
        end = max(b for _, b in spans) if spans else 0
        earlier = {}
        for f in self._previous:
            for topic, n in f["topics"].items():
                earlier[topic] = earlier.get(topic, 0) + n
        topics = [
            {"name": n, "type": t["type"], "offered_qos_profiles": t["qos"],
             "type_description_hash": t["hash"],
             "message_count": earlier.get(n, 0)
             + self._writer.channel_message_count(t["channel_id"])}
            for n, t in self._topics.items()
        ]
        return build_bag_metadata(
            relative_file_paths=[f["path"] for f in files],
            files=[{k: f[k] for k in ("path", "starting_time_ns", "duration_ns", "message_count")}
                   for f in files],
            topics=topics, starting_time_ns=start, duration_ns=end - start,
            message_count=sum(f["message_count"] for f in files), custom_data=self._custom_data,
        )

    def close(self) -> None:
        """Finish the MCAP file (summary, indexes, footer) and write metadata.yaml."""
        if self._closed:
            return
        self._closed = True
        info = self._metadata()
        try:
            self._writer.add_metadata(
                "rosbag2", {"serialized_metadata": dump_metadata_yaml(info, wrap=False)})
            self._writer.finish()
        finally:
            self._sink.close()
        write_text(os.path.join(self.path, "metadata.yaml"), dump_metadata_yaml(info))

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"{self.path}: bag writer is closed")

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()
