"""A GPS receiver speaking NMEA 0183 (``nmea``): on a serial port, live, or from a recorded NMEA log.

Sentences (parsed and checksum-checked by pynmea2; any talker, GP/GN/GL...):

* RMC: one ``gps`` record per fix: course over ground (true, deg -> rad, from north clockwise) and
  ground speed (knots -> m/s), NED velocity from them (``vd`` is NaN: NMEA gives no vertical speed),
  ``valid`` = 1 when the status is A (active) and the latest GGA, if any, has a fix.
* GGA: one ``fix`` record: fix quality (0 none, 1 GPS, 2 DGPS, ...), satellites, HDOP, altitude (m).
* VTG: course and speed, used only by a receiver that sends no RMC (none in the last 2.5 s), stamped
  with the latest GGA's time (a VTG has none of its own); without a GGA it is counted as untimed.

Time: the sentences' UTC time, s of the UTC day (a day added when the time of day wraps past midnight;
RMC's date is kept as the ``date`` of the node's metadata). Live, that is the device's time, shifted onto the run clock
(``time_source: device``, see :mod:`fusionkit.sources._live`), or the reception time (``host``). From a
log file (``path``) the records keep the sentences' time, relative to the first (``relative_time``).
A sentence with a bad checksum, a line that is not NMEA, and other talkers' sentences are counted
(``garbage``; ``ignored`` for well-formed sentences of other types).
"""

from __future__ import annotations

import math
from datetime import date, time as dtime
from typing import Any, Mapping

import numpy as np

from ..node import NodeContext, Param, Port
from ..records import GPS, Chunk, Field, RecordType
from ._live import LIVE_PARAMS, LiveSource
from ._recorded import RecordedSource, require_file, resolve_path

KNOT = 1852.0 / 3600.0  # m/s

FIX = RecordType(
    "gps_fix",
    (
        Field("quality", "", "GGA fix quality: 0 none, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, 6 dead reckoning"),
        Field("satellites", "", "satellites in use"),
        Field("hdop", "", "horizontal dilution of precision"),
        Field("altitude", "m", "altitude above mean sea level"),
    ),
    doc="GPS fix quality from NMEA GGA sentences.",
)

_OUTPUTS = (
    Port("gps", "gps", required=False, doc="course, speed and NED velocity (vd NaN) per RMC fix, valid flag"),
    Port("fix", FIX.name, required=False, doc="fix quality, satellites, HDOP, altitude per GGA"),
)
_NO_RMC_S = 2.5


def _num(v: Any) -> float:
    """A pynmea2 field as a float (NaN when empty)."""
    if v is None or v == "":
        return math.nan
    return float(v)


def _seconds_of_day(t: dtime) -> float:
    return t.hour * 3600.0 + t.minute * 60.0 + t.second + t.microsecond * 1e-6


