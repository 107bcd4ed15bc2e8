"""Take one stage out of a log: ``fusionkit log export RUN.mcap --topic /mekf/attitude -o FILE.csv``.

Formats are looked up in :data:`EXPORTERS` by name (``--format``, else the output's suffix), so a new
one (``ros2``: ROS 2 messages in an MCAP bag) is one function and one entry, plus its CLI flag.
Every exporter gets the record columns of one fusionkit stream: ``t`` (s, the stream's time),
``log_time_ns`` (the record's absolute UTC time, ns since 1970) and one column per field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import FusionkitError
from ..records import Chunk
from .reader import LogContents, read_log


class ExportError(FusionkitError):
    """An export that cannot be done as asked (unknown topic or format, a missing optional package)."""


@dataclass(frozen=True)
class Stream:
    """What an exporter writes: one stream, its topic, and each record's absolute log time."""

    topic: str
    chunk: Chunk
    log_time_ns: np.ndarray
    origin: dict


def write_csv(stream: Stream, out: Path) -> None:
    """Comma-separated with a header row of column names; floats as Python's shortest repr (they read back exactly)."""
    ch = stream.chunk
    line = ",".join(["%r", "%d"] + ["%r"] * len(ch.rtype.fields))
    with open(out, "w", newline="") as fh:
        fh.write(",".join(["t", "log_time_ns", *ch.rtype.columns]) + "\n")
        for t, ns, row in zip(ch.t.tolist(), stream.log_time_ns.tolist(), ch.values.tolist()):
            fh.write(line % (t, ns, *row) + "\n")


def write_parquet(stream: Stream, out: Path) -> None:
    """Parquet (needs pyarrow: ``pip install fusionkit[parquet]``); each field's unit and meaning as field metadata."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ExportError("Parquet export needs pyarrow: pip install 'fusionkit[parquet]'") from None
    ch = stream.chunk
    fields = [
        pa.field("t", pa.float64(), metadata={"unit": "s", "doc": "time in the stream's own time base"}),
        pa.field("log_time_ns", pa.int64(), metadata={"unit": "ns", "doc": "UTC, ns since 1970"}),
    ]
    fields += [pa.field(f.name, pa.float64(), metadata={"unit": f.unit, "doc": f.doc}) for f in ch.rtype.fields]
    schema = pa.schema(
        fields,
        metadata={
            "topic": stream.topic,
            "record_type": ch.rtype.name,
            "doc": ch.rtype.doc,
            "frame": ch.rtype.frame,
            "time_origin_utc": str(stream.origin.get("utc", "")),
        },
    )
    arrays = [pa.array(ch.t), pa.array(stream.log_time_ns.astype(np.int64))]
    arrays += [pa.array(ch.values[:, i]) for i in range(ch.values.shape[1])]
    pq.write_table(pa.Table.from_arrays(arrays, schema=schema), out)


EXPORTERS: dict[str, tuple[str, Callable[[Stream, Path], None]]] = {
    "csv": (".csv", write_csv),
    "parquet": (".parquet", write_parquet),
}


def format_for(output: Path, fmt: str | None) -> str:
    if fmt:
        if fmt not in EXPORTERS:
            raise ExportError(f"--format {fmt!r}: one of {', '.join(EXPORTERS)}")
        return fmt
    for name, (suffix, _) in EXPORTERS.items():
        if output.suffix.lower() == suffix:
            return name
    raise ExportError(
        f"{output}: cannot tell the format from the suffix {output.suffix!r}; give --format "
        f"({', '.join(EXPORTERS)}) or a file ending in "
        f"{', '.join(s for s, _ in EXPORTERS.values())}"
    )


def stream_of(contents: LogContents, topic: str, path: str | Path) -> Stream:
    if topic not in contents.streams:
        known = ", ".join(sorted(t for t, i in contents.channels.items() if not t.endswith("_tf"))) or "none"
        other = " (a Foxglove channel: export its attitude topic instead)" if topic in contents.channels else ""
        raise ExportError(f"{path} has no fusionkit stream {topic!r}{other}; its streams: {known}")
    from .writer import META_LOG

    origin = (contents.metadata.get(META_LOG) or {}).get("time_origin") or {}
    return Stream(topic, contents.streams[topic], contents.log_times[topic], origin if isinstance(origin, dict) else {})


def export(log: str | Path, topic: str, output: str | Path, fmt: str | None = None, on_corrupt: str = "raise") -> Path:
    """Write the stream ``topic`` of ``log`` to ``output`` in format ``fmt`` (default: from its suffix)."""
    out = Path(output)
    name = format_for(out, fmt)
    if out.is_dir():
        raise ExportError(f"{out} is a folder; give a file name, e.g. {out / ('x' + EXPORTERS[name][0])}")
    stream = stream_of(read_log(log, [topic], on_corrupt=on_corrupt), topic, log)
    out.parent.mkdir(parents=True, exist_ok=True)
    EXPORTERS[name][1](stream, out)
    return out
