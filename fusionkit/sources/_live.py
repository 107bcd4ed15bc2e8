"""What the live sources share: a reader thread feeding a bounded queue, the clock model, dropouts.

A live source reads a device (a serial port, a UDP socket) that delivers records at its own pace. A
reader thread receives bytes, splits them into lines, stamps each line on the run clock and parses it
into records, which wait in a bounded queue; the runtime, in real time, asks the source for every
record before the wall-clock window's end (:meth:`LiveSource.read`), so nothing in the window loop
ever blocks on the device.

Time stamps (the clock model, stated in the log's metadata):

* ``host``: the host's monotonic clock at reception, on the run clock (seconds since the run started);
* ``device``: the device's own time stamps, shifted onto the run clock by an offset, the largest
  (reception time - device time) seen so far. So a record is never stamped before it arrived (it could
  not then be handed to a window that has closed), the device's sample spacing is kept, and only a
  reception later than any before moves the offset forward. A device clock running fast against the
  host's adds its drift to the latency.

Dropouts: a device that stops sending gives a warning after ``stall_timeout`` (and one when it sends
again); garbage (a line that does not parse) is counted and the first few are quoted in warnings; a
device that goes away (unplugged: the read fails) gives a warning, and the reader reopens it every
half second while ``reconnect`` is on, else the source ends. The estimators see a gap, as on any
dropout. Nothing in the reader thread raises into the run: its errors become warnings.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any, Callable, Mapping

import numpy as np

from .. import frames
from ..node import NodeContext, Param, Source
from ..records import ACCEL, GYRO, MAG, Chunk
from ..sanitize import sanitize
from ._recorded import POLICY_PARAM

LIVE_PARAMS = (
    Param(
        "duration",
        "float",
        None,
        unit="s",
        minimum=0.0,
        nullable=True,
        doc="end the source after this long (default: run until Ctrl-C)",
    ),
    Param(
        "stall_timeout", "float", 1.0, unit="s", minimum=0.01, doc="warn when the device has sent nothing for this long"
    ),
    Param(
        "reconnect",
        "bool",
        True,
        doc="reopen a device that went away (unplugged) every 0.5 s; off: the source ends with a warning",
    ),
    Param(
        "queue_size",
        "int",
        100_000,
        minimum=16,
        doc="records waiting for the runtime at most; more are dropped and counted (overflow)",
    ),
    POLICY_PARAM,
)

_MAX_LINE = 4096  # bytes without a newline before the buffer is called garbage
_REOPEN_S = 0.5
_WARN_QUOTES = 3  # garbage lines quoted in warnings
_JUMP_S = 1.0  # a device time this far ahead of its reception is a clock jump


class DeviceGone(Exception):
    """The device went away (unplugged, closed): the reader reopens it or ends."""


class LiveSource(Source):
    """Base of the live sources. Subclasses implement :meth:`_open`, :meth:`_read_bytes`, :meth:`_close_device`,
    :meth:`_parse_line` (one line -> records), :meth:`_to_chunks` and :meth:`describe`."""

    live = True
    time_source = "host"  # or "device" (subclasses set it from their params)
    sanitized_ports: tuple[str, ...] | None = None  # ports the bad-record policy applies to (None: all)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self._lock = threading.Lock()
        self._queue: deque = deque()
        self._events: deque = deque()  # (kind, message) from the reader thread, for ctx.warn
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._clock: Callable[[], float] = time.monotonic
        self._t_start = 0.0
        self._offset = -math.inf  # device -> run clock
        self._last_rx = None  # run-clock time of the last line received
        self._stalled = False
        self._gone = False  # the reader ended (device gone without reconnect, or EOF)
        self._ended_at: float | None = None
        self._pending: dict[str, list] = {}
        self._last_t: dict[str, float] = {}
        self._last_row: dict[str, np.ndarray] = {}
        self._garbage_quoted = 0
        self._t_read = -math.inf

    # -- what subclasses provide ---------------------------------------------------------------
    def describe(self) -> str:
        """The device, for messages ("serial port /dev/ttyUSB0")."""
        raise NotImplementedError

    def _open(self) -> None:
        raise NotImplementedError

    def _read_bytes(self) -> bytes | None:
        """Bytes received (b"" when none within a short timeout); None at the end of a file; raises
        DeviceGone or OSError when the device went away."""
        raise NotImplementedError

    def _close_device(self) -> None:
        raise NotImplementedError

    def _parse_line(self, line: str, t_rx: float) -> list[tuple[str, float | None, Any]]:
        """Records of one line: (port, device time s or None, row); raises ValueError for garbage."""
        raise NotImplementedError

    def _to_chunks(self, port: str, t: np.ndarray, rows: list) -> Chunk:
        """The records of ``port`` (rows as :meth:`_parse_line` gave them) as a chunk, canonical units."""
        raise NotImplementedError

    # -- the runtime interface -----------------------------------------------------------------
    def clock_model(self) -> str:
        if self.time_source == "device":
            return (
                f"{self.describe()}: the device's time stamps, s, plus an offset onto the run clock (the "
                "largest reception time - device time seen so far; run clock = host monotonic clock, s "
                "since the run started)"
            )
        return f"{self.describe()}: host monotonic clock at reception, s since the run started"

    def anchor(self, unix_ns: int) -> None:
        """The UTC time (ns since 1970) of the run clock's t = 0 s, which the runtime knows before the run."""
        self._anchor = int(unix_ns)

    def time_origin(self):
        from ..timebase import TimeOrigin

        if getattr(self, "_anchor", None) is None:
            return None
        return TimeOrigin(
            self._anchor,
            "the host's clock (UTC) at the real-time run's start: a live source's t = 0 s is the run clock's",
        )

    def start(self, clock: Callable[[], float]) -> None:
        """Start the reader thread; ``clock()`` is the run clock (s)."""
        self._clock = clock
        self._t_start = clock()
        self._last_rx = self._t_start
        self._thread = threading.Thread(target=self._reader, name=f"fusionkit-{self.ctx.name}", daemon=True)
        self._thread.start()

    def start_time(self) -> float:
        return self._t_start

    def read(self, t_end: float) -> dict[str, Chunk]:
        self._t_read = t_end
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
            events = list(self._events)
            self._events.clear()
            last_rx = self._last_rx
        self._pass_on(events, t_end)
        for port, t, row in items:
            self._pending.setdefault(port, []).append((t, row))
        self._watch_stall(t_end, last_rx)
        out = {}
        for port, recs in self._pending.items():
            k = 0
            while k < len(recs) and recs[k][0] < t_end:
                k += 1
            if not k:
                continue
            now, self._pending[port] = recs[:k], recs[k:]
            ch = self._to_chunks(port, np.array([r[0] for r in now]), [r[1] for r in now])
            last = self._last_t.get(port, -math.inf)
            if self.sanitized_ports is None or port in self.sanitized_ports:
                ch = sanitize(ch, self.p["policy"], self.ctx, port, last_t=last, last_row=self._last_row.get(port))
            else:  # NaN fields are data here; only the time order is enforced
                keep = ch.t > np.maximum.accumulate(np.concatenate([[last], ch.t[:-1]]))
                self.ctx.count(f"{port}.non_increasing", int((~keep).sum()))
                ch = Chunk(ch.rtype, ch.t[keep], ch.values[keep])
            if len(ch):
                self._last_t[port] = float(ch.t[-1])
                self._last_row[port] = ch.values[-1]
                out[port] = ch
        return out

    @property
    def exhausted(self) -> bool:
        d = self.p.get("duration")
        if d is not None and self._t_read >= self._t_start + d:
            return True
        # ended, and read() has passed on everything: the records, and the warnings of why it ended
        return self._gone and not self._queue and not self._events and not any(self._pending.values())

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            if self._thread.is_alive():
                self.ctx.warn(f"{self.describe()}: the reader thread did not stop within 2 s")
        with self._lock:  # what the reader said after the last window (a run cut short by Ctrl-C or duration)
            events = list(self._events)
            self._events.clear()
        self._pass_on(events, None)

    def _pass_on(self, events: list, t: float | None) -> None:
        """The reader thread's events as counters and warnings (garbage: the first few quoted)."""
        for kind, message in events:
            self.ctx.count(kind)
            if kind == "garbage":
                if self._garbage_quoted >= _WARN_QUOTES:
                    continue
                self._garbage_quoted += 1
            self.ctx.warn(f"{self.describe()}: {message}", t)

    # -- the reader thread ---------------------------------------------------------------------
    def _event(self, kind: str, message: str) -> None:
        with self._lock:
            self._events.append((kind, message))

    def _watch_stall(self, t_end: float, last_rx: float | None) -> None:
        if last_rx is None:
            return
        quiet = t_end - last_rx
        if not self._stalled and quiet > self.p["stall_timeout"] and not self._gone:
            self._stalled = True
            self.ctx.count("stalls")
            self.ctx.warn(
                f"{self.describe()}: nothing received for {quiet:.1f} s (stalled, or unplugged); "
                "the estimators go on without it",
                t_end,
            )
        elif self._stalled and quiet <= self.p["stall_timeout"]:
            self._stalled = False
            self.ctx.warn(f"{self.describe()}: receiving again", t_end)

    def _reader(self) -> None:
        opened = False
        buf = b""
        failing = False  # said once per run of failed opens, not every half second
        while not self._stop.is_set():
            if not opened:
                try:
                    self._open()
                    opened = True
                    failing = False
                    buf = b""
                except Exception as exc:  # a device not (yet) there: tried again, never raised into the run
                    if not self.p["reconnect"]:
                        self._event("open_failed", f"cannot open: {exc}; the source ends")
                        break
                    if not failing:
                        failing = True
                        self._event("open_failed", f"cannot open: {exc}; trying again every {_REOPEN_S:g} s")
                    self._stop.wait(_REOPEN_S)
                    continue
            try:
                data = self._read_bytes()
            except Exception as exc:  # unplugged: pyserial's SerialException, OSError (EIO), DeviceGone
                self._close_quietly()
                opened = False
                if self.p["reconnect"]:
                    self._event("unplugged", f"the device went away ({exc}); reopening it every {_REOPEN_S:g} s")
                    self._stop.wait(_REOPEN_S)
                    continue
                self._event("unplugged", f"the device went away ({exc}); the source ends")
                break
            if data is None:  # the end of a file
                self._event("ended", "end of input")
                break
            if not data:
                continue
            buf += data
            items, buf = self._split(buf)
            if len(buf) > _MAX_LINE:
                self._event("garbage", f"{len(buf)} bytes without a line end, dropped")
                buf = b""
            self._take_lines(items)
        self._close_quietly()
        with self._lock:
            self._gone = True

    def _split(self, buf: bytes) -> tuple[list, bytes]:
        """The complete items (lines) at the start of ``buf``, and the rest (an incomplete one)."""
        *lines, rest = buf.split(b"\n")
        return lines, rest

    def _parse_item(self, item, t_parse: float):
        """Records of one item :meth:`_split` gave: a text line by default."""
        line = item.strip(b"\r \t\x00")
        if not line:
            return []
        return self._parse_line(line.decode("ascii"), t_parse)

    def _take_lines(self, items: list) -> None:
        recs = []
        bad = []
        t_parse = self._clock()
        for item in items:
            if isinstance(item, str):  # a framing error found while splitting
                bad.append(item)
                continue
            try:
                recs += self._parse_item(item, t_parse)
            except (ValueError, UnicodeDecodeError) as exc:
                bad.append(f"garbage {bytes(item)[:60]!r} ({exc})")
        with self._lock:
            # stamped and queued under the lock read() drains with: a record stamped before a drain is in
            # it, so none can reach read() stamped before a window that has closed
            t_rx = self._clock()
            self._last_rx = t_rx
            for port, t_dev, row in recs:
                if t_dev is None:
                    t = t_rx
                else:
                    # the offset: the largest reception - device time so far, so t >= the reception time
                    self._offset = max(self._offset, t_rx - t_dev)
                    t = t_dev + self._offset
                    if t > t_rx + _JUMP_S:  # the device's clock leapt ahead (a reset, a new day): re-anchor
                        self._offset = t_rx - t_dev
                        t = t_rx
                        self._events.append(
                            (
                                "clock_jumps",
                                f"the device's clock jumped ahead by {t - t_rx:.3f} s "
                                "or more; its offset onto the run clock is set again",
                            )
                        )
                if len(self._queue) >= self.p["queue_size"]:
                    self._events.append(
                        (
                            "overflow",
                            f"the queue is full ({self.p['queue_size']} records): "
                            "the run is falling behind; a record was dropped",
                        )
                    )
                    continue
                self._queue.append((port, t, row))
            for message in bad:
                self._events.append(("garbage", message))

    def _close_quietly(self) -> None:
        try:
            self._close_device()
        except Exception:  # closing a device that is already gone
            pass


