"""The stage writer: every output port of every node as an MCAP channel, serialised a chunk at a time.

Each port ``<node>.<port>`` becomes the channel ``/<node>/<port>`` with a ``ros2msg`` schema generated
from its record type and CDR messages (see :mod:`fusionkit.log.encoding`); every attitude channel also
gets ``/<node>/attitude_tf`` in Foxglove's ``foxglove_msgs/msg/FrameTransform`` (see
:mod:`fusionkit.log.foxglove`). Records are staged per channel in contiguous float64 arrays (times and
values apart), and a chunk is written once the staged records reach ``chunk_size``: the nodes' thread
checks its log times and hands the staging arrays over; a worker thread lays the chunk out, fills its
bytes (:mod:`fusionkit.log.chunk`: one C call for the whole chunk, or the numpy reference), compresses
it if asked, checksums it and writes it with its message indexes in one ``writev``; nothing per record.

Log time is ``origin + t`` (:mod:`fusionkit.timebase`); a record whose log time would fall before
1970 or past the range of a ROS 2 time stamp is an error, never clamped. Every chunk carries the CRC
of its records and the footer the summary's CRC; the CRC of the whole data section (which also covers
the metadata records) is written with ``data_crc=True``: it is a second pass over every byte written,
so it is off by default, as in the ``mcap`` package's writer.

The file is written as ``<name>.partial.mcap`` beside the target and renamed to ``<name>.mcap`` only
when it is closed after a run that ended ok: a failing, interrupted or killed run never replaces a
good log, and leaves its own log, readable, under the ``.partial`` name.
"""

from __future__ import annotations

import functools
import json
import os
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FusionkitError
from ..records import ATTITUDE, Chunk, RecordType
from ..timebase import DEFAULT_ORIGIN, TimeOrigin
from . import chunk, encoding, foxglove

META_RUN = "fusionkit"
META_SUMMARY = "fusionkit.summary"
META_LOG = "fusionkit.log"
LOG_FORMAT = (
    "fusionkit stage log 4: ros2msg schemas, cdr messages (t and the fields; the log time is origin + t); "
    "one message per node and time on /<node> for the ports of a node that share their times, the others per "
    "port on /<node>/<port>"
)
LOG_VERSION = 4  # META_LOG's "version"; the readers dispatch on it (formats 1 to 3 have none: see reader.log_version)
MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("zstd", "lz4", "")
FILLERS = ("auto", "c", "numpy")
# no compression by default: on the hour at 286 Hz zstd's level -3 was the worker's largest cost (1.2 s of its 2.3 s,
# more than the whole unlogged run's 1.04 s of CPU) for a file 0.55 times the size; the target is the
# run's speed (logging at most 20 % over the unlogged run), and Foxglove and the mcap readers read uncompressed
# chunks as they are. compression="zstd" (CLI: --log-compression zstd) when the file's size matters more
# (benchmarks/speed.md, section 7: the runs and the codec table; docs/logs.md: the sizes)
DEFAULT_COMPRESSION = ""
# zstd's fast level -3 when zstd is asked for: on the hour log's own chunks about a fifth larger than level 1 at 1.7x
# its speed, and lz4 neither faster nor smaller (benchmarks/speed.md, section 7: the codec table)
DEFAULT_ZSTD_LEVEL = -3
# 4 MiB: fewer chunks, so fewer time checks, hand-overs and layouts on either thread; against 1 MiB, paper_test1's
# logged wall 1.19 x instead of 1.45 x the unlogged run (format 3, idle) and 1.15 x instead of 1.37 x (format 4,
# load 7-10), the hour's nodes' thread 1.52 x instead of 1.76 x and 1.87 x instead of 1.99 x (speed.md, section 7)
DEFAULT_CHUNK_SIZE = 4 * 1024 * 1024
DEFAULT_BACKGROUND = True  # compress and write in a worker thread (measured in speed.md, section 7)
DEFAULT_TRANSFORM_RATE = 50.0  # Hz, Foxglove frame transforms of an attitude stream (None: one per record)

_INT32_MAX_NS = (2**31 - 1) * 1_000_000_000
_WRITEV = hasattr(os, "writev")


class LogWriteError(FusionkitError):
    """The log cannot be written: a bad path, or a record whose log time is out of range."""


def topic_of(node: str, port: str) -> str:
    return f"/{node}/{port}"


def compression_options(text: str) -> dict[str, Any]:
    """The stage logger's ``compression`` (and ``level``) of the CLI's ``--log-compression TEXT``: ``none``,
    ``lz4``, ``zstd`` (level -3) or ``zstd:LEVEL`` (an integer, e.g. ``zstd:3``; negative levels are zstd's
    fast ones)."""
    name, _, level = text.strip().lower().partition(":")
    if name in ("none", "") and not level:
        return {"compression": ""}
    if name == "lz4" and not level:
        return {"compression": "lz4"}
    if name == "zstd":
        if not level:
            return {"compression": "zstd"}
        try:
            value = int(level)
        except ValueError:
            value = None
        if value is not None and -(2**17) <= value <= 22:
            return {"compression": "zstd", "level": value}
        raise LogWriteError(f"log compression {text!r}: zstd's level is an integer from -131072 to 22, e.g. zstd:3")
    raise LogWriteError(f"log compression {text!r}: one of none, lz4, zstd or zstd:LEVEL (e.g. zstd:3)")


