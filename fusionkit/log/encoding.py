"""The binary message encoding of the stage log: ROS 2 message schemas (``ros2msg``) and CDR messages.

Every record type is a flat struct of float64 after a stamp, so each channel's messages all have one
size and one layout, and a whole run of records serialises at once as a numpy structured array (no
Python per record) and deserialises as a view of the decompressed chunk. The schema text is generated
from the :class:`~fusionkit.records.RecordType` (one source of truth); Foxglove and the ``mcap`` ROS 2
decoder (mcap-ros2-support) read it without fusionkit.

One message of record type ``attitude`` (schema ``fusionkit_msgs/msg/Attitude``)::

    float64 t                       # s, the stream's own time (bit for bit as the nodes saw it)
    float64 roll                    # rad: ZYX Euler roll
    ...

CDR (little endian, encapsulation ``00 01 00 00``): after the 4-byte header every float64 is already
8-aligned, so there is no padding anywhere: a message is ``4 + 8 * (1 + fields)`` bytes. Non-finite
values (NaN, inf) travel as they are. The log time (the MCAP record's ``log_time``, ``origin + t``) is
the message's time; Foxglove plots by it.

Logs of the stage log 2 format (until 2026-12-16) began each message with a ``builtin_interfaces/Time
stamp``, a copy of the log time (12 bytes after the header instead of 4): :func:`channel_decoder` reads
both, and the JSON messages of the first format.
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
CDR_HEAD = [("cdr_header", "<u4")]
STAMP = CDR_HEAD + [("sec", "<i4"), ("nanosec", "<u4")]  # a header and a builtin_interfaces/Time (FrameTransform)
STAMP_FIELD = "builtin_interfaces/Time stamp"  # the first field of the stage log 2 format's messages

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
    lines.append("float64 t  # [s] time in the stream's own time base (the log time is origin + t, UTC)")
    for f, name in zip(rtype.fields, ros_field_names(rtype.columns)):
        unit = f" [{f.unit}]" if f.unit else ""
        doc = f" {_comment(f.doc)}" if f.doc else ""
        lines.append(f"float64 {name}" + (f"  #{unit}{doc}" if unit or doc else ""))
    return ("\n".join(lines) + "\n").encode()


def node_msg_type_name(node: str) -> str:
    """``mag_heading`` -> ``fusionkit_msgs/msg/MagHeadingNode``: the type of a node message (stage log 4)."""
    return msg_type_name(f"{node}_node")


def node_field_names(ports: list[tuple[str, str, RecordType]]) -> tuple[str, ...]:
    """The fields of a node message after ``t``: ``<port>_<field>`` for each port's fields in order, as ROS 2
    field names (see :func:`ros_field_names`)."""
    return ros_field_names(tuple(f"{port}_{col}" for port, _, rt in ports for col in rt.columns))


def node_schema(node: str, ports: list[tuple[str, str, RecordType]]) -> bytes:
    """The ``ros2msg`` definition of node ``node``'s message (stage log 4): ``t``, then every port's fields
    (``(port, topic, record type)`` each, in order) side by side, each with its port, unit and meaning."""
    lines = [
        f"# {node_msg_type_name(node)}: the records of node {node!r} on ports "
        + ", ".join(f"{port} ({rt.name})" for port, _, rt in ports)
        + ", which share their times: one message per time; generated from the ports' record types",
        "# frames: navigation frame NED, body frame FRD",
        "float64 t  # [s] time in the stream's own time base (the log time is origin + t, UTC)",
    ]
    names = iter(node_field_names(ports))
    for _port, topic, rt in ports:
        for f in rt.fields:
            unit = f" [{f.unit}]" if f.unit else ""
            doc = f" {_comment(f.doc)}" if f.doc else ""
            lines.append(f"float64 {next(names)}  #{unit} {topic} {f.name}:{doc}".rstrip(":"))
    return ("\n".join(lines) + "\n").encode()


def node_metadata(node: str, ports: list[tuple[str, str, RecordType]]) -> dict[str, str]:
    """The channel metadata of a node message: the node, and per port (in field order) its name, topic and
    fusionkit record type, which the readers split the message by."""
    return {
        "node": node,
        "ports": json.dumps(
            [
                {
                    "port": port,
                    "topic": topic,
                    "record_type": rt.name,
                    "fields": [[f.name, f.unit, f.doc] for f in rt.fields],
                    "frame": rt.frame,
                    "doc": rt.doc,
                }
                for port, topic, rt in ports
            ]
        ),
    }


def node_ports_from_metadata(meta: dict[str, str]) -> list[tuple[str, RecordType]] | None:
    """``(topic, record type)`` of each port of a node message, in field order; None when the metadata does
    not say (a damaged or foreign channel)."""
    try:
        ports = json.loads(meta["ports"])
        out = []
        for p in ports:
            rt = record_type_from_metadata(
                {
                    "record_type": str(p["record_type"]),
                    "fields": json.dumps(p["fields"]),
                    "frame": str(p.get("frame", "")),
                    "doc": str(p.get("doc", "")),
                }
            )
            topic = p["topic"]
            if rt is None or not isinstance(topic, str) or not topic:
                return None
            out.append((topic, rt))
    except (KeyError, ValueError, TypeError, AttributeError):
        return None
    topics = [t for t, _ in out]
    return out if out and len(set(topics)) == len(topics) else None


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


def flat_schema(name: str, text: str) -> tuple[RecordType, bool] | None:
    """A record type read back from a flat ``[stamp,] t, float64...`` schema, and whether it has the stamp
    (the stage log 2 layout). None when the schema is not of that shape (a foreign message type)."""
    decls = []
    for raw in text.splitlines():
        if raw.startswith("====="):
            break
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        m = _LINE.match(raw)
        if m is None:
            return None
        decls.append(m.groups())
    stamped = bool(decls) and decls[0][:2] == ("builtin_interfaces/Time", "stamp")
    decls = decls[1:] if stamped else decls
    if not decls or decls[0][:2] != ("float64", "t") or any(typ != "float64" for typ, *_ in decls):
        return None
    fields = tuple(Field(fname, unit or "", (doc or "").strip()) for _, fname, unit, doc in decls[1:])
    base = name.rsplit("/", 1)[-1]
    rname = re.sub(r"(?<!^)(?=[A-Z])", "_", base).lower()
    return RecordType(rname, fields), stamped


def record_type_from_schema(name: str, text: str) -> RecordType | None:
    """The record type of a flat schema (see :func:`flat_schema`), None for a foreign message type."""
    got = flat_schema(name, text)
    return got[0] if got is not None else None


@dataclass(frozen=True)
class FlatLayout:
    """The numpy layouts of one record type: a message payload, and a whole MCAP Message record.

    ``stamped``: the stage log 2 layout, a ``builtin_interfaces/Time`` before ``t`` (read, no longer written).
    """

    n_values: int  # t plus the fields
    stamped: bool = False

    @property
    def _head(self) -> list:
        return STAMP if self.stamped else CDR_HEAD

    @property
    def payload(self) -> np.dtype:
        return np.dtype(self._head + [("values", "<f8", (self.n_values,))])

    @property
    def record(self) -> np.dtype:
        return np.dtype(MESSAGE_RECORD_HEAD + self._head + [("values", "<f8", (self.n_values,))])

    @property
    def payload_size(self) -> int:
        return (12 if self.stamped else 4) + 8 * self.n_values


def layout_of(rtype: RecordType) -> FlatLayout:
    return FlatLayout(1 + len(rtype.fields))


def decode_flat(data: bytes | memoryview | np.ndarray, layout: FlatLayout | int) -> np.ndarray:
    """``values`` (n, n_values), t first, of concatenated flat messages of ``layout`` (an int: the
    stage log 2 layout with that many values).

    Raises ValueError when the bytes are not a whole number of messages of this layout or a message is
    not little-endian CDR.
    """
    if isinstance(layout, int):
        layout = FlatLayout(layout, stamped=True)
    dt = layout.payload
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1)
    if buf.size % dt.itemsize:
        raise ValueError(f"{buf.size} bytes are not a whole number of {dt.itemsize}-byte messages")
    arr = buf.view(dt)
    if arr.size and not (arr["cdr_header"] == CDR_LE_HEADER_U4).all():
        raise ValueError("a message is not little-endian CDR (encapsulation 00 01 00 00)")
    return np.array(arr["values"], dtype=np.float64).reshape(arr.size, layout.n_values)


# ------------------------------------------------------------------------------ decoding a channel


@dataclass(frozen=True)
class ChannelDecoder:
    """How one channel's messages become records: its record type and ``decode(payloads) -> (t, values)``.

    ``payloads``: the channel's message payloads (the bytes after the Message record's 31-byte head),
    as a list of ``(k, size)`` uint8 arrays (k messages of one size each, as the reader cuts them from a
    chunk) in log order. The whole of a channel or any part of it (a chunk's worth) decodes alike.
    """

    rtype: RecordType
    message_encoding: str
    layout: FlatLayout | None = None  # None: JSON
    # a node message (stage log 4): per port its topic, record type and columns of the decoded values
    ports: tuple[tuple[str, RecordType, int, int], ...] | None = None

    @property
    def payload_size(self) -> int | None:
        """Every message's size in bytes (CDR), None for JSON (sizes vary)."""
        return self.layout.payload_size if self.layout is not None else None

    def decode(self, payloads: list[np.ndarray], topic: str = "") -> tuple[np.ndarray, np.ndarray]:
        if self.layout is None:
            return _decode_json(payloads, self.rtype)
        want = self.layout.payload_size
        bad = [b.shape[1] for b in payloads if b.ndim != 2 or b.shape[1] != want]
        if bad:
            raise ValueError(
                f"channel {topic}: messages of {bad[0]} bytes, but its schema makes {want}-byte messages; "
                "the log is not a fusionkit stage log"
            )
        flat = np.concatenate([b.reshape(-1) for b in payloads]) if payloads else np.empty(0, np.uint8)
        arr = decode_flat(flat, self.layout)
        return arr[:, 0], arr[:, 1:]


def channel_decoder(
    message_encoding: str,
    schema_name: str,
    schema_encoding: str,
    schema_data: bytes,
    metadata: dict[str, str],
    version: int = 3,
) -> ChannelDecoder | None:
    """The decoder of a channel of any format fusionkit has written (JSON, CDR with or without the stamp, and
    from ``version`` 4 on the node messages, whose metadata names their ports), None for a channel that is not
    a fusionkit record stream (Foxglove's transforms, foreign types)."""
    if message_encoding == "json" and schema_encoding == "jsonschema" and schema_name.startswith("fusionkit."):
        return ChannelDecoder(_json_record_type(schema_name, json.loads(schema_data)), "json")
    if message_encoding != MESSAGE_ENCODING or schema_encoding != SCHEMA_ENCODING:
        return None
    flat = flat_schema(schema_name, schema_data.decode(errors="replace"))
    if flat is None:
        return None
    if version >= 4 and "ports" in metadata:
        ports = node_ports_from_metadata(metadata)
        if ports is None or flat[1]:
            return None
        fields: list[Field] = []
        spans: list[tuple[str, RecordType, int, int]] = []
        at = 0
        for topic, rt in ports:
            fields.extend(rt.fields)
            spans.append((topic, rt, at, at + len(rt.fields)))
            at += len(rt.fields)
        if at != len(flat[0].fields):
            return None
        wide = RecordType(flat[0].name, tuple(fields), doc=str(metadata.get("node", "")))
        return ChannelDecoder(wide, MESSAGE_ENCODING, FlatLayout(1 + at), tuple(spans))
    rt = record_type_from_metadata(metadata) or flat[0]
    if len(rt.fields) != len(flat[0].fields):
        return None
    return ChannelDecoder(rt, MESSAGE_ENCODING, FlatLayout(1 + len(rt.fields), stamped=flat[1]))


def _json_record_type(name: str, schema: dict) -> RecordType:
    props = schema.get("properties", {})
    fields = []
    for col in schema.get("required", [c for c in props if c != "t"]):
        if col == "t":
            continue
        desc = props.get(col, {}).get("description", "")
        unit = desc[desc.rfind("[") + 1 : -1] if desc.endswith("]") and "[" in desc else ""
        fields.append(Field(col, unit, desc))
    rname = name[len("fusionkit.") :] if name.startswith("fusionkit.") else name
    return RecordType(rname, tuple(fields), doc=schema.get("description", ""))


def _decode_json(rows: list[np.ndarray], rtype: RecordType) -> tuple[np.ndarray, np.ndarray]:
    data = [r.tobytes() for block in rows for r in block]
    cols = ["t", *rtype.columns]
    dicts = json.loads(b"[" + b",".join(data) + b"]") if data else []
    if all(list(d) == cols for d in dicts):  # fusionkit's own messages: keys in schema order
        values = [list(d.values()) for d in dicts]
    else:
        values = [[d.get(c) for c in cols] for d in dicts]
    arr = np.array(values, dtype=np.float64).reshape(len(dicts), len(cols))  # a logged null becomes NaN
    return arr[:, 0], arr[:, 1:]
