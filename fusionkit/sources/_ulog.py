"""A PX4 ULog's data section read a block at a time: pyulog parses a whole file into memory, this does not.

The format (docs.px4.io, "ULog File Format"): a 16-byte header (magic, version, start timestamp in us),
the definitions (flag bits 'B', formats 'F', info and parameters), then the data section: subscriptions
'A' (a msg_id for a format and a multi-instance id) and data messages 'D' (msg_id, then the fields packed
little endian), among logged strings, parameter changes, dropouts and sync messages. Every message is
``uint16 size, uint8 type`` and ``size`` bytes.

Only the data messages of the chosen topics (and instance) are gathered, as numpy structured rows, with
the field names and types pyulog gives them (nested types flattened as ``a.b``, arrays as ``x[0]``,
trailing padding dropped), so each block is a piece of what pyulog's ``ULog(...).data_list`` holds.
What pyulog does with damage is done here too: a data message whose size is not its format's is
skipped; a file cut short ends with its last whole message; a corrupted header (type 0, size 0 or more
than 10,000 bytes) is stepped over one byte at a time, to the next sync sequence while the file has one;
data appended after a crash (flag bits) is read segment by segment, each with its own subscriptions.
Two differences, in logs PX4 does not write: a msg_id subscribed a second time keeps the rows read
before (pyulog drops them), and a topic found in two segments of appended data is one array here (two
datasets in pyulog).
tests/sources/test_ulog_blocks.py compares the two on the PX4 logs and on logs written, cut and damaged
by the test.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

MAGIC = b"\x55\x4c\x6f\x67\x01\x12\x35"
SYNC = b"\x2f\x73\x13\x20\x25\x0c\xbb\x12"
# pyulog's types (bool and char as int8, as pyulog reads them)
_TYPES = {
    "int8_t": "<i1",
    "uint8_t": "<u1",
    "int16_t": "<i2",
    "uint16_t": "<u2",
    "int32_t": "<i4",
    "uint32_t": "<u4",
    "int64_t": "<i8",
    "uint64_t": "<u8",
    "float": "<f4",
    "double": "<f8",
    "bool": "<i1",
    "char": "<i1",
}
_FORMAT, _DATA, _ADD, _FLAGS, _LOGGING, _TAGGED = (ord(c) for c in "FDABLC")
# the types each section handles (as pyulog's two loops do); any other is checked for corruption
_DEFINITION_TYPES = {ord(c) for c in "IMFPQALCB"}
_DATA_TYPES = {ord(c) for c in "IMPQALCDOS"}
_MAX_SIZE = 10_000  # pyulog's bound on a plausible message
_READ = 1 << 20


class ULogError(ValueError):
    """The file is not a ULog, or one this reader (and pyulog) cannot read."""


@dataclass(frozen=True)
class _Sub:
    name: str
    multi_id: int
    dtype: np.dtype


def _fields(formats: dict[str, list], name: str, prefix: str = "") -> list[tuple[str, str]]:
    """The flattened ``(field name, type)`` of format ``name``, as pyulog names them."""
    out: list[tuple[str, str]] = []
    for type_name, n, field in formats[name]:
        names = [f"{prefix}{field}[{i}]" for i in range(n)] if n > 0 else [f"{prefix}{field}"]
        for full in names:
            if type_name in _TYPES:
                out.append((full, type_name))
            else:
                out.extend(_fields(formats, type_name, full + "."))
    return out


def topic_dtype(formats: dict[str, list], name: str) -> np.dtype:
    """The packed little-endian row of topic ``name``, trailing ``_padding`` fields dropped (pyulog's layout)."""
    fields = _fields(formats, name)
    while fields and fields[-1][0].startswith("_padding"):
        fields.pop()
    return np.dtype([(f, _TYPES[t]) for f, t in fields])


def _text(b: bytes) -> str:
    return b.decode("utf-8", "ignore")


def _format(body: bytes) -> tuple[str, list[tuple[str, int, str]]]:
    """A format message ``name:type field;type[n] field;...`` as ``(name, [(type, n, field), ...])``."""
    name, _, spec = _text(body).partition(":")
    fields = []
    for item in spec.split(";"):
        if not item:
            continue
        type_str, field = item.split(" ")[:2]
        if "[" in type_str:
            n = int(type_str[type_str.index("[") + 1 : type_str.index("]")])
            if not 0 <= n <= 0xFFFF:
                raise ValueError(f"invalid array size {n}")
            type_str = type_str[: type_str.index("[")]
        else:
            n = 0
        fields.append((type_str, n, field))
    return name, fields


class ULogData:
    """The header and definitions of a ULog file, and :meth:`blocks` of its data section's chosen topics."""

    def __init__(self, path: str | Path, topics: Iterable[str], instance: int | None = 0) -> None:
        self.path = Path(path)
        self.topics = set(topics)
        self.instance = instance
        with open(self.path, "rb") as fh:
            head = fh.read(16)
            if len(head) != 16:
                raise ULogError("Invalid file format (Header too short)")
            if head[:7] != MAGIC:
                raise ULogError("Invalid file format (Failed to parse header)")
            self.version = head[7]
            (self.start_timestamp,) = struct.unpack_from("<Q", head, 8)
            self.formats: dict[str, list] = {}
            self.appended: list[int] = []
            self.data_start = self._definitions(fh)
        self.size = self.path.stat().st_size

    def _definitions(self, fh) -> int:
        """Read the definitions section; the offset where the data section starts."""
        p = 16
        while True:
            fh.seek(p)
            head = fh.read(3)
            if len(head) < 3:
                return p
            size, typ = struct.unpack("<HB", head)
            body = fh.read(size)
            if typ in (_ADD, _LOGGING, _TAGGED):
                return p
            try:
                if typ == _FORMAT:
                    name, fields = _format(body)
                    self.formats[name] = fields
                elif typ == _FLAGS:
                    incompat = body[8:16]
                    if incompat[0] & ~1 or any(incompat[1:8]):
                        raise ULogError("Unknown incompatible flag set: cannot parse the log")
                    offsets = list(struct.unpack_from("<3Q", body, 16))
                    while offsets and offsets[-1] == 0:
                        offsets.pop()
                    self.appended = offsets if incompat[0] & 1 else []
                elif typ not in _DEFINITION_TYPES and (typ == 0 or size == 0 or size > _MAX_SIZE):
                    p += 1  # a corrupted header: step one byte on
                    continue
            except (IndexError, ValueError, KeyError, struct.error) as exc:
                if isinstance(exc, ULogError):
                    raise
            p += 3 + size

    def blocks(self, rows: int = 1 << 17) -> Iterator[dict[str, np.ndarray]]:
        """The chosen topics' rows, ``rows`` data messages (of all chosen topics together) at a time, in file
        order: topic name -> structured array (pyulog's fields). The last block may be shorter; a topic
        with no message in a block is absent from it."""
        segments = [self.data_start, *self.appended]
        ends = [*self.appended, None]
        room = [rows]  # messages still to go into this block, counted down by the segment walk
        blocks = 0
        with open(self.path, "rb") as fh:
            acc: dict[str, list[np.ndarray]] = {}
            for start, until in zip(segments, ends):
                for got, full in self._segment(fh, start, until, room):
                    for name, arr in got.items():
                        acc.setdefault(name, []).append(arr)
                    if full:
                        yield {k: v[0] if len(v) == 1 else np.concatenate(v) for k, v in acc.items()}
                        acc, room[0], blocks = {}, rows, blocks + 1
            if acc or not blocks:
                yield {k: v[0] if len(v) == 1 else np.concatenate(v) for k, v in acc.items()}

    def _segment(self, fh, start: int, until: int | None, room: list[int]):
        """``(rows gathered, block full)`` pairs for one segment of the data section, its own subscriptions.

        Messages are walked in a buffer of about 1 MiB; the chosen data messages' offsets there are gathered
        into rows (one numpy gather per topic) when the buffer is refilled or a block is full.
        """
        subs: dict[int, _Sub] = {}
        want: dict[int, list[int]] = {}  # msg_id -> offsets of its rows in buf (chosen topics only)
        sizes: dict[int, int] = {}
        has_sync = True
        limit = until if until is not None else 1 << 62
        base, buf, p = start, b"", 0  # buf holds the file from offset base on

        def gather() -> dict[str, np.ndarray]:
            out: dict[str, list[np.ndarray]] = {}
            u = np.frombuffer(buf, np.uint8)
            for mid, offs in want.items():
                if offs:
                    sub = subs[mid]
                    idx = np.asarray(offs, np.int64)[:, None] + np.arange(sub.dtype.itemsize)
                    out.setdefault(sub.name, []).append(u[idx].view(sub.dtype).reshape(len(offs)))
                    offs.clear()
            return {k: v[0] if len(v) == 1 else np.concatenate(v) for k, v in out.items()}

        while True:
            n = len(buf)
            if p + 3 > n or p + 3 + (buf[p] | buf[p + 1] << 8) > n:
                # refill: what was gathered goes out first (its offsets are into this buffer)
                got = gather()
                if got:
                    yield got, False
                fh.seek(base + n)
                more = fh.read(_READ)
                if not more:
                    return
                buf, base, p = buf[p:] + more, base + p, 0
                n = len(buf)
                if p + 3 > n or p + 3 + (buf[p] | buf[p + 1] << 8) > n:
                    return  # the file ends inside this message: cut short
            size = buf[p] | buf[p + 1] << 8
            typ = buf[p + 2]
            end = p + 3 + size
            if base + end > limit:
                return
            if typ == _DATA:
                mid = buf[p + 3] | buf[p + 4] << 8
                offs = want.get(mid)
                if offs is not None and size - 2 == sizes[mid]:
                    offs.append(p + 5)
                    room[0] -= 1
                    if room[0] == 0:
                        p = end
                        yield gather(), True  # the caller starts the next block (room) before resuming
                        continue
            elif typ == _ADD:
                body = buf[p + 3 : end]
                try:
                    multi_id, mid = body[0], int.from_bytes(body[1:3], "little")
                    name = _text(body[3:])
                    dtype = topic_dtype(self.formats, name)
                except (IndexError, KeyError, ValueError):
                    dtype = None  # pyulog counts it as corruption and goes on
                    name = ""
                if dtype is not None:
                    if mid in want and any(want[mid]):
                        got = gather()
                        if got:
                            yield got, False
                    want.pop(mid, None)
                    subs[mid] = _Sub(name, multi_id, dtype)
                    if name in self.topics and (self.instance is None or multi_id == self.instance):
                        want[mid] = []
                        sizes[mid] = dtype.itemsize
            elif typ not in _DATA_TYPES:
                if typ == 0 or size == 0 or size > _MAX_SIZE:
                    end = p + 1  # a corrupted header: one byte on, then to the next sync sequence
                    if has_sync:
                        at = self._find_sync(fh, base + end, None)
                        if at is None:
                            has_sync = False
                        else:
                            end = at - base
                elif has_sync:  # an unknown message type: a sync sequence may hide in its payload
                    at = buf.find(SYNC, p + 3, end)
                    if at >= 0:
                        end = at + len(SYNC)
                if end > len(buf) or end < 0:
                    got = gather()
                    if got:
                        yield got, False
                    buf, base, p = b"", base + end, 0
                    continue
            p = end

    @staticmethod
    def _find_sync(fh, offset: int, stop: int | None) -> int | None:
        """The file offset just after the next sync sequence from ``offset`` (before ``stop``), or None."""
        pos = offset
        while stop is None or pos < stop:
            fh.seek(pos)
            chunk = fh.read(_READ)
            if len(chunk) < len(SYNC):
                return None
            at = chunk.find(SYNC)
            if at >= 0:
                return pos + at + len(SYNC)
            pos += len(chunk) - len(SYNC) + 1
        return None
