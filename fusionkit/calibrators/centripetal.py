"""Removal of the centripetal acceleration omega x v from the accelerometer (paper Table 2).

In body axes the acceleration of a moving body is a = dv_b/dt + omega x v_b, and the accelerometer
measures specific force f = a - g (g the gravity vector; at rest f = -g_body, about [0, 0, -9.81] level).
Levelling needs -g_body, so the corrected specific force is

    f_corrected = f - omega x v_b            (and, optionally, - [dv/dt, 0, 0])

with omega the (bias-corrected) gyro rate, rad/s, and v_b the body-frame velocity, m/s:
- ``velocity_from: speed`` (default): v_b = [speed, 0, 0] from the latest GPS speed: a ground vehicle
  moves along its body x without sideslip or vertical speed (non-holonomic constraint).
- ``velocity_from: attitude``: v_b = R^T v_ned from the latest GPS NED velocity and the latest attitude
  (quaternion, body -> NED).
The optional longitudinal term uses the GPS speed differenced between its last two valid records
(a 1 Hz GPS gives a derivative delayed by about half a second; it is off by default).

An accelerometer sample is passed on uncorrected (and counted) when the gyro, GPS or attitude it needs
is missing, not finite, invalid or older than its ``max_age``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..math.rotations import quat_to_matrix
from ..node import Calibrator, NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, GYRO, Chunk, diagnostics_type
from ._common import CalibrationError, LatestHold, who


def centripetal_acceleration(omega: np.ndarray, v_body: np.ndarray) -> np.ndarray:
    """omega x v_b (m/s^2, body FRD) for rates omega (n, 3) rad/s and body velocities v_b (n, 3) m/s."""
    return np.cross(np.asarray(omega, float), np.asarray(v_body, float))


def body_velocity_from_speed(speed: np.ndarray) -> np.ndarray:
    """v_b = [speed, 0, 0] (m/s, FRD): a ground vehicle without sideslip."""
    s = np.asarray(speed, float).reshape(-1)
    return np.column_stack([s, np.zeros_like(s), np.zeros_like(s)])


def body_velocity_from_attitude(q: np.ndarray, v_ned: np.ndarray) -> np.ndarray:
    """v_b = R(q)^T v_ned (m/s), q scalar-first rotating body vectors into NED, shape (n, 4) and (n, 3)."""
    r = quat_to_matrix(np.asarray(q, float))
    return np.einsum("nji,nj->ni", r, np.asarray(v_ned, float))


# internal only (never output): a GPS record with its validity and speed derivative
_GPS_EXTENDED = diagnostics_type("centripetal_gps", ("speed", "vn", "ve", "vd", "valid", "dvdt"))


@dataclass
class _GpsDerivative:
    """The last valid GPS record, for differencing the speed across windows."""

    t: float = -math.inf
    speed: float = math.nan


class Centripetal(Calibrator):
    """Accelerometer -> accelerometer with omega x v_b removed. Counters: ``uncorrected``."""

    name = "centripetal"
    summary = "removes the centripetal acceleration omega x v from the accelerometer using GPS velocity"
    params = (
        Param(
            "velocity_from",
            "str",
            "speed",
            choices=("speed", "attitude"),
            doc="v_b = [GPS speed, 0, 0], or R^T v_ned with the attitude input",
        ),
        Param("longitudinal", "bool", False, doc="also remove [dv/dt, 0, 0] from the differenced GPS speed"),
        Param("max_gps_age", "float", 1.5, unit="s", minimum=0.0, doc="GPS record may be at most this old"),
        Param("max_gyro_age", "float", 0.1, unit="s", minimum=0.0, doc="gyro sample may be at most this old"),
        Param(
            "max_attitude_age",
            "float",
            0.1,
            unit="s",
            minimum=0.0,
            doc="attitude record may be at most this old (velocity_from 'attitude')",
        ),
    )
    inputs = (
        Port("accel", ("accel",), doc="specific force, body FRD"),
        Port("gyro", ("gyro",), doc="angular rate, bias-corrected, body FRD"),
        Port("gps", ("gps",), doc="GPS speed or NED velocity"),
        Port("attitude", ("attitude",), required=False, doc="attitude (velocity_from 'attitude')"),
    )
    outputs = (Port("accel", ("accel",), doc="specific force with omega x v_b removed"),)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.gyro_hold = LatestHold(len(GYRO.fields))
        # per GPS record: speed, vn, ve, vd, valid, dv/dt (the derivative is computed when it arrives)
        self.gps_hold = LatestHold(6)
        self.att_hold = LatestHold(len(ATTITUDE.fields))
        self.deriv = _GpsDerivative()

    def _gps_rows(self, gps: Chunk) -> Chunk:
        """GPS records extended with dv/dt (m/s^2), differenced with the previous valid record; NaN when
        the record is invalid or has no valid predecessor."""
        n = len(gps)
        speed, valid = gps.col("speed"), (gps.col("valid") == 1.0) & np.isfinite(gps.col("speed"))
        dvdt = np.full(n, np.nan)
        for k in range(n):
            if valid[k]:
                if math.isfinite(self.deriv.t) and gps.t[k] > self.deriv.t:
                    dvdt[k] = (speed[k] - self.deriv.speed) / (gps.t[k] - self.deriv.t)
                self.deriv = _GpsDerivative(float(gps.t[k]), float(speed[k]))
        return Chunk(
            _GPS_EXTENDED, gps.t, np.column_stack([gps.cols("speed", "vn", "ve", "vd"), valid.astype(float), dvdt])
        )

    def process(self, inputs: Mapping[str, Chunk], t_end: float) -> dict[str, Chunk]:
        p = self.p
        accel = inputs.get("accel") or Chunk.empty(ACCEL)
        gps = inputs.get("gps")
        att = inputs.get("attitude")
        if p["velocity_from"] == "attitude" and "attitude" not in inputs:
            raise CalibrationError(f"{who(self)}: velocity_from='attitude' needs the 'attitude' input connected")
        t = accel.t
        w, tw = self.gyro_hold.lookup(inputs.get("gyro"), t)
        g, tg = self.gps_hold.lookup(self._gps_rows(gps) if gps is not None and len(gps) else None, t)
        ok = (
            np.all(np.isfinite(w), axis=1)
            & (t - tw <= p["max_gyro_age"])
            & (g[:, 4] == 1.0)
            & (t - tg <= p["max_gps_age"])
        )
        if p["velocity_from"] == "speed":
            v_b = body_velocity_from_speed(g[:, 0])
        else:
            a, ta = self.att_hold.lookup(att, t)
            q = a[:, ATTITUDE.index("qw") : ATTITUDE.index("qz") + 1]
            ok &= np.all(np.isfinite(q), axis=1) & (t - ta <= p["max_attitude_age"])
            q = np.where(np.isfinite(q), q, [1.0, 0.0, 0.0, 0.0])
            v_b = body_velocity_from_attitude(q, g[:, 1:4])
        ok &= np.all(np.isfinite(v_b), axis=1)
        correction = centripetal_acceleration(np.where(np.isfinite(w), w, 0.0), np.where(np.isfinite(v_b), v_b, 0.0))
        if p["longitudinal"]:
            dvdt = g[:, 5]
            ok &= np.isfinite(dvdt)
            correction[:, 0] += np.where(np.isfinite(dvdt), dvdt, 0.0)
        self.ctx.count("uncorrected", int(np.sum(~ok)))
        if len(accel) == 0:
            return {}
        corrected = accel.values - np.where(ok[:, None], correction, 0.0)
        return {"accel": Chunk(ACCEL, t.copy(), corrected)}
