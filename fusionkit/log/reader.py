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
"""

from __future__ import annotations

import json
import math
import mmap
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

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
        return self.raw(self.u32()).decode()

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
        self.keep[cid] = self.wanted is None or topic in self.wanted
        self.payloads[cid] = []
        self.stamps[cid] = []

    def messages(self, cid: int, block: np.ndarray, size: int) -> None:
        """``block``: (k, size) uint8 rows, each a whole Message record of channel ``cid``."""
        info = self.info.get(cid)
        if info is None:
            raise ValueError(f"a message on channel {cid}, which no Channel record declared before it")
        k = len(block)
        stamps = np.ascontiguousarray(block[:, 15:23]).view("<u8").reshape(k)
        self.stamps[cid].append(stamps)
        if info.first_log_time is None:
            info.first_log_time = int(stamps[0])
        info.last_log_time = int(stamps[-1])
        info.count += k
        if self.keep[cid]:
            self.payloads[cid].append(block[:, 31:size])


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


def _scan(path: str | Path, wanted: set[str] | None, decode_chunks: bool) -> tuple[_Channels, LogContents]:
    meta: dict[str, dict[str, Any]] = {}
    contents = LogContents({}, meta)
    sink = _Channels(wanted)
    with _open(path) as fh:
        size = Path(path).stat().st_size
        if size == 0:
            raise NotAnMcapError(
                f"{path} is empty (0 bytes): not an MCAP log. A fusionkit run writes its "
                "header and metadata first, so even a run killed at once leaves more than this"
            )
        head = fh.read(len(MAGIC))
        if head != MAGIC:
            fh.seek(0)
            raise NotAnMcapError(
                f"{path} is not an MCAP file: {_describe_start(fh.read(16))} (an MCAP file "
                "starts with the bytes 89 4d 43 41 50 30 0d 0a)"
            )
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        _scan_data(mm, size, sink, contents, decode_chunks, str(path))
    finally:
        try:
            mm.close()
        except BufferError:  # views are still alive: they copy what they need first
            pass
    return sink, contents


def _footer(buf, size: int) -> tuple[int, int] | None:
    """``(summary_start, summary_crc)`` when the file ends in a footer and the closing magic, else None."""
    n = len(MAGIC) + 9 + 20
    if size < len(MAGIC) + n or bytes(buf[size - len(MAGIC) : size]) != MAGIC:
        return None
    op, length = _HEAD.unpack_from(buf, size - n)
    if (op, length) != (0x02, 20):
        return None
    summary_start, _, crc = struct.unpack_from("<QQI", buf, size - n + 9)
    return summary_start, crc


def _summary_channels(buf, start: int, size: int, sink: _Channels) -> None:
    """The schemas and channels the summary repeats, so a damaged first chunk does not hide every channel."""
    p = start
    end = size - len(MAGIC) - 29
    try:
        while p + 9 <= end:
            op, length = _HEAD.unpack_from(buf, p)
            body_end = p + 9 + length
            if body_end > end:
                return
            if op == 0x03:
                sink.schema(buf[p + 9 : body_end])
            elif op == 0x04:
                sink.channel(buf[p + 9 : body_end])
            p = body_end
    except (ValueError, UnicodeDecodeError, struct.error):
        return  # a damaged summary: the chunks' own records are used


def _scan_data(mm, size: int, sink: _Channels, contents: LogContents, decode: bool, path: str) -> None:
    u = np.frombuffer(mm, np.uint8)
    buf = memoryview(mm)
    meta = contents.metadata
    footer = _footer(buf, size)
    if footer is not None and footer[0]:
        _summary_channels(buf, footer[0], size, sink)
    p = len(MAGIC)
    chunk_no = 0
    data_end = False

    def other(op: int, pos: int, body) -> None:
        nonlocal data_end
        if op == 0x0C:
            c = _Cursor(body)
            name = c.str()
            meta[name] = {k: _maybe_json(v) for k, v in c.map().items()}
        elif op == 0x0F:  # data end: the CRC of every byte before it
            expect = int.from_bytes(body[:4], "little")
            # a damaged chunk fails this CRC too: it is named already
            known = any(d.what.startswith("chunk ") for d in contents.damage)
            if expect and not known and zlib.crc32(buf[0:pos]) != expect:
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
        op, length = _HEAD.unpack_from(buf, p)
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
                _read_chunk(u, buf, p, end, chunk_no, sink, contents, other)
        elif op in (0x03, 0x04, 0x05):
            try:
                _walk_records(u, p, end, sink, other)
            except ValueError as exc:
                contents.damage.append(Damage(f"a record (opcode 0x{op:02x})", p, str(exc)))
        else:
            other(op, p, buf[p + 9 : end])
        p = end
    if footer is not None and data_end:
        start, crc = footer
        if crc and start and zlib.crc32(buf[start : size - len(MAGIC) - 4]) != crc:
            contents.damage.append(
                Damage("the summary section (indexes)", start, "its CRC does not match; the data was read without it")
            )
    contents.truncated = not (footer is not None and data_end)
    contents.chunks_read = chunk_no


def _read_chunk(u, buf, p: int, end: int, chunk_no: int, sink: _Channels, contents: LogContents, other) -> None:
    c = _Cursor(buf, p + 9)
    t0, t1, usize, crc = c.u64(), c.u64(), c.u64(), c.u32()
    try:
        compression = c.str()
        n = c.u64()
        if c.p + n > end:
            raise ValueError("its records field runs past the chunk's end")
        data = _decompress(compression, bytes(buf[c.p : c.p + n]), usize)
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


def _decode(sink: _Channels, contents: LogContents) -> None:
    for cid, info in sink.info.items():
        contents.channels[info.topic] = info
        if not sink.keep[cid]:
            continue
        _, enc, data = next((s for sid, s in sink.schemas.items() if s[0] == info.schema), ("", "", b""))
        decoder = encoding.channel_decoder(info.encoding, info.schema, enc, data, info.metadata)
        if decoder is None:
            continue
        try:
            t, values = decoder.decode(sink.payloads[cid], info.topic)
        except ValueError as exc:
            raise LogReadError(str(exc)) from None
        rtype = decoder.rtype
        stamps = np.concatenate(sink.stamps[cid]) if sink.stamps[cid] else np.empty(0, np.uint64)
        # chunks may hold a channel's records in any order among themselves; streams run forward in time
        if len(t) > 1 and np.any(np.diff(t) <= 0):
            order = np.argsort(t, kind="stable")
            t, values, stamps = t[order], values[order], stamps[order]
        contents.streams[info.topic] = Chunk(rtype, t, values)
        contents.record_types[info.topic] = rtype
        contents.log_times[info.topic] = stamps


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
    and "summary" when the run ended. Chunks are not decompressed."""
    _, contents = _scan(path, set(), decode_chunks=False)
    meta = contents.metadata
    out = dict(meta.get(META_RUN, {}))
    if META_SUMMARY in meta:
        out["summary"] = meta[META_SUMMARY]
    if META_LOG in meta:
        out["log"] = meta[META_LOG]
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
