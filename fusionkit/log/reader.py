"""Reading a stage log back: every channel as a Chunk, the metadata, and what a damaged file still holds.

The reader walks the file's records itself (the ``mcap`` package's readers cost microseconds a
message): a run of messages of one channel and one size, as the writer lays them out, is cut from the
decompressed chunk as one numpy view. Both encodings fusionkit has written are read: ``ros2msg``/``cdr``
(since the stage log 2 format) and the JSON messages of the first format.

Integrity: every chunk's CRC is checked after decompression, and the data section's and summary's
CRCs where the writer gave them. A damaged chunk is named (number, byte offset, time span) in a
:class:`CorruptLogError` that also says what is still readable; ``on_corrupt="skip"`` reads the rest.
A file cut short (a killed run) is read up to its last complete record (``truncated``). A file that is
not MCAP at all, or is empty, is called that (:class:`NotAnMcapError`).

The file is read by offset (``os.pread``), never mapped: mapped pages that were read count in the
process's resident memory as long as the mapping lives. :func:`read_log` reads
every chunk; :class:`ChunkWalker` reads one chunk at a time in log-time order (the ``mcap`` replay
source), so its memory does not grow with the log.
"""

from __future__ import annotations

import json
import math
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from ..errors import FusionkitError
from ..records import Chunk, RecordType
from . import encoding
from .writer import MAGIC, META_LOG, META_RUN, META_SUMMARY

_U64 = struct.Struct("<Q")
_HEAD = struct.Struct("<BQ")


class LogReadError(FusionkitError):
    """A log that cannot be read as asked: missing, a folder, not MCAP, damaged."""


class NotAnMcapError(LogReadError):
    """The file is empty or is not an MCAP file at all."""


class CorruptLogError(LogReadError):
    """A chunk (or the data section, or the summary) fails its CRC; the message says what is still readable."""

    def __init__(self, message: str, contents: LogContents) -> None:
        super().__init__(message)
        self.contents = contents


@dataclass
class ChannelInfo:
    """A channel as the log holds it, whatever its encoding (also Foxglove's and foreign channels)."""

    topic: str
    schema: str
    encoding: str
    count: int = 0
    first_log_time: int | None = None
    last_log_time: int | None = None
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass
class Damage:
    """A part of the file that failed its check: what, where, and the time span it covered."""

    what: str
    offset: int
    detail: str
    start_ns: int | None = None
    end_ns: int | None = None

    def text(self, origin_ns: int) -> str:
        span = ""
        if self.start_ns is not None and self.end_ns:
            span = f", t = {(self.start_ns - origin_ns) / 1e9:.3f} .. {(self.end_ns - origin_ns) / 1e9:.3f} s"
        return f"{self.what} at byte {self.offset}{span}: {self.detail}"


@dataclass
class LogContents:
    streams: dict[str, Chunk]
    metadata: dict[str, dict[str, Any]]
    truncated: bool = False
    record_types: dict[str, RecordType] = field(default_factory=dict)
    channels: dict[str, ChannelInfo] = field(default_factory=dict)
    damage: list[Damage] = field(default_factory=list)
    log_times: dict[str, np.ndarray] = field(default_factory=dict)  # ns since 1970, per fusionkit stream
    chunks_read: int = 0
    truncated_at: int | None = None

    @property
    def origin_ns(self) -> int:
        """Log time of t = 0 s (0 for logs of the first format, whose log time was t itself)."""
        origin = (self.metadata.get(META_LOG) or {}).get("time_origin") or {}
        return int(origin.get("unix_ns", 0)) if isinstance(origin, dict) else 0

    @property
    def status(self) -> str:
        """ "ok", "failed", "interrupted" from the run's summary, or "unfinished" when the log has none."""
        summary = self.metadata.get(META_SUMMARY)
        return str(summary.get("status", "ok")) if summary else "unfinished"


# ---------------------------------------------------------------------------------------- parsing


class _Cursor:
    __slots__ = ("b", "p")

    def __init__(self, b, p: int = 0) -> None:
        self.b, self.p = b, p

    def u16(self) -> int:
        v = int.from_bytes(self.b[self.p : self.p + 2], "little")
        self.p += 2
        return v

    def u32(self) -> int:
        v = int.from_bytes(self.b[self.p : self.p + 4], "little")
        self.p += 4
        return v

    def u64(self) -> int:
        v = int.from_bytes(self.b[self.p : self.p + 8], "little")
        self.p += 8
        return v

    def raw(self, n: int) -> bytes:
        if self.p + n > len(self.b):
            raise ValueError("a field runs past the end of its record")
        v = bytes(self.b[self.p : self.p + n])
        self.p += n
        return v

    def str(self) -> str:
        try:
            return self.raw(self.u32()).decode()
        except UnicodeDecodeError as exc:
            raise ValueError(
                f"a string field is not UTF-8 text (a cut or invalid byte sequence at its byte {exc.start})"
            ) from None

    def map(self) -> dict[str, str]:
        end = self.p + self.u32()
        out = {}
        while self.p < end:
            k = self.str()
            out[k] = self.str()
        return out


