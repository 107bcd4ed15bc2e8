"""A source reading sensor streams from a CSV file with a header row.

The file is read in blocks of ``block_rows`` rows as the windows advance (:class:`RecordedSource`'s
blocks), so memory does not grow with the recording; a file of one block is read when the node is built.
Every check of the file (not UTF-8, binary, short rows, a cut-off last line, cells that are not numbers)
is made as the text is read and names the same file and line as a reading of the whole file would.
"""

from __future__ import annotations

import codecs
import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from .. import frames
from ..math.rotations import euler_to_quat
from ..node import NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, GYRO, MAG, Chunk
from ..timebase import TimeOrigin, unix_seconds_origin
from ._recorded import BLOCK_ROWS_PARAM, POLICY_PARAM, RecordedSource, gps_chunk, require_file, resolve_path
from ..errors import DataError
from ..units import UnitError, convert

# ---------------------------------------------------------------------------------------------------
# CSV

_VECTOR_STREAMS = {"gyro": ("rad/s", GYRO), "accel": ("m/s^2", ACCEL), "mag": ("uT", MAG)}
_COLUMN_KEYS = ("t", "gyro", "accel", "mag", "reference", "gps", "gps_valid")
_UNIT_KEYS = {"t": "s", "gyro": "rad/s", "accel": "m/s^2", "mag": "uT", "reference": "rad", "gps": "m/s"}


@dataclass
class CsvColumns:
    """The named columns of (a block of rows of) a CSV file: values (NaN where a cell is empty or
    unreadable), which cells were empty, and the lines that were skipped, each with why."""

    values: dict[str, np.ndarray]
    empty: dict[str, np.ndarray]
    skipped: list[str]
    rows: int


CSV_BLOCK_BYTES = 1 << 20


def read_csv_columns(path: Path, names: list[str], delimiter: str = ",", strict: bool = False) -> CsvColumns:
    """The named columns of a CSV file with a header row, as float arrays; empty cells are NaN.

    The whole file at once: :func:`iter_csv_columns`'s blocks joined (same checks, same errors).
    """
    blocks = list(iter_csv_columns(path, names, delimiter, strict, rows=1 << 62))
    if len(blocks) == 1:
        return blocks[0]
    return CsvColumns(
        {k: np.concatenate([b.values[k] for b in blocks]) for k in names},
        {k: np.concatenate([b.empty[k] for b in blocks]) for k in names},
        [s for b in blocks for s in b.skipped],
        sum(b.rows for b in blocks),
    )


class _Lines:
    """The text lines of a UTF-8 file, decoded as they are read; knows the last non-blank line so far.

    Lines are split as ``str.splitlines`` splits the whole text (the last piece of each byte block is
    held back, since a ``\r`` may be followed by ``\n`` in the next block), so line numbers are those
    of the whole-file reading. A byte that is not UTF-8 raises DataError naming its line and offset.
    """

    def __init__(self, fh, path: Path, head: bytes) -> None:
        self.fh, self.path = fh, path
        self.decoder = codecs.getincrementaldecoder("utf-8")()
        bom = head.startswith(codecs.BOM_UTF8)
        self.head = head[3:] if bom else head
        self.offset = 3 if bom else 0  # file offset of the next byte to decode
        self.newlines = 0  # b"\n" before it
        self.line_no = 0  # lines handed out
        self.last_nonblank = 0  # 1-based number of the last non-blank line handed out
        self.cut = False  # the file's last line has no line break (known once done)
        self.done = False

    def _text(self, raw: bytes, final: bool) -> str:
        pending = self.decoder.getstate()[0]  # an unfinished character from the previous block
        try:
            text = self.decoder.decode(raw, final)
        except UnicodeDecodeError as exc:
            data = pending + raw
            line = self.newlines + data[: exc.start].count(b"\n") + 1
            raise DataError(
                f"{self.path}, line {line}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset "
                f"{self.offset - len(pending) + exc.start}); a CSV file must be UTF-8 (or ASCII) "
                "text"
            ) from None
        self.offset += len(raw)
        self.newlines += raw.count(b"\n")
        return text

    def __iter__(self):
        carry = ""
        head = memoryview(self.head)  # the bytes read already (for the binary check), then the file's
        while True:
            raw = bytes(head[:CSV_BLOCK_BYTES]) if len(head) else self.fh.read(CSV_BLOCK_BYTES)
            head = head[len(raw) :]
            final = not raw
            pieces = (carry + self._text(raw, final)).splitlines(keepends=True)
            carry = "" if final or not pieces else pieces.pop()
            for ln in pieces:
                self.line_no += 1
                if ln.strip():
                    self.last_nonblank = self.line_no
                yield ln
            if final:
                self.cut = bool(pieces) and not pieces[-1].endswith(("\n", "\r"))
                self.done = True
                return


