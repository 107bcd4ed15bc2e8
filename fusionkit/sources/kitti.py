"""A source reading a KITTI raw OXTS drive (RT3003 GPS/INS at 10 Hz), with optional MEMS-grade errors.

A drive folder holds ``timestamps.txt`` (one ``YYYY-mm-dd HH:MM:SS.nnnnnnnnn`` per sample) and
``data/NNNNNNNNNN.txt`` (one line of 30 values per sample, see ``dataformat.txt``). The OXTS body frame
is FLU (x forward, y left, z up) and its navigation frame ENU; both are converted to FRD / NED. The
attitude comes from the same RTK-aided unit as the rates, so it is a reference, not independent truth.

``inject_errors`` adds, with a seeded generator, the MEMS errors of the paper's Table 1: white gyro
noise (density), a turn-on gyro bias, a bias instability modelled as a first-order Gauss-Markov process
of that standard deviation, white accelerometer noise and a turn-on accelerometer bias. A ``gps``
stream at ``gps_rate`` is derived from the INS velocities with white noise, course = atan2(ve, vn).
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .. import frames
from ..node import NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, GYRO, Chunk
from ..timebase import TimeOrigin
from ..units import STANDARD_GRAVITY
from ..sim.sensors import white_noise
from ._recorded import POLICY_PARAM, RecordedSource, gps_chunk, require_file, resolve_path

_DEG = np.pi / 180.0

# columns of an OXTS line (dataformat.txt), 0-based
OXTS_COLUMNS = ("lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az",
                "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy",
                "navstat", "numsats", "posmode", "velmode", "orimode")
_COL = {name: i for i, name in enumerate(OXTS_COLUMNS)}


def parse_timestamps(path: Path) -> np.ndarray:
    """Seconds since the first line of a KITTI ``timestamps.txt`` (nanosecond fractions kept exactly).

    The whole seconds and the nanoseconds are kept apart as integers, since a float of seconds since
    1970 has only about 0.2 us resolution.
    """
    return parse_timestamps_ns(path)[0]


def parse_timestamps_ns(path: Path) -> tuple[np.ndarray, int]:
    """``(t, origin)``: seconds since the first line, and that line's UTC time in ns since 1970 (exact)."""
    whole, nanos = [], []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        base, _, frac = s.partition(".")
        try:
            stamp = _dt.datetime.strptime(base, "%Y-%m-%d %H:%M:%S").replace(tzinfo=_dt.UTC)
            if frac and not frac.isdigit():
                raise ValueError
        except ValueError:
            raise ValueError(f"{path}, line {line_no}: {s!r} is not 'YYYY-mm-dd HH:MM:SS.nnnnnnnnn'") from None
        whole.append(int(stamp.timestamp()))
        nanos.append(int((frac + "000000000")[:9]))
    if not whole:
        raise ValueError(f"{path}: no timestamps")
    w = np.asarray(whole, np.int64)
    n = np.asarray(nanos, np.int64)
    return (w - w[0]).astype(float) + (n - n[0]) * 1e-9, int(w[0]) * 1_000_000_000 + int(n[0])


