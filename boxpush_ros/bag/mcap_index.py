"""What one MCAP file holds (schemas, channels, counts, chunks), from its summary.

:class:`FileIndex` is filled either here, from the footer and summary section of a
complete file (:func:`read_summary`), or by :mod:`.mcap_recovery` from a linear scan of
the data when the summary is missing or damaged.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import BinaryIO, Dict, List, Optional, Tuple

from .mcap_format import (FOOTER, FOOTER_AND_MAGIC, MCAP_MAGIC, OP_CHANNEL, OP_CHUNK_INDEX,
                          OP_FOOTER, OP_METADATA_INDEX, OP_SCHEMA, OP_STATISTICS, REC_HDR,
                          U64, Channel, Corrupt, Schema, parse_channel, parse_chunk_index, parse_schema,
                          parse_statistics, read_str)


@dataclass
class FileIndex:
    """Schemas, channels, per-channel message counts and the chunk list of one file."""
    data_end: int                                   # end of the data section
    indexed: bool                                   # from the summary (else recovered)
    schemas: Dict[int, Schema] = field(default_factory=dict)
    channels: Dict[int, Channel] = field(default_factory=dict)
    counts: Dict[int, int] = field(default_factory=dict)
    chunks: List[ChunkRef] = field(default_factory=list)
    loose_messages: bool = False                    # messages outside chunks exist
    truncated: bool = False                         # ends in a cut-off record (or no DataEnd)
    truncated_at: Optional[int] = None
    start_time: Optional[int] = None
    end_time: Optional[int] = None
    metadata: Dict[str, Dict[str, str]] = field(default_factory=dict)   # read by the scan
    metadata_offsets: Dict[str, Tuple[int, int]] = field(default_factory=dict)  # summary's index


def read_summary(f: BinaryIO, size: int, data_start: int) -> Optional[FileIndex]:
    """The index of a complete file from its footer and summary; None when they are
    missing or inconsistent (the caller then scans the data)."""
    if size < data_start + FOOTER_AND_MAGIC:
        return None
    f.seek(size - FOOTER_AND_MAGIC)
    tail = f.read(FOOTER_AND_MAGIC)
    if tail[-8:] != MCAP_MAGIC:
        return None
    op, rlen, summary_start, _summary_offset_start, _crc = FOOTER.unpack_from(tail, 0)
    if op != OP_FOOTER or rlen != 20 or summary_start == 0:
        return None
    if not data_start <= summary_start <= size - FOOTER_AND_MAGIC:
        return None
    idx = FileIndex(data_end=summary_start, indexed=True)
    stats = None
    try:
        f.seek(summary_start)
        summary = f.read(size - FOOTER_AND_MAGIC - summary_start)
        off = 0
        while off < len(summary):
            op, length = REC_HDR.unpack_from(summary, off)
            body = memoryview(summary)[off + 9: off + 9 + length]
            if len(body) != length:
                return None
            off += 9 + length
            if op == OP_SCHEMA:
                sid, schema = parse_schema(body)
                idx.schemas[sid] = schema
            elif op == OP_CHANNEL:
                cid, channel = parse_channel(body)
                idx.channels[cid] = channel
            elif op == OP_STATISTICS:
                stats = parse_statistics(body)
            elif op == OP_CHUNK_INDEX:
                ref = parse_chunk_index(body)
                if ref.offset < data_start or ref.offset + ref.length > summary_start:
                    return None
                idx.chunks.append(ref)
            elif op == OP_METADATA_INDEX:
                m_off, = U64.unpack_from(body, 0)
                m_len, = U64.unpack_from(body, 8)
                name, _ = read_str(body, 16)
                if data_start <= m_off and m_off + m_len <= summary_start:
                    idx.metadata_offsets[name] = (m_off, m_len)
    except (Corrupt, struct.error, UnicodeDecodeError):
        return None
    if stats is None:
        return None
    message_count, start, end, counts = stats
    if message_count and not idx.chunks:
        return None  # unchunked file: a linear scan is needed anyway
    if sum(counts.values()) != message_count:
        return None
    idx.counts = counts
    if message_count:
        idx.start_time, idx.end_time = start, end
    return idx
