"""What every recorded source shares: slicing by time, the bad-record policy, reading in blocks of rows.

A recording that fits in one block (``block_rows``) is converted and sanitised whole when the node is
built. A longer one is read block by block as the windows advance (:meth:`RecordedSource._set_blocks`), so
memory holds two or three blocks whatever the recording's length (a block is sanitised once the next one
is read, so that a stamp far ahead at its end is told from a real jump); the records handed out are the
same, bit for bit, as the whole-file reading's (tests/sources/test_windowed.py). What differs for a long
recording:
counters grow as it is read rather than all at construction, a ``fail`` policy stops the run when the bad
record is reached (the row it names counts from the block's start), and gaps are judged against each
block's own median interval.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import numpy as np

from .. import frames
from ..node import NodeContext, Param, Source
from ..records import BUILTIN_TYPES, GPS, Chunk
from ..sanitize import (
    GAP_FACTOR,
    POLICIES,
    BadRecordError,
    describe_non_increasing,
    drop_ahead,
    running_previous,
    sanitize,
)

POLICY_PARAM = Param(
    "policy", "str", "drop", choices=POLICIES, doc="bad-record policy for the sensor streams (see fusionkit.sanitize)"
)


def resolve_path(path: str, ctx: NodeContext) -> Path:
    """``path`` resolved against the config's folder ``ctx.base_dir`` when it is relative."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else Path(ctx.base_dir) / p


def require_file(path: Path, what: str) -> Path:
    """``path`` if it exists, else FileNotFoundError naming it and what it should be."""
    if not path.exists():
        raise FileNotFoundError(f"{what} {str(path)!r} does not exist")
    return path


BLOCK_ROWS_PARAM = Param(
    "block_rows",
    "int",
    1 << 17,
    minimum=16,
    doc="rows read at a time from a long recording (memory holds about two blocks of "
    "every stream); the result does not depend on it",
)

DURATION_PARAM = Param(
    "duration",
    "float",
    None,
    unit="s",
    minimum=0.0,
    nullable=True,
    doc="read only the first this many seconds of the recording (default: all of it)",
)