# ------------------------------------------------------------------------------------------------
# the line protocol of an IMU board: one line per sample, fields as a CSV header names them
# ------------------------------------------------------------------------------------------------

_LINE_STREAMS = {"gyro": ("rad/s", GYRO), "accel": ("m/s^2", ACCEL), "mag": ("uT", MAG)}
_LINE_UNIT_KEYS = {"t": "s", "gyro": "rad/s", "accel": "m/s^2", "mag": "uT"}


def _csv_param(name: str) -> Param:
    """The csv source's declaration of ``name``: the line protocol declares units and frames alike."""
    from .csv_source import CsvSource

    return next(p for p in CsvSource.params if p.name == name)


LINE_PARAMS = (
    Param(
        "fields",
        "str",
        doc="the names of a line's fields in order, comma-separated, as a CSV header "
        "(for example 't_ms,gx,gy,gz,ax,ay,az,mx,my,mz')",
    ),
    Param(
        "columns",
        "mapping",
        doc="which fields give each stream, as the csv source's columns: t (one name; optional: without "
        "it, lines are stamped at reception), gyro / accel / mag (3 names each, data-frame x, y, z)",
    ),
    _csv_param("units"),
    _csv_param("body_frame"),
    _csv_param("body_matrix"),
    _csv_param("delimiter"),
    Param(
        "framing",
        "str",
        "text",
        choices=("text", "binary"),
        doc="text: lines as above; binary: frames of 0xA5 0x5A, the fields as little-endian float32 (or "
        "float64, binary_type) in the order of fields, then a CRC-16/CCITT-FALSE (little-endian) of "
        "the values",
    ),
    Param("binary_type", "str", "float32", choices=("float32", "float64"), doc="binary framing: the fields' type"),
)