def iter_csv_columns(
    path: Path, names: list[str], delimiter: str = ",", strict: bool = False, rows: int = 1 << 17
) -> Iterator[CsvColumns]:
    """The named columns of a CSV file with a header row in blocks of ``rows`` data rows, read as needed.

    A row with more or fewer cells than the header, and a last line without a line break (a file cut
    off while it was written: ``0.00983`` may have become ``0.00``), are skipped and listed in the
    block's ``skipped``; with ``strict`` they raise DataError instead. Raises KeyError naming the file,
    the missing column and the columns there are; ValueError naming the file, line, column and the cell
    that is not a number; DataError for a file that is not UTF-8 text or holds no data rows. The file is
    read as the blocks are asked for, so an error further on comes with the block that holds it.
    """
    try:
        fh = open(path, "rb")
        head = fh.read(65536)
    except IsADirectoryError:
        raise DataError(f"{path}: is a folder, not a CSV file") from None
    with fh:
        if b"\0" in head:
            raise DataError(f"{path}: this is a binary file (it holds NUL bytes), not a CSV text file")
        lines = _Lines(fh, path, head)
        try:
            yield from _parse_csv(path, lines, names, delimiter, strict, rows)
        except csv.Error as exc:
            raise DataError(f"{path}: not a readable CSV file: {exc}") from None


def _parse_csv(path, lines: _Lines, names, delimiter, strict, rows) -> Iterator[CsvColumns]:
    reader = csv.reader(lines, delimiter=delimiter)
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise DataError(f"{path}: the file is empty; a header row naming the columns is needed") from None
    index = {}
    for name in names:
        if name not in header:
            raise KeyError(f"{path}: no column {name!r}; the header has {', '.join(header)}")
        index[name] = header.index(name)
    cols: dict[str, list[float]] = {n: [] for n in names}
    empty: dict[str, list[bool]] = {n: [] for n in names}
    skipped: list[str] = []
    total = 0
    pending: list[tuple[int, list[str]]] = []  # rows that may still turn out to be the file's last line

    def take(line_no: int, row: list[str]) -> None:
        problem = None
        if len(row) != len(header):
            problem = f"line {line_no} has {len(row)} cells, the header {len(header)}"
        elif lines.done and lines.cut and line_no == lines.last_nonblank:
            problem = (
                f"line {line_no}, the last, has no line break at its end: the file looks cut off "
                "while it was written, so its last value may be incomplete"
            )
        if problem:
            if strict:
                raise DataError(f"{path}: {problem} (policy 'fail'; 'drop' or 'hold' skip such lines)")
            skipped.append(problem)
            return
        for name, j in index.items():
            cell = row[j].strip()
            empty[name].append(not cell)
            try:
                cols[name].append(float(cell) if cell else math.nan)
            except ValueError:
                raise ValueError(f"{path}, line {line_no}, column {name!r}: {cell!r} is not a number") from None

    def block() -> CsvColumns:
        nonlocal cols, empty, skipped
        out = CsvColumns(
            {k: np.asarray(v, float) for k, v in cols.items()},
            {k: np.asarray(v, bool) for k, v in empty.items()},
            skipped,
            len(cols[names[0]]) if names else 0,
        )
        cols, empty, skipped = {n: [] for n in names}, {n: [] for n in names}, []
        return out

    for row in reader:
        if not row or all(not c.strip() for c in row):
            continue  # a blank line (often the last) is not a record
        pending.append((reader.line_num, row))
        # a row before the last non-blank line read so far cannot be the file's last line
        while pending and pending[0][0] < lines.last_nonblank:
            take(*pending.pop(0))
        if names and len(cols[names[0]]) >= rows:
            total += len(cols[names[0]])
            yield block()
    for item in pending:
        take(*item)
    last = block()
    total += last.rows
    if total == 0:
        raise DataError(
            f"{path}: no data rows after the header"
            + (f" ({len(last.skipped)} line(s) skipped: {last.skipped[0]})" if last.skipped else "")
        )
    yield last