class RecordedSource(Source):
    """A source whose streams are loaded, converted and sanitised in full when it is built.

    Subclasses call :meth:`_set_streams` once from ``__init__``. Every output port declared in
    :attr:`outputs` that was not given returns empty chunks.
    """

    def _set_streams(self, streams: Mapping[str, Chunk], sanitized: tuple[str, ...]) -> None:
        """Store the streams; those named in ``sanitized`` go through the ``policy`` param first.

        Streams left out of ``sanitized`` (a reference whose NaN rows mark occlusions) keep their NaN
        values; only records whose time is not after the previous one are removed (and counted), since
        no stream may run backwards.
        """
        unknown = set(streams) - {p.name for p in self.outputs}
        if unknown:
            raise ValueError(f"{type(self).__name__}: streams {sorted(unknown)} have no output port")
        self._streams: dict[str, Chunk] = {}
        limit = self.p.get("duration")
        if limit is not None:
            t0 = min((c.t[0] for c in streams.values() if len(c)), default=0.0)
            streams = {port: c.split_at(t0 + limit)[0] for port, c in streams.items()}
        memo: dict = {}  # streams of one clock share their gap test
        for port, chunk in streams.items():
            c = (
                sanitize(chunk, self.p["policy"], self.ctx, port, gap_memo=memo)
                if port in sanitized
                else self._time_ordered(chunk, port)
            )
            self._streams[port] = Chunk.of_arrays(c.rtype, c.t, c.values, ordered=True)  # both leave t increasing
        known = {rt.name: rt for rt in (*BUILTIN_TYPES, *self.record_types)}
        self._empty = {p.name: Chunk.empty(known[p.types[0]]) for p in self.outputs}
        self._cursor = {port: 0 for port in self._streams}
        self._unfinished = {port for port, c in self._streams.items() if len(c)}

    def _time_ordered(
        self,
        chunk: Chunk,
        port: str,
        last_t: float = -np.inf,
        later_t: float = np.inf,
        ahead_out: list[np.ndarray] | None = None,
    ) -> Chunk:
        """``chunk`` without the records whose time is not finite and after every earlier one (the policy's rule),
        nor those stamped far ahead of the records around them (:func:`fusionkit.sanitize.ahead_rows`)."""
        t = chunk.t
        if len(t) and bool(np.isfinite(t).all()) and t[0] > last_t and t[-1] < later_t and bool((t[1:] > t[:-1]).all()):
            return chunk  # in order already (one pass): nothing to drop
        policy = self.p.get("policy", "fail")
        ahead = drop_ahead(t, last_t, later_t, GAP_FACTOR, policy, self.ctx, port, ahead_out)
        prev = running_previous(t if ahead is None else np.where(ahead, -np.inf, t), last_t)
        bad = ~np.isfinite(t) | (t <= prev)
        if ahead is not None:
            bad &= ~ahead
        if bad.any() and policy == "fail":
            i = int(np.argmax(bad))
            raise BadRecordError(
                f"{self.ctx.name}: stream {port!r}, row {i}: timestamp {float(t[i])!r} is not after "
                f"the previous {float(prev[i])!r}; set the source's policy to 'drop' or 'hold' "
                "to accept such records"
            )
        self.ctx.count(f"{port}.non_increasing", int(bad.sum()))
        if bad.any():
            self.ctx.warn(describe_non_increasing(port, t, prev, bad))
        drop = bad if ahead is None else bad | ahead
        return Chunk(chunk.rtype, t[~drop], chunk.values[~drop]) if drop.any() else chunk

    # -- reading in blocks -----------------------------------------------------------------------

    def _set_blocks(
        self, blocks: Iterable[Mapping[str, Chunk]], sanitized: tuple[str, ...], end_time: float = math.inf
    ) -> None:
        """Streams given as successive blocks of rows (converted, not yet sanitised), in recording order.

        One block: :meth:`_set_streams` on it (the whole-file reading). More: kept as an iterator and read
        as the windows need, each block sanitised with the state the previous ones left (the last time and,
        for ``hold``, the last finite value of each column), so that the records are those of the whole file.
        ``end_time``: the last record's time if known (for progress display), else inf.
        """
        self._blocks = iter(blocks)
        first = next(self._blocks, None)
        second = next(self._blocks, None) if first is not None else None
        self._windowed = second is not None
        if not self._windowed:
            self._set_streams(first or {}, sanitized)
            return
        ports = set(first) | set(second)
        unknown = ports - {p.name for p in self.outputs}
        if unknown:
            raise ValueError(f"{type(self).__name__}: streams {sorted(unknown)} have no output port")
        known = {rt.name: rt for rt in (*BUILTIN_TYPES, *self.record_types)}
        self._empty = {p.name: Chunk.empty(known[p.types[0]]) for p in self.outputs}
        self._sanitized = sanitized
        self._end_estimate = end_time
        # per port, the sanitised blocks not yet handed out (a list: no copy of a block per ingest), the first
        # from row self._pos[port] on
        self._buf: dict[str, list[Chunk]] = {port: [] for port in ports}
        self._pos = dict.fromkeys(ports, 0)
        self._last_t = dict.fromkeys(ports, -np.inf)
        self._last_row: dict[str, np.ndarray | None] = dict.fromkeys(ports)
        self._finished: set[str] = set()
        limit = self.p.get("duration")
        t0 = min((c.t[0] for c in first.values() if len(c)), default=0.0)
        self._t_limit = None if limit is None else t0 + limit
        self._more = True
        self._until = -math.inf
        # a block is sanitised once the next one has been read: a stamp far ahead at a block's end is told
        # from a real jump by the record that follows it (fusionkit.sanitize.ahead_rows)
        self._pending: Mapping[str, Chunk] | None = second
        self._ingest(first, second)

    def _read_block(self) -> None:
        """Sanitise the block read last (knowing the one after it) and read the next."""
        block = next(self._blocks, None)
        pending, self._pending = self._pending, block
        if pending is not None:
            self._ingest(pending, block)
        if block is None:
            self._more = False

    def _ingest(self, block: Mapping[str, Chunk], after: Mapping[str, Chunk] | None = None) -> None:
        """Sanitise ``block`` into the buffers; ``after``: the next block (None: this is the last)."""
        self._until = max(self._until, getattr(block, "until", -math.inf))
        memo: dict = {}  # streams of one clock share their gap test
        for port, chunk in block.items():
            if port in self._finished:
                continue
            if self._t_limit is not None:
                chunk, rest = chunk.split_at(self._t_limit)
                if len(rest):
                    self._finished.add(port)
            nxt = after.get(port) if after is not None else None
            later = float(nxt.t[0]) if nxt is not None and nxt.t.shape[0] and math.isfinite(nxt.t[0]) else math.inf
            ahead: list[np.ndarray] = []
            if port in self._sanitized:
                out = sanitize(
                    chunk,
                    self.p["policy"],
                    self.ctx,
                    port,
                    last_t=self._last_t[port],
                    last_row=self._last_row[port],
                    later_t=later,
                    ahead_out=ahead,
                    gap_memo=memo,
                )
                self._last_row[port] = _last_finite(chunk.values, self._last_row[port])
            else:
                out = self._time_ordered(chunk, port, self._last_t[port], later, ahead)
            t = chunk.t
            if ahead:  # a damaged stamp far ahead is no time the next records must follow
                t = np.where(ahead[0], -np.inf, t)
            finite = np.isfinite(t)
            if finite.all():
                if len(t):
                    self._last_t[port] = max(self._last_t[port], float(t.max()))
            elif finite.any():
                self._last_t[port] = max(self._last_t[port], float(t[finite].max()))
            if len(out):
                # both leave t strictly increasing after the stream's earlier records
                self._buf[port].append(Chunk.of_arrays(out.rtype, out.t, out.values, ordered=True))
        if self._finished >= set(self._buf) or self._until == math.inf:
            self._more = False
        # how far every unfinished stream has been read: the windows before it need no further block
        self._read_until = min((self._last_t[p] for p in self._buf if p not in self._finished), default=math.inf)

    def stream(self, port: str) -> Chunk:
        """The whole (converted, sanitised) stream of ``port``; empty when the recording has none."""
        if self._windowed:
            raise RuntimeError(
                f"{self.ctx.name}: the recording is read in blocks of {self.p.get('block_rows')} rows; "
                "it has no whole stream in memory: read() it, or raise block_rows"
            )
        return self._streams.get(port, self._empty[port])

    def start_time(self) -> float:
        if self._windowed:
            ts = [parts[0].t[self._pos[port]] for port, parts in self._buf.items() if parts]
        else:
            ts = [c.t[0] for c in self._streams.values() if len(c)]
        return float(min(ts)) if ts else 0.0

    def end_time(self) -> float:
        if self._windowed:
            return self._end_estimate
        ts = [c.t[-1] for c in self._streams.values() if len(c)]
        return float(max(ts)) if ts else 0.0

    def read(self, t_end: float) -> dict[str, Chunk]:
        if self._windowed:
            return self._read_blocks(t_end)
        out = dict(self._empty)
        cursor = self._cursor
        shared: tuple[np.ndarray | None, int, int, np.ndarray | None] = (
            None,
            -1,
            -1,
            None,
        )  # (time array, start, stop, its slice): streams of one clock share it
        for port, chunk in self._streams.items():
            start = cursor[port]
            t = chunk.t
            if start >= t.shape[0] or t[start] >= t_end:
                continue  # nothing new on this port: its empty chunk
            if t is not shared[0] or start != shared[1]:
                stop = int(t.searchsorted(t_end, side="left"))
                shared = (t, start, stop, t[start:stop])
            stop = shared[2]
            cursor[port] = stop
            out[port] = Chunk.of_arrays(chunk.rtype, shared[3], chunk.values[start:stop], True)
            if stop >= t.shape[0]:
                self._unfinished.discard(port)
        return out

    def next_time(self) -> float:
        """The time of the next record :meth:`read` returns; inf when none is left (reads blocks as needed)."""
        if not self._windowed:
            cursor = self._cursor
            return min(
                (float(c.t[cursor[port]]) for port, c in self._streams.items() if cursor[port] < c.t.shape[0]),
                default=math.inf,
            )
        while True:
            nxt = min(
                (float(parts[0].t[self._pos[port]]) for port, parts in self._buf.items() if parts), default=math.inf
            )
            # as in _read_blocks: no unread block can hold a record before nxt once every stream is read up to it
            if not (self._more and self._until < nxt and self._read_until < nxt):
                return nxt
            self._read_block()

    def _read_blocks(self, t_end: float) -> dict[str, Chunk]:
        # a later row with t < t_end would be dropped as not after the times already read
        while self._more and self._until < t_end and self._read_until < t_end:
            self._read_block()
        out = dict(self._empty)
        pos = self._pos
        of_arrays = Chunk.of_arrays
        # (time array, start, stop, its slice): streams of one clock share it, so it is cut once per window
        shared_t, shared_start, shared_stop, shared_slice = None, -1, -1, None
        for port, parts in self._buf.items():
            if not parts:
                continue
            c, start = parts[0], pos[port]
            t = c.t
            if t is shared_t and start == shared_start:
                stop = shared_stop
            else:
                stop = int(t.searchsorted(t_end, side="left"))
                shared_t, shared_start, shared_stop, shared_slice = t, start, stop, t[start:stop]
            if stop < t.shape[0]:  # the usual case: the window ends inside the first block
                if stop > start:
                    out[port] = of_arrays(c.rtype, shared_slice, c.values[start:stop], True)
                    pos[port] = stop
                continue
            pieces = [of_arrays(c.rtype, shared_slice, c.values[start:], True)] if t.shape[0] > start else []
            parts.pop(0)
            pos[port] = 0
            while parts:  # a window across a block edge
                c = parts[0]
                stop = int(c.t.searchsorted(t_end, side="left"))
                if stop:
                    pieces.append(of_arrays(c.rtype, c.t[:stop], c.values[:stop], True))
                if stop < c.t.shape[0]:
                    pos[port] = stop
                    break
                parts.pop(0)
            if pieces:
                # only the window's own rows are copied
                out[port] = (
                    pieces[0]
                    if len(pieces) == 1
                    else of_arrays(
                        pieces[0].rtype,
                        np.concatenate([c.t for c in pieces]),
                        np.concatenate([c.values for c in pieces]),
                        ordered=True,
                    )
                )
        return out

    def close(self) -> None:
        """Stop reading: a recording read in blocks closes its file (also when the run fails)."""
        close = getattr(self._blocks, "close", None) if self._windowed else None
        if close is not None:
            close()

    @property
    def exhausted(self) -> bool:
        if self._windowed:
            return not self._more and not any(self._buf.values())
        return not self._unfinished

    _windowed = False


