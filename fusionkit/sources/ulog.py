"""A source reading a PX4 flight log (ULog), a block of messages at a time.

PX4 already uses the canonical frames: sensor_combined's gyro (rad/s) and accelerometer (m/s^2) are in
body FRD (about [0, 0, -9.8] at rest, level) and vehicle_attitude's ``q`` is FRD relative to NED, scalar
first. Magnetometer values are in gauss and become uT. Times are the log's microsecond timestamps,
as seconds since the log's start (the ULog header timestamp), so all streams share one time base.

The attitude in a PX4 log is the autopilot's own EKF2 estimate: a reference to compare with, not truth.
A topic the log does not have gives an empty stream and a warning naming the topic.

The file is read by fusionkit's own reader of the ULog data section (:mod:`._ulog`; pyulog parses a
whole file into memory), ``block_rows`` messages of the topics read at a time. A first pass over the
file finds which topics have data, where each block's earliest record lies (so that a block is handed
out only when no later one can precede it), the end time and the first GPS fix with a UTC time; the
second converts block by block as the windows advance. The records are those of the whole-file
reading, bit for bit (tests/sources/test_ulog_blocks.py), with one difference for a long log whose
sensor_combined carries the magnetometer: a repeated sample is recognised within a block and across
one block edge, so a sample time that comes back after a later one (time stepping back) is dropped as
not increasing rather than as repeated (the counters differ, not the records).
"""

from __future__ import annotations

from typing import Any, Iterator, Mapping

import numpy as np

from .. import frames
from ..node import NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, GYRO, MAG, Chunk
from ..timebase import TimeOrigin
from ._recorded import BLOCK_ROWS_PARAM, POLICY_PARAM, Block, RecordedSource, gps_chunk, require_file, resolve_path

# PX4 marks a sensor_combined relative timestamp that has no sample with this value
RELATIVE_TIMESTAMP_INVALID = 0x7FFFFFFF
# a GPS fix of at least this type (3D) is valid
GPS_FIX_3D = 3
# a receiver that has no time sends 0; a UTC time after 2000-01-01 is a real one
UTC_VALID_AFTER_US = 946_684_800_000_000
# the topics read; only their data messages are gathered
TOPICS = ("sensor_combined", "vehicle_magnetometer", "sensor_mag", "vehicle_gps_position", "vehicle_attitude")
SANITIZED = ("gyro", "accel", "mag", "gps", "reference")


def vector_fields(data: Mapping[str, np.ndarray], prefix: str) -> np.ndarray:
    """The fields ``prefix[0..2]`` of a topic's rows as an (n, 3) float array."""
    return np.column_stack([np.asarray(data[f"{prefix}[{i}]"], float) for i in range(3)])


def _fields(rows: np.ndarray | None) -> dict[str, np.ndarray] | None:
    """A topic's structured rows as pyulog's dict of field -> array (views)."""
    return None if rows is None else {name: rows[name] for name in rows.dtype.names}


