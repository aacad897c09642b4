"""The MCAP record layout (https://mcap.dev/spec), shared by the writer and the reader.

Magic bytes, opcodes, the fixed-size parts of the records as ``struct`` layouts, and the
parsers of the record bodies the reader needs (schema, channel, statistics, chunk).
A body that is inconsistent with its own lengths raises :class:`Corrupt`.
"""

from __future__ import annotations

import struct
import zlib
from typing import Dict, NamedTuple, Optional, Tuple

from ..util import one_line

MCAP_MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA, OP_DATA_END = 0x07, 0x08, 0x0B, 0x0C, 0x0F
OP_METADATA_INDEX = 0x0D
MAX_OPCODE = 0x0F

REC_HDR = struct.Struct("<BQ")           # opcode, record length
MSG_HDR = struct.Struct("<HIQQ")         # channel id, sequence, log time, publish time
U16 = struct.Struct("<H")
U32 = struct.Struct("<I")
U64 = struct.Struct("<Q")
CHUNK_HDR = struct.Struct("<QQQI")       # start, end, uncompressed size, uncompressed crc
FOOTER = struct.Struct("<BQQQI")         # opcode, length, summary_start, summary_offset_start, crc
FOOTER_AND_MAGIC = FOOTER.size + len(MCAP_MAGIC)   # 37 bytes at the end of a complete file


class Corrupt(Exception):
    """Data inside the file is inconsistent (not a truncation)."""


class Schema(NamedTuple):
    name: str          # the message type, e.g. std_msgs/msg/String
    encoding: str      # ros2msg
    data: bytes        # the message definition


class Channel(NamedTuple):
    topic: str
    schema_id: int
    message_encoding: str
    metadata: Dict[str, str]     # rosbag2: offered_qos_profiles, topic_type_hash


class ChunkRef(NamedTuple):
    """Where a chunk is: its time range and its record's place in the file."""
    start: int      # message_start_time
    end: int        # message_end_time
    offset: int     # file offset of the chunk record (opcode byte)
    length: int     # total record length including the 9-byte record header
    # channel id -> file offset of its MessageIndex record (from the summary's chunk
    # index); None when unknown (a recovered file)
    index_offsets: Optional[Dict[int, int]] = None
    index_length: int = 0     # bytes of the MessageIndex records after the chunk


def parse_chunk_index(body) -> ChunkRef:
    """A ChunkIndex record's body as a :class:`ChunkRef` (with its message index map)."""
    s, e, c_off, c_len = struct.unpack_from("<QQQQ", body, 0)
    (n,) = U32.unpack_from(body, 32)
    off, stop = 36, 36 + n
    if stop + 8 > len(body) or n % 10:
        raise Corrupt("chunk index map runs past its record")
    offsets = {}
    while off < stop:
        cid, where = struct.unpack_from("<HQ", body, off)
        offsets[cid] = where
        off += 10
    (index_length,) = U64.unpack_from(body, stop)
    return ChunkRef(s, e, c_off, c_len, offsets, index_length)


def read_bytes(buf, off: int, what: str = "byte array") -> Tuple[bytes, int]:
    """The u32-length-prefixed bytes at ``off`` and the offset after them."""
    (n,) = U32.unpack_from(buf, off)
    off += 4
    end = off + n
    if end > len(buf):
        raise Corrupt(f"{what} runs past its record")
    return bytes(buf[off:end]), end


def read_str(buf, off: int) -> Tuple[str, int]:
    data, end = read_bytes(buf, off, "string")
    return data.decode("utf-8"), end


def read_str_map(buf, off: int) -> Tuple[Dict[str, str], int]:
    (n,) = U32.unpack_from(buf, off)
    off += 4
    end = off + n
    if end > len(buf):
        raise Corrupt("map runs past its record")
    out: Dict[str, str] = {}
    while off < end:
        k, off = read_str(buf, off)
        v, off = read_str(buf, off)
        out[k] = v
    return out, end


def parse_schema(body) -> Tuple[int, Schema]:
    (sid,) = U16.unpack_from(body, 0)
    name, off = read_str(body, 2)
    enc, off = read_str(body, off)
    data, _ = read_bytes(body, off)
    return sid, Schema(name, enc, data)


def parse_channel(body) -> Tuple[int, Channel]:
    cid, schema_id = struct.unpack_from("<HH", body, 0)
    topic, off = read_str(body, 4)
    enc, off = read_str(body, off)
    meta, _ = read_str_map(body, off)
    return cid, Channel(topic, schema_id, enc, meta)


def parse_metadata(body) -> Tuple[str, Dict[str, str]]:
    name, off = read_str(body, 0)
    values, _ = read_str_map(body, off)
    return name, values


def parse_statistics(body):
    """(message_count, start_time, end_time, {channel id: count})."""
    message_count, = U64.unpack_from(body, 0)
    # schema_count u16, channel_count u32, attachment u32, metadata u32, chunk u32
    start, end = struct.unpack_from("<QQ", body, 8 + 2 + 4 * 4)
    off = 8 + 2 + 16 + 16
    (n,) = U32.unpack_from(body, off)
    off += 4
    counts: Dict[int, int] = {}
    stop = off + n
    if stop > len(body):
        raise Corrupt("statistics map runs past its record")
    while off < stop:
        cid, cnt = struct.unpack_from("<HQ", body, off)
        counts[cid] = cnt
        off += 10
    return message_count, start, end, counts


def _decompress(compression: str, data, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(bytes(data))
    raise Corrupt(f"unsupported chunk compression {compression!r}")


def chunk_records(body, off: int, validate_crc: bool = True) -> bytes:
    """The decompressed records of the chunk whose body (after the record header) is
    ``body``; ``off`` (the chunk's file offset) names it in errors."""
    _s, _e, usize, crc = CHUNK_HDR.unpack_from(body, 0)
    compression, o = read_str(body, CHUNK_HDR.size)
    (clen,) = U64.unpack_from(body, o)
    o += 8
    if o + clen > len(body):
        raise Corrupt(f"chunk at offset {off} has records past its end")
    try:
        data = _decompress(compression, memoryview(body)[o:o + clen], usize)
    except Corrupt:
        raise
    except Exception as exc:
        raise Corrupt(f"chunk at offset {off} does not decompress ({one_line(exc)})") from None
    if len(data) != usize:
        raise Corrupt(f"chunk at offset {off} has wrong uncompressed size")
    if validate_crc and crc and zlib.crc32(data) != crc:
        raise Corrupt(f"chunk at offset {off} fails its CRC check")
    return data
