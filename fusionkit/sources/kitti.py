"""A source reading a KITTI raw OXTS drive (RT3003 GPS/INS at 10 Hz), with optional MEMS-grade errors.

A drive folder holds ``timestamps.txt`` (one ``YYYY-mm-dd HH:MM:SS.nnnnnnnnn`` per sample) and
``data/NNNNNNNNNN.txt`` (one line of 30 values per sample, see ``dataformat.txt``). The OXTS body frame
is FLU (x forward, y left, z up) and its navigation frame ENU; both are converted to FRD / NED. The
attitude comes from the same RTK-aided unit as the rates, so it is a reference, not independent truth.

``inject_errors`` adds, with a seeded generator, the MEMS errors of the paper's Table 1: white gyro
noise (density), a turn-on gyro bias, a bias instability modelled as a first-order Gauss-Markov process
of that standard deviation, white accelerometer noise and a turn-on accelerometer bias. A ``gps``
stream at ``gps_rate`` is derived from the INS velocities with white noise, course = atan2(ve, vn).

KITTI fills lost OXTS packets by linear interpolation and marks those rows with position, velocity and
orientation modes -1: ``interpolated_rows: drop`` leaves them out of the gyro, accel and reference streams (a gap
an estimator can model as unmeasured), ``keep`` (the default) publishes them as the dataset does.

A drive longer than ``block_rows`` samples is read block by block as the windows advance (only that block's
data files are opened); the injected errors are drawn block by block from generators set where one draw
over the whole drive would be, so the records are the same, bit for bit, as the whole drive read at once.
"""

from __future__ import annotations

import copy
import datetime as _dt
import os
from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .. import frames
from ..node import NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, GYRO, Chunk
from ..timebase import TimeOrigin
from ..units import STANDARD_GRAVITY
from ..sim.sensors import white_noise
from ._recorded import BLOCK_ROWS_PARAM, POLICY_PARAM, RecordedSource, gps_chunk, require_file, resolve_path, row_blocks

_DEG = np.pi / 180.0

# columns of an OXTS line (dataformat.txt), 0-based
OXTS_COLUMNS = (
    "lat",
    "lon",
    "alt",
    "roll",
    "pitch",
    "yaw",
    "vn",
    "ve",
    "vf",
    "vl",
    "vu",
    "ax",
    "ay",
    "az",
    "af",
    "al",
    "au",
    "wx",
    "wy",
    "wz",
    "wf",
    "wl",
    "wu",
    "pos_accuracy",
    "vel_accuracy",
    "navstat",
    "numsats",
    "posmode",
    "velmode",
    "orimode",
)
_COL = {name: i for i, name in enumerate(OXTS_COLUMNS)}


def parse_timestamps(path: Path) -> np.ndarray:
    """Seconds since the first line of a KITTI ``timestamps.txt`` (nanosecond fractions kept exactly).

    The whole seconds and the nanoseconds are kept apart as integers, since a float of seconds since
    1970 has only about 0.2 us resolution.
    """
    return parse_timestamps_ns(path)[0]


def parse_timestamps_ns(path: Path) -> tuple[np.ndarray, int]:
    """``(t, origin)``: seconds since the first line, and that line's UTC time in ns since 1970 (exact)."""
    whole, nanos = array("q"), array("q")  # 16 bytes a line, not a Python int each
    with open(path) as fh:
        for line_no, line in enumerate(fh, start=1):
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
    w = np.frombuffer(whole, np.int64)
    n = np.frombuffer(nanos, np.int64)
    return (w - w[0]).astype(float) + (n - n[0]) * 1e-9, int(w[0]) * 1_000_000_000 + int(n[0])


def read_oxts(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(t, values)`` of a drive folder: t (n,) s since the first sample, values (n, 30) as in dataformat.txt."""
    t, files = oxts_files(folder)
    return t, read_oxts_files(files)


def oxts_files(folder: Path) -> tuple[np.ndarray, Sequence[Path]]:
    """``(t, files)``: the sample times (s since the first) and the drive's one data file per sample, in order."""
    ts_path = require_file(folder / "timestamps.txt", "KITTI timestamps file")
    data_dir = require_file(folder / "data", "KITTI OXTS data folder")
    t = parse_timestamps(ts_path)
    files = _data_files(data_dir)
    if len(files) != len(t):
        raise ValueError(
            f"{folder}: {len(files)} files in data/ but {len(t)} lines in timestamps.txt; each sample needs both"
        )
    return t, files


class _Numbered(Sequence):
    """``data/0000000000.txt`` .. of a drive that has exactly those files: their paths, made one at a time as
    they are read (a list of Path objects costs ~500 bytes a sample)."""

    def __init__(self, folder: Path, n: int, start: int = 0) -> None:
        self.folder, self.n, self.start = folder, n, start

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i):
        if isinstance(i, slice):
            a, b, step = i.indices(self.n)
            if step != 1:
                raise ValueError("only contiguous slices")
            return _Numbered(self.folder, max(b - a, 0), self.start + a)
        if not -self.n <= i < self.n:
            raise IndexError(i)
        return self.folder / f"{self.start + i % self.n:010d}.txt"

    def __iter__(self):
        for k in range(self.start, self.start + self.n):
            yield self.folder / f"{k:010d}.txt"


