"""The binary message encoding of the stage log: ROS 2 message schemas (``ros2msg``) and CDR messages.

Every record type is a flat struct of float64 after a stamp, so each channel's messages all have one
size and one layout, and a whole run of records serialises at once as a numpy structured array (no
Python per record) and deserialises as a view of the decompressed chunk. The schema text is generated
from the :class:`~fusionkit.records.RecordType` (one source of truth); Foxglove and the ``mcap`` ROS 2
decoder (mcap-ros2-support) read it without fusionkit.

One message of record type ``attitude`` (schema ``fusionkit_msgs/msg/Attitude``)::

    builtin_interfaces/Time stamp   # the log time: the recording's absolute time (see fusionkit.log.timebase)
    float64 t                       # s, the stream's own time (bit for bit as the nodes saw it)
    float64 roll                    # rad: ZYX Euler roll
    ...

CDR (little endian, encapsulation ``00 01 00 00``): after the 4-byte header, ``stamp`` is an int32 and a
uint32 (8 bytes), then every float64 is already 8-aligned, so there is no padding anywhere: a message
is ``12 + 8 * (1 + fields)`` bytes. Non-finite values (NaN, inf) travel as they are.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

import numpy as np

from ..records import Field, RecordType

SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
PACKAGE = "fusionkit_msgs"
CDR_LE_HEADER = b"\x00\x01\x00\x00"
CDR_LE_HEADER_U4 = int.from_bytes(CDR_LE_HEADER, "little")

# the fixed part of an MCAP Message record: opcode, record length, channel id, sequence, log and publish time
MESSAGE_RECORD_HEAD = [
    ("op", "<u1"),
    ("length", "<u8"),
    ("channel", "<u2"),
    ("sequence", "<u4"),
    ("log_time", "<u8"),
    ("publish_time", "<u8"),
]
MESSAGE_RECORD_HEAD_SIZE = 31
STAMP = [("cdr_header", "<u4"), ("sec", "<i4"), ("nanosec", "<u4")]

_ROS_FIELD = re.compile(r"[a-z](?:[a-z0-9]|_(?!_))*(?<!_)")
_RESERVED = {"stamp", "t"}


def msg_type_name(rtype_name: str) -> str:
    """``gyro_bias`` -> ``fusionkit_msgs/msg/GyroBias`` (ROS 2 type names are CamelCase)."""
    camel = "".join(p[:1].upper() + p[1:] for p in re.split(r"[^0-9A-Za-z]+", rtype_name) if p)
    if not camel or not camel[0].isalpha():
        camel = "Record" + camel
    return f"{PACKAGE}/msg/{camel}"


def ros_field_names(columns: tuple[str, ...]) -> tuple[str, ...]:
    """Each column as a valid ROS 2 field name (lower snake case, no double or trailing underscore).

    Built-in and shipped record types already comply and keep their names; a plugin's column such as
    ``Gain1`` becomes ``gain1``. The fusionkit record type (original names) travels in the channel's
    metadata, so nothing is lost.
    """
    out: list[str] = []
    for c in columns:
        name = c if _ROS_FIELD.fullmatch(c) and c not in _RESERVED else None
        if name is None:
            s = re.sub(r"_+", "_", re.sub(r"[^a-z0-9_]", "_", c.lower())).strip("_")
            name = s if s and s[0].isalpha() and s not in _RESERVED else f"field_{s}".rstrip("_")
        base, k = name, 2
        while name in out:
            name, k = f"{base}_{k}", k + 1
        out.append(name)
    return tuple(out)


def _comment(text: str) -> str:
    return " ".join(text.split())


def ros2msg_schema(rtype: RecordType) -> bytes:
    """The ``ros2msg`` definition of one message of ``rtype``, with each field's unit and meaning as comments."""
    lines = [f"# {msg_type_name(rtype.name)}: fusionkit record type {rtype.name!r}, generated from the record type"]
    if rtype.doc:
        lines.append(f"# {_comment(rtype.doc)}")
    if rtype.frame:
        lines.append(f"# frame: {rtype.frame} (navigation frame NED, body frame FRD)")
    lines.append("builtin_interfaces/Time stamp  # log time: the recording's absolute time (UTC)")
    lines.append("float64 t  # [s] time in the stream's own time base")
    for f, name in zip(rtype.fields, ros_field_names(rtype.columns)):
        unit = f" [{f.unit}]" if f.unit else ""
        doc = f" {_comment(f.doc)}" if f.doc else ""
        lines.append(f"float64 {name}" + (f"  #{unit}{doc}" if unit or doc else ""))
    return ("\n".join(lines) + "\n").encode()