class SentenceReader:
    """NMEA sentences -> (port, time s, row) records; keeps the date and the latest GGA between sentences."""

    def __init__(self) -> None:
        self.day: date | None = None
        self.last_sod = -math.inf
        self.day_wraps = 0
        self.gga_quality: float | None = None
        self.gga_t: float | None = None
        self.vtg_t: float | None = None
        self.rmc_seen_at = -math.inf  # reception time of the last RMC
        self.ignored = 0
        self.untimed = 0

    def _time(self, t: dtime | None) -> float | None:
        """s of the UTC day, a day added at each wrap past midnight (the date, when RMC gives one, is kept
        apart: a time base that leapt from the time of day to the epoch at the first RMC would break
        the stream's order)."""
        if t is None:
            return None
        sod = _seconds_of_day(t)
        if sod < self.last_sod - 43200.0:  # past midnight
            self.day_wraps += 1
        self.last_sod = sod
        return sod + 86400.0 * self.day_wraps

    def records(self, line: str, t_rx: float) -> list[tuple[str, float | None, list[float]]]:
        import pynmea2

        try:
            msg = pynmea2.parse(line, check=True)
        except pynmea2.ParseError as exc:
            raise ValueError(str(exc.args[0]) if exc.args else "not an NMEA sentence") from None
        kind = type(msg).__name__
        try:
            if kind == "RMC":
                return self._rmc(msg, t_rx)
            if kind == "GGA":
                return self._gga(msg)
            if kind == "VTG":
                return self._vtg(msg, t_rx)
        except (TypeError, AttributeError) as exc:
            raise ValueError(f"malformed {kind} sentence ({exc})") from None
        self.ignored += 1
        return []

    def _rmc(self, msg, t_rx: float):
        if msg.datestamp is not None:
            self.day = msg.datestamp
        t = self._time(msg.timestamp)
        if t is None:
            raise ValueError("RMC sentence without a time")
        self.rmc_seen_at = t_rx
        active = msg.status == "A" and (self.gga_quality is None or self.gga_quality > 0)
        return [("gps", t, _velocity_row(_num(msg.true_course), _num(msg.spd_over_grnd) * KNOT, active))]

    def _gga(self, msg):
        t = self._time(msg.timestamp)
        if t is None:
            raise ValueError("GGA sentence without a time")
        q = _num(msg.gps_qual)
        self.gga_quality = q
        self.gga_t = t
        return [("fix", t, [q, _num(msg.num_sats), _num(msg.horizontal_dil), _num(msg.altitude)])]

    def _vtg(self, msg, t_rx: float):
        if t_rx - self.rmc_seen_at < _NO_RMC_S:
            return []  # RMC gives this fix already
        if self.gga_t is None or self.gga_t == self.vtg_t:
            self.untimed += 1
            return []
        self.vtg_t = self.gga_t
        speed = _num(msg.spd_over_grnd_kts) * KNOT
        if not math.isfinite(speed):
            speed = _num(msg.spd_over_grnd_kmph) / 3.6
        active = self.gga_quality is not None and self.gga_quality > 0
        return [("gps", self.gga_t, _velocity_row(_num(msg.true_track), speed, active))]


def _velocity_row(course_deg: float, speed: float, valid: bool) -> list[float]:
    c = math.radians(course_deg) % (2 * math.pi) if math.isfinite(course_deg) else math.nan
    vn = speed * math.cos(c) if math.isfinite(c) else (0.0 if speed == 0.0 else math.nan)
    ve = speed * math.sin(c) if math.isfinite(c) else (0.0 if speed == 0.0 else math.nan)
    return [c, speed, vn, ve, math.nan, 1.0 if valid else 0.0]


def _chunk(port: str, t: np.ndarray, rows: list) -> Chunk:
    return Chunk(GPS if port == "gps" else FIX, t, np.asarray(rows, float).reshape(len(t), -1))


class _NmeaRecording(RecordedSource):
    """An NMEA log file read whole, as the recorded sources are."""

    outputs = _OUTPUTS
    record_types = (FIX,)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext, path) -> None:
        super().__init__(params, ctx)
        reader = SentenceReader()
        recs: dict[str, list] = {"gps": [], "fix": []}
        bad = 0
        with open(path, "rb") as fh:
            for line_no, raw in enumerate(fh, start=1):
                line = raw.strip(b"\r\n \t\x00")
                if not line:
                    continue
                try:
                    for port, t, row in reader.records(line.decode("ascii"), math.nan):
                        recs[port].append((t, row))
                except (ValueError, UnicodeDecodeError) as exc:
                    bad += 1
                    if bad <= 3:
                        ctx.warn(f"{path}, line {line_no}: {line[:60]!r} is not a valid NMEA sentence ({exc})")
        ctx.count("garbage", bad)
        ctx.count("ignored", reader.ignored)
        ctx.count("untimed", reader.untimed)
        self.reader = reader
        t0 = min((r[0][0] for r in recs.values() if r), default=0.0) if self.p["relative_time"] else 0.0
        streams = {
            port: _chunk(port, np.array([x[0] for x in r]) - t0, [x[1] for x in r]) for port, r in recs.items() if r
        }
        self._set_streams(streams, sanitized=())  # NaN course (standing still) and vd are data, not errors


