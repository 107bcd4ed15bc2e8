"""A source reading sensor streams from a CSV file with a header row, and the base of recorded sources.

:class:`RecordedSource` is the common machinery of the sources that read a whole recording at once
(CSV, BROAD, KITTI, ULog): the streams are converted and sanitised once, when the node is built, and
:meth:`read` hands out the records before each window's end. Because nothing depends on where the
windows fall, the result does not depend on the window length.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .. import frames
from ..math.rotations import euler_to_quat
from ..node import NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, GYRO, MAG, Chunk
from ..timebase import TimeOrigin, unix_seconds_origin
from ._recorded import POLICY_PARAM, RecordedSource, gps_chunk, require_file, resolve_path
from ..units import UnitError

# ---------------------------------------------------------------------------------------------------
# CSV

_VECTOR_STREAMS = {"gyro": ("rad/s", GYRO), "accel": ("m/s^2", ACCEL), "mag": ("uT", MAG)}
_COLUMN_KEYS = ("t", "gyro", "accel", "mag", "reference", "gps", "gps_valid")
_UNIT_KEYS = {"t": "s", "gyro": "rad/s", "accel": "m/s^2", "mag": "uT", "reference": "rad", "gps": "m/s"}


def read_csv_columns(path: Path, names: list[str], delimiter: str = ",") -> dict[str, np.ndarray]:
    """The named columns of a CSV file with a header row, as float arrays; empty cells are NaN.

    Raises KeyError naming the file, the missing column and the columns there are, and ValueError naming
    the file, line, column and the cell that is not a number.
    """
    with open(path, newline="") as fh:
        reader = csv.reader(fh, delimiter=delimiter)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise ValueError(f"{path}: the file is empty; a header row naming the columns is needed") from None
        index = {}
        for name in names:
            if name not in header:
                raise KeyError(f"{path}: no column {name!r}; the header has {', '.join(header)}")
            index[name] = header.index(name)
        cols: dict[str, list[float]] = {n: [] for n in names}
        for line_no, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue  # a blank line (often the last) is not a record
            for name, j in index.items():
                cell = row[j].strip() if j < len(row) else ""
                try:
                    cols[name].append(float(cell) if cell else math.nan)
                except ValueError:
                    raise ValueError(f"{path}, line {line_no}, column {name!r}: {cell!r} is not a number") from None
    return {n: np.asarray(v, float) for n, v in cols.items()}


def _column_list(path: Path, key: str, value: Any, lengths: tuple[int, ...]) -> list[str]:
    """A stream's column names from the mapping, checked for count."""
    if isinstance(value, str) or not isinstance(value, (list, tuple)) or len(value) not in lengths:
        raise ValueError(f"{path}: columns.{key} must be a list of {' or '.join(map(str, lengths))} column names, "
                         f"got {value!r}")
    return [str(v) for v in value]