_LENGTHS = {"gyro": (3,), "accel": (3,), "mag": (3,), "reference": (3, 4), "gps": (3,)}


def settings_problems(p: Mapping[str, Any]) -> list[tuple[str | None, str]]:
    """What is wrong with a CSV source's settings (canonical parameter values), without reading the file."""
    return [(field, msg) for field, msg, _ in _settings_problems(p)]


def _settings_problems(p: Mapping[str, Any]) -> list[tuple[str | None, str, type[ValueError]]]:
    out = _Problems()
    spec = p.get("columns") or {}
    unit_spec = p.get("units") or {}
    if not isinstance(unit_spec, dict):
        out.append(("units", f"{unit_spec!r} is not a mapping of stream to unit"))
        unit_spec = {}
    unknown = set(spec) - set(_COLUMN_KEYS)
    if unknown:
        out.append(("columns", f"unknown key(s) {sorted(map(str, unknown))}; allowed: {', '.join(_COLUMN_KEYS)}"))
    if "t" not in spec:
        out.append(("columns", "columns.t (the time column) is required"))
    elif not isinstance(spec["t"], (str, int)) or isinstance(spec["t"], bool):
        out.append(("columns", f"columns.t must be one column name, got {spec['t']!r}"))
    if not set(spec) & set(_LENGTHS):
        out.append(("columns", "columns names no stream; give at least one of gyro, accel, mag, reference, gps"))
    for key, lengths in _LENGTHS.items():
        value = spec.get(key)
        if key in spec and (
            isinstance(value, str)
            or not isinstance(value, (list, tuple))
            or len(value) not in lengths
            or not all(isinstance(v, (str, int)) for v in value)
        ):
            out.append(
                (
                    "columns",
                    f"columns.{key} must be a list of {' or '.join(map(str, lengths))} column names, got {value!r}",
                )
            )
    if "gps_valid" in spec and not isinstance(spec["gps_valid"], (str, int)):
        out.append(("columns", f"columns.gps_valid must be one column name, got {spec['gps_valid']!r}"))
    unknown = set(unit_spec) - set(_UNIT_KEYS)
    if unknown:
        out.append(("units", f"unknown key(s) {sorted(map(str, unknown))}; allowed: {', '.join(_UNIT_KEYS)}"))
    for key, unit in unit_spec.items():
        if key not in _UNIT_KEYS:
            continue
        if key == "reference" and len(spec.get("reference") or ()) == 4 and unit not in ("", "rad"):
            out.append(
                ("units", f"units.reference {unit!r} applies to Euler angles; a quaternion (4 columns) has no unit"),
                UnitError,
            )
            continue
        try:
            convert(1.0, str(unit), _UNIT_KEYS[key])
        except UnitError as exc:
            out.append(("units", f"units.{key}: {exc}"), UnitError)
    if p.get("body_matrix") is not None:
        try:
            frames.check_rotation_matrix(p["body_matrix"], "body_matrix")
        except frames.FrameError as exc:
            out.append(("body_matrix", str(exc)), frames.FrameError)
    else:
        try:
            frames.body_axes_to_frd(p.get("body_frame", "FRD"))
        except frames.FrameError as exc:
            out.append(("body_frame", str(exc)), frames.FrameError)
    d = p.get("delimiter", ",")
    if not isinstance(d, str) or len(d) != 1 or d in '"\r\n':
        out.append(
            (
                "delimiter",
                f"{d!r}: one character other than a quote or line break, such as ',' ';' or "
                "'\\t' (write \"\\t\" in YAML for a tab)",
            )
        )
    return out


class _Problems(list):
    def append(self, item, cls=ValueError):  # type: ignore[override]
        super().append((*item, cls))


