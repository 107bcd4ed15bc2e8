"""Tilt-compensated magnetometer heading (paper Eq. 10 to 12; design note section 6).

Roll and pitch come from the accelerometer by levelling or from an attitude estimate. With specific
force f (m/s^2, body FRD), at rest f = -g_body = -R^T [0, 0, g], so

    phi = atan2(-f_y, -f_z),   theta = atan2(f_x, hypot(f_y, f_z)).

(hypot, as the C core's accel_roll_pitch: correctly rounded far more often than sqrt(f_y^2 + f_z^2), and
free of its underflow and overflow.)

The field (body FRD) is levelled into the horizontal frame (NED, ZYX Euler):

    M_h_x = M_x cos theta + M_y sin theta sin phi + M_z cos phi sin theta
    M_h_y = M_y cos phi - M_z sin phi          (not M_y cos phi + M_z sin phi: 82 deg wrong at 20 deg roll)
    psi_raw = atan2(-M_h_y, M_h_x) mod 2 pi    (equals the paper's quadrant table, Eq. 12)

The output heading is psi_raw + declination, wrapped to (-pi, pi]. Declination (east positive) makes a
magnetic heading a true one; a heading_swing table fitted against GPS absorbs it in its constant term, so
leave it 0 when one follows.

Two backends, as the estimators have: ``numpy`` (the functions below, the readable reference) and ``c``,
one call per window of the C core's ``fk_tilt_heading`` (:mod:`fusionkit.native.tilt`), whose per-sample
heading is the function the FMUs' heading aid (``fk_mag_heading``) uses too; ``auto`` (the default) takes
``c`` where the library is built. tests/calibrators/test_tilt_heading_c.py holds them together.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from ..math.rotations import TWO_PI, wrap_pi
from ..node import Calibrator, NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, HEADING, Chunk
from ..units import STANDARD_GRAVITY
from ._common import CalibrationError, LatestHold, who

SOURCE_MAGNETOMETER = 2.0
BACKENDS = ("auto", "numpy", "c")


def roll_pitch_from_specific_force(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch (rad, ZYX) of a body at rest from its specific force f (..., 3), m/s^2, body FRD."""
    f = np.asarray(f, float)
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    return np.arctan2(-fy, -fz), np.arctan2(fx, np.hypot(fy, fz))