SYNC = b"\xa5\x5a"


def crc16_ccitt(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (polynomial 0x1021, initial 0xFFFF, no reflection, no final XOR)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def split_frames(buf: bytes, n_fields: int, size: int) -> tuple[list, bytes]:
    """Binary frames at the start of ``buf``: (items, rest). An item is the tuple of a frame's values, or
    a str saying what garbage was skipped (bytes before a sync word, a frame whose CRC fails)."""
    import struct

    fmt = "<" + ("f" if size == 4 else "d") * n_fields
    body = n_fields * size
    frame = 2 + body + 2
    items: list = []
    i = 0
    while True:
        j = buf.find(SYNC, i)
        if j < 0:
            if len(buf) - i > 1:
                items.append(f"garbage: {len(buf) - i - 1} bytes without a frame start")
            return items, buf[-1:] if buf[-1:] == SYNC[:1] else b""
        if j > i:
            items.append(f"garbage: {j - i} bytes before a frame start")
        if len(buf) - j < frame:
            return items, buf[j:]
        payload = buf[j + 2 : j + 2 + body]
        crc = int.from_bytes(buf[j + 2 + body : j + frame], "little")
        if crc16_ccitt(payload) != crc:
            items.append("garbage: a frame whose CRC does not match")
            i = j + 1  # resynchronise on the next sync word
            continue
        items.append(struct.unpack(fmt, payload))
        i = j + frame


class LineLayout:
    """How a line of the IMU protocol maps to streams: field indices, units, the body frame.

    Built from the params :data:`LINE_PARAMS` declares (checked, with errors naming ``where``).
    """

    def __init__(self, p: Mapping[str, Any], where: str) -> None:
        self.where = where
        self.delimiter = p["delimiter"]
        self.fields = [f.strip() for f in str(p["fields"]).split(",")]
        if len(set(self.fields)) != len(self.fields) or not all(self.fields):
            raise ValueError(f"{where}: fields {p['fields']!r} must be distinct, non-empty names")
        spec = dict(p["columns"] or {})
        units = dict(p.get("units") or {})
        unknown = set(spec) - {"t", *_LINE_STREAMS}
        if unknown:
            raise ValueError(f"{where}: columns has unknown key(s) {sorted(unknown)}; allowed: t, gyro, accel, mag")
        if not set(spec) & set(_LINE_STREAMS):
            raise ValueError(f"{where}: columns names no stream; give at least one of gyro, accel, mag")
        unknown = set(units) - set(_LINE_UNIT_KEYS)
        if unknown:
            raise ValueError(
                f"{where}: units has unknown key(s) {sorted(unknown)}; allowed: {', '.join(_LINE_UNIT_KEYS)}"
            )
        self.index: dict[str, list[int]] = {}
        for key, value in spec.items():
            names = [value] if key == "t" else value
            if key != "t" and (isinstance(value, str) or not isinstance(value, (list, tuple)) or len(value) != 3):
                raise ValueError(f"{where}: columns.{key} must be a list of 3 field names, got {value!r}")
            missing = [n for n in names if str(n) not in self.fields]
            if missing:
                raise ValueError(
                    f"{where}: columns.{key} names {missing}, which are not among the fields {', '.join(self.fields)}"
                )
            self.index[key] = [self.fields.index(str(n)) for n in names]
        self.units = units
        # the unit conversions, checked now (a wrong unit is a config error, not garbage at run time)
        self.t_scale = (
            float(frames.to_canonical(np.array([1.0]), units.get("t", "s"), "s", f"{where}, field t")[0])
            if "t" in spec
            else None
        )
        for key, (canonical, _) in _LINE_STREAMS.items():
            if key in spec:
                frames.to_canonical(np.zeros((1, 3)), units.get(key, canonical), canonical, f"{where}, {key}")
        if p.get("body_matrix") is not None:
            self.m = frames.check_rotation_matrix(p["body_matrix"], f"{where}: body_matrix")
        else:
            try:
                self.m = frames.body_axes_to_frd(p["body_frame"])
            except frames.FrameError as e:
                raise frames.FrameError(f"{where}: {e}") from None
        self.ports = [k for k in _LINE_STREAMS if k in spec]

    @property
    def has_time(self) -> bool:
        return "t" in self.index

    def from_values(self, values) -> tuple[float | None, list[float]]:
        """(device time s or None, the field values) of one binary frame's values."""
        row = list(values)
        t = None
        if self.t_scale is not None:
            t = row[self.index["t"][0]] * self.t_scale
            if not math.isfinite(t):
                raise ValueError("the time field is not a number")
        return t, row

    def parse(self, line: str) -> tuple[float | None, list[float]]:
        """(device time s or None, the field values); ValueError for a line that is not one."""
        cells = line.split(self.delimiter)
        if len(cells) != len(self.fields):
            raise ValueError(f"{len(cells)} fields, expected {len(self.fields)}")
        row = [float(c) if c.strip() else math.nan for c in cells]
        t = None
        if self.t_scale is not None:
            t = row[self.index["t"][0]] * self.t_scale
            if not math.isfinite(t):
                raise ValueError("the time field is not a number")
        return t, row

    def records(self, t: float | None, row: list[float]) -> list[tuple[str, float | None, list[float]]]:
        return [(port, t, row) for port in self.ports]

    def chunk(self, port: str, t: np.ndarray, rows: list) -> Chunk:
        canonical, rtype = _LINE_STREAMS[port]
        v = np.asarray(rows, float)[:, self.index[port]]
        given = ~np.all(np.isnan(v), axis=1)  # all fields empty: this line has no sample of the stream
        if not given.all():
            t, v = t[given], v[given]
        v = frames.to_canonical(v, self.units.get(port, canonical), canonical, f"{self.where}, {port}")
        return Chunk(rtype, t, frames.rotate_vectors(self.m, v))


LINE_OUTPUTS_DOC = {
    "gyro": "angular rate, rad/s, body FRD",
    "accel": "specific force, m/s^2, body FRD",
    "mag": "magnetic flux density, uT, body FRD",
}