class _Channels:
    """What the walk collects: schemas, channels, and per channel the message payloads and log times."""

    def __init__(self, wanted: set[str] | None) -> None:
        self.wanted = wanted
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.info: dict[int, ChannelInfo] = {}
        self.keep: dict[int, bool] = {}
        self.payloads: dict[int, list] = {}
        self.stamps: dict[int, list[np.ndarray]] = {}
        self.decoders: dict[int, encoding.ChannelDecoder | None] = {}
        # where each collected block lies: (chunk number << 24) + its place among the chunk's blocks (log order)
        self.positions: dict[int, list[int]] = {}
        self.chunk_no = 0
        self.block_no = 0
        self.port_topics: dict[int, list[str]] = {}  # a node message's port topics (stage log 4)
        self.version = 3  # the log's format (log_version), set once its metadata is read
        self.collect = True  # False: only the schemas, channels and counts (a first look for the channels)
        self.strict = True  # False: messages on a channel not declared (yet) are passed over

    def schema(self, body) -> None:
        c = _Cursor(body)
        sid = c.u16()
        name, enc = c.str(), c.str()
        self.schemas[sid] = (name, enc, c.raw(c.u32()))

    def channel(self, body) -> None:
        c = _Cursor(body)
        cid, sid = c.u16(), c.u16()
        topic, enc = c.str(), c.str()
        meta = c.map()
        if cid in self.info:
            return
        sname = self.schemas.get(sid, ("", "", b""))[0]
        self.info[cid] = ChannelInfo(topic, sname, enc, metadata=meta)
        ports = encoding.node_ports_from_metadata(meta) if "ports" in meta else None
        self.port_topics[cid] = [t for t, _ in ports] if ports else []
        names = [topic, *self.port_topics[cid]]
        self.keep[cid] = self.wanted is None or any(t in self.wanted for t in names)
        self.payloads[cid] = []
        self.stamps[cid] = []
        self.positions[cid] = []

    def topics(self) -> set[str]:
        """Every channel's topic and every node message's port topics."""
        out = {i.topic for i in self.info.values()}
        for names in self.port_topics.values():
            out.update(names)
        return out

    def messages(self, cid: int, block: np.ndarray, size: int) -> None:
        """``block``: (k, size) uint8 rows, each a whole Message record of channel ``cid``."""
        info = self.info.get(cid)
        if info is None:
            if not self.strict:
                return
            raise ValueError(f"a message on channel {cid}, which no Channel record declared before it")
        k = len(block)
        stamps = np.ascontiguousarray(block[:, 15:23]).view("<u8").reshape(k)
        if info.first_log_time is None:
            info.first_log_time = int(stamps[0])
        info.last_log_time = int(stamps[-1])
        info.count += k
        # only the chosen channels' stamps are kept: 8 bytes a message of every channel grew with the log
        if self.keep[cid] and self.collect:
            self.stamps[cid].append(stamps)
            self.payloads[cid].append(block[:, 31:size])
            self.positions[cid].append((self.chunk_no << 24) + self.block_no)
            self.block_no += 1


def _run_length(u: np.ndarray, p: int, size: int, end: int) -> int:
    """How many Message records of the same size and channel follow from ``p`` back to back (at least 1)."""
    limit = (end - p) // size
    if limit <= 1:
        return 1
    head = u[p : p + 11]
    k, step = 1, 16
    while k < limit:
        m = min(limit, k + step)
        rows = u[p + k * size : p + m * size].reshape(m - k, size)[:, :11]
        bad = np.flatnonzero((rows != head).any(axis=1))
        if bad.size:
            return k + int(bad[0])
        k, step = m, step * 4
    return k


def _walk_records(u: np.ndarray, start: int, end: int, sink: _Channels, on_other) -> None:
    """The records in ``u[start:end]`` (a decompressed chunk's records, or an unchunked data section)."""
    p = start
    buf = memoryview(u)
    while p < end:
        if p + 9 > end:
            raise ValueError(f"a record header is cut at byte {p}")
        op, length = _HEAD.unpack_from(buf, p)
        body_end = p + 9 + length
        if body_end > end:
            raise ValueError(f"a record (opcode 0x{op:02x}) of {length} bytes runs past the end at byte {p}")
        if op == 0x05:
            size = 9 + length
            k = _run_length(u, p, size, end)
            cid = int.from_bytes(buf[p + 9 : p + 11], "little")
            sink.messages(cid, u[p : p + k * size].reshape(k, size), size)
            p += k * size
            continue
        if op == 0x03:
            sink.schema(buf[p + 9 : body_end])
        elif op == 0x04:
            sink.channel(buf[p + 9 : body_end])
        else:
            on_other(op, p, buf[p + 9 : body_end])
        p = body_end


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unknown compression {compression!r}")


