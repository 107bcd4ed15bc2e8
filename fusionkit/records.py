"""Record types and the columnar chunks in which streams move between nodes.

A stream is a sequence of timestamped records of one :class:`RecordType`. Between nodes it moves as a
:class:`Chunk`: a float64 time column ``t`` (seconds, strictly increasing within a stream) and a float64
value matrix with one column per field, never one Python object per sample. Flags are stored as 0.0/1.0
and enumerations as small integers, so that every record is a row of floats and every field plots in
Foxglove.

Ports are typed by record-type *name*; the graph validator refuses to wire a stream into a port that does
not accept its type (a magnetometer stream into a gyro port). Plugins may declare record types of their
own through the ``fusionkit_record_types`` hook.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np


@dataclass(frozen=True)
class Field:
    """One column of a record type: its name, its unit (canonical units only) and what it means."""

    name: str
    unit: str = ""
    doc: str = ""


@dataclass(frozen=True)
class RecordType:
    """The layout of one kind of record.

    ``frame`` names the frame its vector fields are expressed in ("body FRD", "NED", or "" when the
    record carries no vector).
    """

    name: str
    fields: tuple[Field, ...]
    frame: str = ""
    doc: str = ""

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def index(self, column: str) -> int:
        try:
            return self.columns.index(column)
        except ValueError:
            raise KeyError(
                f"record type {self.name!r} has no field {column!r}; its fields are {', '.join(self.columns)}"
            ) from None

    def json_schema(self) -> dict:
        """JSON schema of one logged message of this type (time plus every field), for MCAP channels."""
        props: dict[str, Any] = {"t": {"type": "number", "description": "time, s"}}
        for f in self.fields:
            props[f.name] = {"type": ["number", "null"], "description": f"{f.doc} [{f.unit}]".strip()}
        return {
            "title": f"fusionkit.{self.name}",
            "description": self.doc + (f" Frame: {self.frame}." if self.frame else ""),
            "type": "object",
            "properties": props,
            "required": ["t", *self.columns],
        }


def _fields(*spec: tuple[str, str, str]) -> tuple[Field, ...]:
    return tuple(Field(*s) for s in spec)


GYRO = RecordType(
    "gyro",
    _fields(
        ("wx", "rad/s", "rate about body x (forward)"),
        ("wy", "rad/s", "rate about body y (right)"),
        ("wz", "rad/s", "rate about body z (down)"),
    ),
    frame="body FRD",
    doc="Angular rate of the body relative to inertial space, measured by a gyroscope.",
)
ACCEL = RecordType(
    "accel",
    _fields(
        ("fx", "m/s^2", "specific force along body x"),
        ("fy", "m/s^2", "specific force along body y"),
        ("fz", "m/s^2", "specific force along body z"),
    ),
    frame="body FRD",
    doc="Specific force (acceleration minus gravity) measured by an accelerometer; about [0, 0, -9.80665] at rest, level.",
)
MAG = RecordType(
    "mag",
    _fields(("mx", "uT", "field along body x"), ("my", "uT", "field along body y"), ("mz", "uT", "field along body z")),
    frame="body FRD",
    doc="Magnetic flux density measured by a magnetometer.",
)
GPS = RecordType(
    "gps",
    _fields(
        ("course", "rad", "course over ground from north, clockwise, in [0, 2 pi)"),
        ("speed", "m/s", "horizontal ground speed"),
        ("vn", "m/s", "velocity north"),
        ("ve", "m/s", "velocity east"),
        ("vd", "m/s", "velocity down"),
        ("valid", "", "1 when the fix is valid, 0 during an outage"),
    ),
    frame="NED",
    doc="GPS velocity solution: course, speed and NED velocity.",
)
HEADING = RecordType(
    "heading",
    _fields(
        ("heading", "rad", "heading of body x from north, clockwise, wrapped to (-pi, pi]"),
        ("valid", "", "1 when this heading may be used"),
        ("source", "", "0 none, 1 GPS course, 2 magnetometer"),
    ),
    frame="NED",
    doc="A heading aid for an estimator.",
)
ATTITUDE = RecordType(
    "attitude",
    _fields(
        ("roll", "rad", "ZYX Euler roll"),
        ("pitch", "rad", "ZYX Euler pitch"),
        ("heading", "rad", "ZYX Euler yaw from north, wrapped to (-pi, pi]"),
        ("qw", "", "quaternion scalar part"),
        ("qx", "", "quaternion x"),
        ("qy", "", "quaternion y"),
        ("qz", "", "quaternion z"),
    ),
    frame="body FRD relative to NED",
    doc="Orientation of the body frame relative to the navigation frame; quaternion scalar first, Hamilton, "
    "rotating body vectors into NED.",
)
GYRO_BIAS = RecordType(
    "gyro_bias",
    _fields(
        ("bx", "rad/s", "bias about body x"),
        ("by", "rad/s", "bias about body y"),
        ("bz", "rad/s", "bias about body z"),
        ("sx", "rad/s", "1-sigma uncertainty of bx"),
        ("sy", "rad/s", "1-sigma uncertainty of by"),
        ("sz", "rad/s", "1-sigma uncertainty of bz"),
    ),
    frame="body FRD",
    doc="Gyro bias estimate (true rate = measured rate - bias) and its uncertainty.",
)

BUILTIN_TYPES: tuple[RecordType, ...] = (GYRO, ACCEL, MAG, GPS, HEADING, ATTITUDE, GYRO_BIAS)

ANY = "any"
"""Port type name that accepts a stream of any record type (sinks, generic calibrators)."""


def diagnostics_type(name: str, columns: Iterable[str], doc: str = "", unit: str = "") -> RecordType:
    """A free-form record type for diagnostics (innovations, gains, flags): unitless unless told."""
    return RecordType(name, tuple(Field(c, unit) for c in columns), doc=doc)


@dataclass(frozen=True, slots=True, eq=False)
class Chunk:
    """A run of records of one type: ``t`` shape (n,), ``values`` shape (n, len(rtype.fields)), float64.

    ``ordered``: the maker has established that ``t`` is strictly increasing (a source that sanitised its
    stream, a driver that drops non-increasing samples), so the runtime checks only the window bounds
    and the continuity with the stream's earlier records; slices keep the flag.
    """

    rtype: RecordType
    t: np.ndarray
    values: np.ndarray
    ordered: bool = False

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        v = np.asarray(self.values, dtype=np.float64)
        if v.ndim == 1 and len(self.rtype.fields) == 1:
            v = v.reshape(-1, 1)
        if v.shape != (t.shape[0], len(self.rtype.fields)):
            raise ValueError(
                f"chunk of {self.rtype.name!r}: values have shape {v.shape}, expected ({t.shape[0]}, "
                f"{len(self.rtype.fields)}) for fields {', '.join(self.rtype.columns)}"
            )
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "values", v)

    @classmethod
    def of_arrays(cls, rtype: RecordType, t: np.ndarray, values: np.ndarray, ordered: bool = False) -> Chunk:
        """A chunk of arrays that are float64, ``t`` (n,) and ``values`` (n, fields) by construction (a
        C driver's output buffers): the checks of the constructor skipped, as hot paths need."""
        c = _new(cls)
        _SET_RTYPE(c, rtype)  # the slots' own setters: a frozen dataclass refuses plain assignment
        _SET_T(c, t)
        _SET_VALUES(c, values)
        _SET_ORDERED(c, ordered)
        return c

    @classmethod
    def empty(cls, rtype: RecordType) -> Chunk:
        return cls(rtype, np.empty(0), np.empty((0, len(rtype.fields))))

    @classmethod
    def from_columns(cls, rtype: RecordType, t: np.ndarray, columns: Mapping[str, np.ndarray]) -> Chunk:
        missing = set(rtype.columns) - set(columns)
        if missing:
            raise KeyError(f"record type {rtype.name!r} needs columns {sorted(missing)}")
        t = np.asarray(t, dtype=np.float64)
        return cls(
            rtype,
            t,
            np.column_stack([np.broadcast_to(np.asarray(columns[c], float), t.shape) for c in rtype.columns])
            if len(t)
            else np.empty((0, len(rtype.fields))),
        )

    def __len__(self) -> int:
        return self.t.shape[0]

    def col(self, name: str) -> np.ndarray:
        return self.values[:, self.rtype.index(name)]

    def cols(self, *names: str) -> np.ndarray:
        return self.values[:, [self.rtype.index(n) for n in names]]

    def slice(self, start: int, stop: int) -> Chunk:
        # rows of a checked chunk are one: no need to check them again (sources slice once per window)
        return Chunk.of_arrays(self.rtype, self.t[start:stop], self.values[start:stop], self.ordered)

    def split_at(self, t_end: float) -> tuple[Chunk, Chunk]:
        """The records with t < t_end, and the rest."""
        k = int(np.searchsorted(self.t, t_end, side="left"))
        return self.slice(0, k), self.slice(k, len(self))

    @staticmethod
    def concat(chunks: Iterable[Chunk]) -> Chunk:
        chunks = list(chunks)
        if not chunks:
            raise ValueError("concat needs at least one chunk")
        if len(chunks) == 1:
            return chunks[0]
        rtype = chunks[0].rtype
        for c in chunks[1:]:
            if c.rtype.name != rtype.name:
                raise ValueError(f"cannot concatenate {rtype.name!r} with {c.rtype.name!r}")
        return Chunk(rtype, np.concatenate([c.t for c in chunks]), np.concatenate([c.values for c in chunks]))


_new = object.__new__
_SET_RTYPE, _SET_T, _SET_VALUES = Chunk.rtype.__set__, Chunk.t.__set__, Chunk.values.__set__
_SET_ORDERED = Chunk.ordered.__set__


def merge_order(inputs: Mapping[str, Chunk], priority: Iterable[str]) -> tuple[np.ndarray, np.ndarray]:
    """The time order in which a node must consume several input chunks.

    Returns ``(port_index, row)``: for each event in time order, the index into ``priority`` of its port
    and the row within that port's chunk. Events at equal times are ordered by ``priority`` (for example
    gyro before the aiding measurements, so a sample's prediction precedes its update), which makes the
    order, and so the result, independent of how the streams were chunked.
    """
    names = [p for p in priority if p in inputs]
    ts, ports, rows = [], [], []
    for name in names:
        n = len(inputs[name])
        ts.append(inputs[name].t)
        ports.append(np.full(n, list(priority).index(name), dtype=np.intp))
        rows.append(np.arange(n, dtype=np.intp))
    if not ts:
        return np.empty(0, np.intp), np.empty(0, np.intp)
    t = np.concatenate(ts)
    p = np.concatenate(ports)
    r = np.concatenate(rows)
    order = np.lexsort((r, p, t))
    return p[order], r[order]