class NmeaSource(LiveSource):
    """A GPS receiver's NMEA 0183 sentences (RMC, GGA, VTG) from a serial port or a recorded log file."""

    name = "nmea"
    summary = "GPS receiver, NMEA 0183 (RMC/GGA/VTG: course, speed, fix quality) on a serial port or from a log file"
    params = (
        Param("port", "str", None, nullable=True, doc="the serial device of the receiver (live); or give path"),
        Param("path", "path", None, nullable=True, doc="a recorded NMEA log file (one sentence per line)"),
        Param("baudrate", "int", 4800, minimum=50, doc="4800 is NMEA 0183's standard rate"),
        Param(
            "time_source",
            "str",
            "device",
            choices=("device", "host"),
            doc="live: the sentences' UTC time shifted onto the run clock, or the reception time",
        ),
        Param("relative_time", "bool", True, doc="log file: subtract the first sentence's time"),
        *LIVE_PARAMS,
    )
    outputs = _OUTPUTS
    record_types = (FIX,)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        if (self.p["port"] is None) == (self.p["path"] is None):
            raise ValueError(
                f"node {ctx.name!r}: give exactly one of port (a live receiver) or path (an NMEA log file)"
            )
        self._file = None
        if self.p["path"] is not None:
            self.live = False
            path = require_file(resolve_path(self.p["path"], ctx), "NMEA log file")
            self._file = _NmeaRecording(self.p, ctx, path)
        self.time_source = self.p["time_source"]
        self._sentences = SentenceReader()

    def state_metadata(self) -> dict[str, Any]:
        day = (self._file.reader if self._file is not None else self._sentences).day
        return {"date": day.isoformat()} if day is not None else {}

    def describe(self) -> str:
        return f"NMEA receiver on {self.p['port']}" if self._file is None else f"NMEA log {self.p['path']}"

    def clock_model(self) -> str:
        if self._file is not None:
            return f"{self.describe()}: the sentences' UTC time, s" + (
                " from the first" if self.p["relative_time"] else ""
            )
        return super().clock_model()

    # a log file is a recording
    def time_origin(self):
        return self._file.time_origin() if self._file is not None else super().time_origin()

    def start_time(self) -> float:
        return self._file.start_time() if self._file is not None else super().start_time()

    def end_time(self) -> float:
        return self._file.end_time() if self._file is not None else super().end_time()

    def read(self, t_end: float) -> dict[str, Chunk]:
        if self._file is not None:
            return self._file.read(t_end)
        out = super().read(t_end)
        s = self._sentences
        self.ctx.count("ignored", s.ignored)
        self.ctx.count("untimed", s.untimed)
        s.ignored = s.untimed = 0
        return out

    @property
    def exhausted(self) -> bool:
        return self._file.exhausted if self._file is not None else super().exhausted

    def next_time(self) -> float | None:
        return self._file.next_time() if self._file is not None else None

    # live
    sanitized_ports = ()

    def _open(self) -> None:
        import serial

        self._dev = serial.serial_for_url(self.p["port"], baudrate=self.p["baudrate"], timeout=0.02)

    def _read_bytes(self) -> bytes:
        return self._dev.read(max(1, self._dev.in_waiting))

    def _close_device(self) -> None:
        dev = getattr(self, "_dev", None)
        if dev is not None:
            self._dev = None
            dev.close()

    def _parse_line(self, line: str, t_rx: float):
        recs = self._sentences.records(line, t_rx)
        if self.time_source == "host":
            return [(port, None, row) for port, _, row in recs]
        return recs

    def _to_chunks(self, port: str, t: np.ndarray, rows: list) -> Chunk:
        return _chunk(port, t, rows)