class CsvSource(RecordedSource):
    """Gyro, accelerometer, magnetometer, reference attitude and GPS velocity from one CSV file.

    Every row carries one time (column ``columns.t``) and the values of the streams it has; a stream
    sampled more slowly leaves its cells empty, which the ``policy`` treats as NaN records.
    Vectors are rotated from ``body_frame`` (or ``body_matrix``) into body FRD; the reference attitude
    and the GPS velocity from ``nav_frame`` into NED; every stream is converted to canonical units.
    """

    name = "csv"
    summary = "Sensor streams from a CSV file with a header row (any units, body and navigation frame)."
    params = (
        Param("path", "path", doc="the CSV file; a header row names the columns"),
        POLICY_PARAM,
        Param("columns", "mapping",
              doc="which columns give each stream: t (one name), gyro / accel / mag (3 names, data-frame "
                  "x, y, z), reference (4 names qw, qx, qy, qz of the data frame relative to nav_frame, or "
                  "3 names roll, pitch, yaw: ZYX Euler angles of the same), gps (3 names: velocity along "
                  "nav_frame's x, y, z), gps_valid (one name, 0/1; optional)"),
        Param("units", "mapping", {},
              doc="unit of each stream when not canonical: t (s, ms, us), gyro (rad/s, deg/s), accel "
                  "(m/s^2, g, mg), mag (uT, gauss, nT), reference (rad, deg; Euler angles only), gps (m/s)"),
        Param("body_frame", "str", "FRD",
              doc="the data's body axes: three letters from F, B, R, L, U, D (FRD, FLU, RFU, ...)"),
        Param("body_matrix", "floats", None, length=9, nullable=True,
              doc="instead of body_frame: the rows of the 3x3 rotation M with v_frd = M v_data"),
        Param("nav_frame", "str", "NED", choices=frames.NAV_FRAMES,
              doc="navigation frame of the reference attitude and GPS velocity"),
        Param("relative_time", "bool", True, doc="subtract the first row's time, so the stream starts at 0 s"),
        Param("epoch_time", "bool", False,
              doc="the time column holds UNIX time (s since 1970-01-01 UTC once in seconds): the log then "
                  "carries the recording's date and time"),
        Param("delimiter", "str", ",", doc="the column separator"),
    )
    outputs = (
        Port("gyro", "gyro", required=False, doc="angular rate, rad/s, body FRD"),
        Port("accel", "accel", required=False, doc="specific force, m/s^2, body FRD"),
        Port("mag", "mag", required=False, doc="magnetic flux density, uT, body FRD"),
        Port("reference", "attitude", required=False, doc="reference attitude, body FRD relative to NED"),
        Port("gps", "gps", required=False, doc="GPS velocity, NED, m/s, with course and speed"),
    )

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.path = require_file(resolve_path(self.p["path"], ctx), "CSV file")
        spec = dict(self.p["columns"] or {})
        unit_spec = dict(self.p.get("units") or {})
        self._check_keys(spec, unit_spec)
        m = self._body_matrix()
        c = frames.nav_to_ned_matrix(self.p["nav_frame"])

        names = self._names(spec)
        data = read_csv_columns(self.path, names, self.p["delimiter"])
        t = frames.to_canonical(data[spec["t"]], unit_spec.get("t", "s"), "s", f"{self.path}, column {spec['t']!r}")
        first = float(t[np.isfinite(t)][0]) if np.isfinite(t).any() else 0.0
        self._origin = None
        if self.p["epoch_time"]:
            how = f"{self.path}, column {spec['t']!r}: UNIX time"
            self._origin = unix_seconds_origin(first, how + ", first row") if self.p["relative_time"] else \
                TimeOrigin(0, how)
        if self.p["relative_time"] and len(t):
            t = t - first

        streams: dict[str, Chunk] = {}
        for key, (canonical, rtype) in _VECTOR_STREAMS.items():
            if key in spec:
                v = self._stream(data, spec, unit_spec, key, canonical)
                streams[key] = Chunk(rtype, t, frames.rotate_vectors(m, v))
        if "reference" in spec:
            streams["reference"] = self._reference(data, spec, unit_spec, t, c, m)
        if "gps" in spec:
            streams["gps"] = self._gps(data, spec, unit_spec, t, c)
        # the reference keeps its NaN rows (occlusions), like the other recorded sources
        self._set_streams(streams, sanitized=("gyro", "accel", "mag", "gps"))

    def time_origin(self) -> TimeOrigin | None:
        return self._origin

    def _check_keys(self, spec: dict, unit_spec: dict) -> None:
        unknown = set(spec) - set(_COLUMN_KEYS)
        if unknown:
            raise ValueError(f"{self.path}: columns has unknown key(s) {sorted(unknown)}; allowed: {', '.join(_COLUMN_KEYS)}")
        if "t" not in spec:
            raise ValueError(f"{self.path}: columns.t (the time column) is required")
        if not set(spec) & {"gyro", "accel", "mag", "reference", "gps"}:
            raise ValueError(f"{self.path}: columns names no stream; give at least one of gyro, accel, mag, reference, gps")
        unknown = set(unit_spec) - set(_UNIT_KEYS)
        if unknown:
            raise ValueError(f"{self.path}: units has unknown key(s) {sorted(unknown)}; allowed: {', '.join(_UNIT_KEYS)}")

    def _body_matrix(self) -> np.ndarray:
        if self.p.get("body_matrix") is not None:
            return frames.check_rotation_matrix(self.p["body_matrix"], f"{self.path}: body_matrix")
        try:
            return frames.body_axes_to_frd(self.p["body_frame"])
        except frames.FrameError as e:
            raise frames.FrameError(f"{self.path}: {e}") from None

    def _names(self, spec: dict) -> list[str]:
        lengths = {"gyro": (3,), "accel": (3,), "mag": (3,), "reference": (3, 4), "gps": (3,)}
        names = [str(spec["t"])]
        for key, ok in lengths.items():
            if key in spec:
                names += _column_list(self.path, key, spec[key], ok)
        if "gps_valid" in spec:
            names.append(str(spec["gps_valid"]))
        return list(dict.fromkeys(names))

    def _stream(self, data, spec, unit_spec, key, canonical) -> np.ndarray:
        """The columns of stream ``key`` as an (n, k) array in ``canonical`` units (not yet rotated)."""
        cols = [str(n) for n in spec[key]]
        v = np.column_stack([data[n] for n in cols])
        return frames.to_canonical(v, unit_spec.get(key, canonical), canonical,
                                   f"{self.path}, columns {', '.join(cols)} ({key})")

    def _reference(self, data, spec, unit_spec, t, c, m) -> Chunk:
        cols = [str(n) for n in spec["reference"]]
        v = np.column_stack([data[n] for n in cols])
        if len(cols) == 4:
            if unit_spec.get("reference", "") not in ("", "rad"):
                raise UnitError(f"{self.path}: units.reference {unit_spec['reference']!r} applies to Euler angles; "
                                "a quaternion (4 columns) has no unit")
            q = v
        else:
            v = frames.to_canonical(v, unit_spec.get("reference", "rad"), "rad",
                                    f"{self.path}, columns {', '.join(cols)} (reference)")
            q = euler_to_quat(v[:, 0], v[:, 1], v[:, 2])
        return Chunk(ATTITUDE, t, frames.attitude_values(frames.convert_attitude(q, c, m)))

    def _gps(self, data, spec, unit_spec, t, c) -> Chunk:
        v = frames.rotate_vectors(c, self._stream(data, spec, unit_spec, "gps", "m/s"))
        valid = data[str(spec["gps_valid"])] if "gps_valid" in spec else np.ones(len(t))
        return gps_chunk(t, v, valid)