def record_type_metadata(rtype: RecordType) -> dict[str, str]:
    """The channel metadata that carries the fusionkit record type itself (names as the nodes use them)."""
    return {
        "record_type": rtype.name,
        "fields": json.dumps([[f.name, f.unit, f.doc] for f in rtype.fields]),
        "frame": rtype.frame,
        "doc": rtype.doc,
    }


def record_type_from_metadata(meta: dict[str, str]) -> RecordType | None:
    try:
        fields = tuple(Field(str(n), str(u), str(d)) for n, u, d in json.loads(meta["fields"]))
        return RecordType(meta["record_type"], fields, frame=meta.get("frame", ""), doc=meta.get("doc", ""))
    except (KeyError, ValueError, TypeError):
        return None


_LINE = re.compile(r"^\s*(\S+)\s+([A-Za-z_][A-Za-z0-9_]*)\s*(?:#\s*(?:\[([^\]]*)\])?\s*(.*))?$")


def record_type_from_schema(name: str, text: str) -> RecordType | None:
    """A record type read back from a flat ``stamp, t, float64...`` schema (a log written without the metadata).

    None when the schema is not of that shape (a foreign message type).
    """
    fields = []
    seen = []
    for raw in text.splitlines():
        if raw.startswith("====="):
            break
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        m = _LINE.match(raw)
        if m is None:
            return None
        typ, fname, unit, doc = m.groups()
        seen.append((typ, fname))
        if len(seen) == 1:
            if (typ, fname) != ("builtin_interfaces/Time", "stamp"):
                return None
            continue
        if typ != "float64":
            return None
        if len(seen) == 2:
            if fname != "t":
                return None
            continue
        fields.append(Field(fname, unit or "", (doc or "").strip()))
    if len(seen) < 2:
        return None
    base = name.rsplit("/", 1)[-1]
    rname = re.sub(r"(?<!^)(?=[A-Z])", "_", base).lower()
    return RecordType(rname, tuple(fields))


@dataclass(frozen=True)
class FlatLayout:
    """The numpy layouts of one record type: a message payload, and a whole MCAP Message record."""

    n_values: int  # t plus the fields

    @property
    def payload(self) -> np.dtype:
        return np.dtype(STAMP + [("values", "<f8", (self.n_values,))])

    @property
    def record(self) -> np.dtype:
        return np.dtype(MESSAGE_RECORD_HEAD + STAMP + [("values", "<f8", (self.n_values,))])

    @property
    def payload_size(self) -> int:
        return 12 + 8 * self.n_values


def layout_of(rtype: RecordType) -> FlatLayout:
    return FlatLayout(1 + len(rtype.fields))


def fill_stamp(out: np.ndarray, log_time_ns: np.ndarray) -> None:
    """Write the CDR header and the ``builtin_interfaces/Time`` of each log time (ns since 1970) into ``out``."""
    out["cdr_header"] = CDR_LE_HEADER_U4
    sec, nsec = np.divmod(log_time_ns, 1_000_000_000)
    out["sec"] = sec
    out["nanosec"] = nsec


def decode_flat(data: bytes | memoryview | np.ndarray, n_values: int) -> tuple[np.ndarray, np.ndarray]:
    """``(log_time_ns, values)`` of concatenated flat messages; values (n, n_values) with t first.

    Raises ValueError when the bytes are not a whole number of messages of this layout or a message is
    not little-endian CDR.
    """
    dt = FlatLayout(n_values).payload
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    if buf.size % dt.itemsize:
        raise ValueError(f"{buf.size} bytes are not a whole number of {dt.itemsize}-byte messages")
    arr = buf.view(dt)
    if arr.size and not (arr["cdr_header"] == CDR_LE_HEADER_U4).all():
        raise ValueError("a message is not little-endian CDR (encapsulation 00 01 00 00)")
    stamps = arr["sec"].astype(np.int64) * 1_000_000_000 + arr["nanosec"].astype(np.int64)
    return stamps, np.array(arr["values"], dtype=np.float64).reshape(arr.size, n_values)