def _describe_start(head: bytes) -> str:
    text = head[:16]
    if text.lstrip().startswith((b"{", b"[")):
        return "it starts like JSON"
    if head.startswith(b"\x89HDF"):
        return "it is an HDF5 file"
    if head.startswith(b"ULog"):
        return "it is a PX4 ULog"
    if head.startswith(b"PK"):
        return "it is a zip archive (an FMU?)"
    if head.startswith(b"#ROSBAG"):
        return "it is a ROS 1 bag"
    try:
        shown = text.decode("utf-8")
    except UnicodeDecodeError:
        shown = None
    if shown is not None and all(ch.isprintable() or ch in "\t\r\n" for ch in shown):
        return f"it starts with the text {shown!r}"
    return f"it starts with the bytes {text.hex(' ')}"


def _open(path: str | Path):
    p = Path(path)
    if not p.exists():
        raise LogReadError(f"{p}: no such file; give the path of a run log (.mcap)")
    if p.is_dir():
        hint = sorted(p.glob("*.mcap"))[:3]
        raise LogReadError(
            f"{p} is a folder, not a log" + (f"; logs in it: {', '.join(h.name for h in hint)}" if hint else "")
        )
    try:
        fh = open(p, "rb")
    except OSError as exc:
        raise LogReadError(f"{p}: cannot be read: {exc.strerror or exc}") from None
    return fh


class _File:
    """A log read by offset: what is read is a copy the caller drops, so memory holds only what is in use."""

    __slots__ = ("fh", "fd", "size")

    def __init__(self, fh, size: int) -> None:
        self.fh, self.fd, self.size = fh, fh.fileno(), size

    def read(self, offset: int, n: int) -> bytes:
        return os.pread(self.fd, max(0, min(n, self.size - offset)), offset)

    def crc(self, start: int, end: int, step: int = 1 << 20) -> int:
        crc = 0
        for a in range(start, end, step):
            crc = zlib.crc32(self.read(a, min(step, end - a)), crc)
        return crc


def _open_mcap(path: str | Path) -> _File:
    """The log opened for reading, after the checks that it is one (not empty, the MCAP magic)."""
    fh = _open(path)
    try:
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            raise NotAnMcapError(
                f"{path} is empty (0 bytes): not an MCAP log. A fusionkit run writes its "
                "header and metadata first, so even a run killed at once leaves more than this"
            )
        head = fh.read(16)
        if head[: len(MAGIC)] != MAGIC:
            raise NotAnMcapError(
                f"{path} is not an MCAP file: {_describe_start(head)} (an MCAP file "
                "starts with the bytes 89 4d 43 41 50 30 0d 0a)"
            )
    except BaseException:
        fh.close()
        raise
    return _File(fh, size)


def _scan(path: str | Path, wanted: set[str] | None, decode_chunks: bool) -> tuple[_Channels, LogContents]:
    meta: dict[str, dict[str, Any]] = {}
    contents = LogContents({}, meta)
    sink = _Channels(wanted)
    f = _open_mcap(path)
    with f.fh:
        _scan_data(f, sink, contents, decode_chunks, str(path))
    return sink, contents


@dataclass(frozen=True)
class _ChunkRef:
    """Where a chunk record lies (``offset`` .. ``end``), its number in the file (from 1) and its log-time span."""

    offset: int
    end: int
    number: int
    start_ns: int
    end_ns: int


def _footer(f: _File) -> tuple[int, int] | None:
    """``(summary_start, summary_crc)`` when the file ends in a footer and the closing magic, else None."""
    size = f.size
    n = len(MAGIC) + 9 + 20
    if size < len(MAGIC) + n:
        return None
    tail = f.read(size - n, n)
    if tail[-len(MAGIC) :] != MAGIC:
        return None
    op, length = _HEAD.unpack_from(tail, 0)
    if (op, length) != (0x02, 20):
        return None
    summary_start, _, crc = struct.unpack_from("<QQI", tail, 9)
    return summary_start, crc


def _summary_channels(summary: bytes, sink: _Channels) -> None:
    """The schemas and channels the summary repeats, so a damaged first chunk does not hide every channel."""
    p = 0
    end = len(summary)
    try:
        while p + 9 <= end:
            op, length = _HEAD.unpack_from(summary, p)
            body_end = p + 9 + length
            if body_end > end:
                return
            if op == 0x03:
                sink.schema(summary[p + 9 : body_end])
            elif op == 0x04:
                sink.channel(summary[p + 9 : body_end])
            p = body_end
    except (ValueError, UnicodeDecodeError, struct.error):
        return  # a damaged summary: the chunks' own records are used


