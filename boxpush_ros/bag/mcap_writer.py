"""A chunked MCAP writer whose per-message path is one struct pack and two appends.

``mcap.writer.Writer`` builds a ``Message`` record object and makes ~30 Python calls
per message (~5 us here); world_sim records about 8 messages per tick on the lockstep's
critical process, so that was a visible share of the step rate.  This writer produces
the same file structure as ``mcap.writer.Writer`` with its defaults (chunked, message
and chunk indexes, schemas and channels in the chunks and repeated in the summary,
statistics, summary offsets, summary CRC, no data-section CRC) and reuses the
``mcap.records`` classes for every record but the message.

Crash safety: each finished chunk and its message indexes go to the sink in a single
``write()``, so a process killed at any moment leaves whole chunks behind.
"""

from __future__ import annotations

import struct
import zlib
from typing import Dict, List, Tuple

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)

from .mcap_format import MCAP_MAGIC

# opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = _MESSAGE_HEAD.size - 9      # record content before the data
_INDEX_HEAD = struct.Struct("<BQHI")         # opcode, length, channel id, bytes of entries


def _record_bytes(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


def chunk_compression(name) -> str:
    """The writer's name for a chunk compression: "zstd", "lz4" or "" (none)."""
    comp = (name or "none").lower()
    if comp not in ("zstd", "lz4", "none", ""):
        raise ValueError(f"unsupported chunk compression {name!r} (zstd, lz4, none)")
    return "" if comp == "none" else comp


def _compressor(compression: str):
    compression = chunk_compression(compression)
    if compression == "zstd":
        import zstandard
        return zstandard.compress
    if compression == "lz4":
        import lz4.frame
        return lz4.frame.compress
    return None


class _OpenChunk:
    """A chunk in progress: its records, per channel its index entries, its time range."""
    __slots__ = ("data", "index", "times")

    def __init__(self):
        self.data = bytearray()
        self.index: Dict[int, List[int]] = {}      # channel -> [t0, off0, t1, off1, ...]
        self.times: Tuple[int, int] | None = None


_BACKLOG = 4       # background chunk writes queued at most before flush() waits


class ChunkedMcapWriter:
    """Write an MCAP file to ``sink`` (an object with ``write(bytes)``)."""

    def __init__(self, sink, chunk_size: int, compression: str = "zstd",
                 background: bool = False):
        """``background``: full chunks are compressed, checksummed and written by one
        worker thread, in order (zstd and crc32 release the GIL), so that the caller's
        thread -- a recording world's lockstep -- only appends; the file's bytes are the
        same.  A process killed meanwhile loses the chunks still queued (at most
        ``_BACKLOG``) beside the one in progress."""
        self._sink = sink
        self._pool = None
        self._pending = []              # the worker's queued chunk writes (futures)
        if background:
            from concurrent.futures import ThreadPoolExecutor
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap_chunks")
        self._pos = 0
        self._chunk_size = chunk_size
        self._compression = chunk_compression(compression)
        self._compress = _compressor(compression)
        self._schemas: List[Schema] = []
        self._channels: List[Channel] = []
        # the chunks in progress, one per chunk group (register_channel's ``group``)
        self._open: List[_OpenChunk] = [_OpenChunk()]
        self._group_of: Dict[int, int] = {}          # channel -> its chunk group
        self._chunk_indexes: List[ChunkIndex] = []
        self._metadata_indexes: List[MetadataIndex] = []
        self._counts: Dict[int, int] = {}
        self._times: Tuple[int, int] | None = None
        self._message_count = 0
        self._chunk_count = 0

    def _emit(self, data: bytes) -> None:
        self._sink.write(data)
        self._pos += len(data)

    def start(self, profile: str, library: str) -> None:
        self._emit(MCAP_MAGIC + _record_bytes(Header(profile=profile, library=library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._open[0].data += _record_bytes(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: Dict[str, str], group: int = 0) -> int:
        """A channel; its messages go into chunks of chunk ``group`` (0 unless told): the
        groups' chunks are written side by side at each flush, so a reader that wants only
        some groups' channels decompresses only their chunks (the chunk index says which
        channels a chunk holds)."""
        channel = Channel(id=len(self._channels) + 1, topic=topic, schema_id=schema_id,
                          message_encoding=message_encoding, metadata=dict(metadata))
        self._channels.append(channel)
        self._open[0].data += _record_bytes(channel)
        while len(self._open) <= group:
            self._open.append(_OpenChunk())
        self._group_of[channel.id] = group
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int | None = None) -> None:
        """Append a message; ``sequence`` defaults to the channel's message count (1, 2, ...)."""
        count = self._counts.get(channel_id, 0) + 1
        self._counts[channel_id] = count
        if sequence is None:
            sequence = count & 0xFFFFFFFF
        oc = self._open[self._group_of.get(channel_id, 0)]
        chunk = oc.data
        entries = oc.index.get(channel_id)
        if entries is None:
            entries = oc.index[channel_id] = []
        entries += (log_time, len(chunk))
        chunk += _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id,
                                    sequence, log_time, publish_time)
        chunk += data
        self._message_count += 1
        times = oc.times
        if times is None:
            oc.times = (log_time, log_time)
        elif log_time < times[0] or log_time > times[1]:
            oc.times = (min(times[0], log_time), max(times[1], log_time))
        if len(chunk) > self._chunk_size:
            self.flush()

    @property
    def message_count(self) -> int:
        return self._message_count

    def channel_message_count(self, channel_id: int) -> int:
        return self._counts.get(channel_id, 0)

    def time_range(self) -> Tuple[int, int] | None:
        """(first, last) log time of every message added so far, or None."""
        self._drain()
        ranges = [r for r in (self._times, *(oc.times for oc in self._open)) if r is not None]
        if not ranges:
            return None
        return min(r[0] for r in ranges), max(r[1] for r in ranges)

    def flush(self, wait: bool = False) -> None:
        """Write the chunks in progress (those holding a message) and their indexes, in
        one write (by the worker thread with ``background``; ``wait``: until written)."""
        full = []
        for g, oc in enumerate(self._open):
            if oc.times is not None:
                full.append(oc)
                self._open[g] = _OpenChunk()
        if not full:
            if wait:
                self._drain()
            return
        if self._pool is None:
            self._write_chunks(full)
            return
        self._pending.append(self._pool.submit(self._write_chunks, full))
        while self._pending and (wait or self._pending[0].done()
                                 or len(self._pending) > _BACKLOG):
            self._pending.pop(0).result()     # in order; a failed write raises here

    def _write_chunks(self, chunks) -> None:
        out = bytearray()
        for oc in chunks:
            out += self._finish_chunk(oc, self._pos + len(out))
        self._emit(bytes(out))                # one write: a kill leaves whole chunks

    def _drain(self) -> None:
        """Wait for the worker's queued chunk writes (before anything reads the file's
        position or the chunks' totals)."""
        while self._pending:
            self._pending.pop(0).result()

    def _finish_chunk(self, oc: "_OpenChunk", pos: int) -> bytes:
        """The chunk record of ``oc`` at file offset ``pos`` and its message indexes."""
        data = bytes(oc.data)
        body = self._compress(data) if self._compress else data
        start, end = oc.times
        chunk = _record_bytes(Chunk(message_start_time=start, message_end_time=end,
                                    uncompressed_size=len(data),
                                    uncompressed_crc=zlib.crc32(data),
                                    compression=self._compression, data=body))
        indexes = bytearray()
        offsets = {}
        for channel_id, entries in oc.index.items():
            offsets[channel_id] = pos + len(chunk) + len(indexes)
            n = 8 * len(entries)
            indexes += _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + n, channel_id, n)
            indexes += struct.pack(f"<{len(entries)}Q", *entries)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=pos,
            chunk_length=len(chunk), message_index_offsets=offsets,
            message_index_length=len(indexes), compression=self._compression,
            compressed_size=len(body), uncompressed_size=len(data)))
        self._times = (start, end) if self._times is None else (
            min(self._times[0], start), max(self._times[1], end))
        self._chunk_count += 1
        oc.data, oc.index, oc.times = bytearray(), {}, None
        return chunk + indexes

    def add_metadata(self, name: str, data: Dict[str, str]) -> None:
        """A Metadata record, written now (before the chunk in progress, as mcap's)."""
        self._drain()
        record = _record_bytes(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(record),
                                                    name=name))
        self._emit(record)

    def finish(self) -> None:
        """Last chunk, data end, summary (with offsets and CRC), footer, magic."""
        self.flush()
        self._drain()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        self._emit(_record_bytes(DataEnd(data_section_crc=0)))
        summary_start = self._pos
        summary = bytearray()
        offsets = []
        first, last = self._times or (0, 0)
        statistics = Statistics(
            message_count=self._message_count, schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0,
            metadata_count=len(self._metadata_indexes), chunk_count=self._chunk_count,
            message_start_time=first, message_end_time=last,
            channel_message_counts=dict(self._counts))
        groups = ((Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
                  (Opcode.STATISTICS, [statistics]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.ATTACHMENT_INDEX, []), (Opcode.METADATA_INDEX, self._metadata_indexes))
        for opcode, records in groups:
            group_start = len(summary)
            for record in records:
                summary += _record_bytes(record)
            offsets.append(SummaryOffset(group_opcode=opcode,
                                         group_start=summary_start + group_start,
                                         group_length=len(summary) - group_start))
        summary_offset_start = summary_start + len(summary)
        for offset in offsets:
            summary += _record_bytes(offset)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start,
                                     summary_offset_start), zlib.crc32(summary))
        self._emit(bytes(summary) + _record_bytes(Footer(
            summary_start=summary_start, summary_offset_start=summary_offset_start,
            summary_crc=crc)) + MCAP_MAGIC)