def _data_files(data_dir: Path) -> Sequence[Path]:
    """The ``*.txt`` files of ``data/`` in name order (KITTI numbers them from 0: kept as a count then)."""
    names, seen = 0, bytearray()
    numbered = True
    with os.scandir(data_dir) as it:
        for e in it:
            if not e.name.endswith(".txt"):
                continue
            names += 1
            stem = e.name[:-4]
            if numbered and len(stem) == 10 and stem.isdigit():
                k = int(stem)
                if k >= len(seen):
                    seen.extend(bytes(k + 1 - len(seen)))
                numbered = not seen[k]
                seen[k] = 1
            else:
                numbered = False
    if numbered and names == len(seen):
        return _Numbered(data_dir, names)
    return sorted(data_dir.glob("*.txt"))


def read_oxts_files(files: Sequence[Path]) -> np.ndarray:
    """The OXTS lines of ``files`` as an (n, 30) array; ValueError naming a file that is not 30 numbers."""
    out = np.empty((len(files), len(OXTS_COLUMNS)))  # each line into its row: no Python float kept per value
    for i, f in enumerate(files):
        fields = f.read_text().split()
        if len(fields) != len(OXTS_COLUMNS):
            raise ValueError(f"{f}: {len(fields)} values, expected {len(OXTS_COLUMNS)} ({', '.join(OXTS_COLUMNS)})")
        try:
            out[i] = [float(x) for x in fields]
        except ValueError:
            raise ValueError(f"{f}: a value is not a number: {fields}") from None
    return out


def columns(values: np.ndarray, *names: str) -> np.ndarray:
    """The named OXTS columns of ``values`` (n, 30), shape (n, len(names))."""
    return values[:, [_COL[n] for n in names]]


def interpolated_rows(values: np.ndarray) -> np.ndarray:
    """(n,) bool: the rows of ``values`` (n, 30) that KITTI filled in for lost OXTS packets, whose position,
    velocity and orientation modes are all -1 (the other values linearly interpolated)."""
    return (columns(values, "posmode", "velmode", "orimode") == -1).all(axis=1)


def gauss_markov(rng: np.random.Generator, t: np.ndarray, sigma: float, tau: float, dim: int = 3) -> np.ndarray:
    """A stationary first-order Gauss-Markov process (n, dim) of standard deviation ``sigma``, time constant ``tau`` s.

    Exact discretisation at the sample times: x_k = a x_{k-1} + sqrt(1 - a^2) sigma w_k, a = exp(-dt/tau).
    """
    return gauss_markov_block(rng, rng, t, sigma, tau, dim)[0]


def gauss_markov_block(
    rng0: np.random.Generator,
    rng: np.random.Generator,
    t: np.ndarray,
    sigma: float,
    tau: float,
    dim: int = 3,
    last: tuple[float, np.ndarray] | None = None,
) -> tuple[np.ndarray, tuple]:
    """:func:`gauss_markov` for the samples ``t`` that follow ``last`` = (time, value) of the previous block
    (None: the first block), and the new ``last``. ``rng0`` draws the first value, ``rng`` the driving noise,
    so that blocks drawn in turn from generators set as one call would leave them give the same process.
    """
    n = len(t)
    out = np.zeros((n, dim))
    if n == 0 or sigma == 0:
        return out, last
    if last is None:
        out[0] = sigma * rng0.standard_normal(dim)
        a = np.exp(-np.diff(t) / tau)
        first = 1
    else:
        a = np.exp(-np.diff(np.concatenate([[last[0]], t])) / tau)
        first = 0
    w = rng.standard_normal((len(a), dim)) * (sigma * np.sqrt(1.0 - a * a))[:, None]
    prev = out[0] if last is None else last[1]
    for k in range(first, n):
        out[k] = a[k - first] * prev + w[k - first]
        prev = out[k]
    return out, (float(t[-1]), out[-1].copy())