def _scan_data(
    f: _File,
    sink: _Channels,
    contents: LogContents,
    decode: bool,
    path: str,
    chunks: list[_ChunkRef] | None = None,
) -> None:
    """The file's top-level records in file order: metadata, schemas and channels, messages outside chunks,
    and each chunk, read at once (``decode``) or listed in ``chunks`` for reading later."""
    size = f.size
    meta = contents.metadata
    footer = _footer(f)
    summary = b""
    if footer is not None and len(MAGIC) <= footer[0] < size:
        summary = f.read(footer[0], size - footer[0] - len(MAGIC) - 4)  # up to the footer's CRC
        _summary_channels(summary[: max(0, len(summary) - 25)], sink)  # without the footer
    p = len(MAGIC)
    chunk_no = 0
    data_end = False

    def other(op: int, pos: int, body) -> None:
        nonlocal data_end
        if op == 0x0C:
            c = _Cursor(body)
            name = c.str()
            meta[name] = {k: _maybe_json(v) for k, v in c.map().items()}
            sink.version = log_version(meta)
        elif op == 0x0F:  # data end: the CRC of every byte before it
            expect = int.from_bytes(body[:4], "little")
            # a damaged chunk fails this CRC too: it is named already
            known = any(d.what.startswith("chunk ") for d in contents.damage)
            if expect and not known and f.crc(0, pos) != expect:
                contents.damage.append(
                    Damage(
                        "the data section",
                        0,
                        "its CRC does not match (a metadata, schema or channel record outside the chunks is damaged)",
                    )
                )
            data_end = True

    while p < size and not data_end:
        if p + 9 > size:
            contents.truncated_at = p
            break
        op, length = _HEAD.unpack(f.read(p, 9))
        end = p + 9 + length
        if end > size:
            if footer is not None:  # a whole file: the length field itself is damaged
                contents.damage.append(
                    Damage(
                        f"a record (opcode 0x{op:02x})",
                        p,
                        "its length field points past the end of the file; the rest of the file cannot be walked",
                    )
                )
            else:
                contents.truncated_at = p
            break
        if op == 0x06:
            chunk_no += 1
            if decode:
                _read_chunk(f.read(p, end - p), p, chunk_no, sink, contents, other)
            elif chunks is not None:
                t0, t1 = struct.unpack_from("<QQ", f.read(p + 9, 16)) if length >= 16 else (0, 0)
                chunks.append(_ChunkRef(p, end, chunk_no, t0, t1))
        elif op in (0x03, 0x04, 0x05):
            try:
                _walk_records(np.frombuffer(f.read(p, end - p), np.uint8), 0, end - p, sink, other)
            except ValueError as exc:
                contents.damage.append(Damage(f"a record (opcode 0x{op:02x})", p, str(exc)))
        elif op in (0x0C, 0x0F):
            try:
                other(op, p, f.read(p + 9, length))
            except ValueError as exc:  # no CRC of its own: the data end's CRC names it too
                contents.damage.append(Damage(f"a metadata record (opcode 0x{op:02x})", p, str(exc)))
        p = end
    if footer is not None and data_end:
        start, crc = footer
        if crc and start and zlib.crc32(summary) != crc:
            contents.damage.append(
                Damage("the summary section (indexes)", start, "its CRC does not match; the data was read without it")
            )
    contents.truncated = not (footer is not None and data_end)
    contents.chunks_read = chunk_no


def _read_chunk(rec: bytes, p: int, chunk_no: int, sink: _Channels, contents: LogContents, other) -> None:
    """The records of one chunk (``rec``: the whole Chunk record, found at byte ``p`` of the file) into ``sink``."""
    c = _Cursor(rec, 9)
    end = len(rec)
    t0, t1, usize, crc = c.u64(), c.u64(), c.u64(), c.u32()
    try:
        compression = c.str()
        n = c.u64()
        if c.p + n > end:
            raise ValueError("its records field runs past the chunk's end")
        data = _decompress(compression, bytes(rec[c.p : c.p + n]), usize)
    except Exception as exc:  # zstd/lz4 raise their own types on damaged frames
        contents.damage.append(Damage(f"chunk {chunk_no}", p, f"cannot be decompressed ({exc})", t0, t1))
        return
    if len(data) != usize:
        contents.damage.append(
            Damage(f"chunk {chunk_no}", p, f"holds {len(data)} bytes, its header says {usize}", t0, t1)
        )
        return
    if crc and zlib.crc32(data) != crc:
        contents.damage.append(Damage(f"chunk {chunk_no}", p, "its CRC does not match (the data is damaged)", t0, t1))
        return
    d = np.frombuffer(data, np.uint8)
    sink.chunk_no, sink.block_no = chunk_no, 0
    try:
        _walk_records(d, 0, len(d), sink, other)
    except ValueError as exc:
        contents.damage.append(Damage(f"chunk {chunk_no}", p, str(exc), t0, t1))


def _maybe_json(v: str) -> Any:
    try:
        return json.loads(v)
    except (json.JSONDecodeError, TypeError):
        return v


# ---------------------------------------------------------------------------------------- decoding