class Block(dict):
    """A block of streams (port -> Chunk) that also says ``until``: no later block has a record before it.

    A source whose streams are not row-aligned (a bag's topics, each at its own rate, one of them perhaps
    empty) gives it, so that a port with no record in a block does not make the reading run ahead.
    """

    def __init__(self, *args, until: float = -math.inf, **kw) -> None:
        super().__init__(*args, **kw)
        self.until = until


def _last_finite(values: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
    """Per column, the last finite value of ``values`` (n, k), else ``prev``'s (NaN if None): hold's carry."""
    if len(values) and np.isfinite(values[-1]).all():
        return values[-1].copy()
    out = np.full(values.shape[1], np.nan) if prev is None else prev.copy()
    ok = np.isfinite(values)
    for j in range(values.shape[1]):
        idx = np.flatnonzero(ok[:, j])
        if len(idx):
            out[j] = values[idx[-1], j]
    return out


def row_blocks(n: int, rows: int) -> Iterator[tuple[int, int]]:
    """``(start, stop)`` of successive blocks of ``rows`` rows covering ``range(n)``."""
    for a in range(0, n, rows):
        yield a, min(a + rows, n)


def gps_chunk(t: np.ndarray, v_ned: np.ndarray, valid: np.ndarray) -> Chunk:
    """A GPS chunk from NED velocities (n, 3), m/s: course in [0, 2 pi) from north clockwise, speed."""
    v_ned = np.asarray(v_ned, float).reshape(-1, 3)
    course = frames.course_from_velocity(v_ned[:, 0], v_ned[:, 1])
    speed = np.hypot(v_ned[:, 0], v_ned[:, 1])
    return Chunk(GPS, t, np.column_stack([course, speed, v_ned, np.asarray(valid, float)]))