def horizontal_field(m: np.ndarray, roll: np.ndarray, pitch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The field's north-like and east-like horizontal components (M_h_x, M_h_y) in the levelled frame,
    from the body-FRD field m (..., 3) and roll, pitch (rad): Eq. 10 to 11 with the correct M_h_y."""
    m = np.asarray(m, float)
    mx, my, mz = m[..., 0], m[..., 1], m[..., 2]
    sp, cp, st, ct = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
    return mx * ct + my * st * sp + mz * cp * st, my * cp - mz * sp


def tilt_compensated_heading(m: np.ndarray, roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """psi_raw (rad, [0, 2 pi), magnetic north, clockwise) = atan2(-M_h_y, M_h_x) mod 2 pi."""
    mhx, mhy = horizontal_field(m, roll, pitch)
    psi = np.arctan2(-mhy, mhx)
    # wrap_2pi on atan2's [-pi, pi], bit for bit (np.mod adds 2 pi to a negative angle and turns -0 into +0),
    # without np.mod's division
    return np.asarray(psi + np.where(psi < 0.0, TWO_PI, 0.0), float)


class TiltHeading(Calibrator):
    """Magnetometer (+ accelerometer or attitude) -> HEADING, source 2, one record per magnetometer sample.

    Roll and pitch are those of the latest accelerometer (or attitude) record at or before each
    magnetometer sample. ``valid`` = 1 when the field and the tilt are finite, the tilt record is at most
    ``max_age`` old and (tilt_from 'accel') | |f| - gravity | <= accel_tolerance (else the accelerometer
    is not measuring gravity alone and the tilt is wrong). The heading is NaN when it cannot be computed.
    Counters: ``invalid``, ``accel_not_gravity``, ``no_tilt``.
    """

    name = "tilt_heading"
    summary = "tilt-compensated magnetometer heading (paper Eq. 10 to 12)"
    params = (
        Param(
            "tilt_from",
            "str",
            "accel",
            choices=("accel", "attitude"),
            doc="roll and pitch from the accelerometer (levelling) or from an attitude input",
        ),
        Param(
            "declination",
            "float",
            0.0,
            unit="rad",
            minimum=-math.pi,
            maximum=math.pi,
            doc="magnetic declination, east positive, added to the heading",
        ),
        Param("gravity", "float", STANDARD_GRAVITY, unit="m/s^2", minimum=0.0, doc="local gravity"),
        Param(
            "accel_tolerance",
            "float",
            0.5,
            unit="m/s^2",
            minimum=0.0,
            doc="valid only when | |f| - gravity | is at most this",
        ),
        Param("max_age", "float", 0.5, unit="s", minimum=0.0, doc="the tilt record may be at most this old"),
        Param(
            "backend",
            "str",
            "auto",
            choices=BACKENDS,
            doc="'numpy': the Python reference; 'c': one C call per window (the same results, bit for bit "
            "where the C library's and numpy's trigonometry agree); 'auto': 'c' when the C library is "
            "available, else 'numpy' with one warning",
        ),
    )
    inputs = (
        Port("mag", ("mag",), doc="calibrated magnetometer, body FRD"),
        Port("accel", ("accel",), required=False, doc="specific force, body FRD (tilt_from 'accel')"),
        Port("attitude", ("attitude",), required=False, doc="roll and pitch (tilt_from 'attitude')"),
    )
    outputs = (Port("heading", ("heading",), doc="magnetic heading psi_raw + declination, source 2"),)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.tilt_port = self.p["tilt_from"]
        width = len(ACCEL.fields) if self.tilt_port == "accel" else len(ATTITUDE.fields)
        self.hold = LatestHold(width)
        self.backend, self._kernel = self._resolve_backend(self.p.get("backend", "auto"), width)

    def _resolve_backend(self, backend: str, width: int):
        """``("numpy", None)`` or ``("c", TiltKernel)`` for the ``backend`` param (module docstring)."""
        from .. import native

        if not native.use_core(backend, who(self), CalibrationError):
            return "numpy", None
        from ..native.tilt import TiltKernel

        p = self.p
        return "c", TiltKernel(
            from_attitude=self.tilt_port == "attitude",
            width=width,
            roll_col=ATTITUDE.index("roll"),
            pitch_col=ATTITUDE.index("pitch"),
            declination=float(p["declination"]),
            gravity=float(p["gravity"]),
            accel_tolerance=float(p["accel_tolerance"]),
            max_age=float(p["max_age"]),
        )

    def process(self, inputs: Mapping[str, Chunk], t_end: float) -> dict[str, Chunk]:
        mag = inputs.get("mag")
        tilt = inputs.get(self.tilt_port)
        if self.tilt_port not in inputs:
            raise CalibrationError(
                f"{who(self)}: tilt_from={self.tilt_port!r} needs its {self.tilt_port!r} input connected"
            )
        if mag is None or len(mag) == 0:
            self.hold.lookup(tilt, np.empty(0))
            return {}
        if self._kernel is not None:
            done = self._process_c(mag, tilt)
            if done is not None:
                return done
        vals, t_tilt = self.hold.lookup(tilt, mag.t)
        p = self.p
        if self.tilt_port == "accel":
            roll, pitch = roll_pitch_from_specific_force(vals)
            # |f| with the products and sums of np.linalg.norm(vals, axis=1), (x^2 + y^2) + z^2, without its
            # per-call checks nor a row-wise reduction (five times slower on three columns)
            fx, fy, fz = vals[:, 0], vals[:, 1], vals[:, 2]
            f2 = fx * fx
            f2 += fy * fy
            f2 += fz * fz
            np.sqrt(f2, out=f2)
            f2 -= p["gravity"]
            norm_ok = np.abs(f2, out=f2) <= p["accel_tolerance"]
        else:
            roll, pitch = vals[:, ATTITUDE.index("roll")], vals[:, ATTITUDE.index("pitch")]
            norm_ok = np.ones(len(mag), bool)
        heading = np.asarray(wrap_pi(tilt_compensated_heading(mag.values, roll, pitch) + p["declination"]), float)
        heading = heading.reshape(-1)
        fresh = mag.t - t_tilt <= p["max_age"]
        computable = np.isfinite(heading) & fresh
        valid = computable & norm_ok
        n = len(mag)
        self.ctx.count("no_tilt", n - int(np.count_nonzero(fresh)))
        self.ctx.count("accel_not_gravity", int(np.count_nonzero(computable & ~norm_ok)))
        self.ctx.count("invalid", n - int(np.count_nonzero(valid)))
        out = np.empty((n, 3))
        out[:, 0] = np.where(computable, heading, np.nan)
        out[:, 1] = valid
        out[:, 2] = SOURCE_MAGNETOMETER
        # one record at each magnetometer time: in time order when the magnetometer's records are
        return {"heading": Chunk.of_arrays(HEADING, mag.t.copy(), out, mag.ordered)}

    def _process_c(self, mag: Chunk, tilt: Chunk | None) -> dict[str, Chunk] | None:
        """``process`` by the C core (None when it refuses a tilt stream out of time order: then the numpy
        path, which defines the result, runs instead)."""
        hold = self.hold
        if tilt is None:
            tilt = Chunk.empty(ACCEL if self.tilt_port == "accel" else ATTITUDE)
        res = self._kernel.run(mag.t, mag.values, tilt.t, tilt.values, hold.t, hold.values)
        if res is None:
            return None
        out, hold.t, counts = res
        from ..native.tilt import COUNT_NAMES

        for name, k in zip(COUNT_NAMES, counts):
            self.ctx.count(name, k)
        return {"heading": Chunk.of_arrays(HEADING, mag.t.copy(), out, mag.ordered)}
