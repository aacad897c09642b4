"""One MCAP file: opened from its summary or recovered by a scan, messages in log-time order.

Messages come out in log-time order: chunks ordered by their start time, merged where
their time ranges overlap, messages inside a chunk sorted stably.  Anything that is not
a readable MCAP file raises :class:`BagError` with one line naming the path.
"""

from __future__ import annotations

import heapq
import os
import struct
from concurrent.futures import ThreadPoolExecutor
from typing import Dict, Iterator, List, NamedTuple, Optional, Tuple

import numpy as np

from ..util import one_line
from .errors import BagError
from .mcap_format import (MCAP_MAGIC, MSG_HDR, OP_CHANNEL, OP_HEADER, OP_MESSAGE,
                          OP_MESSAGE_INDEX, OP_METADATA,
                          OP_SCHEMA, REC_HDR, ChunkRef, Corrupt, chunk_records, parse_channel,
                          parse_metadata, parse_schema, read_str)
from .mcap_index import FileIndex, read_summary
from .mcap_recovery import complete_records, scan

RawMessage = Tuple[int, int, int, bytes]    # (log time, order key, channel id, data)


class Block(NamedTuple):
    """Messages of one chunk, as arrays over its decompressed records ``buf``: message k
    is on channel ``cid[k]``, its record at ``rec[k]``, logged at ``time[k]``, its data
    ``buf[start[k]:start[k] + length[k]]``; in record order."""
    chunk_offset: int
    buf: bytes
    cid: np.ndarray
    rec: np.ndarray
    time: np.ndarray
    start: np.ndarray
    length: np.ndarray


