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
from mcap.exceptions import McapError
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from .records import Chunk, Field, RecordType

META_RUN = "fusionkit"
META_SUMMARY = "fusionkit.summary"
SCHEMA_PREFIX = "fusionkit."


def topic_of(node: str, port: str) -> str:
    return f"/{node}/{port}"


class StageLogger:
    """Writes chunks to an MCAP file; a context manager, idempotent close."""

    def __init__(self, path: str | Path, metadata: dict[str, Any] | None = None, chunk_size: int = 256 * 1024) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="fusionkit")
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
        self._writer.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v, default=str)
                                         for k, v in data.items()})

    def _channel(self, topic: str, rtype: RecordType) -> tuple[int, str, str]:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(rtype.name)
            if sid is None:
                sid = self._writer.register_schema(SCHEMA_PREFIX + rtype.name, "jsonschema",
                                                   json.dumps(rtype.json_schema()).encode())
                self._schemas[rtype.name] = sid
            cid = self._writer.register_channel(topic, "json", sid, {"record_type": rtype.name})
            template = "{" + ",".join(['"t":%r'] + [f'"{c}":%r' for c in rtype.columns]) + "}"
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
        finite = np.isfinite(rows).all(axis=1)
        stamps = np.round(np.maximum(chunk.t, 0.0) * 1e9).astype(np.int64).tolist()
        add = self._writer.add_message
        seq = self._seq
        for i, row in enumerate(rows.tolist()):
            if finite[i]:
                data = template % tuple(row)
            else:
                data = template % tuple(x if math.isfinite(x) else None for x in row)
                data = data.replace("None", "null")
            add(cid, stamps[i], data.encode(), stamps[i], seq)
            seq += 1
        self._seq = seq
        self.counts[topic] = self.counts.get(topic, 0) + n

    def flush(self) -> None:
        self._fh.flush()

    def close(self, summary: dict[str, Any] | None = None) -> None:
        if self._closed:
            return
        self._closed = True
        try:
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
        except (McapError, EOFError, ValueError, KeyError, OSError) as exc:
            truncated = True
            meta.setdefault("_read_error", {"error": f"{type(exc).__name__}: {exc}"})
    streams: dict[str, Chunk] = {}
    rtypes: dict[str, RecordType] = {}
    for cid, (topic, rtype) in channels.items():
        data = rows[topic]
        cols = ("t",) + rtype.columns
        arr = np.array([[np.nan if (x := d.get(c)) is None else x for c in cols]
                        for d in map(json.loads, data)], dtype=np.float64).reshape(len(data), len(cols))
        streams[topic] = Chunk(rtype, arr[:, 0], arr[:, 1:])
        rtypes[topic] = rtype
    return LogContents(streams, meta, truncated, rtypes)


def read_streams(path: str | Path, topics: Iterable[str] | None = None) -> dict[str, Chunk]:
    """Every channel of a run log (or the chosen topics) as a Chunk, keyed by topic ``/<node>/<port>``."""
    return read_log(path, topics).streams


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The run's metadata: "graph" (as run), "command", "versions", and "summary" when the run ended."""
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