def gps_sample_rows(t: np.ndarray, rate: float) -> np.ndarray:
    """Indices of the first sample at or after each multiple of 1/rate s (one per period that has samples)."""
    if len(t) == 0:
        return np.empty(0, np.intp)
    period = np.floor(t * rate + 1e-9).astype(np.int64)
    return np.flatnonzero(np.concatenate([[True], np.diff(period) > 0]))


def _skip_normals(rng: np.random.Generator, n: int) -> None:
    """Advance ``rng`` past ``n`` standard normal draws (a draw's length varies: they are drawn and dropped)."""
    while n > 0:
        k = min(n, 1 << 20)
        rng.standard_normal(k)
        n -= k


@dataclass
class _InjectedErrors:
    """The MEMS errors of a drive, added block by block (the generators and the drift carry across blocks)."""

    b_g: np.ndarray
    b_a: np.ndarray
    drift_rng: np.random.Generator
    w_g_rng: np.random.Generator
    w_a_rng: np.random.Generator
    rate: float
    p: Mapping[str, Any]
    last: tuple | None = None

    def add(self, t: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = self.p
        drift, self.last = gauss_markov_block(
            self.drift_rng, self.drift_rng, t, p["gyro_bias_instability"], p["bias_correlation_time"], last=self.last
        )
        # the density is one-sided, as datasheets and the simulator read it: sigma = N sqrt(rate / 2)
        w_g = white_noise(len(t), p["gyro_noise_density"], self.rate, self.w_g_rng)
        w_a = p["accel_noise"] * self.w_a_rng.standard_normal(accel.shape)
        return gyro + self.b_g + drift + w_g, accel + self.b_a + w_a


class KittiOxtsSource(RecordedSource):
    """A KITTI raw OXTS drive: gyro and accel in body FRD, the OXTS attitude as reference, a derived GPS."""

    name = "kitti_oxts"
    summary = (
        "A KITTI raw OXTS drive folder: IMU streams, INS attitude reference, 1 Hz GPS course; optional MEMS errors."
    )
    params = (
        Param("path", "path", io="read", doc="the drive folder holding timestamps.txt and data/"),
        POLICY_PARAM,
        Param("inject_errors", "bool", False, doc="add the MEMS-grade sensor errors below"),
        Param("seed", "int", 0, doc="seed of the error and GPS noise generator"),
        Param(
            "gyro_noise_density",
            "float",
            0.05 * _DEG,
            unit="rad/s/sqrt(Hz)",
            minimum=0.0,
            doc="white gyro noise density, one-sided as datasheets give it (Table 1: 0.05 deg/s/sqrt(Hz))",
        ),
        Param(
            "gyro_turn_on_bias",
            "float",
            3.0 * _DEG,
            unit="rad/s",
            minimum=0.0,
            doc="1-sigma constant gyro bias per axis, drawn once (Table 1: 3 deg/s)",
        ),
        Param(
            "gyro_bias_instability",
            "float",
            0.01 * _DEG,
            unit="rad/s",
            minimum=0.0,
            doc="1-sigma of the Gauss-Markov gyro bias drift (Table 1: 0.01 deg/s)",
        ),
        Param(
            "bias_correlation_time",
            "float",
            100.0,
            unit="s",
            minimum=1e-3,
            doc="time constant of the Gauss-Markov bias drift",
        ),
        Param(
            "accel_noise",
            "float",
            0.01,
            unit="m/s^2",
            minimum=0.0,
            doc="1-sigma white accelerometer noise per sample (Table 1: 0.01 m/s^2)",
        ),
        Param(
            "accel_turn_on_bias",
            "float",
            0.02 * STANDARD_GRAVITY,
            unit="m/s^2",
            minimum=0.0,
            doc="1-sigma constant accelerometer bias per axis (Table 1: 0.02 g)",
        ),
        Param(
            "gps_rate",
            "float",
            1.0,
            unit="Hz",
            minimum=1e-3,
            maximum=100.0,
            doc="rate of the derived GPS stream (at most the OXTS rate; samples are picked, not interpolated)",
        ),
        Param(
            "gps_velocity_noise",
            "float",
            0.1,
            unit="m/s",
            minimum=0.0,
            doc="1-sigma white noise on each GPS velocity component",
        ),
        Param(
            "interpolated_rows",
            "str",
            "keep",
            choices=("keep", "drop"),
            doc="the rows KITTI filled in for lost packets (position, velocity and orientation modes -1: the rates, "
            "specific force and attitude linearly interpolated, not measured): 'keep' them as published, or "
            "'drop' them from the gyro, accel and reference streams (a gap, which an estimator can treat as "
            "unmeasured: gyro_gap_noise of the quaternion filters); the injected errors are drawn as for 'keep'",
        ),
        BLOCK_ROWS_PARAM,
    )
    outputs = (
        Port("gyro", "gyro", doc="angular rate, rad/s, body FRD"),
        Port("accel", "accel", doc="specific force, m/s^2, body FRD"),
        Port("reference", "attitude", doc="OXTS attitude, body FRD relative to NED"),
        Port(
            "gps",
            "gps",
            doc="GPS velocity (NED), course and speed at gps_rate; valid where the receiver had a velocity fix",
        ),
    )

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.folder = require_file(resolve_path(self.p["path"], ctx), "KITTI drive folder")
        t, files = oxts_files(self.folder)
        # separate generators per purpose, so that switching the errors off leaves the GPS noise unchanged
        err_rng, gps_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(self.p["seed"]).spawn(2))
        self.injected: dict[str, list[float]] = {}
        errors = self._errors(err_rng, t) if self.p["inject_errors"] else None
        self._set_blocks(
            self._drive_blocks(t, files, errors, gps_rng),
            sanitized=("gyro", "accel", "reference", "gps"),
            end_time=float(t[-1]) if len(t) else 0.0,
        )

    def _drive_blocks(self, t, files, errors, gps_rng):
        """The drive's streams in blocks of ``block_rows`` samples, reading only that block's files."""
        gps_rows = gps_sample_rows(t, self.p["gps_rate"])
        for a, b in row_blocks(len(t), self.p["block_rows"]):
            tb, v = t[a:b], read_oxts_files(files[a:b])
            gyro = frames.flu_to_frd(columns(v, "wx", "wy", "wz"))
            accel = frames.flu_to_frd(columns(v, "ax", "ay", "az"))
            if errors is not None:
                gyro, accel = errors.add(tb, gyro, accel)
            q = frames.kitti_attitude(*columns(v, "roll", "pitch", "yaw").T)
            rows = gps_rows[(gps_rows >= a) & (gps_rows < b)]
            ref = frames.attitude_values(q)
            if self.p["interpolated_rows"] == "drop":
                keep = ~interpolated_rows(v)
                tb, gyro, accel, ref = tb[keep], gyro[keep], accel[keep], ref[keep]
            yield {
                "gyro": Chunk(GYRO, tb, gyro),
                "accel": Chunk(ACCEL, tb, accel),
                "reference": Chunk(ATTITUDE, tb, ref),
                "gps": self._gps(gps_rng, t[rows], v[rows - a]),
            }

    def _errors(self, rng: np.random.Generator, t: np.ndarray) -> _InjectedErrors:
        """The configured errors, drawn block by block as one draw over the drive would draw them."""
        p = self.p
        dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
        b_g = p["gyro_turn_on_bias"] * rng.standard_normal(3)
        b_a = p["accel_turn_on_bias"] * rng.standard_normal(3)
        self.injected = {"gyro_turn_on_bias": b_g.tolist(), "accel_turn_on_bias": b_a.tolist()}
        # the one draw: the drift's first value and its n - 1 driving values, then the gyro's and the
        # accelerometer's white noise (n each): each part gets a generator set where that draw begins
        drift_rng = copy.deepcopy(rng)
        n = len(t)
        if n and p["gyro_bias_instability"] != 0:
            _skip_normals(rng, 3 * n)
        w_g_rng = copy.deepcopy(rng)
        _skip_normals(rng, 3 * n)
        return _InjectedErrors(b_g, b_a, drift_rng, w_g_rng, rng, 1.0 / dt, p)

    def _gps(self, rng, t, v) -> Chunk:
        """The GPS records at times ``t`` from their OXTS lines ``v``."""
        vn, ve, vu = columns(v, "vn", "ve", "vu").T
        v_ned = np.column_stack([vn, ve, -vu]) + self.p["gps_velocity_noise"] * rng.standard_normal((len(t), 3))
        valid = columns(v, "velmode")[:, 0] > 0
        return gps_chunk(t, v_ned, valid)

    def time_origin(self) -> TimeOrigin:
        # KITTI's timestamps.txt is UTC (the OXTS unit's GPS time as the dataset publishes it)
        _, origin = parse_timestamps_ns(self.folder / "timestamps.txt")
        return TimeOrigin(origin, f"{self.folder / 'timestamps.txt'}, first line (UTC)")

    def state_metadata(self) -> dict[str, Any]:
        return {"folder": str(self.folder), **({"injected": self.injected} if self.injected else {})}
