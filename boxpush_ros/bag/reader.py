"""Robust reader for rosbag2 MCAP bags (directory or bare ``.mcap``).

Two ways to read an MCAP file, chosen per file:

* **indexed** -- the file has a valid footer and summary (schemas, channels,
  statistics, chunk indexes): topics and counts come from the summary, chunks
  are read via their indexes.
* **recovery** -- no footer/summary (writer killed, disk full, ...) or a
  damaged summary: the data section is parsed as a plain record stream from
  the start; the scan stops cleanly at the first record that is cut off by
  end-of-file, so every chunk completely written before the crash is used.

Either way messages come out in log-time order (chunks ordered by their start
time, merged where their time ranges overlap, messages inside a chunk sorted
stably).  Anything that is not a readable bag raises :class:`BagError` with a
one-line message that names the path.

The MCAP parsing is done here (struct + zstandard/lz4), not by the ``mcap``
package, so that truncation and corruption can be told apart precisely and so
no library traceback leaks to callers.
"""

from __future__ import annotations

import heapq
import os
import re
import struct
import zlib
from typing import Any, Dict, Iterable, Iterator, List, NamedTuple, Optional, Tuple

from ..util import one_line
from .errors import BagError

__all__ = ["BagError", "BagMessage", "BagReader", "TopicInfo", "deserialize", "get_message_class"]

from .mcap_format import (CHUNK_HDR as _CHUNK_HDR, FOOTER as _FOOTER, MAX_OPCODE as _MAX_OPCODE,
                          MCAP_MAGIC, MSG_HDR as _MSG_HDR, OP_CHANNEL, OP_CHUNK, OP_CHUNK_INDEX,
                          OP_DATA_END, OP_FOOTER, OP_HEADER, OP_MESSAGE, OP_METADATA, OP_SCHEMA,
                          OP_STATISTICS, REC_HDR as _REC_HDR, U16 as _U16, U32 as _U32,
                          U64 as _U64)


class TopicInfo(NamedTuple):
    name: str
    type: str
    count: int


class BagMessage(NamedTuple):
    topic: str
    type_name: str
    data: bytes
    log_time_ns: int


class _Corrupt(Exception):
    """Internal: data inside the file is inconsistent (not a truncation)."""


# -- low-level parsing helpers ------------------------------------------------

def _str(buf, off: int) -> Tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + n
    if end > len(buf):
        raise _Corrupt("string runs past its record")
    return bytes(buf[off:end]).decode("utf-8"), end