def _message_index(raw: bytes, at: int, cid: int) -> Optional[np.ndarray]:
    """The (n, 2) (log time, record offset) entries of the MessageIndex record of channel
    ``cid`` at ``at`` in ``raw``, or None when it is not one."""
    if at < 0 or at + 15 > len(raw):
        return None
    op, length = REC_HDR.unpack_from(raw, at)
    rcid, nbytes = struct.unpack_from("<HI", raw, at + 9)
    if op != OP_MESSAGE_INDEX or rcid != cid or nbytes % 16 or 6 + nbytes > length \
            or at + 15 + nbytes > len(raw):
        return None
    return np.frombuffer(raw, dtype="<u8", count=nbytes // 8, offset=at + 15).reshape(-1, 2)


def _indexed_block(records: bytes, chunk_offset: int, parts) -> Optional[Block]:
    """The Block of the message index entries ``parts`` ([(cid, entries)]), each entry
    checked against the record it points at (a message record of that channel and time,
    inside the chunk); None when one is not."""
    u8 = np.frombuffer(records, dtype=np.uint8)
    n = len(u8)
    cid = np.concatenate([np.full(len(e), c, dtype=np.int64) for c, e in parts])
    time = np.concatenate([e[:, 0] for _c, e in parts]).astype(np.int64)
    rec = np.concatenate([e[:, 1] for _c, e in parts]).astype(np.int64)
    if not rec.size:
        return None
    if rec.min() < 0 or rec.max() + 31 > n:
        return None
    head = u8[rec[:, None] + np.arange(31)]        # opcode, length, channel, seq, log time
    length = np.ascontiguousarray(head[:, 1:9]).view("<u8").ravel().astype(np.int64)
    ok = (head[:, 0] == OP_MESSAGE) & (length >= 22) & (rec + 9 + length <= n) \
        & (np.ascontiguousarray(head[:, 9:11]).view("<u2").ravel() == cid) \
        & (np.ascontiguousarray(head[:, 15:23]).view("<u8").ravel().astype(np.int64) == time)
    if not ok.all():
        return None
    order = np.argsort(rec, kind="stable")
    rec = rec[order]
    return Block(chunk_offset, records, cid[order], rec, time[order], rec + 31,
                 length[order] - 22)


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
    def _walk(self, records, chunk: ChunkRef):
        """(channel ids, record offsets, log times, record body lengths) of the message
        records of one decompressed chunk, in record order; channels and schemas found
        inside the chunk are registered."""
        mv = memoryview(records)
        n = len(mv)
        off = 0
        unpack_hdr = REC_HDR.unpack_from
        unpack_msg = MSG_HDR.unpack_from
        cids, offs, times, lens = [], [], [], []
        while off < n:
            op, length = unpack_hdr(mv, off)
            body_start = off + 9
            end = body_start + length
            if end > n:
                raise Corrupt(f"record runs past chunk end at offset {chunk.offset}")
            if op == OP_MESSAGE:
                if length < 22:
                    raise Corrupt(f"message record too short in chunk at offset {chunk.offset}")
                cid, _seq, log_time, _pub = unpack_msg(mv, body_start)
                cids.append(cid)
                offs.append(off)
                times.append(log_time)
                lens.append(length)
            elif op == OP_CHANNEL:    # schemas/channels can appear inside chunks
                cid, channel = parse_channel(mv[body_start:end])
                self.index.channels.setdefault(cid, channel)
            elif op == OP_SCHEMA:
                sid, schema = parse_schema(mv[body_start:end])
                self.index.schemas.setdefault(sid, schema)
            off = end
        return cids, offs, times, lens

    def _chunk_messages(self, chunk: ChunkRef, wanted: Optional[set]) -> List[RawMessage]:
        """The messages of one chunk, sorted by log time."""
        records = self._chunk_records(chunk)
        base = chunk.offset << 32
        out = [(t, base + o, c, records[o + 31:o + 9 + n])
               for c, o, t, n in zip(*self._walk(records, chunk))
               if wanted is None or c in wanted]
        if any(out[k][0] > out[k + 1][0] for k in range(len(out) - 1)):
            out.sort(key=lambda m: (m[0], m[1]))
        return out

    def _chunk_records(self, chunk: ChunkRef, extra: int = 0):
        """The chunk's decompressed records (and the ``extra`` bytes after the chunk record,
        its message index records, if wanted: then a pair)."""
        want = chunk.length - 9 + extra
        raw = os.pread(self._f.fileno(), want, chunk.offset + 9)
        if len(raw) < chunk.length - 9:
            raise Corrupt(f"chunk at offset {chunk.offset} is cut off")
        records = chunk_records(memoryview(raw)[:chunk.length - 9], chunk.offset,
                                self.validate_crc)
        return (records, raw) if extra else records

    # -- bulk access: a chunk's messages as arrays -----------------------------------
    def _block(self, chunk: ChunkRef, wanted: set) -> Optional[Block]:
        """The messages of ``wanted`` channels in one chunk as a :class:`Block`, or None
        when the chunk holds none (its message index says so).  Found by the chunk's
        message index records when the summary has them (no pass over the records in
        Python), else by a walk over the records."""
        offsets = chunk.index_offsets
        indexed = bool(offsets) and chunk.index_length > 0
        if indexed and not any(c in offsets for c in wanted):
            return None
        if not indexed:
            return self._walked_block(self._chunk_records(chunk), chunk, wanted)
        records, raw = self._chunk_records(chunk, chunk.index_length)
        parts = []
        for cid in sorted(c for c in wanted if c in offsets):
            at = offsets[cid] - chunk.offset - 9
            entries = _message_index(raw, at, cid)
            if entries is None:
                return self._walked_block(records, chunk, wanted)
            parts.append((cid, entries))
        block = _indexed_block(records, chunk.offset, parts)
        return block if block is not None else self._walked_block(records, chunk, wanted)

    def _walked_block(self, records, chunk: ChunkRef, wanted: set) -> Optional[Block]:
        cids, offs, times, lens = (np.asarray(a, dtype=np.int64)
                                   for a in self._walk(records, chunk))
        keep = np.isin(cids, np.fromiter(wanted, dtype=np.int64, count=len(wanted)))
        if not keep.any():
            return None
        offs = offs[keep]
        return Block(chunk.offset, records, cids[keep], offs, times[keep], offs + 31,
                     lens[keep] - 22)

    def iter_blocks(self, wanted: set, prefetch: int = 3) -> Iterator[Block]:
        """Per chunk (in the order of their start times) that holds messages of the
        ``wanted`` channels: a :class:`Block` (its records and where each such message
        is).  Chunks are read, decompressed and checked ``prefetch`` ahead in worker
        threads (zstd and crc32 release the GIL).  Messages outside chunks are not
        covered: see ``index.loose_messages``."""
        chunks = sorted(self.index.chunks, key=lambda c: (c.start, c.offset))
        if not wanted or not chunks:
            return
        try:
            if prefetch < 1 or len(chunks) < 2:
                for ch in chunks:
                    b = self._block(ch, wanted)
                    if b is not None:
                        yield b
                return
            with ThreadPoolExecutor(max_workers=2) as pool:
                pending = [pool.submit(self._block, ch, wanted) for ch in chunks[:prefetch]]
                nxt = prefetch
                while pending:
                    b = pending.pop(0).result()
                    if nxt < len(chunks):
                        pending.append(pool.submit(self._block, chunks[nxt], wanted))
                        nxt += 1
                    if b is not None:
                        yield b
        except (Corrupt, struct.error, UnicodeDecodeError, OSError, ValueError, EOFError) as exc:
            raise BagError(f"{self.path}: corrupt MCAP data: {one_line(exc)}") from None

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