def read_oxts(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(t, values)`` of a drive folder: t (n,) s since the first sample, values (n, 30) as in dataformat.txt."""
    ts_path = require_file(folder / "timestamps.txt", "KITTI timestamps file")
    data_dir = require_file(folder / "data", "KITTI OXTS data folder")
    t = parse_timestamps(ts_path)
    files = sorted(data_dir.glob("*.txt"))
    if len(files) != len(t):
        raise ValueError(f"{folder}: {len(files)} files in data/ but {len(t)} lines in timestamps.txt; "
                         "each sample needs both")
    rows = []
    for f in files:
        fields = f.read_text().split()
        if len(fields) != len(OXTS_COLUMNS):
            raise ValueError(f"{f}: {len(fields)} values, expected {len(OXTS_COLUMNS)} "
                             f"({', '.join(OXTS_COLUMNS)})")
        try:
            rows.append([float(x) for x in fields])
        except ValueError:
            raise ValueError(f"{f}: a value is not a number: {fields}") from None
    return t, np.asarray(rows, float).reshape(-1, len(OXTS_COLUMNS))


def columns(values: np.ndarray, *names: str) -> np.ndarray:
    """The named OXTS columns of ``values`` (n, 30), shape (n, len(names))."""
    return values[:, [_COL[n] for n in names]]


def gauss_markov(rng: np.random.Generator, t: np.ndarray, sigma: float, tau: float, dim: int = 3) -> np.ndarray:
    """A stationary first-order Gauss-Markov process (n, dim) of standard deviation ``sigma``, time constant ``tau`` s.

    Exact discretisation at the sample times: x_k = a x_{k-1} + sqrt(1 - a^2) sigma w_k, a = exp(-dt/tau).
    """
    n = len(t)
    out = np.zeros((n, dim))
    if n == 0 or sigma == 0:
        return out
    out[0] = sigma * rng.standard_normal(dim)
    a = np.exp(-np.diff(t) / tau)
    w = rng.standard_normal((n - 1, dim)) * (sigma * np.sqrt(1.0 - a * a))[:, None]
    for k in range(1, n):
        out[k] = a[k - 1] * out[k - 1] + w[k - 1]
    return out


def gps_sample_rows(t: np.ndarray, rate: float) -> np.ndarray:
    """Indices of the first sample at or after each multiple of 1/rate s (one per period that has samples)."""
    if len(t) == 0:
        return np.empty(0, np.intp)
    period = np.floor(t * rate + 1e-9).astype(np.int64)
    return np.flatnonzero(np.concatenate([[True], np.diff(period) > 0]))


class KittiOxtsSource(RecordedSource):
    """A KITTI raw OXTS drive: gyro and accel in body FRD, the OXTS attitude as reference, a derived GPS."""

    name = "kitti_oxts"
    summary = "A KITTI raw OXTS drive folder: IMU streams, INS attitude reference, 1 Hz GPS course; optional MEMS errors."
    params = (
        Param("path", "path", io="read", doc="the drive folder holding timestamps.txt and data/"),
        POLICY_PARAM,
        Param("inject_errors", "bool", False, doc="add the MEMS-grade sensor errors below"),
        Param("seed", "int", 0, doc="seed of the error and GPS noise generator"),
        Param("gyro_noise_density", "float", 0.05 * _DEG, unit="rad/s/sqrt(Hz)", minimum=0.0,
              doc="white gyro noise density, one-sided as datasheets give it (Table 1: 0.05 deg/s/sqrt(Hz))"),
        Param("gyro_turn_on_bias", "float", 3.0 * _DEG, unit="rad/s", minimum=0.0,
              doc="1-sigma constant gyro bias per axis, drawn once (Table 1: 3 deg/s)"),
        Param("gyro_bias_instability", "float", 0.01 * _DEG, unit="rad/s", minimum=0.0,
              doc="1-sigma of the Gauss-Markov gyro bias drift (Table 1: 0.01 deg/s)"),
        Param("bias_correlation_time", "float", 100.0, unit="s", minimum=1e-3,
              doc="time constant of the Gauss-Markov bias drift"),
        Param("accel_noise", "float", 0.01, unit="m/s^2", minimum=0.0,
              doc="1-sigma white accelerometer noise per sample (Table 1: 0.01 m/s^2)"),
        Param("accel_turn_on_bias", "float", 0.02 * STANDARD_GRAVITY, unit="m/s^2", minimum=0.0,
              doc="1-sigma constant accelerometer bias per axis (Table 1: 0.02 g)"),
        Param("gps_rate", "float", 1.0, unit="Hz", minimum=1e-3, maximum=100.0,
              doc="rate of the derived GPS stream (at most the OXTS rate; samples are picked, not interpolated)"),
        Param("gps_velocity_noise", "float", 0.1, unit="m/s", minimum=0.0,
              doc="1-sigma white noise on each GPS velocity component"),
    )
    outputs = (
        Port("gyro", "gyro", doc="angular rate, rad/s, body FRD"),
        Port("accel", "accel", doc="specific force, m/s^2, body FRD"),
        Port("reference", "attitude", doc="OXTS attitude, body FRD relative to NED"),
        Port("gps", "gps", doc="GPS velocity (NED), course and speed at gps_rate; valid where the receiver had a velocity fix"),
    )

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.folder = require_file(resolve_path(self.p["path"], ctx), "KITTI drive folder")
        t, v = read_oxts(self.folder)
        gyro = frames.flu_to_frd(columns(v, "wx", "wy", "wz"))
        accel = frames.flu_to_frd(columns(v, "ax", "ay", "az"))
        # separate generators per purpose, so that switching the errors off leaves the GPS noise unchanged
        err_rng, gps_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(self.p["seed"]).spawn(2))
        self.injected: dict[str, list[float]] = {}
        if self.p["inject_errors"]:
            gyro, accel = self._inject(err_rng, t, gyro, accel)
        q = frames.kitti_attitude(*columns(v, "roll", "pitch", "yaw").T)
        streams = {
            "gyro": Chunk(GYRO, t, gyro),
            "accel": Chunk(ACCEL, t, accel),
            "reference": Chunk(ATTITUDE, t, frames.attitude_values(q)),
            "gps": self._gps(gps_rng, t, v),
        }
        self._set_streams(streams, sanitized=("gyro", "accel", "reference", "gps"))

    def _inject(self, rng, t, gyro, accel):
        """gyro, accel (n, 3) with the configured errors added; the drawn turn-on biases kept in ``injected``."""
        p = self.p
        dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
        b_g = p["gyro_turn_on_bias"] * rng.standard_normal(3)
        b_a = p["accel_turn_on_bias"] * rng.standard_normal(3)
        drift = gauss_markov(rng, t, p["gyro_bias_instability"], p["bias_correlation_time"])
        # the density is one-sided, as datasheets and the simulator read it: sigma = N sqrt(rate / 2)
        w_g = white_noise(len(t), p["gyro_noise_density"], 1.0 / dt, rng)
        w_a = p["accel_noise"] * rng.standard_normal(accel.shape)
        self.injected = {"gyro_turn_on_bias": b_g.tolist(), "accel_turn_on_bias": b_a.tolist()}
        return gyro + b_g + drift + w_g, accel + b_a + w_a

    def _gps(self, rng, t, v) -> Chunk:
        rows = gps_sample_rows(t, self.p["gps_rate"])
        vn, ve, vu = columns(v[rows], "vn", "ve", "vu").T
        v_ned = np.column_stack([vn, ve, -vu]) + self.p["gps_velocity_noise"] * rng.standard_normal((len(rows), 3))
        valid = columns(v[rows], "velmode")[:, 0] > 0
        return gps_chunk(t[rows], v_ned, valid)

    def time_origin(self) -> TimeOrigin:
        # KITTI's timestamps.txt is UTC (the OXTS unit's GPS time as the dataset publishes it)
        _, origin = parse_timestamps_ns(self.folder / "timestamps.txt")
        return TimeOrigin(origin, f"{self.folder / 'timestamps.txt'}, first line (UTC)")

    def state_metadata(self) -> dict[str, Any]:
        return {"folder": str(self.folder), **({"injected": self.injected} if self.injected else {})}