def _bytes32(buf, off: int) -> Tuple[bytes, int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + n
    if end > len(buf):
        raise _Corrupt("byte array runs past its record")
    return bytes(buf[off:end]), end


def _str_map(buf, off: int) -> Tuple[Dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + n
    if end > len(buf):
        raise _Corrupt("map runs past its record")
    out: Dict[str, str] = {}
    while off < end:
        k, off = _str(buf, off)
        v, off = _str(buf, off)
        out[k] = v
    return out, end


def _decompress(compression: str, data, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(bytes(data))
    raise _Corrupt(f"unsupported chunk compression {compression!r}")


class _Chunk(NamedTuple):
    start: int      # message_start_time
    end: int        # message_end_time
    offset: int     # file offset of the chunk record (opcode byte)
    length: int     # total record length including the 9-byte record header


class _McapFile:
    """One MCAP file: schemas, channels, counts and a chunk list."""

    def __init__(self, path: str, validate_crc: bool = True):
        self.path = path
        self.validate_crc = validate_crc
        self.schemas: Dict[int, Tuple[str, str, bytes]] = {}   # id -> (name, encoding, data)
        self.channels: Dict[int, Tuple[str, int, str, Dict[str, str]]] = {}
        self.counts: Dict[int, int] = {}
        self.chunks: List[_Chunk] = []
        self.loose_messages: bool = False  # messages outside chunks exist
        self.indexed = False
        self.truncated = False
        self.truncated_at: Optional[int] = None
        self.profile = ""
        self.library = ""
        self.metadata_records: Dict[str, Dict[str, str]] = {}
        self.start_time: Optional[int] = None
        self.end_time: Optional[int] = None
        try:
            self.size = os.path.getsize(path)
        except OSError as exc:
            raise BagError(f"{path}: cannot open: {exc.strerror or exc}") from None
        try:
            self._f = open(path, "rb")
        except OSError as exc:
            raise BagError(f"{path}: cannot open: {exc.strerror or exc}") from None
        try:
            self._open()
        except BagError:
            self.close()
            raise
        except (_Corrupt, struct.error, UnicodeDecodeError, ValueError, OSError, EOFError,
                MemoryError, KeyError, RuntimeError) as exc:
            self.close()
            raise BagError(f"{path}: corrupt MCAP file: {one_line(exc)}") from None

    def close(self) -> None:
        f = getattr(self, "_f", None)
        if f is not None:
            f.close()
            self._f = None

    # -- opening ------------------------------------------------------------
    def _read_at(self, offset: int, n: int) -> bytes:
        self._f.seek(offset)
        return self._f.read(n)

    def _open(self) -> None:
        if self.size == 0:
            raise BagError(f"{self.path}: empty file (0 bytes), not an MCAP bag")
        head = self._read_at(0, 8)
        if head != MCAP_MAGIC:
            raise BagError(f"{self.path}: not an MCAP file (bad magic bytes)")
        hdr = self._read_at(8, 9)
        if len(hdr) < 9:
            raise BagError(f"{self.path}: MCAP file truncated inside its header")
        op, length = _REC_HDR.unpack(hdr)
        if op != OP_HEADER or 17 + length > self.size:
            raise BagError(f"{self.path}: MCAP file has no valid header record")
        body = self._read_at(17, length)
        self.profile, off = _str(body, 0)
        self.library, _ = _str(body, off)
        self.data_start = 17 + length
        if not self._try_summary():
            self._scan()

    def _try_summary(self) -> bool:
        """Use footer + summary if they are present and consistent."""
        if self.size < self.data_start + 37:
            return False
        tail = self._read_at(self.size - 37, 37)
        if tail[-8:] != MCAP_MAGIC:
            return False
        op, rlen, summary_start, _summary_offset_start, _crc = _FOOTER.unpack_from(tail, 0)
        if op != OP_FOOTER or rlen != 20 or summary_start == 0:
            return False
        if not self.data_start <= summary_start <= self.size - 37:
            return False
        try:
            summary = self._read_at(summary_start, self.size - 37 - summary_start)
            schemas: Dict[int, Tuple[str, str, bytes]] = {}
            channels: Dict[int, Tuple[str, int, str, Dict[str, str]]] = {}
            chunks: List[_Chunk] = []
            stats = None
            off = 0
            while off < len(summary):
                op, length = _REC_HDR.unpack_from(summary, off)
                body = memoryview(summary)[off + 9: off + 9 + length]
                if len(body) != length:
                    return False
                off += 9 + length
                if op == OP_SCHEMA:
                    sid, name, enc, data = self._parse_schema(body)
                    schemas[sid] = (name, enc, data)
                elif op == OP_CHANNEL:
                    cid, rec = self._parse_channel(body)
                    channels[cid] = rec
                elif op == OP_STATISTICS:
                    stats = self._parse_statistics(body)
                elif op == OP_CHUNK_INDEX:
                    s, e, c_off, c_len = struct.unpack_from("<QQQQ", body, 0)
                    if c_off < self.data_start or c_off + c_len > summary_start:
                        return False
                    chunks.append(_Chunk(s, e, c_off, c_len))
        except (_Corrupt, struct.error, UnicodeDecodeError):
            return False
        if stats is None:
            return False
        message_count, start, end, counts = stats
        if message_count and not chunks:
            return False  # unchunked file: a linear scan is needed anyway
        if sum(counts.values()) != message_count:
            return False
        self.schemas, self.channels, self.chunks, self.counts = schemas, channels, chunks, counts
        self.data_end = summary_start
        if message_count:
            self.start_time, self.end_time = start, end
        self.indexed = True
        # metadata records (e.g. rosbag2 serialized_metadata) are read lazily
        return True

    def _parse_schema(self, body) -> Tuple[int, str, str, bytes]:
        (sid,) = _U16.unpack_from(body, 0)
        name, off = _str(body, 2)
        enc, off = _str(body, off)
        data, _ = _bytes32(body, off)
        return sid, name, enc, data

    def _parse_channel(self, body) -> Tuple[int, Tuple[str, int, str, Dict[str, str]]]:
        cid, schema_id = struct.unpack_from("<HH", body, 0)
        topic, off = _str(body, 4)
        enc, off = _str(body, off)
        meta, _ = _str_map(body, off)
        return cid, (topic, schema_id, enc, meta)

    @staticmethod
    def _parse_statistics(body):
        message_count, = _U64.unpack_from(body, 0)
        # schema_count u16, channel_count u32, attachment u32, metadata u32, chunk u32
        start, end = struct.unpack_from("<QQ", body, 8 + 2 + 4 * 4)
        off = 8 + 2 + 16 + 16
        (n,) = _U32.unpack_from(body, off)
        off += 4
        counts: Dict[int, int] = {}
        stop = off + n
        if stop > len(body):
            raise _Corrupt("statistics map runs past its record")
        while off < stop:
            cid, cnt = struct.unpack_from("<HQ", body, off)
            counts[cid] = cnt
            off += 10
        return message_count, start, end, counts

    # -- linear scan (recovery) ---------------------------------------------
    def _records(self, start: int, stop: int) -> Iterator[Tuple[int, int, int]]:
        """Yield (opcode, offset, total_len) for complete records in [start, stop).
        Stops cleanly (marking truncation) at a record cut off by end-of-file."""
        f = self._f
        off = start
        while off < stop:
            f.seek(off)
            hdr = f.read(9)
            if len(hdr) < 9:
                self._mark_truncated(off)
                return
            op, length = _REC_HDR.unpack(hdr)
            if op == 0 or op > _MAX_OPCODE:
                if off + 9 + length > self.size or self._looks_like_tail(off):
                    self._mark_truncated(off)
                    return
                raise _Corrupt(f"invalid record opcode 0x{op:02x} at offset {off}")
            total = 9 + length
            if off + total > self.size:
                self._mark_truncated(off)
                return
            yield op, off, total
            if op in (OP_DATA_END, OP_FOOTER):
                return
            off += total

    def _looks_like_tail(self, off: int) -> bool:
        # zero-filled tail (e.g. file extended but never written): treat as truncation
        f = self._f
        f.seek(off)
        rest = f.read(min(self.size - off, 1 << 16))
        return rest.count(0) == len(rest) and off + len(rest) >= self.size

    def _mark_truncated(self, off: int) -> None:
        if off < self.size:
            self.truncated = True
            self.truncated_at = off
        elif not self.indexed:
            self.truncated = True  # no DataEnd/footer at all
            self.truncated_at = off

    def _scan(self) -> None:
        self.indexed = False
        self.data_end = self.size
        saw_end = False
        for op, off, total in self._records(self.data_start, self.size):
            if op == OP_CHUNK:
                body = self._read_at(off + 9, total - 9)
                s, e = struct.unpack_from("<QQ", body, 0)
                records = self._chunk_records(body, off)
                n_msgs = self._inner_scan(records, off)
                if n_msgs:
                    self.chunks.append(_Chunk(s, e, off, total))
            elif op in (OP_SCHEMA, OP_CHANNEL):
                body = self._read_at(off + 9, total - 9)
                self._inner_scan(bytes([op]) + _U64.pack(total - 9) + body, off)
            elif op == OP_MESSAGE:
                body = self._read_at(off + 9, total - 9)
                self.loose_messages = True
                self._inner_scan(bytes([op]) + _U64.pack(total - 9) + body, off)
            elif op == OP_METADATA:
                body = self._read_at(off + 9, total - 9)
                name, o = _str(body, 0)
                self.metadata_records[name], _ = _str_map(body, o)
            elif op in (OP_DATA_END, OP_FOOTER):
                saw_end = True
        if not saw_end and not self.truncated:
            self.truncated = True
            self.truncated_at = self.size

    def _chunk_records(self, body, off: int) -> bytes:
        s, e, usize, crc = _CHUNK_HDR.unpack_from(body, 0)
        compression, o = _str(body, _CHUNK_HDR.size)
        (clen,) = _U64.unpack_from(body, o)
        o += 8
        if o + clen > len(body):
            raise _Corrupt(f"chunk at offset {off} has records past its end")
        try:
            data = _decompress(compression, memoryview(body)[o:o + clen], usize)
        except _Corrupt:
            raise
        except Exception as exc:
            raise _Corrupt(f"chunk at offset {off} does not decompress ({one_line(exc)})") from None
        if len(data) != usize:
            raise _Corrupt(f"chunk at offset {off} has wrong uncompressed size")
        if self.validate_crc and crc and zlib.crc32(data) != crc:
            raise _Corrupt(f"chunk at offset {off} fails its CRC check")
        return data

    def _inner_scan(self, records, where: int) -> int:
        """Register schemas/channels, count messages, track times. Returns #messages."""
        mv = memoryview(records)
        n = len(mv)
        off = 0
        msgs = 0
        counts = self.counts
        while off < n:
            if off + 9 > n:
                raise _Corrupt(f"record header cut inside chunk at offset {where}")
            op, length = _REC_HDR.unpack_from(mv, off)
            body_start = off + 9
            body_end = body_start + length
            if body_end > n:
                raise _Corrupt(f"record runs past chunk end at offset {where}")
            if op == OP_MESSAGE:
                cid, _seq, log_time, _pub = _MSG_HDR.unpack_from(mv, body_start)
                counts[cid] = counts.get(cid, 0) + 1
                msgs += 1
                if self.start_time is None or log_time < self.start_time:
                    self.start_time = log_time
                if self.end_time is None or log_time > self.end_time:
                    self.end_time = log_time
            elif op == OP_SCHEMA:
                sid, name, enc, data = self._parse_schema(mv[body_start:body_end])
                self.schemas[sid] = (name, enc, data)
            elif op == OP_CHANNEL:
                cid, rec = self._parse_channel(mv[body_start:body_end])
                self.channels[cid] = rec
            off = body_end
        return msgs

    # -- message iteration ---------------------------------------------------
    def _chunk_messages(self, chunk: _Chunk, wanted: Optional[set]) -> List[Tuple[int, int, int, bytes]]:
        """(log_time, seq_in_file, channel_id, data) of one chunk, sorted by log time."""
        body = self._read_at(chunk.offset + 9, chunk.length - 9)
        if len(body) != chunk.length - 9:
            raise _Corrupt(f"chunk at offset {chunk.offset} is cut off")
        records = self._chunk_records(body, chunk.offset)
        out = []
        mv = memoryview(records)
        n = len(mv)
        off = 0
        base = chunk.offset << 20
        unpack_hdr = _REC_HDR.unpack_from
        unpack_msg = _MSG_HDR.unpack_from
        i = 0
        while off < n:
            op, length = unpack_hdr(mv, off)
            body_start = off + 9
            off = body_start + length
            if off > n:
                raise _Corrupt(f"record runs past chunk end at offset {chunk.offset}")
            if op == OP_MESSAGE:
                cid, _seq, log_time, _pub = unpack_msg(mv, body_start)
                if wanted is None or cid in wanted:
                    out.append((log_time, base + i, cid, records[body_start + 22:off]))
                i += 1
            elif op == OP_SCHEMA or op == OP_CHANNEL:
                # schemas/channels can appear inside chunks; register if new
                if op == OP_CHANNEL:
                    cid, rec = self._parse_channel(mv[body_start:off])
                    self.channels.setdefault(cid, rec)
                else:
                    sid, name, enc, data = self._parse_schema(mv[body_start:off])
                    self.schemas.setdefault(sid, (name, enc, data))
        if any(out[k][0] > out[k + 1][0] for k in range(len(out) - 1)):
            out.sort(key=lambda m: (m[0], m[1]))
        return out

    def _loose_messages(self, wanted: Optional[set]) -> List[Tuple[int, int, int, bytes]]:
        out = []
        for op, off, total in self._records(self.data_start, self.data_end):
            if op == OP_MESSAGE:
                body = self._read_at(off + 9, total - 9)
                cid, _seq, log_time, _pub = _MSG_HDR.unpack_from(body, 0)
                if wanted is None or cid in wanted:
                    out.append((log_time, off, cid, body[22:]))
        out.sort(key=lambda m: (m[0], m[1]))
        return out

    def _iter_chunks(self, wanted: Optional[set]) -> Iterator[Tuple[int, int, int, bytes]]:
        chunks = sorted(self.chunks, key=lambda c: (c.start, c.offset))
        heap: List[Tuple[int, int, int, bytes]] = []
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

    def iter_raw(self, wanted: Optional[set]) -> Iterator[Tuple[int, int, int, bytes]]:
        """Yield (log_time, order_key, channel_id, data) in log-time order."""
        if wanted is not None and not wanted:
            return
        try:
            if self.loose_messages:
                loose = self._loose_messages(wanted)
                yield from heapq.merge(loose, self._iter_chunks(wanted))
            else:
                yield from self._iter_chunks(wanted)
        except (_Corrupt, struct.error, UnicodeDecodeError, OSError, ValueError, EOFError) as exc:
            raise BagError(f"{self.path}: corrupt MCAP data: {one_line(exc)}") from None


_IDX_RE = re.compile(r"_(\d+)\.mcap$")


def _file_order(name: str):
    m = _IDX_RE.search(name)
    return (int(m.group(1)) if m else -1, name)


# -- public reader -------------------------------------------------------------

class BagReader:
    """Read a rosbag2 MCAP bag directory or a bare ``.mcap`` file.

    Attributes: ``path``, ``metadata`` (the ``rosbag2_bagfile_information``
    mapping from metadata.yaml, or ``None``), ``files`` (paths read),
    ``recovered`` (True if some file had no usable summary),
    ``truncated`` (True if some file ended in a cut-off record),
    ``warnings`` (list of one-line strings)."""

    def __init__(self, path: "os.PathLike[str] | str", *, validate_crc: bool = True):
        self.path = os.fspath(path)
        self.metadata: Optional[Dict[str, Any]] = None
        self.warnings: List[str] = []
        self._files: List[_McapFile] = []
        p = self.path
        if not os.path.exists(p):
            raise BagError(f"{p}: no such file or directory")
        if os.path.isdir(p):
            paths = self._bag_dir_files(p)
        elif os.path.isfile(p):
            if os.path.basename(p) == "metadata.yaml":
                self.path = p = os.path.dirname(os.path.abspath(p))
                paths = self._bag_dir_files(p)
            else:
                paths = [p]
        else:
            raise BagError(f"{p}: not a regular file or directory")
        try:
            for fp in paths:
                self._files.append(_McapFile(fp, validate_crc=validate_crc))
        except BagError:
            self.close()
            raise
        self.files = [f.path for f in self._files]
        self._build_topics()

    # -- discovery ------------------------------------------------------------
    def _bag_dir_files(self, d: str) -> List[str]:
        meta_path = os.path.join(d, "metadata.yaml")
        mcaps = sorted((n for n in os.listdir(d) if n.endswith(".mcap")), key=_file_order)
        if os.path.isfile(meta_path):
            try:
                import yaml

                with open(meta_path, "r", encoding="utf-8") as f:
                    doc = yaml.safe_load(f)
                info = doc["rosbag2_bagfile_information"]
                if not isinstance(info, dict):
                    raise TypeError("rosbag2_bagfile_information is not a mapping")
            except Exception as exc:  # unreadable metadata: fall back to the .mcap files
                if not mcaps:
                    raise BagError(f"{meta_path}: invalid rosbag2 metadata ({one_line(exc)}) "
                                   "and no .mcap file in the directory") from None
                self.warnings.append(f"{meta_path}: ignored invalid metadata ({one_line(exc)})")
            else:
                self.metadata = info
                storage = info.get("storage_identifier", "mcap")
                if storage != "mcap":
                    raise BagError(f"{d}: storage {storage!r} is not supported (only mcap)")
                if info.get("compression_mode") or info.get("compression_format"):
                    if str(info.get("compression_mode", "")).lower() not in ("", "none"):
                        raise BagError(f"{d}: rosbag2 file/message compression "
                                       f"({info.get('compression_format')!r}) is not supported")
                rel = info.get("relative_file_paths") or []
                listed = [os.path.join(d, os.path.basename(str(r))) for r in rel]
                missing = [x for x in listed if not os.path.isfile(x)]
                if missing:
                    raise BagError(f"{d}: file(s) listed in metadata.yaml missing: "
                                   + ", ".join(os.path.basename(x) for x in missing))
                if listed:
                    extra = [os.path.join(d, n) for n in mcaps
                             if os.path.join(d, n) not in listed]
                    if extra:
                        self.warnings.append(f"{d}: .mcap files not in metadata.yaml ignored: "
                                             + ", ".join(os.path.basename(x) for x in extra))
                    return listed
        if not mcaps:
            raise BagError(f"{d}: not a rosbag2 bag (no metadata.yaml and no .mcap file)")
        return [os.path.join(d, n) for n in mcaps]

    def _build_topics(self) -> None:
        topics: Dict[str, List[Any]] = {}
        self._chan_maps: List[Dict[int, Tuple[str, str]]] = []
        for f in self._files:
            cmap: Dict[int, Tuple[str, str]] = {}
            for cid, (topic, schema_id, _enc, _meta) in f.channels.items():
                schema = f.schemas.get(schema_id)
                type_name = schema[0] if schema else ""
                cmap[cid] = (topic, type_name)
                entry = topics.setdefault(topic, [type_name, 0])
                if not entry[0]:
                    entry[0] = type_name
                entry[1] += f.counts.get(cid, 0)
            self._chan_maps.append(cmap)
        self._topics = topics
        if any(not f.indexed for f in self._files):
            which = ", ".join(os.path.basename(f.path) for f in self._files if not f.indexed)
            self.warnings.append(f"{self.path}: no usable MCAP summary in {which}; "
                                 "recovered by scanning the data")
        for f in self._files:
            if f.truncated and f.truncated_at is not None and f.truncated_at < f.size:
                self.warnings.append(f"{f.path}: truncated record at offset {f.truncated_at} "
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
        return any(not f.indexed for f in self._files)

    @property
    def truncated(self) -> bool:
        return any(f.truncated for f in self._files)

    @property
    def start_time_ns(self) -> Optional[int]:
        ts = [f.start_time for f in self._files if f.start_time is not None]
        return min(ts) if ts else None

    @property
    def end_time_ns(self) -> Optional[int]:
        ts = [f.end_time for f in self._files if f.end_time is not None]
        return max(ts) if ts else None

    def message_definition(self, topic: str) -> Tuple[str, str]:
        """(schema encoding, schema text) stored for ``topic``."""
        for f in self._files:
            for _cid, (t, sid, _e, _m) in f.channels.items():
                if t == topic and sid in f.schemas:
                    _n, enc, data = f.schemas[sid]
                    return enc, data.decode("utf-8", "replace")
        raise KeyError(topic)

    # -- messages -----------------------------------------------------------------
    def messages(self, topics: Optional[Iterable[str]] = None, *,
                 start_ns: Optional[int] = None,
                 end_ns: Optional[int] = None) -> Iterator[BagMessage]:
        """Yield :class:`BagMessage` ``(topic, type_name, data, log_time_ns)`` in
        log-time order; ``topics`` filters by topic name, ``start_ns``/``end_ns``
        bound log time (inclusive / exclusive)."""
        want = None if topics is None else ({topics} if isinstance(topics, str) else set(topics))
        iters = []
        for f, cmap in zip(self._files, self._chan_maps):
            wanted = None if want is None else {c for c, (t, _ty) in cmap.items() if t in want}
            iters.append(f.iter_raw(wanted))
        stream = iters[0] if len(iters) == 1 else heapq.merge(*iters, key=lambda m: m[0])
        maps = self._chan_maps
        single = maps[0] if len(maps) == 1 else None
        for log_time, _k, cid, data in stream:
            if start_ns is not None and log_time < start_ns:
                continue
            if end_ns is not None and log_time >= end_ns:
                break
            if single is not None:
                info = single.get(cid)
            else:
                info = next((m[cid] for m in maps if cid in m), None)
            if info is None:
                # message on a channel never declared: unusable, skip it
                continue
            yield BagMessage(info[0], info[1], data, log_time)

    def __iter__(self) -> Iterator[BagMessage]:
        return self.messages()

    def close(self) -> None:
        for f in self._files:
            f.close()

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- deserialisation (rclpy, lazily) ---------------------------------------------

_MSG_CLASSES: Dict[str, Any] = {}


def get_message_class(type_name: str):
    """Message class for 'pkg/msg/Type' (or 'pkg/Type'), via
    ``rosidl_runtime_py.utilities.get_message`` when available, else by
    importing ``pkg.msg`` directly (what get_message does)."""
    cls = _MSG_CLASSES.get(type_name)
    if cls is not None:
        return cls
    from .schema import normalize_type_name, split_type_name

    full = normalize_type_name(type_name)
    try:
        from rosidl_runtime_py.utilities import get_message  # type: ignore

        cls = get_message(full)
    except ImportError:
        import importlib

        pkg, ns, name = split_type_name(full)
        try:
            cls = getattr(importlib.import_module(f"{pkg}.{ns}"), name)
        except (ImportError, AttributeError):
            raise ValueError(f"message type {type_name!r} is not available in Python") from None
    except (AttributeError, ModuleNotFoundError, ValueError):
        raise ValueError(f"message type {type_name!r} is not available in Python") from None
    _MSG_CLASSES[type_name] = cls
    return cls


def deserialize(type_name: str, cdr_bytes) -> Any:
    """CDR bytes -> rclpy message object (``rclpy.serialization.deserialize_message``)."""
    from rclpy.serialization import deserialize_message

    return deserialize_message(bytes(cdr_bytes), get_message_class(type_name))