def log_version(metadata: dict[str, dict[str, Any]]) -> int:
    """The stage log format of a log's metadata: its ``fusionkit.log`` record's ``version`` (from format 4 on),
    else the number its ``format`` text begins with (formats 2 and 3), else 1 (the JSON logs, which had no
    such record). The readers dispatch on it: node messages (``/<node>``, whose channel metadata names their
    ports) exist from format 4 on."""
    log = metadata.get(META_LOG)
    if not isinstance(log, dict):
        return 1
    v = log.get("version")
    if isinstance(v, int) and not isinstance(v, bool) and v > 0:
        return v
    text = log.get("format")
    if isinstance(text, str) and text.startswith("fusionkit stage log "):
        word = text[len("fusionkit stage log ") :].split(":")[0].strip()
        if word.isdigit():
            return int(word)
    return 3


def _decoder_of(sink: _Channels, cid: int) -> encoding.ChannelDecoder | None:
    """Channel ``cid``'s decoder (kept: the chunk walker decodes a channel once per chunk), None for a
    channel that is not a fusionkit record stream (Foxglove transforms, foreign types)."""
    if cid not in sink.decoders:
        info = sink.info[cid]
        _, enc, data = next((s for sid, s in sink.schemas.items() if s[0] == info.schema), ("", "", b""))
        sink.decoders[cid] = encoding.channel_decoder(
            info.encoding, info.schema, enc, data, info.metadata, version=sink.version
        )
    return sink.decoders[cid]


