"""A source reading a PX4 flight log (ULog) through pyulog.

PX4 already uses the canonical frames: sensor_combined's gyro (rad/s) and accelerometer (m/s^2) are in
body FRD (about [0, 0, -9.8] at rest, level) and vehicle_attitude's ``q`` is FRD relative to NED, scalar
first. Magnetometer values are in gauss and become uT. Times are the log's microsecond timestamps,
as seconds since the log's start (the ULog header timestamp), so all streams share one time base.

The attitude in a PX4 log is the autopilot's own EKF2 estimate: a reference to compare with, not truth.
A topic the log does not have gives an empty stream and a warning naming the topic.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from .. import frames
from ..node import NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, GYRO, MAG, Chunk
from ..timebase import TimeOrigin
from ._recorded import POLICY_PARAM, RecordedSource, gps_chunk, require_file, resolve_path

# PX4 marks a sensor_combined relative timestamp that has no sample with this value
RELATIVE_TIMESTAMP_INVALID = 0x7FFFFFFF
# a GPS fix of at least this type (3D) is valid
GPS_FIX_3D = 3
# the topics read; pyulog parses only these, which makes loading several times faster
TOPICS = ("sensor_combined", "vehicle_magnetometer", "sensor_mag", "vehicle_gps_position", "vehicle_attitude")


def vector_fields(data: Mapping[str, np.ndarray], prefix: str) -> np.ndarray:
    """The fields ``prefix[0..2]`` of a pyulog dataset as an (n, 3) float array."""
    return np.column_stack([np.asarray(data[f"{prefix}[{i}]"], float) for i in range(3)])


class ULogSource(RecordedSource):
    """Gyro, accel, magnetometer, GPS velocity and the EKF2 attitude from a PX4 ULog file."""

    name = "ulog"
    summary = "A PX4 ULog flight log: sensor_combined, magnetometer, GPS and the autopilot's attitude."
    params = (
        Param("path", "path", io="read", doc="the .ulg file"),
        POLICY_PARAM,
        Param("instance", "int", 0, minimum=0, doc="multi-instance id of each topic to read"),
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
        from ..optional import require

        ULog = require("pyulog", "the ulog source (PX4 logs)").ULog

        try:
            self.ulog = ULog(str(self.path), message_name_filter_list=list(TOPICS))
        except Exception as e:  # pyulog raises plain exceptions for a file that is not a ULog
            raise ValueError(f"{self.path}: cannot be read as a ULog file: {e}") from None
        self.t0 = int(self.ulog.start_timestamp)
        streams: dict[str, Chunk] = {}
        sc = self._topic("sensor_combined")
        if sc is not None:
            t = self._seconds(sc["timestamp"])
            streams["gyro"] = Chunk(GYRO, t, vector_fields(sc, "gyro_rad"))
            t_acc = self._seconds(sc["timestamp"] + self._relative(sc, "accelerometer_timestamp_relative"))
            streams["accel"] = Chunk(ACCEL, t_acc, vector_fields(sc, "accelerometer_m_s2"))
        mag = self._mag(sc)
        if mag is not None:
            streams["mag"] = mag
        gps = self._topic("vehicle_gps_position")
        if gps is not None:
            v = np.column_stack([gps[k].astype(float) for k in ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s")])
            valid = (gps["fix_type"] >= GPS_FIX_3D) & (gps["vel_ned_valid"] != 0 if "vel_ned_valid" in gps else True)
            streams["gps"] = gps_chunk(self._seconds(gps["timestamp"]), v, valid)
        att = self._topic("vehicle_attitude")
        if att is not None:
            q = np.column_stack([att[f"q[{i}]"].astype(float) for i in range(4)])
            streams["reference"] = Chunk(ATTITUDE, self._seconds(att["timestamp"]), frames.attitude_values(q))
        self._set_streams(streams, sanitized=("gyro", "accel", "mag", "gps", "reference"))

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

    def _topic(self, name: str, warn: bool = True) -> dict[str, np.ndarray] | None:
        """The fields of topic ``name`` (the configured instance), or None with a warning when absent."""
        for d in self.ulog.data_list:
            if d.name == name and d.multi_id == self.p["instance"]:
                return d.data
        if warn:
            self.ctx.warn(
                f"{self.path}: the log has no topic {name!r} (instance {self.p['instance']}); its stream is empty"
            )
        return None

    def _mag(self, sc: Mapping[str, np.ndarray] | None) -> Chunk | None:
        """The magnetometer in uT, from vehicle_magnetometer, sensor_mag or (older logs) sensor_combined."""
        vm = self._topic("vehicle_magnetometer", warn=False)
        if vm is not None:
            return Chunk(
                MAG,
                self._seconds(vm["timestamp"]),
                frames.to_canonical(
                    vector_fields(vm, "magnetometer_ga"), "gauss", "uT", f"{self.path}, vehicle_magnetometer"
                ),
            )
        sm = self._topic("sensor_mag", warn=False)
        if sm is not None:
            # sensor_mag is in the FRD board frame, before calibration and the board rotation: a fallback
            # for logs without vehicle_magnetometer
            xyz = np.column_stack([sm[k].astype(float) for k in "xyz"])
            return Chunk(
                MAG, self._seconds(sm["timestamp"]), frames.to_canonical(xyz, "gauss", "uT", f"{self.path}, sensor_mag")
            )
        if sc is not None and "magnetometer_ga[0]" in sc:
            # older logs carry the magnetometer in sensor_combined, repeating a sample in every message until
            # a new one arrives: the sample time (timestamp + relative) identifies a sample, keep its first copy
            rel = np.asarray(sc.get("magnetometer_timestamp_relative", np.zeros(len(sc["timestamp"]))), np.int64)
            t_us = np.asarray(sc["timestamp"], np.int64) + rel
            # a message with the invalid marker carries no magnetometer sample
            t_us = np.where(rel == RELATIVE_TIMESTAMP_INVALID, -1, t_us)
            _, first = np.unique(t_us, return_index=True)
            first = np.sort(first[t_us[first] >= 0])
            self.ctx.count("mag.repeated_samples_removed", len(t_us) - len(first))
            return Chunk(
                MAG,
                self._seconds(t_us[first]),
                frames.to_canonical(
                    vector_fields(sc, "magnetometer_ga")[first], "gauss", "uT", f"{self.path}, sensor_combined"
                ),
            )
        self.ctx.warn(
            f"{self.path}: the log has no magnetometer topic (vehicle_magnetometer, sensor_mag or "
            "sensor_combined.magnetometer_ga); the mag stream is empty"
        )
        return None

    def time_origin(self) -> TimeOrigin | None:
        """UTC of t = 0 from the first GPS fix that carries a UTC time (PX4's timestamps count from boot).

        The fix's UTC time minus its boot timestamp is the boot's UTC time, up to the receiver's latency
        (tens of ms). None when the log has no such fix.
        """
        gps = self._topic("vehicle_gps_position")
        if gps is None or "time_utc_usec" not in gps:
            return None
        utc = np.asarray(gps["time_utc_usec"], np.int64)
        ok = np.flatnonzero(utc > 946_684_800_000_000)  # after 2000-01-01: a receiver that has no time sends 0
        if not ok.size:
            return None
        k = int(ok[0])
        origin_us = int(utc[k]) - (int(gps["timestamp"][k]) - self.t0)
        return TimeOrigin(
            origin_us * 1000,
            f"{self.path}: vehicle_gps_position.time_utc_usec of the first fix "
            "with a UTC time, minus its boot timestamp",
        )

    def state_metadata(self) -> dict[str, Any]:
        return {"file": str(self.path), "start_timestamp_us": self.t0}
