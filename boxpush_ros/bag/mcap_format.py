"""The MCAP record layout both the writer and the reader use (https://mcap.dev/spec).

Magic bytes, opcodes and the fixed-size parts of the records, as ``struct`` layouts.
"""

from __future__ import annotations

import struct

MCAP_MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA, OP_DATA_END = 0x07, 0x08, 0x0B, 0x0C, 0x0F
MAX_OPCODE = 0x0F

REC_HDR = struct.Struct("<BQ")           # opcode, record length
MSG_HDR = struct.Struct("<HIQQ")         # channel id, sequence, log time, publish time
U16 = struct.Struct("<H")
U32 = struct.Struct("<I")
U64 = struct.Struct("<Q")
CHUNK_HDR = struct.Struct("<QQQI")       # start, end, uncompressed size, uncompressed crc
FOOTER = struct.Struct("<BQQQI")         # opcode, length, summary_start, summary_offset_start, crc