def _decode_channel(
    sink: _Channels, cid: int
) -> list[tuple[str, RecordType, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """``(topic, record type, t, values, log times, positions)`` per stream of the messages of channel ``cid``
    collected so far (taken out of ``sink``), in log order: one stream, or a node message's ports (stage log 4)
    each; none for a channel that is not chosen or not of fusionkit record types. ``positions``: each
    record's place in the log (see _Channels.positions), by which streams on several channels merge."""
    info = sink.info[cid]
    if not sink.keep[cid]:
        return []
    decoder = _decoder_of(sink, cid)
    if decoder is None:
        return []
    blocks, sink.payloads[cid] = sink.payloads[cid], []
    stamp_blocks, sink.stamps[cid] = sink.stamps[cid], []
    pos_blocks, sink.positions[cid] = sink.positions[cid], []
    try:
        t, values = decoder.decode(blocks, info.topic)
    except ValueError as exc:
        raise LogReadError(str(exc)) from None
    stamps = np.concatenate(stamp_blocks) if stamp_blocks else np.empty(0, np.uint64)
    if pos_blocks and len(pos_blocks) == len(blocks):
        positions = np.repeat(np.array(pos_blocks, np.int64), [len(b) for b in blocks])
    else:  # (blocks collected without positions: none are)
        positions = np.zeros(len(t), np.int64)
    if decoder.ports is None:
        return [(info.topic, decoder.rtype, t, values, stamps, positions)]
    wanted = sink.wanted
    return [
        (topic, rt, t, np.ascontiguousarray(values[:, a:b]), stamps, positions)
        for topic, rt, a, b in decoder.ports
        if wanted is None or topic in wanted
    ]


def _in_order(t: np.ndarray, values: np.ndarray, stamps: np.ndarray, positions: np.ndarray):
    """A stream's records in ``t`` order, ties in log order (chunks may hold a channel's records in any order
    among themselves, and a node message's port also on its own channel; streams run forward in time)."""
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        order = np.lexsort((positions, t))
        t, values, stamps, positions = t[order], values[order], stamps[order], positions[order]
    return t, values, stamps, positions


def _merge(parts: list) -> tuple:
    """``(t, values, log times, positions)`` of one stream from its parts (one channel's, or several): in
    ``t`` order, ties in log order (:func:`_in_order`; the blocks' positions are unique across channels)."""
    t, values, stamps, positions = parts[0] if len(parts) == 1 else (np.concatenate(col) for col in zip(*parts))
    return _in_order(t, values, stamps, positions)


def _port_info(topic: str, rtype: RecordType, node: ChannelInfo) -> ChannelInfo:
    """The channel info of a port that a node message carries (stage log 4): its counts are the node's."""
    meta = encoding.record_type_metadata(rtype) | {"node_message": node.topic}
    return ChannelInfo(topic, node.schema, node.encoding, node.count, node.first_log_time, node.last_log_time, meta)


def _add_info(channels: dict[str, ChannelInfo], info: ChannelInfo) -> None:
    """``info`` into ``channels`` by topic; a port on two channels (its node's and its own) adds their counts."""
    have = channels.get(info.topic)
    if have is None:
        channels[info.topic] = info
        return
    firsts = [x for x in (have.first_log_time, info.first_log_time) if x is not None]
    lasts = [x for x in (have.last_log_time, info.last_log_time) if x is not None]
    channels[info.topic] = ChannelInfo(
        info.topic,
        have.schema,
        have.encoding,
        have.count + info.count,
        min(firsts) if firsts else None,
        max(lasts) if lasts else None,
        {**info.metadata, **have.metadata},
    )


def _channel_infos(sink: _Channels) -> dict[str, ChannelInfo]:
    """Per topic the channel info the log's readers show: each channel's, but a node message's as one per port."""
    out: dict[str, ChannelInfo] = {}
    for cid, info in sink.info.items():
        decoder = _decoder_of(sink, cid) if sink.port_topics.get(cid) else None
        if decoder is not None and decoder.ports is not None:
            for topic, rt, _, _ in decoder.ports:
                _add_info(out, _port_info(topic, rt, info))
        else:
            _add_info(out, info)
    return out


def _decode(sink: _Channels, contents: LogContents) -> None:
    contents.channels.update(_channel_infos(sink))
    streams: dict[str, list] = {}
    types: dict[str, RecordType] = {}
    for cid in sink.info:
        for topic, rtype, t, values, stamps, positions in _decode_channel(sink, cid):
            if topic in types and types[topic].columns != rtype.columns:
                raise LogReadError(
                    f"stream {topic}: records of type {rtype.name!r} on one channel and {types[topic].name!r} on "
                    "another; the log is not a fusionkit stage log"
                )
            types.setdefault(topic, rtype)
            streams.setdefault(topic, []).append((t, values, stamps, positions))
    for topic, parts in streams.items():
        t, values, stamps, _ = _merge(parts)
        contents.streams[topic] = Chunk(types[topic], t, values)
        contents.record_types[topic] = types[topic]
        contents.log_times[topic] = stamps


# ---------------------------------------------------------------------------------------- public


def read_log(path: str | Path, topics: Iterable[str] | None = None, on_corrupt: str = "raise") -> LogContents:
    """Every fusionkit channel (or the chosen ``topics``) of a log as Chunks, its metadata and channels.

    ``on_corrupt``: "raise" (a :class:`CorruptLogError` naming each damaged part and what is still
    readable) or "skip" (the readable rest, the damage listed in ``damage``). A file cut short by a
    crash is read up to its last complete record and has ``truncated = True``.
    """
    if on_corrupt not in ("raise", "skip"):
        raise ValueError(f"on_corrupt={on_corrupt!r}: 'raise' or 'skip'")
    sink, contents = _scan(path, set(topics) if topics is not None else None, decode_chunks=True)
    _decode(sink, contents)
    if contents.damage and on_corrupt == "raise":
        raise CorruptLogError(corruption_message(path, contents), contents)
    return contents


class ChunkWalker:
    """The chosen channels of a log, read one chunk at a time in log-time order (the ``mcap`` replay source).

    At construction the file's top-level records are walked (only the headers of chunks are read): the
    metadata, the chunks' byte ranges and log-time spans, and the channels (the summary repeats them; a
    log cut short without one has its chunks read ahead until every chosen channel is found, nothing
    kept). :meth:`batches` then reads the chunks in the order of their first log time: after each, every
    record of a chosen channel whose log time comes before the next chunk's first is final and handed
    out, the rest (chunks whose spans overlap) waits, so memory holds a chunk and the overlap, not the log.
    Each batch's records are in ``t`` order, stamped like the whole reading's (:func:`read_log`); the
    concatenated batches are its streams, bit for bit.

    Damage: what the top-level walk finds (a length field, the data section's or the summary's CRC)
    raises at construction, as :func:`read_log` would; a damaged chunk raises when it is reached (after
    the batches before it), naming it and what was read, or, with ``on_corrupt="skip"``, is listed in
    ``contents.damage`` and passed over. A log with messages outside chunks (no fusionkit log) has no
    chunk spans to go by and is read whole, as one batch.
    """

    def __init__(self, path: str | Path, topics: Iterable[str], on_corrupt: str = "raise") -> None:
        if on_corrupt not in ("raise", "skip"):
            raise ValueError(f"on_corrupt={on_corrupt!r}: 'raise' or 'skip'")
        self.path = path
        self.on_corrupt = on_corrupt
        self.sink = _Channels(set(topics))
        self.contents = LogContents({}, {})
        self._refs: list[_ChunkRef] = []
        self._f: _File | None = _open_mcap(path)
        self._whole: LogContents | None = None
        # every record read so far has log time origin + t, and lies in its chunk's span (t_before relies on both)
        self._bounds_hold = True
        try:
            _scan_data(self._f, self.sink, self.contents, False, str(path), chunks=self._refs)
            if any(self.sink.payloads.values()):  # messages outside chunks: no spans to go by
                self.close()
                self._whole = read_log(path, self.sink.wanted, on_corrupt)
                self.contents = self._whole
                return
            self._check_data_section()
            self._raise_on_damage(0)
            self._find_channels()
            # chunks are read out of file order where their spans overlap, so a channel may be used before
            # the chunk that declares it is read: every chosen channel is known by now, the others are passed over
            self.sink.strict = False
        except BaseException:
            self.close()
            raise

    def _check_data_section(self) -> None:
        """A data-section CRC that fails: a damaged chunk fails it too, and is then named instead."""
        if not any(d.what == "the data section" for d in self.contents.damage):
            return
        probe = LogContents({}, {})
        self.sink.collect = False
        try:
            for ref in self._refs:
                _read_chunk(self._read_bytes(ref), ref.offset, ref.number, self.sink, probe, _ignore)
        finally:
            self.sink.collect = True
        if probe.damage:
            self.contents.damage = [d for d in self.contents.damage if d.what != "the data section"] + probe.damage

    def _find_channels(self) -> None:
        wanted = self.sink.wanted or set()
        if not wanted - self.sink.topics():
            return
        self.sink.collect = False
        try:
            for ref in self._refs:
                self._read(ref)
                if not wanted - self.sink.topics():
                    break
        finally:
            self.sink.collect = True

    def _read(self, ref: _ChunkRef, read_before: int = 0) -> bool:
        """One chunk's records into the sink; False (or CorruptLogError) when it is damaged."""
        before = len(self.contents.damage)
        _read_chunk(self._read_bytes(ref), ref.offset, ref.number, self.sink, self.contents, _ignore)
        if len(self.contents.damage) == before:
            return True
        self._raise_on_damage(read_before)
        return False

    def _read_bytes(self, ref: _ChunkRef) -> bytes:
        return self._f.read(ref.offset, ref.end - ref.offset)

    def _raise_on_damage(self, chunks_before: int) -> None:
        if not self.contents.damage or self.on_corrupt != "raise":
            return
        origin = self.contents.origin_ns
        lines = [f"{self.path} is damaged:"] + [f"  {d.text(origin)}" for d in self.contents.damage]
        lines.append(
            f"  {len(self._refs)} chunks in all; the damage is found as the chunks are read"
            + (f" (this one after {chunks_before} read before it)" if chunks_before else "")
        )
        lines.append("  (`fusionkit log info --skip-damaged` and read_log(..., on_corrupt='skip') read the rest)")
        raise CorruptLogError("\n".join(lines), self.contents)

    # -- what the log holds

    @property
    def truncated(self) -> bool:
        return self.contents.truncated

    @property
    def metadata(self) -> dict[str, dict[str, Any]]:
        return self.contents.metadata

    def topics(self) -> dict[str, RecordType | None]:
        """Every channel's topic, with its fusionkit record type (None: another schema, not replayable)."""
        if self._whole is not None:
            return {t: self._whole.record_types.get(t) for t in self._whole.channels}
        out: dict[str, RecordType | None] = {}
        for cid, info in self.sink.info.items():
            decoder = _decoder_of(self.sink, cid)
            if decoder is not None and decoder.ports is not None:  # a node message: its ports (stage log 4)
                for topic, rt, _, _ in decoder.ports:
                    out[topic] = out.get(topic) or rt
            else:
                out[info.topic] = out.get(info.topic) or (None if decoder is None else decoder.rtype)
        return out

    @property
    def end_ns(self) -> int | None:
        """The greatest log time of any chunk (None without chunks)."""
        return max((r.end_ns for r in self._refs), default=None)

    def t_before(self, log_time_ns: int | None) -> float:
        """A time ``t`` before that of every record whose log time is at least ``log_time_ns``: inf for None,
        -inf when the log's log times are not fusionkit's ``origin + t`` (a log of another tool), or a
        record read so far has another (the metadata, which no CRC guards by default, may be damaged) or
        lies outside its chunk's span."""
        if log_time_ns is None:
            return math.inf
        meta = self.contents.metadata
        if not self._bounds_hold or (META_LOG not in meta and META_RUN not in meta):
            return -math.inf
        origin = self.contents.origin_ns
        if META_LOG not in meta and log_time_ns <= 0:
            return -math.inf  # the first format clamped negative times to a log time of 0
        # 1 ms below: t was rounded to the ns, and the division rounds too
        return (log_time_ns - origin - 1_000_000) / 1e9

    def batches(self) -> Iterator[tuple[int | None, dict[str, tuple[Chunk, np.ndarray]]]]:
        """``(bound, {topic: (records, log times)})`` per chunk read: every chosen record with a log time
        before ``bound`` (None: the last batch, everything left) not handed out before."""
        if self._whole is not None:
            yield None, {t: (c, self._whole.log_times[t]) for t, c in self._whole.streams.items()}
            return
        refs = sorted(self._refs, key=lambda r: (r.start_ns, r.offset))
        # per stream (a port may come on its node's message channel and on its own): t, values, log times, positions
        pending: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]] = {}
        types: dict[str, RecordType] = {}
        try:
            for i, ref in enumerate(refs):
                if self._read(ref, i):
                    for cid in list(self.sink.info):
                        for topic, rtype, t, values, stamps, positions in _decode_channel(self.sink, cid):
                            self._check_times(t, stamps, ref)
                            types.setdefault(topic, rtype)
                            pending.setdefault(topic, []).append((t, values, stamps, positions))
                bound = refs[i + 1].start_ns if i + 1 < len(refs) else None
                yield bound, {topic: _take(types[topic], parts, bound) for topic, parts in pending.items()}
            if not refs:
                yield None, {}
        finally:
            self.close()

    def _check_times(self, t: np.ndarray, stamps: np.ndarray, ref: _ChunkRef) -> None:
        """Whether these records' log times are origin + t (within 1 ms) and within the span their chunk's
        header gives (which its CRC does not cover), as :meth:`t_before` assumes."""
        if self._bounds_hold and len(t):
            off = (stamps.astype(np.int64) - self.contents.origin_ns) / 1e9 - t
            inside = int(stamps.min()) >= ref.start_ns and int(stamps.max()) <= ref.end_ns
            self._bounds_hold = inside and bool(np.all(np.abs(off) <= 1e-3))

    def close(self) -> None:
        if self._f is not None:
            self._f.fh.close()
            self._f = None