def partial_path(path: str | Path) -> Path:
    """Where the log of ``path`` is written until its run ends ok: ``run.mcap`` -> ``run.partial.mcap``."""
    p = Path(path)
    return p.with_name(p.stem + ".partial" + p.suffix) if p.suffix else p.with_name(p.name + ".partial")


# ---------------------------------------------------------------------------------------- MCAP records


def _str(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _map(m: dict[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in sorted(m.items()))
    return struct.pack("<I", len(body)) + body


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


class _Channel:
    """One channel: its staged records (the nodes' thread) and the constant bytes of its records.

    ``log`` copies each window's ``t`` into ``t`` and its values into ``vals``, two contiguous float64
    arrays (two memcpy-like copies: a copy into the columns of a wider array is a strided loop, twice as
    slow); a flush hands both to the chunk builder and stages into a free pair. ``tmpl`` is one
    Message record with the fields that never change (opcode, record length, channel id, CDR header,
    Foxglove's frame names); :mod:`fusionkit.log.chunk` fills in the rest. ``seq`` and ``last_bin``
    belong to the chunk builder (the worker thread, chunk after chunk); ``handed`` counts the records
    handed to it (the nodes' thread).
    """

    __slots__ = (
        "id",
        "topic",
        "node",
        "port",
        "cost",
        "rtype",
        "itemsize",
        "tmpl",
        "cols",
        "values_at",
        "stamp_at",
        "t",
        "vals",
        "n",
        "handed",
        "seq",
        "tf",
        "last",
        "calls",
        "last_bin",
        "free",
    )

    def __init__(
        self, cid: int, topic: str, rtype: RecordType | None, dtype: np.dtype, block: np.ndarray | None = None
    ) -> None:
        self.id = cid  # 0: no Channel record yet (a port of a node message is declared only if it is used alone)
        self.topic = topic
        parts = topic.strip("/").split("/")
        self.node, self.port = (parts[0], parts[1]) if len(parts) == 2 and all(parts) else ("", "")
        self.rtype = rtype
        self.itemsize = dtype.itemsize
        self.cost = dtype.itemsize  # staged bytes a record counts towards the chunk size
        rec = np.zeros(1, dtype)
        rec["op"] = 0x05
        rec["length"] = self.itemsize - 9
        rec["channel"] = cid
        rec["cdr_header"] = encoding.CDR_LE_HEADER_U4
        if block is None:
            self.values_at = dtype.fields["values"][1]
            self.stamp_at = 0
            self.cols = np.arange(dtype["values"].shape[0] - 1, dtype=np.int32)  # t is staged apart
        else:  # a Foxglove transform: the attitude's roll, pitch, heading, qw, qx, qy, qz -> x, y, z, w
            rec["frames"] = block
            self.values_at = dtype.fields["rotation"][1]
            self.stamp_at = dtype.fields["sec"][1]
            self.cols = np.array([4, 5, 6, 3], np.int32)
        self.tmpl = rec.view(np.uint8).copy()
        self.set_id(cid)
        self.n = 0
        self.seq = 0
        self.handed = 0
        self.tf: _Channel | None = None
        self.last = 0  # records of the last log() call (the last window, which a chunk may have staged in part)
        self.calls = 0  # log() calls with records, since the start
        self.last_bin = -np.inf
        # staging pairs (t, vals) the builder is done with (list ops are atomic)
        self.free: list[tuple[np.ndarray, np.ndarray]] = []
        self.t = np.empty(1024, np.float64) if rtype is not None else None
        self.vals = np.empty((1024, len(rtype.fields)), np.float64) if rtype is not None else None

    def set_id(self, cid: int) -> None:
        self.id = cid
        self.tmpl[9:11] = np.frombuffer(struct.pack("<H", cid), np.uint8)

    def grow(self, size: int) -> None:
        t, vals = np.empty(size, np.float64), np.empty((size, self.vals.shape[1]), np.float64)
        t[: self.n] = self.t[: self.n]
        vals[: self.n] = self.vals[: self.n]
        self.t, self.vals = t, vals

    def take_staging(self) -> tuple[np.ndarray, np.ndarray]:
        """Hand the staged times and values over and stage into a free pair at least as large."""
        t, vals = self.t, self.vals
        fresh = self.free.pop() if self.free else None
        if fresh is not None and fresh[0].shape[0] >= t.shape[0]:
            self.t, self.vals = fresh
        else:
            self.t, self.vals = np.empty_like(t), np.empty_like(vals)
        self.handed += self.n
        self.n = 0
        return t, vals


class _Group:
    """A node message channel ``/<node>`` (stage log 4): one message per time carrying the fields of every member
    port (``t``, then each port's fields in member order), for the ports of one node that share their times.

    The members are fixed when the node's first chunk is written (its ports whose staged times agree); a chunk
    in which they do not (a member without records, other times) writes those members' records on their own
    port channels instead, as the ports outside the group always are."""

    __slots__ = ("id", "topic", "node", "members", "itemsize", "tmpl", "t_at", "offsets", "seq")

    def __init__(self, node: str, members: list[_Channel]) -> None:
        self.node = node
        self.topic = "/" + node
        self.members = members
        widths = [len(m.rtype.fields) for m in members]
        dtype = encoding.FlatLayout(1 + sum(widths)).record
        self.itemsize = dtype.itemsize
        rec = np.zeros(1, dtype)
        rec["op"] = 0x05
        rec["length"] = self.itemsize - 9
        rec["cdr_header"] = encoding.CDR_LE_HEADER_U4
        self.tmpl = rec.view(np.uint8).copy()
        self.t_at = dtype.fields["values"][1]
        self.offsets = list(self.t_at + 8 + 8 * np.concatenate([[0], np.cumsum(widths)[:-1]]).astype(int))
        self.seq = 0
        self.id = 0

    def set_id(self, cid: int) -> None:
        self.id = cid
        self.tmpl[9:11] = np.frombuffer(struct.pack("<H", cid), np.uint8)


def _shared(chans: list[_Channel]) -> int | None:
    """How many staged records ``chans`` share from the start (``m``, the least count), or None when they do
    not: their times agree there bit for bit, and each one's further records are those of its last window
    alone (a window that the chunk's end staged in part: the other ports' records of it come next)."""
    m = min(ch.n for ch in chans)
    lead = chans[0].t[:m].view(np.int64)
    for ch in chans:
        if ch.n - m > ch.last:
            return None
        if ch is not chans[0] and not np.array_equal(ch.t[:m].view(np.int64), lead):  # bits: -0.0 is not 0.0
            return None
    return m


FORM_AFTER_CALLS = 3  # a node's group forms once a port has logged this many windows (see StageLogger._plan)


class StageLogger:
    """Writes a run's streams to an MCAP file; a context manager, idempotent close.

    ``time_origin``: the UTC time of t = 0 s (default: the documented epoch of :mod:`fusionkit.timebase`).
    ``compression``: "" (none, the default: see DEFAULT_COMPRESSION), "zstd" (at ``level``) or "lz4";
    :func:`compression_options` reads the CLI's spelling of them. ``background``: compress and
    write chunks in a worker thread. ``data_crc``: also the data section's CRC. ``transform_rate``: at most
    this many Foxglove frame transforms per second of each attitude stream (None: one per record).
    ``filler``: what fills a chunk's bytes, "auto" (the C core's, when its library loads, else numpy's),
    "c" or "numpy" (the same bytes; see :mod:`fusionkit.log.chunk`). ``path`` is where the finished
    log goes; :attr:`written` is where it is (``path``, or the ``.partial`` name for a run that did not
    end ok).
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, Any] | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        time_origin: TimeOrigin | None = None,
        compression: str = DEFAULT_COMPRESSION,
        level: int = DEFAULT_ZSTD_LEVEL,
        foxglove_transforms: bool = True,
        background: bool = DEFAULT_BACKGROUND,
        data_crc: bool = False,
        transform_rate: float | None = DEFAULT_TRANSFORM_RATE,
        filler: str = "auto",
    ) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise LogWriteError(f"{self.path} is a folder; give the log a file name, e.g. {self.path / 'run.mcap'}")
        if compression not in COMPRESSIONS:
            raise LogWriteError(f"compression {compression!r}: one of {', '.join(map(repr, COMPRESSIONS))}")
        if filler not in FILLERS:
            raise LogWriteError(f"filler {filler!r}: one of {', '.join(map(repr, FILLERS))}")
        if filler == "c" and not chunk.c_available():
            raise LogWriteError("filler 'c': the C core library does not load here; use filler 'auto' or 'numpy'")
        self.partial = partial_path(self.path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # unbuffered: every write is a few large ones (a chunk with its indexes in one writev), and
            # what was written is in the file at once, for a run that gets killed
            self._fh = open(self.partial, "wb", buffering=0)
        except OSError as exc:
            raise LogWriteError(f"cannot write the log {self.partial}: {exc.strerror or exc}") from None
        self.written = self.partial
        self.origin = time_origin or DEFAULT_ORIGIN
        self._origin_ns = int(self.origin.unix_ns)
        self._chunk_size = int(chunk_size)
        self._compression = compression
        self._compress = self._compressor(compression, level)
        self._foxglove = foxglove_transforms
        self._transform_rate = transform_rate
        # compression, CRCs and the file writes of a chunk in one worker thread (zstd and zlib release the
        # GIL), while the nodes compute the next one; at most two chunks wait, which bounds the memory
        self._pool = None
        self._inflight: list = []
        if background:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(1, thread_name_prefix="fusionkit-log")
        self._offset = 0
        self._crc = 0
        self._data_crc = data_crc
        self._channels: dict[str, _Channel] = {}  # the ports' staging, by topic (transforms hang on their attitude)
        self._groups: dict[str, _Group | None] = {}  # per node its node message, once its first chunk is written
        self._schemas: dict[tuple[str, bytes], int] = {}
        self._pending: list[bytes] = []  # schema and channel records for the next chunk
        self._staged_bytes = 0
        self._staged_bytes_carried = 0  # of the records a chunk left staged (a node message's members' rest)
        self._buf = np.empty(0, np.uint8)  # the chunk builder's (one chunk at a time)
        self._fill = chunk.fill_numpy if filler == "numpy" else chunk.best_fill()
        self._schema_records: list[bytes] = []
        self._channel_records: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._t_range: list[int] = []
        self._chunk_count = 0
        self._closed = False
        self._write(MAGIC)
        self._write(_record(0x01, _str("") + _str("fusionkit")))
        self.add_metadata(
            META_LOG,
            {
                "format": LOG_FORMAT,
                "version": LOG_VERSION,
                "time_origin": self.origin.as_dict(),
                "log_time": "origin + t (the record's own time t, s), ns since 1970 UTC",
                "frames": foxglove.FRAME_CONVENTION,
            },
        )
        if metadata:
            self.add_metadata(META_RUN, metadata)
        # the header and metadata reach the disk now, so a killed run still says what it was
        self._fh.flush()

    @staticmethod
    def _compressor(compression: str, level: int):
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdCompressor(level=level).compress
        if compression == "lz4":
            import lz4.frame

            return lambda data: lz4.frame.compress(data)
        return lambda data: data  # no copy: the chunk's buffer is written as it is

    # -- low level

    def _write(self, *parts) -> int:
        """Append ``parts`` (bytes-like) to the file in one system call where the OS has ``writev`` (it
        releases the GIL once, and nothing is copied to join them); the offset where they start."""
        offset = self._offset
        views = [memoryview(p).cast("B") for p in parts]
        total = sum(v.nbytes for v in views)
        fd = self._fh.fileno()
        done = os.writev(fd, views) if _WRITEV else self._fh.write(b"".join(views))
        while done < total:  # a short write: the rest
            rest, skip = [], done
            for v in views:
                if skip < v.nbytes:
                    rest.append(v[skip:])
                skip = max(0, skip - v.nbytes)
            views, total = rest, total - done
            done = os.writev(fd, views) if _WRITEV else self._fh.write(b"".join(views))
        if self._data_crc:
            for v in parts:
                self._crc = zlib.crc32(v, self._crc)
        self._offset += sum(memoryview(p).nbytes for p in parts)
        return offset

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        self._drain()
        meta = {k: v if isinstance(v, str) else json.dumps(v, default=str) for k, v in data.items()}
        rec = _record(0x0C, _str(name) + _map(meta))
        offset = self._write(rec)
        self._metadata_indexes.append(_record(0x0D, struct.pack("<QQ", offset, len(rec)) + _str(name)))

    def _schema(self, name: str, data: bytes) -> int:
        key = (name, data)
        sid = self._schemas.get(key)
        if sid is None:
            taken = {n for n, _ in self._schemas}
            base, k = name, 2
            while name in taken:  # two node messages whose types CamelCase alike: the schemas differ
                name, k = f"{base}{k}", k + 1
            sid = self._schemas[key] = len(self._schemas) + 1
            rec = _record(
                0x03,
                struct.pack("<H", sid)
                + _str(name)
                + _str(encoding.SCHEMA_ENCODING)
                + struct.pack("<I", len(data))
                + data,
            )
            self._schema_records.append(rec)
            self._pending.append(rec)
        return sid

    def _declare(self, target, topic: str, schema_id: int, meta: dict[str, str]) -> None:
        """The Channel record of ``target`` (a port's channel, a node message's, a transform's): its id now."""
        cid = len(self._channel_records) + 1
        rec = _record(
            0x04, struct.pack("<HH", cid, schema_id) + _str(topic) + _str(encoding.MESSAGE_ENCODING) + _map(meta)
        )
        self._channel_records.append(rec)
        self._pending.append(rec)
        target.set_id(cid)

    def _declare_port(self, ch: _Channel) -> None:
        """A port's own channel ``/<node>/<port>``, declared when its records are first written on it."""
        rtype = ch.rtype
        sid = self._schema(encoding.msg_type_name(rtype.name), encoding.ros2msg_schema(rtype))
        self._declare(ch, ch.topic, sid, encoding.record_type_metadata(rtype))

    def _declare_group(self, g: _Group) -> None:
        ports = [(m.port, m.topic, m.rtype) for m in g.members]
        sid = self._schema(encoding.node_msg_type_name(g.node), encoding.node_schema(g.node, ports))
        self._declare(g, g.topic, sid, encoding.node_metadata(g.node, ports))

    def _channel(self, topic: str, rtype: RecordType) -> _Channel:
        ch = self._channels.get(topic)
        if ch is not None:
            if ch.rtype is None or ch.rtype.name != rtype.name:
                raise ValueError(
                    f"channel {topic} carries {ch.rtype.name if ch.rtype else 'other'!r} records, not {rtype.name!r}"
                )
            return ch
        ch = _Channel(0, topic, rtype, encoding.layout_of(rtype).record)
        if not ch.node:  # not /<node>/<port>: never part of a node message
            self._declare_port(ch)
        self._channels[topic] = ch
        if self._foxglove and rtype.name == ATTITUDE.name and rtype.columns == ATTITUDE.columns:
            node = topic.strip("/").split("/")[0]
            tf_dtype, block = foxglove.transform_dtype(foxglove.NAV_FRAME, foxglove.body_frame(node), True)
            tsid = self._schema(foxglove.SCHEMA_NAME, foxglove.SCHEMA)
            tf = _Channel(0, foxglove.topic_for(topic), None, tf_dtype, block)
            self._declare(
                tf,
                tf.topic,
                tsid,
                {
                    "attitude_topic": topic,
                    "parent_frame_id": foxglove.NAV_FRAME,
                    "child_frame_id": foxglove.body_frame(node),
                },
            )
            ch.tf = tf
        return ch

    # -- records

    def log(self, topic: str, chunk: Chunk) -> None:
        """Stage the records of ``chunk`` on ``topic`` (a copy: the caller may reuse its arrays)."""
        self.log_outputs({"": topic}, {"": chunk})

    def log_outputs(self, topics: dict[str, str], outs: dict[str, Chunk]) -> None:
        """Stage one node's window: the records of every port of ``outs`` on its topic (``topics``: port ->
        topic), as :meth:`log` of each would (copies), with one check of the chunk size after them all.

        The runtime's hand-over: one call per node and window instead of one per port (the per-call cost is
        most of what staging a short window costs), and a node's ports of one window are staged before a
        chunk is written, so a node message's members seldom have a window staged in part."""
        channels = self._channels
        added = 0
        for port, c in outs.items():
            t = c.t
            n = t.shape[0]
            if n == 0:
                continue
            topic = topics[port]
            ch = channels.get(topic)
            if ch is None or ch.rtype is not c.rtype:
                ch = self._channel(topic, c.rtype)
            k = ch.n
            m = k + n
            if m > ch.t.shape[0]:
                ch.grow(max(2 * ch.t.shape[0], m))
            ch.t[k:m] = t
            ch.vals[k:m] = c.values
            ch.n = m
            ch.last = n
            ch.calls += 1
            added += n * ch.cost
        self._staged_bytes += added
        if self._staged_bytes >= self._chunk_size:
            self.flush_chunk()

    @property
    def counts(self) -> dict[str, int]:
        """Records logged so far (staged included), per topic."""
        return {ch.topic: ch.handed + ch.n for ch in self._channels.values() if ch.rtype is not None}

    def _check_times(self, ch: _Channel, t: np.ndarray) -> bool:
        """An error, not a clamp, when a log time ``origin + t`` falls outside 1970 .. 2038 (a ROS 2 time
        stamp); else whether the times need seconds and fraction apart (:func:`~fusionkit.log.chunk.needs_split`)."""
        # NaN propagates: one check covers finiteness too (the ufuncs' reduce: t.min()'s wrapper costs more)
        lo, hi = float(np.minimum.reduce(t)), float(np.maximum.reduce(t))
        lo_ns, hi_ns = lo * 1e9 + self._origin_ns, hi * 1e9 + self._origin_ns
        if not (lo_ns >= 0 and hi_ns <= _INT32_MAX_NS):
            bad = ~(np.isfinite(t) & (t * 1e9 + self._origin_ns >= 0) & (t * 1e9 + self._origin_ns <= _INT32_MAX_NS))
            i = int(np.argmax(bad))
            raise LogWriteError(
                f"{ch.topic}: record at t = {float(t[i])!r} s has no valid log time: origin {self.origin.iso()} plus "
                f"t must lie in 1970-01-01 .. 2038-01-19 UTC (a ROS 2 time stamp); the log does not clamp times. "
                f"Origin: {self.origin.how}"
            )
        return chunk.needs_split(max(abs(lo), abs(hi)))

    def _transform_rows(self, ch: _Channel, t: np.ndarray) -> np.ndarray:
        """The rows of the staged attitude records that get a frame transform: the first in each
        ``1 / transform_rate`` bin, so a 286 Hz estimate shows in Foxglove's 3D panel at 50 Hz for a
        sixth of the bytes (every record, when the rate is None)."""
        if self._transform_rate is None:
            return np.arange(len(t))
        # the nudge keeps a stream at exactly the rate whole: 0.02 * k * 50 may fall a hair below k
        bins = np.floor(t * self._transform_rate + 1e-6)
        first = np.empty(len(t), bool)
        first[0] = bins[0] > ch.tf.last_bin
        np.not_equal(bins[1:], bins[:-1], out=first[1:])
        ch.tf.last_bin = float(bins[-1])
        return np.flatnonzero(first)

    def _plan(self, live: list[_Channel], carry: bool) -> list[tuple]:
        """What the chunk of the ``live`` channels' staged records holds: ``("port", channel)`` for records on a
        port's own channel, ``("group", group, m)`` for the first ``m`` staged records of each member of a node
        message (their times agree bit for bit). A node's first chunk forms its group, of the ports whose
        times agree with those of the first port that has the most such companions (at least two ports);
        a later chunk writes the group when every member has records and their times agree on the first
        ``m = min(counts)``, the rest of each member's staged records (a window staged in part) waiting for
        the next chunk (``carry``; else, the last chunk, they go on the port channels); when the times do
        not agree, or a member has none, every member's records of this chunk go on their port channels."""
        plan: list[tuple] = []
        by_node: dict[str, list[_Channel]] = {}
        for ch in live:
            if ch.node:
                by_node.setdefault(ch.node, []).append(ch)
            else:
                plan.append(("port", ch))
        for node, chans in by_node.items():
            if node not in self._groups:
                most = max(ch.calls for ch in chans)
                if most < FORM_AFTER_CALLS and carry:  # too few windows to tell which ports share their times
                    plan.extend(("port", ch) for ch in chans)
                    continue
                candidates = [ch for ch in chans if ch.calls >= most - 1]
                best: list[_Channel] = []
                for lead in candidates:
                    together = [ch for ch in candidates if ch is lead or (_shared([lead, ch]) or 0) > 0]
                    if len(together) > len(best):
                        best = together
                group = _Group(node, best) if len(best) >= 2 else None
                self._groups[node] = group
                if group is not None:
                    for ch in best:
                        ch.cost = 8 * len(ch.rtype.fields)
                    best[0].cost += encoding.MESSAGE_RECORD_HEAD_SIZE + 4 + 8 + 16  # head, CDR, t, index entry
            g = self._groups[node]
            if g is None:
                plan.extend(("port", ch) for ch in chans)
                continue
            m = _shared(g.members)
            if m:
                plan.append(("group", g, m))
                if not carry:
                    plan.extend(("rest", ch) for ch in g.members if ch.n > m)
            elif m is None or not carry:  # the members' records of this chunk go on their port channels
                plan.extend(("port", ch) for ch in g.members if ch.n)
            # (m == 0: each member's records are of its last window, which the others have not logged yet: they wait)
            members = set(map(id, g.members))
            plan.extend(("port", ch) for ch in chans if id(ch) not in members)
        return plan

    def flush_chunk(self, carry: bool = True) -> None:
        """Write every staged record as one chunk (with its message indexes); with ``carry``, records of a
        node message's members past those all of them share wait for the next chunk (see :meth:`_plan`).

        On this (the nodes') thread only the time check (so that a bad time is raised here, with the
        records still staged) and the hand-over of each channel's staging arrays; the rest is the chunk
        builder's (:meth:`_build_chunk`), in the worker thread when there is one: the rows that get a
        Foxglove transform, the chunk's layout (:class:`~fusionkit.log.chunk.Block` per channel), its
        bytes (log times included) by the filler of :mod:`fusionkit.log.chunk`, compression, checksum
        and write. With the C core's filler that is three calls there that release the GIL (fill and
        CRC, compress, write), so the worker seldom waits for the nodes' thread to hand the GIL back;
        numpy's filler takes dozens of calls per chunk, each such a hand-over, so without the C core
        the layout and the bytes are made here and only the rest goes to the worker (benchmarks/speed.md,
        section 7).
        """
        live = [ch for ch in self._channels.values() if ch.rtype is not None and ch.n]
        if not live:  # schemas and channels with no message yet wait for the next chunk
            return
        # every time checked before any state changes: a bad one leaves the records staged
        splits = {ch.topic: self._check_times(ch, ch.t[: ch.n]) for ch in live}
        plan = self._plan(live, carry)
        staged: list[tuple] = []
        for item in plan:  # channels declared by the plan go into this chunk's head
            if item[0] in ("port", "rest"):
                ch = item[1]
                if not ch.id:
                    self._declare_port(ch)
                n = ch.n
                staged.append(("port", ch, n, *ch.take_staging(), splits[ch.topic]))
            else:
                g, m = item[1], item[2]
                if not g.id:
                    self._declare_group(g)
                parts = []
                for ch in g.members:
                    n = ch.n
                    t, vals = ch.take_staging()
                    if n > m:  # records past the ones all members share wait for the next chunk
                        rest = n - m
                        ch.t[:rest] = t[m:n]
                        ch.vals[:rest] = vals[m:n]
                        ch.n = rest
                        ch.handed -= rest
                        if carry:
                            self._staged_bytes_carried += rest * ch.cost
                    parts.append((ch, t, vals))
                staged.append(("group", g, m, parts, any(splits[ch.topic] for ch in g.members)))
        if not staged:  # every port waits for the rest of its node's window (members that share no record yet)
            return
        head = b"".join(self._pending)
        self._pending = []
        self._staged_bytes, self._staged_bytes_carried = self._staged_bytes_carried, 0
        if self._pool is None:
            self._build_chunk(head, staged)
            return
        if self._fill is chunk.fill_numpy:
            job = self._layout(head, staged)
            buf = np.empty(job[0], np.uint8)  # a buffer of its own: the worker may still be writing the last
            crc = self._fill_job(buf, job)
            submit = functools.partial(self._write_built, buf, job, crc)
        else:
            submit = functools.partial(self._build_chunk, head, staged)
        while len(self._inflight) >= 2:
            self._inflight.pop(0).result()
        self._inflight.append(self._pool.submit(submit))

    def _layout(self, head: bytes, staged: list) -> tuple:
        """The chunk of ``staged`` records after the records in ``head``: ``("port", channel, count, t, values,
        split)`` or ``("group", group, count, [(member, t, values)], split)`` (a node message: the first
        member's block writes the head, ``t``, its fields and the index entries, the others' only their fields).
        Its size, blocks, message index buffer, index heads (channel id, offset), the staging arrays to free
        and the log-time arrays the filler writes. Sequence numbers, message counts and the transform bins
        advance here, so chunks are laid out one after the other, in order."""
        blocks = [chunk.Block(0, np.frombuffer(head, np.uint8), raw=True)] if head else []
        heads: list[tuple[int, int]] = []  # per message index: channel id, where in the index buffer
        index_heads: list[bytes] = []
        release = []
        size, isize = len(head), 0
        stamp_arrays = []
        counts = self._counts
        origin_ns = self._origin_ns
        for kind, target, n, *rest in staged:
            stamps = np.empty(n, np.int64)  # origin + t in ns, written by the filler (the first block)
            stamp_arrays.append(stamps)
            if kind == "group":
                parts, split = rest
                ports = [(ch, vals) for ch, _, vals in parts]
                t = parts[0][1]
                release.extend(parts)
                ch0, vals0 = ports[0]
                blocks.append(
                    chunk.Block(
                        size,
                        target.tmpl,
                        n,
                        vals0,
                        stamps,
                        None,
                        ch0.cols,
                        target.seq,
                        target.offsets[0],
                        isize + 15,
                        make_stamps=True,
                        origin_ns=origin_ns,
                        split=split,
                        t=t,
                        t_at=target.t_at,
                        rest_filled=True,
                    )
                )
                for (ch, vals), at in zip(ports[1:], target.offsets[1:]):
                    blocks.append(
                        chunk.Block(size, target.tmpl, n, vals, None, None, ch.cols, values_at=at, values_only=True)
                    )
            else:
                t, vals, split = rest
                ch = target
                ports = [(ch, vals)]
                release.append((ch, t, vals))
                blocks.append(
                    chunk.Block(
                        size,
                        ch.tmpl,
                        n,
                        vals,
                        stamps,
                        None,
                        ch.cols,
                        ch.seq,
                        ch.values_at + 8,
                        isize + 15,
                        make_stamps=True,
                        origin_ns=origin_ns,
                        split=split,
                        t=t,
                        t_at=ch.values_at,
                    )
                )
            targets = [(target, n)]
            at, iat = size + target.itemsize * n, isize + 15 + 16 * n
            for ch, vals in ports:
                tf = ch.tf
                if tf is None:
                    continue
                # the Foxglove transform of the attitude records just staged
                keep = self._transform_rows(ch, t[:n])
                m = len(keep)
                if m:
                    blocks.append(
                        chunk.Block(
                            at,
                            tf.tmpl,
                            m,
                            vals,
                            stamps,
                            keep if m < n else None,
                            tf.cols,
                            tf.seq,
                            tf.values_at,
                            iat + 15,
                            stamp_at=tf.stamp_at,
                        )
                    )
                    targets.append((tf, m))
                    at += tf.itemsize * m
                    iat += 15 + 16 * m
            for tgt, m in targets:
                heads.append((tgt.id, isize))
                index_heads.append(struct.pack("<BQHI", 0x07, 6 + 16 * m, tgt.id, 16 * m))
                size += tgt.itemsize * m
                isize += 15 + 16 * m
                counts[tgt.id] = counts.get(tgt.id, 0) + m
                tgt.seq += m
        index = np.empty(isize, np.uint8)
        for (_, at), h in zip(heads, index_heads):
            index[at : at + 15] = np.frombuffer(h, np.uint8)
        return size, blocks, index, heads, release, stamp_arrays

    def _fill_job(self, buf: np.ndarray, job: tuple) -> int | None:
        """Fill the chunk's bytes into ``buf``; their CRC when the filler computed it on the way (else None)."""
        size, blocks, index, _, release, _ = job
        crc = self._fill(buf, index, blocks, crc_size=size)
        for ch, t, vals in release:
            ch.free.append((t, vals))
        return crc

    def _drain(self) -> None:
        """Wait for the chunks still being written by the worker (and raise what failed there)."""
        while self._inflight:
            self._inflight.pop(0).result()

    def _build_chunk(self, head: bytes, staged: list) -> None:
        """Lay out, fill, compress, checksum and write one chunk (the worker's job, or the nodes' thread's
        without a worker); one buffer serves every chunk, since one chunk at a time is built here."""
        job = self._layout(head, staged)
        if self._buf.size < job[0]:
            self._buf = np.empty(max(job[0], 2 * self._buf.size), np.uint8)
        buf = self._buf
        crc = self._fill_job(buf, job)
        self._write_built(buf, job, crc)

    def _write_built(self, buf: np.ndarray, job: tuple, crc: int | None) -> None:
        size, _, index, heads, _, stamp_arrays = job
        # the chunk's span, which readers seek by: the least and greatest log time (a stream may step back)
        t_min = min(int(np.minimum.reduce(s)) for s in stamp_arrays)
        t_max = max(int(np.maximum.reduce(s)) for s in stamp_arrays)
        self._write_chunk(memoryview(buf[:size]), t_min, t_max, index, heads, crc)

    def _write_chunk(
        self,
        data: memoryview,
        t_min: int,
        t_max: int,
        index: np.ndarray,
        heads: list[tuple[int, int]],
        crc: int | None = None,
    ) -> None:
        """Compress, checksum (unless the filler gave ``crc``) and write one chunk and its message indexes
        (``index``: their records; ``heads``: each one's channel and offset there), and note its chunk index."""
        compressed = self._compress(data)
        body = (
            struct.pack("<QQQI", t_min, t_max, len(data), zlib.crc32(data) if crc is None else crc)
            + _str(self._compression)
            + struct.pack("<Q", len(compressed))
        )
        head = struct.pack("<BQ", 0x06, len(body) + len(compressed)) + body
        start = self._offset
        index_start = start + len(head) + len(compressed)
        offs = b"".join(struct.pack("<HQ", cid, index_start + at) for cid, at in heads)
        # one write of the three: each write releases the GIL, and getting it back can wait for the nodes' thread
        self._write(head, compressed, index)
        self._chunk_indexes.append(
            _record(
                0x08,
                struct.pack("<QQQQ", t_min, t_max, start, index_start - start)
                + struct.pack("<I", len(offs))
                + offs
                + struct.pack("<Q", len(index))
                + _str(self._compression)
                + struct.pack("<QQ", len(compressed), len(data)),
            )
        )
        self._chunk_count += 1
        self._t_range = [
            t_min if not self._t_range else min(self._t_range[0], t_min),
            t_max if not self._t_range else max(self._t_range[1], t_max),
        ]

    def flush(self) -> None:
        self.flush_chunk(carry=False)
        self._drain()
        self._fh.flush()

    # -- the end

    def _finish(self) -> None:
        self.flush_chunk(carry=False)
        self._drain()
        if self._pending:  # channels registered but never written to
            data = b"".join(self._pending)
            compressed = self._compress(data)
            self._write(
                _record(
                    0x06,
                    struct.pack("<QQQI", 0, 0, len(data), zlib.crc32(data))
                    + _str(self._compression)
                    + struct.pack("<Q", len(compressed))
                    + compressed,
                )
            )
            self._pending = []
        self._write(_record(0x0F, struct.pack("<I", self._crc if self._data_crc else 0)))
        summary_start = self._offset
        groups: list[tuple[int, bytes]] = []
        counts = b"".join(struct.pack("<HQ", cid, n) for cid, n in sorted(self._counts.items()))
        t0, t1 = self._t_range or [0, 0]
        stats = _record(
            0x0B,
            struct.pack(
                "<QHIIIIQQ",
                sum(self._counts.values()),
                len(self._schemas),
                len(self._channel_records),
                0,
                len(self._metadata_indexes),
                self._chunk_count,
                t0,
                t1,
            )
            + struct.pack("<I", len(counts))
            + counts,
        )
        for op, recs in (
            (0x03, self._schema_records),
            (0x04, self._channel_records),
            (0x0B, [stats]),
            (0x08, self._chunk_indexes),
            (0x0D, self._metadata_indexes),
        ):
            if recs:
                groups.append((op, b"".join(recs)))
        summary = b""
        offsets = b""
        for op, blob in groups:
            offsets += _record(0x0E, struct.pack("<BQQ", op, summary_start + len(summary), len(blob)))
            summary += blob
        summary_offset_start = summary_start + len(summary)
        footer_head = struct.pack("<BQQQ", 0x02, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary + offsets))
        self._write(summary + offsets + footer_head + struct.pack("<I", crc) + MAGIC)

    def close(self, summary: dict[str, Any] | None = None) -> Path:
        """Finish the file; rename it to :attr:`path` unless ``summary`` says the run did not end ok.

        Records that cannot be logged (a log time out of range) make the run count as failed: the
        file is still finished, with the reason in its summary, and the error is raised when the run
        itself had ended ok.
        """
        if self._closed:
            return self.written
        self._closed = True
        error = None
        try:
            try:
                self.flush_chunk(carry=False)
            except LogWriteError as exc:
                error = exc
                for ch in self._channels.values():
                    ch.n = 0
                summary = dict(summary or {})
                if summary.get("status", "ok") == "ok":
                    summary |= {"status": "failed", "error": str(exc)}
                else:
                    error = None  # the run's own error is the one to report
            if summary is not None:
                self.add_metadata(META_SUMMARY, summary)
            self._finish()
        finally:
            try:
                self._drain()
            finally:
                if self._pool is not None:
                    self._pool.shutdown()
                self._fh.close()
        if summary is None or summary.get("status", "ok") == "ok":
            os.replace(self.partial, self.path)
            self.written = self.path
        if error is not None:
            raise error
        return self.written

    def __enter__(self) -> StageLogger:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.close(
                {
                    "status": "failed" if issubclass(exc_type, Exception) else "interrupted",
                    "error": f"{exc_type.__name__}: {exc}",
                }
            )