def _names(spec: dict) -> list[str]:
    names = [str(spec["t"])]
    for key in _LENGTHS:
        if key in spec:
            names += [str(v) for v in spec[key]]
    if "gps_valid" in spec:
        names.append(str(spec["gps_valid"]))
    return list(dict.fromkeys(names))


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
        Param("path", "path", io="read", doc="the CSV file; a header row names the columns"),
        POLICY_PARAM,
        Param(
            "columns",
            "mapping",
            doc="which columns give each stream: t (one name), gyro / accel / mag (3 names, data-frame "
            "x, y, z), reference (4 names qw, qx, qy, qz of the data frame relative to nav_frame, or "
            "3 names roll, pitch, yaw: ZYX Euler angles of the same), gps (3 names: velocity along "
            "nav_frame's x, y, z), gps_valid (one name, 0/1; optional)",
        ),
        Param(
            "units",
            "mapping",
            {},
            doc="unit of each stream when not canonical: t (s, ms, us), gyro (rad/s, deg/s), accel "
            "(m/s^2, g, mg), mag (uT, gauss, nT), reference (rad, deg; Euler angles only), gps (m/s)",
        ),
        Param(
            "body_frame",
            "str",
            "FRD",
            doc="the data's body axes: three letters from F, B, R, L, U, D (FRD, FLU, RFU, ...)",
        ),
        Param(
            "body_matrix",
            "floats",
            None,
            length=9,
            nullable=True,
            doc="instead of body_frame: the rows of the 3x3 rotation M with v_frd = M v_data",
        ),
        Param(
            "nav_frame",
            "str",
            "NED",
            choices=frames.NAV_FRAMES,
            doc="navigation frame of the reference attitude and GPS velocity",
        ),
        Param("relative_time", "bool", True, doc="subtract the first row's time, so the stream starts at 0 s"),
        Param(
            "epoch_time",
            "bool",
            False,
            doc="the time column holds UNIX time (s since 1970-01-01 UTC once in seconds): the log then "
            "carries the recording's date and time",
        ),
        Param("delimiter", "str", ",", doc="the column separator"),
        BLOCK_ROWS_PARAM,
    )
    outputs = (
        Port("gyro", "gyro", required=False, doc="angular rate, rad/s, body FRD"),
        Port("accel", "accel", required=False, doc="specific force, m/s^2, body FRD"),
        Port("mag", "mag", required=False, doc="magnetic flux density, uT, body FRD"),
        Port("reference", "attitude", required=False, doc="reference attitude, body FRD relative to NED"),
        Port("gps", "gps", required=False, doc="GPS velocity, NED, m/s, with course and speed"),
    )

    @classmethod
    def check_config(cls, params, connected_inputs, given_params):
        """Every setting that can be checked without reading the file: columns, units, frames, delimiter."""
        return [(f"params.{fld}" if fld else "", msg) for fld, msg in settings_problems(params)]

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.path = require_file(resolve_path(self.p["path"], ctx), "CSV file")
        problems = _settings_problems(self.p)
        if problems:
            _, msg, cls = problems[0]
            raise cls(f"{self.path}: {msg}")
        spec = dict(self.p["columns"] or {})
        unit_spec = dict(self.p.get("units") or {})
        m = self._body_matrix()
        c = frames.nav_to_ned_matrix(self.p["nav_frame"])

        self._spec, self._units, self._m, self._c = spec, unit_spec, m, c
        self._origin: TimeOrigin | None = None
        self._first: float | None = None
        blocks = iter_csv_columns(
            self.path, _names(spec), self.p["delimiter"], strict=self.p["policy"] == "fail", rows=self.p["block_rows"]
        )
        # the reference keeps its NaN rows (occlusions), like the other recorded sources
        self._set_blocks(self._convert(blocks), sanitized=("gyro", "accel", "mag", "gps"))

    def _convert(self, blocks: Iterator[CsvColumns]) -> Iterator[dict[str, Chunk]]:
        """Each block of rows as the node's streams; streams without any value, said at the file's end."""
        spec, ctx = self._spec, self.ctx
        said = False
        seen = dict.fromkeys((k for k in ("gyro", "accel", "mag", "gps") if k in spec), False)
        waiting: list[CsvColumns] = []  # blocks before the first finite time (which relative_time subtracts)
        block = next(blocks)
        while block is not None:
            following = next(blocks, None)
            ctx.count("csv.skipped_lines", len(block.skipped))
            if block.skipped and not said:
                # the first skipped line is said when it is read (a warning at the end could be crowded out)
                n = f"{len(block.skipped)}" if following is None else "the counter csv.skipped_lines counts the"
                ctx.warn(f"{self.path}: {n} line(s) skipped, the first: {block.skipped[0]}")
                said = True
            if self._first is None:
                t = frames.to_canonical(
                    block.values[spec["t"]], self._units.get("t", "s"), "s", f"{self.path}, column {spec['t']!r}"
                )
                if np.isfinite(t).any() or following is None:
                    self._start(float(t[np.isfinite(t)][0]) if np.isfinite(t).any() else 0.0)
                else:
                    waiting.append(block)
                    block = following
                    continue
            streams = [self._streams_of(b, seen) for b in (*waiting, block)]
            waiting = []
            if following is None:  # the whole file is read: what the whole-file reading said at the start
                for key, any_value in seen.items():
                    if not any_value:
                        cols = ", ".join(str(n) for n in spec[key])
                        ctx.warn(f"{self.path}: stream {key!r} (columns {cols}) has no values in any row")
            yield from streams
            block = following

    def _start(self, first: float) -> None:
        """The first row's time is known: the time origin (epoch_time) and what relative_time subtracts."""
        spec = self._spec
        self._first = first
        if self.p["epoch_time"]:
            how = f"{self.path}, column {spec['t']!r}: UNIX time"
            self._origin = (
                unix_seconds_origin(first, how + ", first row") if self.p["relative_time"] else TimeOrigin(0, how)
            )

    def _streams_of(self, table: CsvColumns, seen: dict[str, bool]) -> dict[str, Chunk]:
        """The streams of one block of rows: converted into canonical units and frames, absent samples left out."""
        spec, unit_spec, m, c = self._spec, self._units, self._m, self._c
        data = table.values
        t = frames.to_canonical(data[spec["t"]], unit_spec.get("t", "s"), "s", f"{self.path}, column {spec['t']!r}")
        if self.p["relative_time"] and len(t):
            t = t - self._first
        streams: dict[str, Chunk] = {}
        for key, (canonical, rtype) in _VECTOR_STREAMS.items():
            if key in spec:
                v = self._stream(data, spec, unit_spec, key, canonical)
                streams[key] = Chunk(rtype, t, frames.rotate_vectors(m, v))
        if "reference" in spec:
            streams["reference"] = self._reference(data, spec, unit_spec, t, c, m)
        if "gps" in spec:
            streams["gps"] = self._gps(data, spec, unit_spec, t, c)
        # A row where every cell of a sensor stream is empty has no sample of that stream (a slower stream in
        # a mixed-rate file): the sample is absent, not bad, so no policy applies to it and nothing is counted.
        # The reference keeps such rows as NaN: there they mark occlusions, which evaluation must see.
        for key, chunk in streams.items():
            if key == "reference":
                continue
            present = ~np.all(np.column_stack([table.empty[str(n)] for n in spec[key]]), axis=1)
            streams[key] = Chunk(chunk.rtype, chunk.t[present], chunk.values[present])
            seen[key] = seen[key] or bool(present.any())
        return streams

    def time_origin(self) -> TimeOrigin | None:
        return self._origin

    def _body_matrix(self) -> np.ndarray:
        if self.p.get("body_matrix") is not None:
            return frames.check_rotation_matrix(self.p["body_matrix"], f"{self.path}: body_matrix")
        try:
            return frames.body_axes_to_frd(self.p["body_frame"])
        except frames.FrameError as e:
            raise frames.FrameError(f"{self.path}: {e}") from None

    def _stream(self, data, spec, unit_spec, key, canonical) -> np.ndarray:
        """The columns of stream ``key`` as an (n, k) array in ``canonical`` units (not yet rotated)."""
        cols = [str(n) for n in spec[key]]
        v = np.column_stack([data[n] for n in cols])
        return frames.to_canonical(
            v, unit_spec.get(key, canonical), canonical, f"{self.path}, columns {', '.join(cols)} ({key})"
        )

    def _reference(self, data, spec, unit_spec, t, c, m) -> Chunk:
        cols = [str(n) for n in spec["reference"]]
        v = np.column_stack([data[n] for n in cols])
        if len(cols) == 4:
            if unit_spec.get("reference", "") not in ("", "rad"):
                raise UnitError(
                    f"{self.path}: units.reference {unit_spec['reference']!r} applies to Euler angles; "
                    "a quaternion (4 columns) has no unit"
                )
            q = v
        else:
            v = frames.to_canonical(
                v, unit_spec.get("reference", "rad"), "rad", f"{self.path}, columns {', '.join(cols)} (reference)"
            )
            q = euler_to_quat(v[:, 0], v[:, 1], v[:, 2])
        return Chunk(ATTITUDE, t, frames.attitude_values(frames.convert_attitude(q, c, m)))

    def _gps(self, data, spec, unit_spec, t, c) -> Chunk:
        v = frames.rotate_vectors(c, self._stream(data, spec, unit_spec, "gps", "m/s"))
        valid = data[str(spec["gps_valid"])] if "gps_valid" in spec else np.ones(len(t))
        return gps_chunk(t, v, valid)
