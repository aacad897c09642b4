"""Recovery: the index of an MCAP file without a usable summary, from a linear scan.

A recorder killed before it closed its bag (SIGKILL, power loss, disk full) leaves an
MCAP file without footer and summary -- and no ``metadata.yaml``.  The data section is
then read as a plain record stream from the start; the scan stops cleanly at the first
record cut off by end-of-file, so every chunk written completely before the crash is
used.  A record that is inconsistent inside (not cut off) raises :class:`Corrupt`.
"""

from __future__ import annotations

import struct
from typing import BinaryIO, Iterator, Tuple

from .mcap_format import (MAX_OPCODE, MSG_HDR, OP_CHANNEL, OP_CHUNK, OP_DATA_END, OP_FOOTER,
                          OP_MESSAGE, OP_METADATA, OP_SCHEMA, REC_HDR, U64, ChunkRef, Corrupt,
                          chunk_records, parse_channel, parse_metadata, parse_schema)
from .mcap_index import FileIndex


def complete_records(f: BinaryIO, size: int, start: int, stop: int,
                     idx: FileIndex) -> Iterator[Tuple[int, int, int]]:
    """(opcode, offset, total length) of the complete records in [start, stop); at a
    record cut off by end-of-file it marks ``idx`` truncated and stops."""
    off = start
    while off < stop:
        f.seek(off)
        hdr = f.read(9)
        if len(hdr) < 9:
            _mark_truncated(idx, off)
            return
        op, length = REC_HDR.unpack(hdr)
        if op == 0 or op > MAX_OPCODE:
            if off + 9 + length > size or _zero_tail(f, size, off):
                _mark_truncated(idx, off)
                return
            raise Corrupt(f"invalid record opcode 0x{op:02x} at offset {off}")
        total = 9 + length
        if off + total > size:
            _mark_truncated(idx, off)
            return
        yield op, off, total
        if op in (OP_DATA_END, OP_FOOTER):
            return
        off += total


def _zero_tail(f: BinaryIO, size: int, off: int) -> bool:
    # zero-filled tail (e.g. file extended but never written): treat as truncation
    f.seek(off)
    rest = f.read(min(size - off, 1 << 16))
    return rest.count(0) == len(rest) and off + len(rest) >= size


def _mark_truncated(idx: FileIndex, off: int) -> None:
    idx.truncated = True
    idx.truncated_at = off


def scan(f: BinaryIO, size: int, data_start: int, validate_crc: bool = True) -> FileIndex:
    """The index of the file's data section, read record by record."""
    idx = FileIndex(data_end=size, indexed=False)
    saw_end = False

    def body(off, total):
        f.seek(off + 9)
        return f.read(total - 9)

    for op, off, total in complete_records(f, size, data_start, size, idx):
        if op == OP_CHUNK:
            b = body(off, total)
            s, e = struct.unpack_from("<QQ", b, 0)
            if register(idx, chunk_records(b, off, validate_crc), off):
                idx.chunks.append(ChunkRef(s, e, off, total))
        elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
            if op == OP_MESSAGE:
                idx.loose_messages = True
            register(idx, bytes([op]) + U64.pack(total - 9) + body(off, total), off)
        elif op == OP_METADATA:
            name, values = parse_metadata(body(off, total))
            idx.metadata[name] = values
        elif op in (OP_DATA_END, OP_FOOTER):
            saw_end = True
    if not saw_end and not idx.truncated:
        _mark_truncated(idx, size)    # no DataEnd/footer at all
    return idx


def register(idx: FileIndex, records, where: int) -> int:
    """Add the schemas, channels, message counts and times in ``records`` (a record
    stream) to ``idx``; return the number of messages."""
    mv = memoryview(records)
    n = len(mv)
    off = 0
    msgs = 0
    counts = idx.counts
    while off < n:
        if off + 9 > n:
            raise Corrupt(f"record header cut inside chunk at offset {where}")
        op, length = REC_HDR.unpack_from(mv, off)
        body_start = off + 9
        body_end = body_start + length
        if body_end > n:
            raise Corrupt(f"record runs past chunk end at offset {where}")
        if op == OP_MESSAGE:
            cid, _seq, log_time, _pub = MSG_HDR.unpack_from(mv, body_start)
            counts[cid] = counts.get(cid, 0) + 1
            msgs += 1
            if idx.start_time is None or log_time < idx.start_time:
                idx.start_time = log_time
            if idx.end_time is None or log_time > idx.end_time:
                idx.end_time = log_time
        elif op == OP_SCHEMA:
            sid, schema = parse_schema(mv[body_start:body_end])
            idx.schemas[sid] = schema
        elif op == OP_CHANNEL:
            cid, channel = parse_channel(mv[body_start:body_end])
            idx.channels[cid] = channel
        off = body_end
    return msgs