class ULogSource(RecordedSource):
    """Gyro, accel, magnetometer, GPS velocity and the EKF2 attitude from a PX4 ULog file."""

    name = "ulog"
    summary = "A PX4 ULog flight log: sensor_combined, magnetometer, GPS and the autopilot's attitude."
    params = (
        Param("path", "path", io="read", doc="the .ulg file"),
        POLICY_PARAM,
        Param("instance", "int", 0, minimum=0, doc="multi-instance id of each topic to read"),
        BLOCK_ROWS_PARAM,
    )
    outputs = (
        Port("gyro", "gyro", doc="angular rate, rad/s, body FRD (sensor_combined)"),
        Port("accel", "accel", doc="specific force, m/s^2, body FRD (sensor_combined)"),
        Port(
            "mag",
            "mag",
            required=False,
            doc="magnetic flux density, uT, body FRD (vehicle_magnetometer, else sensor_mag, else sensor_combined)",
        ),
        Port("gps", "gps", required=False, doc="GPS velocity NED, course, speed (vehicle_gps_position)"),
        Port("reference", "attitude", required=False, doc="PX4 EKF2 attitude, FRD relative to NED (vehicle_attitude)"),
    )

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.path = require_file(resolve_path(self.p["path"], ctx), "ULog file")
        from ._ulog import ULogData, ULogError

        try:
            self.ulog = ULogData(self.path, TOPICS, self.p["instance"])
        except (ULogError, OSError) as e:
            raise ValueError(f"{self.path}: cannot be read as a ULog file: {e}") from None
        self.t0 = int(self.ulog.start_timestamp)
        self._survey()
        for name in ("sensor_combined", "vehicle_gps_position", "vehicle_attitude"):
            if name not in self._present:
                self.ctx.warn(
                    f"{self.path}: the log has no topic {name!r} (instance {self.p['instance']}); its stream is empty"
                )
        if self._mag_from is None:
            self.ctx.warn(
                f"{self.path}: the log has no magnetometer topic (vehicle_magnetometer, sensor_mag or "
                "sensor_combined.magnetometer_ga); the mag stream is empty"
            )
        self._last_mag_us: int | None = None
        end = (self._end_us - self.t0) * 1e-6 if self._end_us is not None else 0.0
        self._set_blocks(self._converted_blocks(), sanitized=SANITIZED, end_time=end)

    # -- the first pass: what the log holds

    def _survey(self) -> None:
        """Which topics have data, each block's earliest record time, the last, and the first UTC fix."""
        present: set[str] = set()
        earliest: list[int | None] = []
        self._end_us: int | None = None
        self._utc_fix: tuple[int, int] | None = None
        mag_in_combined = False
        for block in self.ulog.blocks(self.p["block_rows"]):
            present |= {name for name, rows in block.items() if len(rows)}
            times = [t for name, rows in block.items() if len(rows) for t in self._record_times(name, rows)]
            earliest.append(min((int(t.min()) for t in times), default=None))
            last = max((int(t.max()) for t in times), default=None)
            if last is not None:
                self._end_us = last if self._end_us is None else max(self._end_us, last)
            sc = block.get("sensor_combined")
            mag_in_combined |= sc is not None and "magnetometer_ga[0]" in sc.dtype.names
            gps = block.get("vehicle_gps_position")
            if self._utc_fix is None and gps is not None and "time_utc_usec" in gps.dtype.names:
                ok = np.flatnonzero(np.asarray(gps["time_utc_usec"], np.int64) > UTC_VALID_AFTER_US)
                if ok.size:
                    k = int(ok[0])
                    self._utc_fix = (int(gps["time_utc_usec"][k]), int(gps["timestamp"][k]))
        self._present = present
        self._mag_from: str | None = next((n for n in ("vehicle_magnetometer", "sensor_mag") if n in present), None)
        if self._mag_from is None and mag_in_combined:
            self._mag_from = "sensor_combined"
        # no later block has a record before this (us): the least earliest time of the blocks after each
        self._until_us: list[int | None] = [None] * len(earliest)
        least: int | None = None
        for k in range(len(earliest) - 1, -1, -1):
            self._until_us[k] = least
            if earliest[k] is not None:
                least = earliest[k] if least is None else min(least, earliest[k])

    @staticmethod
    def _record_times(name: str, rows: np.ndarray) -> list[np.ndarray]:
        """Every time (us) a record made from these rows can have (the relative timestamps included)."""
        ts = np.asarray(rows["timestamp"], np.int64)
        out = [ts]
        if name == "sensor_combined":
            for field in ("accelerometer_timestamp_relative", "magnetometer_timestamp_relative"):
                if field in rows.dtype.names:
                    rel = np.asarray(rows[field], np.int64)
                    out.append(ts + np.where(rel == RELATIVE_TIMESTAMP_INVALID, 0, rel))
        return out

    # -- the second pass: the streams, block by block

    def _converted_blocks(self) -> Iterator[Block]:
        for k, block in enumerate(self.ulog.blocks(self.p["block_rows"])):
            until = self._until_us[k]
            streams = self._convert(block)
            yield Block(streams, until=np.inf if until is None else float(self._seconds(np.array([until]))[0]))

    def _convert(self, block: Mapping[str, np.ndarray]) -> dict[str, Chunk]:
        """One block's rows as the source's streams (every stream the log has, empty where the block has none)."""
        empty = np.zeros(0, np.dtype([("timestamp", "<u8")]))
        streams: dict[str, Chunk] = {}
        if "sensor_combined" in self._present:
            sc = _fields(block.get("sensor_combined"))
            if sc is None:
                streams["gyro"], streams["accel"] = Chunk.empty(GYRO), Chunk.empty(ACCEL)
            else:
                t = self._seconds(sc["timestamp"])
                streams["gyro"] = Chunk(GYRO, t, vector_fields(sc, "gyro_rad"))
                t_acc = self._seconds(sc["timestamp"] + self._relative(sc, "accelerometer_timestamp_relative"))
                streams["accel"] = Chunk(ACCEL, t_acc, vector_fields(sc, "accelerometer_m_s2"))
        if self._mag_from is not None:
            rows = block.get(self._mag_from)
            streams["mag"] = self._mag(_fields(rows)) if rows is not None else Chunk.empty(MAG)
        if "vehicle_gps_position" in self._present:
            gps = _fields(block.get("vehicle_gps_position", empty))
            if not len(gps["timestamp"]):
                streams["gps"] = gps_chunk(np.zeros(0), np.zeros((0, 3)), np.zeros(0, bool))
            else:
                v = np.column_stack([gps[k].astype(float) for k in ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s")])
                valid = (gps["fix_type"] >= GPS_FIX_3D) & (
                    gps["vel_ned_valid"] != 0 if "vel_ned_valid" in gps else True
                )
                streams["gps"] = gps_chunk(self._seconds(gps["timestamp"]), v, valid)
        if "vehicle_attitude" in self._present:
            att = _fields(block.get("vehicle_attitude"))
            if att is None:
                streams["reference"] = Chunk.empty(ATTITUDE)
            else:
                q = np.column_stack([att[f"q[{i}]"].astype(float) for i in range(4)])
                streams["reference"] = Chunk(ATTITUDE, self._seconds(att["timestamp"]), frames.attitude_values(q))
        return streams

    def _seconds(self, timestamp_us: np.ndarray) -> np.ndarray:
        """Microsecond timestamps as seconds since the log's start; integer arithmetic before the float."""
        return (np.asarray(timestamp_us, np.int64) - self.t0) * 1e-6

    @staticmethod
    def _relative(data: Mapping[str, np.ndarray], field: str) -> np.ndarray:
        """A sensor_combined relative timestamp (us), 0 where absent; invalid markers become 0 too."""
        if field not in data:
            return np.zeros(len(data["timestamp"]), np.int64)
        rel = np.asarray(data[field], np.int64)
        return np.where(rel == RELATIVE_TIMESTAMP_INVALID, 0, rel)

    def _mag(self, data: Mapping[str, np.ndarray]) -> Chunk:
        """The magnetometer in uT, from vehicle_magnetometer, sensor_mag or (older logs) sensor_combined."""
        if self._mag_from == "vehicle_magnetometer":
            return Chunk(
                MAG,
                self._seconds(data["timestamp"]),
                frames.to_canonical(
                    vector_fields(data, "magnetometer_ga"), "gauss", "uT", f"{self.path}, vehicle_magnetometer"
                ),
            )
        if self._mag_from == "sensor_mag":
            # sensor_mag is in the FRD board frame, before calibration and the board rotation: a fallback
            # for logs without vehicle_magnetometer
            xyz = np.column_stack([data[k].astype(float) for k in "xyz"])
            return Chunk(
                MAG,
                self._seconds(data["timestamp"]),
                frames.to_canonical(xyz, "gauss", "uT", f"{self.path}, sensor_mag"),
            )
        # older logs carry the magnetometer in sensor_combined, repeating a sample in every message until
        # a new one arrives: the sample time (timestamp + relative) identifies a sample, keep its first copy
        rel = np.asarray(data.get("magnetometer_timestamp_relative", np.zeros(len(data["timestamp"]))), np.int64)
        t_us = np.asarray(data["timestamp"], np.int64) + rel
        # a message with the invalid marker carries no magnetometer sample
        t_us = np.where(rel == RELATIVE_TIMESTAMP_INVALID, -1, t_us)
        _, first = np.unique(t_us, return_index=True)
        first = np.sort(first[t_us[first] >= 0])
        if self._last_mag_us is not None and len(first) and t_us[first[0]] == self._last_mag_us:
            first = first[1:]  # the sample the previous block ended with, repeated across the edge
        if len(first):
            self._last_mag_us = int(t_us[first[-1]])
        self.ctx.count("mag.repeated_samples_removed", len(t_us) - len(first))
        return Chunk(
            MAG,
            self._seconds(t_us[first]),
            frames.to_canonical(
                vector_fields(data, "magnetometer_ga")[first], "gauss", "uT", f"{self.path}, sensor_combined"
            ),
        )

    def time_origin(self) -> TimeOrigin | None:
        """UTC of t = 0 from the first GPS fix that carries a UTC time (PX4's timestamps count from boot).

        The fix's UTC time minus its boot timestamp is the boot's UTC time, up to the receiver's latency
        (tens of ms). None when the log has no such fix.
        """
        if self._utc_fix is None:
            return None
        utc, boot = self._utc_fix
        origin_us = utc - (boot - self.t0)
        return TimeOrigin(
            origin_us * 1000,
            f"{self.path}: vehicle_gps_position.time_utc_usec of the first fix "
            "with a UTC time, minus its boot timestamp",
        )

    def state_metadata(self) -> dict[str, Any]:
        return {"file": str(self.path), "start_timestamp_us": self.t0}