def _ignore(op: int, pos: int, body) -> None:
    """Records other than messages inside a chunk (none are expected there) when chunks are walked again."""


def _take(rtype: RecordType, parts: list, bound: int | None) -> tuple[Chunk, np.ndarray]:
    """The records of ``parts`` (t, values, log times, positions in the file) with log time before ``bound``,
    in t order (ties in file order, as the whole reading's sort leaves them); ``parts`` keeps the rest."""
    if not parts:
        return Chunk.empty(rtype), np.empty(0, np.uint64)
    t, values, stamps, number = (np.concatenate(col) if len(parts) > 1 else col[0] for col in zip(*parts))
    parts.clear()
    if bound is not None:
        later = stamps >= np.uint64(bound)
        if later.any():
            parts.append((t[later], values[later], stamps[later], number[later]))
            keep = ~later
            t, values, stamps, number = t[keep], values[keep], stamps[keep], number[keep]
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        order = np.lexsort((number, t))
        t, values, stamps = t[order], values[order], stamps[order]
    return Chunk(rtype, t, values), stamps


def corruption_message(path: str | Path, contents: LogContents) -> str:
    origin = contents.origin_ns
    lines = [f"{path} is damaged:"] + [f"  {d.text(origin)}" for d in contents.damage]
    n_bad = sum(d.what.startswith("chunk ") for d in contents.damage)
    readable = sum(len(c) for c in contents.streams.values())
    lines.append(
        f"  still readable: {contents.chunks_read - n_bad} of {contents.chunks_read} chunks, "
        f"{readable} records in {len(contents.streams)} streams, and the metadata"
        + (" (the run's summary included)" if META_SUMMARY in contents.metadata else "")
    )
    lines.append("  (`fusionkit log info --skip-damaged` and read_log(..., on_corrupt='skip') read the rest)")
    return "\n".join(lines)


