"""What every source that holds its streams in memory shares: slicing by time, the bad-record policy."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from .. import frames
from ..node import NodeContext, Param, Source
from ..records import BUILTIN_TYPES, GPS, Chunk
from ..sanitize import POLICIES, BadRecordError, describe_non_increasing, sanitize

POLICY_PARAM = Param("policy", "str", "drop", choices=POLICIES,
                     doc="bad-record policy for the sensor streams (see fusionkit.sanitize)")


def resolve_path(path: str, ctx: NodeContext) -> Path:
    """``path`` resolved against the config's folder ``ctx.base_dir`` when it is relative."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else Path(ctx.base_dir) / p


def require_file(path: Path, what: str) -> Path:
    """``path`` if it exists, else FileNotFoundError naming it and what it should be."""
    if not path.exists():
        raise FileNotFoundError(f"{what} {str(path)!r} does not exist")
    return path


DURATION_PARAM = Param("duration", "float", None, unit="s", minimum=0.0, nullable=True,
                       doc="read only the first this many seconds of the recording (default: all of it)")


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
        for port, chunk in streams.items():
            c = sanitize(chunk, self.p["policy"], self.ctx, port) if port in sanitized else self._time_ordered(chunk, port)
            self._streams[port] = Chunk.of_arrays(c.rtype, c.t, c.values, ordered=True)   # both leave t increasing
        known = {rt.name: rt for rt in (*BUILTIN_TYPES, *self.record_types)}
        self._empty = {p.name: Chunk.empty(known[p.types[0]]) for p in self.outputs}
        self._cursor = {port: 0 for port in self._streams}
        self._unfinished = {port for port, c in self._streams.items() if len(c)}

    def _time_ordered(self, chunk: Chunk, port: str) -> Chunk:
        """``chunk`` without the records whose time is not finite and after every earlier one (the policy's rule)."""
        t = chunk.t
        prev = np.maximum.accumulate(np.concatenate([[-np.inf], np.where(np.isfinite(t), t, -np.inf)]))[:-1]
        bad = ~np.isfinite(t) | (t <= prev)
        if bad.any() and self.p.get("policy", "fail") == "fail":
            i = int(np.argmax(bad))
            raise BadRecordError(f"{self.ctx.name}: stream {port!r}, row {i}: timestamp {float(t[i])!r} is not after "
                                 f"the previous {float(prev[i])!r}; set the source's policy to 'drop' or 'hold' "
                                 "to accept such records")
        self.ctx.count(f"{port}.non_increasing", int(bad.sum()))
        if bad.any():
            self.ctx.warn(describe_non_increasing(port, t, prev, bad))
        return Chunk(chunk.rtype, t[~bad], chunk.values[~bad])

    def stream(self, port: str) -> Chunk:
        """The whole (converted, sanitised) stream of ``port``; empty when the recording has none."""
        return self._streams.get(port, self._empty[port])

    def start_time(self) -> float:
        ts = [c.t[0] for c in self._streams.values() if len(c)]
        return float(min(ts)) if ts else 0.0

    def end_time(self) -> float:
        ts = [c.t[-1] for c in self._streams.values() if len(c)]
        return float(max(ts)) if ts else 0.0

    def read(self, t_end: float) -> dict[str, Chunk]:
        out = dict(self._empty)
        cursor = self._cursor
        for port, chunk in self._streams.items():
            start = cursor[port]
            t = chunk.t
            if start >= t.shape[0] or t[start] >= t_end:
                continue   # nothing new on this port: its empty chunk
            stop = int(t.searchsorted(t_end, side="left"))
            cursor[port] = stop
            out[port] = chunk.slice(start, stop)
            if stop >= t.shape[0]:
                self._unfinished.discard(port)
        return out

    @property
    def exhausted(self) -> bool:
        return not self._unfinished



def gps_chunk(t: np.ndarray, v_ned: np.ndarray, valid: np.ndarray) -> Chunk:
    """A GPS chunk from NED velocities (n, 3), m/s: course in [0, 2 pi) from north clockwise, speed."""
    v_ned = np.asarray(v_ned, float).reshape(-1, 3)
    course = frames.course_from_velocity(v_ned[:, 0], v_ned[:, 1])
    speed = np.hypot(v_ned[:, 0], v_ned[:, 1])
    return Chunk(GPS, t, np.column_stack([course, speed, v_ned, np.asarray(valid, float)]))
