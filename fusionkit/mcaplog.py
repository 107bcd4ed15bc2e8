"""The stage logger: every output port of every node as an MCAP channel, and the reader back.

Each port ``<node>.<port>`` becomes the channel ``/<node>/<port>``, with a JSON schema of its record type
and one JSON message per record (``{"t": ..., "<field>": ...}``), in zstd-compressed chunks, so Foxglove
plots every field. Channels are registered lazily, on a port's first record. Floats are written with
Python's shortest round-trip repr, so a replayed stream equals the logged one bit for bit; non-finite
values are written as null and read back as NaN.

The file's metadata record ``fusionkit`` holds the graph as run, the versions of fusionkit and of every
plugin distribution, and the command line, written first, so that even a log cut short by a crash says
how to reproduce it; ``fusionkit.summary`` (counters, warnings, status) is written when the run ends.

A log cut short (the process killed mid-run) has no summary section; :func:`read_streams` reads it
sequentially up to its last complete chunk.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import struct
import zlib

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (Channel, ChunkIndex, DataEnd, Footer, Header, Message, Metadata,
                          MetadataIndex, Schema, Statistics, SummaryOffset)
from mcap.records import Chunk as McapChunk
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC

from .records import Chunk, Field, RecordType

META_RUN = "fusionkit"
META_SUMMARY = "fusionkit.summary"
SCHEMA_PREFIX = "fusionkit."


def topic_of(node: str, port: str) -> str:
    return f"/{node}/{port}"


class _ChunkedWriter:
    """A minimal MCAP writer that takes messages in bulk (the ``mcap`` package's Writer has a per-message Python cost).

    It writes the same records as ``mcap.writer.Writer`` (built with ``mcap.records``): header; chunks of
    schemas, channels and messages, each followed by its message indexes; metadata; then data end, a
    summary (schemas, channels, statistics, chunk and metadata indexes, summary offsets) and the footer.
    Tested against the ``mcap`` package's seeking and streaming readers.
    """

    def __init__(self, fh, chunk_size: int) -> None:
        self._fh = fh
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=3)
        self._parts: list[bytes] = []
        self._size = 0
        self._index: dict[int, list[np.ndarray]] = {}
        self._t_min: int | None = None
        self._t_max = 0
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.stats = Statistics(attachment_count=0, channel_count=0, channel_message_counts={}, chunk_count=0,
                                message_count=0, message_end_time=0, message_start_time=0, metadata_count=0,
                                schema_count=0)
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self._fh.write(MCAP0_MAGIC)
        self._emit(Header(profile="", library="fusionkit"))

    def _emit(self, record) -> tuple[int, int]:
        b = RecordBuilder()
        record.write(b)
        data = b.end()
        offset = self._fh.tell()
        self._fh.write(data)
        return offset, len(data)

    def _in_chunk(self, record) -> None:
        b = RecordBuilder()
        record.write(b)
        data = b.end()
        self._parts.append(data)
        self._size += len(data)

    def schema(self, name: str, encoding: str, data: bytes) -> int:
        sch = Schema(id=len(self.schemas) + 1, name=name, encoding=encoding, data=data)
        self.schemas.append(sch)
        self.stats.schema_count += 1
        self._in_chunk(sch)
        return sch.id

    def channel(self, topic: str, schema_id: int, metadata: dict[str, str]) -> int:
        ch = Channel(id=len(self.channels) + 1, topic=topic, message_encoding="json", schema_id=schema_id,
                     metadata=metadata)
        self.channels.append(ch)
        self.stats.channel_count += 1
        self._in_chunk(ch)
        return ch.id

    def messages(self, channel_id: int, stamps: np.ndarray, payloads: list[bytes], first_seq: int) -> None:
        """Append messages of one channel; ``stamps`` are log (= publish) times in ns."""
        n = len(payloads)
        sizes = np.fromiter(map(len, payloads), dtype=np.int64, count=n) + 31  # 9 record + 22 fixed bytes
        offsets = self._size + np.concatenate([[0], np.cumsum(sizes[:-1])])
        head = np.empty(n, dtype=_MESSAGE_HEAD)
        head["op"] = 0x05
        head["length"] = sizes - 9
        head["channel"] = channel_id
        head["sequence"] = (first_seq + np.arange(n)) & 0xFFFFFFFF
        head["log_time"] = stamps
        head["publish_time"] = stamps
        raw = head.tobytes()
        parts = self._parts
        for i, payload in enumerate(payloads):
            parts.append(raw[31 * i:31 * i + 31])
            parts.append(payload)
        self._size += int(sizes.sum())
        self._index.setdefault(channel_id, []).append(np.column_stack([stamps, offsets]).astype(np.uint64))
        lo, hi = int(stamps.min()), int(stamps.max())
        self._t_min = lo if self._t_min is None else min(self._t_min, lo)
        self._t_max = max(self._t_max, hi)
        st = self.stats
        st.message_start_time = lo if st.message_count == 0 else min(st.message_start_time, lo)
        st.message_end_time = max(st.message_end_time, hi)
        st.message_count += n
        st.channel_message_counts[channel_id] = st.channel_message_counts.get(channel_id, 0) + n
        if self._size >= self._chunk_size:
            self.flush_chunk()

    def flush_chunk(self) -> None:
        if not self._index:  # schemas and channels with no message yet wait for the next chunk
            return
        data = b"".join(self._parts)
        compressed = self._zstd.compress(data)
        chunk = McapChunk(message_start_time=self._t_min, message_end_time=self._t_max,
                          uncompressed_size=len(data), uncompressed_crc=zlib.crc32(data), compression="zstd",
                          data=compressed)
        start, length = self._emit(chunk)
        index_start = self._fh.tell()
        offsets = {}
        for cid, blocks in self._index.items():
            recs = np.concatenate(blocks)
            offsets[cid] = self._fh.tell()
            # a MessageIndex record, written from the array at once (mcap.records writes entry by entry)
            body = recs.astype("<u8").tobytes()
            self._fh.write(struct.pack("<BQHI", 0x07, 6 + len(body), cid, len(body)) + body)
        self.chunk_indexes.append(ChunkIndex(
            message_start_time=self._t_min, message_end_time=self._t_max, chunk_start_offset=start,
            chunk_length=length, message_index_offsets=offsets, message_index_length=self._fh.tell() - index_start,
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(data)))
        self.stats.chunk_count += 1
        self._parts, self._size, self._index, self._t_min, self._t_max = [], 0, {}, None, 0

    def metadata(self, name: str, data: dict[str, str]) -> None:
        offset, length = self._emit(Metadata(name=name, metadata=data))
        self.metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self.stats.metadata_count += 1

    def finish(self) -> None:
        self.flush_chunk()
        if self._parts:  # channels registered but never written to
            data = b"".join(self._parts)
            compressed = self._zstd.compress(data)
            self._emit(McapChunk(message_start_time=0, message_end_time=0, uncompressed_size=len(data),
                                 uncompressed_crc=zlib.crc32(data), compression="zstd", data=compressed))
            self._parts = []
        self._emit(DataEnd(data_section_crc=0))
        summary_start = self._fh.tell()
        b = RecordBuilder()
        groups = []
        for opcode, records in ((Opcode.SCHEMA, self.schemas), (Opcode.CHANNEL, self.channels),
                                (Opcode.STATISTICS, [self.stats]), (Opcode.CHUNK_INDEX, self.chunk_indexes),
                                (Opcode.METADATA_INDEX, self.metadata_indexes)):
            if not records:
                continue
            g0 = b.count
            for r in records:
                r.write(b)
            groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + g0, group_length=b.count - g0))
        summary_offset_start = summary_start + b.count
        for g in groups:
            g.write(b)
        summary = b.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self._fh.write(summary)
        self._emit(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc))
        self._fh.write(MCAP0_MAGIC)


_MESSAGE_HEAD = np.dtype([("op", "<u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
                          ("log_time", "<u8"), ("publish_time", "<u8")])
assert _MESSAGE_HEAD.itemsize == 31


class StageLogger:
    """Writes chunks to an MCAP file; a context manager, idempotent close."""

    def __init__(self, path: str | Path, metadata: dict[str, Any] | None = None, chunk_size: int = 512 * 1024) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        self._writer = _ChunkedWriter(self._fh, chunk_size)
        self._channels: dict[str, tuple[int, str, str]] = {}
        self._schemas: dict[str, int] = {}
        self._seq = 0
        self.counts: dict[str, int] = {}
        self._closed = False
        if metadata:
            self.add_metadata(META_RUN, metadata)
        # the header and metadata reach the disk now, so a killed run still says what it was
        self._fh.flush()

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        self._writer.metadata(name, {k: v if isinstance(v, str) else json.dumps(v, default=str)
                                     for k, v in data.items()})

    def _channel(self, topic: str, rtype: RecordType) -> tuple[int, str, str]:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(rtype.name)
            if sid is None:
                sid = self._writer.schema(SCHEMA_PREFIX + rtype.name, "jsonschema", json.dumps(rtype.json_schema()).encode())
                self._schemas[rtype.name] = sid
            cid = self._writer.channel(topic, sid, {"record_type": rtype.name})
            # 17 significant digits read back to the same float64, so a replay is bit for bit
            template = "{" + ",".join(['"t":%.17g'] + [f'"{c}":%.17g' for c in rtype.columns]) + "}"
            ch = (cid, template, rtype.name)
            self._channels[topic] = ch
        elif ch[2] != rtype.name:
            raise ValueError(f"channel {topic} carries {ch[2]!r} records, not {rtype.name!r}")
        return ch

    def log(self, topic: str, chunk: Chunk) -> None:
        n = len(chunk)
        if n == 0:
            return
        cid, template, _ = self._channel(topic, chunk.rtype)
        rows = np.column_stack([chunk.t, chunk.values])
        stamps = np.round(np.maximum(chunk.t, 0.0) * 1e9).astype(np.uint64)
        if np.isfinite(rows).all():
            payloads = [(template % tuple(r)).encode() for r in rows.tolist()]
        else:
            null_template = template.replace("%.17g", "%s")
            payloads = [(template % tuple(r)).encode() if ok else
                        (null_template % tuple(repr(x) if math.isfinite(x) else "null" for x in r)).encode()
                        for r, ok in zip(rows.tolist(), np.isfinite(rows).all(axis=1).tolist())]
        self._writer.messages(cid, stamps, payloads, self._seq)
        self._seq += n
        self.counts[topic] = self.counts.get(topic, 0) + n

    def flush(self) -> None:
        self._writer.flush_chunk()
        self._fh.flush()

    def close(self, summary: dict[str, Any] | None = None) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.flush_chunk()
            if summary is not None:
                self.add_metadata(META_SUMMARY, summary)
            self._writer.finish()
        finally:
            self._fh.close()

    def __enter__(self) -> StageLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -------------------------------------------------------------------------------------------- reading


@dataclass
class LogContents:
    streams: dict[str, Chunk]
    metadata: dict[str, dict[str, Any]]
    truncated: bool = False
    record_types: dict[str, RecordType] = field(default_factory=dict)


def _rtype_from_schema(name: str, schema: dict) -> RecordType:
    props = schema.get("properties", {})
    fields = []
    for col in schema.get("required", [c for c in props if c != "t"]):
        if col == "t":
            continue
        desc = props.get(col, {}).get("description", "")
        unit = desc[desc.rfind("[") + 1:-1] if desc.endswith("]") and "[" in desc else ""
        fields.append(Field(col, unit, desc))
    rname = name[len(SCHEMA_PREFIX):] if name.startswith(SCHEMA_PREFIX) else name
    return RecordType(rname, tuple(fields), doc=schema.get("description", ""))


def read_log(path: str | Path, topics: Iterable[str] | None = None) -> LogContents:
    """Every channel (or the chosen ``topics``) of a fusionkit log as Chunks, and its metadata.

    Reads sequentially, so a file cut short by a crash is read up to its last complete record; the result
    then has ``truncated = True``.
    """
    wanted = set(topics) if topics is not None else None
    schemas: dict[int, RecordType] = {}
    channels: dict[int, tuple[str, RecordType]] = {}
    rows: dict[str, list[bytes]] = {}
    meta: dict[str, dict[str, Any]] = {}
    truncated = False
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, validate_crcs=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = _rtype_from_schema(rec.name, json.loads(rec.data))
                elif isinstance(rec, Channel):
                    if wanted is None or rec.topic in wanted:
                        channels[rec.id] = (rec.topic, schemas[rec.schema_id])
                        rows.setdefault(rec.topic, [])
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is not None:
                        rows[ch[0]].append(rec.data)
                elif isinstance(rec, Metadata):
                    meta[rec.name] = {k: _maybe_json(v) for k, v in rec.metadata.items()}
        except (McapError, EOFError, ValueError, KeyError, OSError, struct.error) as exc:
            truncated = True
            meta.setdefault("_read_error", {"error": f"{type(exc).__name__}: {exc}"})
    streams: dict[str, Chunk] = {}
    rtypes: dict[str, RecordType] = {}
    for topic, rtype in channels.values():
        data = rows[topic]
        cols = ["t", *rtype.columns]
        dicts = json.loads(b"[" + b",".join(data) + b"]") if data else []
        if all(list(d) == cols for d in dicts):  # fusionkit's own messages: keys in schema order
            values = [list(d.values()) for d in dicts]
        else:
            values = [[d.get(c) for c in cols] for d in dicts]
        # None (a logged null) becomes NaN
        arr = np.array(values, dtype=np.float64).reshape(len(dicts), len(cols))
        streams[topic] = Chunk(rtype, arr[:, 0], arr[:, 1:])
        rtypes[topic] = rtype
    return LogContents(streams, meta, truncated, rtypes)


def read_streams(path: str | Path, topics: Iterable[str] | None = None) -> dict[str, Chunk]:
    """Every channel of a run log (or the chosen topics) as a Chunk, keyed by topic ``/<node>/<port>``."""
    return read_log(path, topics).streams


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The run's metadata: "graph" (as run), "command", "versions", and "summary" when the run ended.

    A finished log is read through its metadata index (without decompressing a chunk); a log cut short
    has none and is read sequentially.
    """
    try:
        with open(path, "rb") as fh:
            meta = {m.name: {k: _maybe_json(v) for k, v in m.metadata.items()}
                    for m in make_reader(fh).iter_metadata()}
    except (McapError, EOFError, ValueError, OSError, struct.error):
        meta = read_log(path, topics=()).metadata
    out = dict(meta.get(META_RUN, {}))
    if META_SUMMARY in meta:
        out["summary"] = meta[META_SUMMARY]
    return out


def _maybe_json(v: str) -> Any:
    try:
        return json.loads(v)
    except (json.JSONDecodeError, TypeError):
        return v


def log_info(path: str | Path) -> list[dict[str, Any]]:
    """Per channel: topic, record type, count, first and last time, mean rate."""
    contents = read_log(path)
    out = []
    for topic, ch in sorted(contents.streams.items()):
        n = len(ch)
        t0 = float(ch.t[0]) if n else math.nan
        t1 = float(ch.t[-1]) if n else math.nan
        rate = (n - 1) / (t1 - t0) if n > 1 and t1 > t0 else math.nan
        out.append({"topic": topic, "type": ch.rtype.name, "count": n, "start": t0, "end": t1, "rate_hz": rate})
    return out
