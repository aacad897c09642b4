"""One MCAP file: opened from its summary or recovered by a scan, messages in log-time order.

Messages come out in log-time order: chunks ordered by their start time, merged where
their time ranges overlap, messages inside a chunk sorted stably.  Anything that is not
a readable MCAP file raises :class:`BagError` with one line naming the path.
"""

from __future__ import annotations

import heapq
import os
import struct
from typing import Dict, Iterator, List, Optional, Tuple

from ..util import one_line
from .errors import BagError
from .mcap_format import (MCAP_MAGIC, MSG_HDR, OP_CHANNEL, OP_HEADER, OP_MESSAGE, OP_METADATA,
                          OP_SCHEMA, REC_HDR, ChunkRef, Corrupt, chunk_records, parse_channel,
                          parse_metadata, parse_schema, read_str)
from .mcap_index import FileIndex, read_summary
from .mcap_recovery import complete_records, scan

RawMessage = Tuple[int, int, int, bytes]    # (log time, order key, channel id, data)


class McapFile:
    """An open MCAP file: ``index`` (:class:`FileIndex`), ``profile``, ``library``."""

    def __init__(self, path: str, validate_crc: bool = True):
        self.path = path
        self.validate_crc = validate_crc
        try:
            self.size = os.path.getsize(path)
            self._f = open(path, "rb")
        except OSError as exc:
            raise BagError(f"{path}: cannot open: {exc.strerror or exc}") from None
        try:
            self._open()
        except BagError:
            self.close()
            raise
        except (Corrupt, struct.error, UnicodeDecodeError, ValueError, OSError, EOFError,
                MemoryError, KeyError, RuntimeError) as exc:
            self.close()
            raise BagError(f"{path}: corrupt MCAP file: {one_line(exc)}") from None

    def close(self) -> None:
        f = getattr(self, "_f", None)
        if f is not None:
            f.close()
            self._f = None

    def _read_at(self, offset: int, n: int) -> bytes:
        self._f.seek(offset)
        return self._f.read(n)

    def _open(self) -> None:
        if self.size == 0:
            raise BagError(f"{self.path}: empty file (0 bytes), not an MCAP bag")
        if self._read_at(0, 8) != MCAP_MAGIC:
            raise BagError(f"{self.path}: not an MCAP file (bad magic bytes)")
        hdr = self._read_at(8, 9)
        if len(hdr) < 9:
            raise BagError(f"{self.path}: MCAP file truncated inside its header")
        op, length = REC_HDR.unpack(hdr)
        if op != OP_HEADER or 17 + length > self.size:
            raise BagError(f"{self.path}: MCAP file has no valid header record")
        body = self._read_at(17, length)
        self.profile, off = read_str(body, 0)
        self.library, _ = read_str(body, off)
        self.data_start = 17 + length
        self.index: FileIndex = (read_summary(self._f, self.size, self.data_start)
                                 or scan(self._f, self.size, self.data_start, self.validate_crc))

    def metadata(self) -> Dict[str, Dict[str, str]]:
        """The file's MCAP metadata records, name -> values (rosbag2 stores its
        metadata.yaml content as ``rosbag2``/``serialized_metadata``)."""
        out = dict(self.index.metadata)
        try:
            for name, (off, length) in self.index.metadata_offsets.items():
                rec = self._read_at(off, length)
                op, n = REC_HDR.unpack_from(rec, 0)
                if op == OP_METADATA and 9 + n <= len(rec):
                    out[name] = parse_metadata(memoryview(rec)[9:9 + n])[1]
        except (Corrupt, struct.error, UnicodeDecodeError, OSError) as exc:
            raise BagError(f"{self.path}: corrupt MCAP metadata: {one_line(exc)}") from None
        return out

    # -- message iteration ---------------------------------------------------
    def _chunk_messages(self, chunk: ChunkRef, wanted: Optional[set]) -> List[RawMessage]:
        """The messages of one chunk, sorted by log time."""
        body = self._read_at(chunk.offset + 9, chunk.length - 9)
        if len(body) != chunk.length - 9:
            raise Corrupt(f"chunk at offset {chunk.offset} is cut off")
        records = chunk_records(body, chunk.offset, self.validate_crc)
        out = []
        mv = memoryview(records)
        n = len(mv)
        off = 0
        base = chunk.offset << 20
        unpack_hdr = REC_HDR.unpack_from
        unpack_msg = MSG_HDR.unpack_from
        i = 0
        while off < n:
            op, length = unpack_hdr(mv, off)
            body_start = off + 9
            off = body_start + length
            if off > n:
                raise Corrupt(f"record runs past chunk end at offset {chunk.offset}")
            if op == OP_MESSAGE:
                cid, _seq, log_time, _pub = unpack_msg(mv, body_start)
                if wanted is None or cid in wanted:
                    out.append((log_time, base + i, cid, records[body_start + 22:off]))
                i += 1
            elif op == OP_CHANNEL:    # schemas/channels can appear inside chunks
                cid, channel = parse_channel(mv[body_start:off])
                self.index.channels.setdefault(cid, channel)
            elif op == OP_SCHEMA:
                sid, schema = parse_schema(mv[body_start:off])
                self.index.schemas.setdefault(sid, schema)
        if any(out[k][0] > out[k + 1][0] for k in range(len(out) - 1)):
            out.sort(key=lambda m: (m[0], m[1]))
        return out

    def _loose_messages(self, wanted: Optional[set]) -> List[RawMessage]:
        out = []
        for op, off, total in complete_records(self._f, self.size, self.data_start,
                                               self.index.data_end, self.index):
            if op == OP_MESSAGE:
                body = self._read_at(off + 9, total - 9)
                cid, _seq, log_time, _pub = MSG_HDR.unpack_from(body, 0)
                if wanted is None or cid in wanted:
                    out.append((log_time, off, cid, body[22:]))
        out.sort(key=lambda m: (m[0], m[1]))
        return out

    def _iter_chunks(self, wanted: Optional[set]) -> Iterator[RawMessage]:
        chunks = sorted(self.index.chunks, key=lambda c: (c.start, c.offset))
        heap: List[RawMessage] = []
        for i, ch in enumerate(chunks):
            # nothing in a later chunk is older than its start time
            while heap and heap[0][0] < ch.start:
                yield heapq.heappop(heap)
            msgs = self._chunk_messages(ch, wanted)
            next_start = chunks[i + 1].start if i + 1 < len(chunks) else None
            if not heap and (not msgs or next_start is None or msgs[-1][0] <= next_start):
                yield from msgs  # fast path: chunk does not interleave with the next
                continue
            for m in msgs:
                heapq.heappush(heap, m)
        while heap:
            yield heapq.heappop(heap)

    def iter_raw(self, wanted: Optional[set]) -> Iterator[RawMessage]:
        """(log_time, order_key, channel_id, data) of the channels ``wanted`` (None: all)
        in log-time order."""
        if wanted is not None and not wanted:
            return
        try:
            if self.index.loose_messages:
                loose = self._loose_messages(wanted)
                yield from heapq.merge(loose, self._iter_chunks(wanted))
            else:
                yield from self._iter_chunks(wanted)
        except (Corrupt, struct.error, UnicodeDecodeError, OSError, ValueError, EOFError) as exc:
            raise BagError(f"{self.path}: corrupt MCAP data: {one_line(exc)}") from None