def read_streams(path: str | Path, topics: Iterable[str] | None = None) -> dict[str, Chunk]:
    """Every channel of a run log (or the chosen topics) as a Chunk, keyed by topic ``/<node>/<port>``."""
    return read_log(path, topics).streams


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The run's metadata: "graph" (as run), "command", "versions", "log" (format, time origin, frames),
    "summary" when the run ended, and "damage" (one line per damaged part) when the walk met any. Chunks are
    not decompressed."""
    _, contents = _scan(path, set(), decode_chunks=False)
    meta = contents.metadata
    out = dict(meta.get(META_RUN, {}))
    if META_SUMMARY in meta:
        out["summary"] = meta[META_SUMMARY]
    if META_LOG in meta:
        out["log"] = meta[META_LOG]
    if contents.damage:
        out["damage"] = [f"{d.what} at byte {d.offset}: {d.detail}" for d in contents.damage]
    return out


def run_status(contents: LogContents) -> str:
    """One line on how the run ended, from its summary (or the lack of one)."""
    summary = contents.metadata.get(META_SUMMARY)
    if summary is None:
        return (
            "the run did not finish: the log was cut short, it has no summary (the process was killed or "
            "crashed); read up to its last complete chunk"
        )
    status = summary.get("status", "ok")
    if status == "ok":
        return "the run finished ok"
    return f"the run {status}" + (f": {summary['error']}" if summary.get("error") else "")


def log_info(path: str | Path, on_corrupt: str = "raise") -> list[dict[str, Any]]:
    """Per channel: topic, record type (or schema), count, first and last time (s), mean rate."""
    return channel_rows(read_log(path, on_corrupt=on_corrupt))


def channel_rows(contents: LogContents) -> list[dict[str, Any]]:
    out = []
    origin = contents.origin_ns
    for topic, info in sorted(contents.channels.items()):
        ch = contents.streams.get(topic)
        if ch is not None:
            n = len(ch)
            t0 = float(ch.t[0]) if n else math.nan
            t1 = float(ch.t[-1]) if n else math.nan
            kind = ch.rtype.name
        else:
            n = info.count
            t0 = (info.first_log_time - origin) / 1e9 if n else math.nan
            t1 = (info.last_log_time - origin) / 1e9 if n else math.nan
            kind = info.schema.rsplit("/", 1)[-1] if info.schema else info.encoding
        rate = (n - 1) / (t1 - t0) if n > 1 and t1 > t0 else math.nan
        out.append({"topic": topic, "type": kind, "count": n, "start": t0, "end": t1, "rate_hz": rate})
    return out
