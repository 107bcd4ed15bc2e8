"""The bytes of one MCAP chunk's Message records and Message Index entries, filled block by block.

A block is ``n`` records of one channel, all of one layout (see :mod:`fusionkit.log.encoding`): a
record is a template (opcode, record length, channel id, CDR header and any constant payload, e.g. a
Foxglove transform's frame names) with these fields filled in, little endian, unaligned:

====================  ==========  ===============================================================
bytes                 type        value of record ``i`` (``r = rows[i]``, or ``i`` without ``rows``)
====================  ==========  ===============================================================
11 .. 15              uint32      sequence ``seq0 + i`` (mod 2^32)
15 .. 23, 23 .. 31    uint64      log time and publish time ``stamps[r]`` (ns since 1970)
``stamp_at`` .. + 8   2 x uint32  when ``stamp_at``: a ``builtin_interfaces/Time``, ``stamps[r] // 10**9``
                                  and ``stamps[r] % 10**9`` (a Foxglove transform's ``timestamp``)
``t_at`` .. + 8       float64     when ``t_at``: ``t[r]`` (a fusionkit message's own time, bit for bit)
``values_at`` ..      float64     ``vals[r, cols[j]]`` for each ``j`` (bit for bit)
====================  ==========  ===============================================================

and, in the index buffer, one 16-byte entry per record (log time, the record's offset in the chunk).
A block with ``make_stamps`` first writes ``stamps`` itself: :func:`log_times` of its ``t`` (the block's
``t`` array, the times the stage writer stages apart from the values; without one, column 0 of ``vals``),
which later blocks of the chunk (its Foxglove transforms) read by row.
A ``raw`` block is its template copied once (the schema and channel records a chunk starts with).
A ``values_only`` block writes only its values (``vals[r, cols[j]]`` from ``values_at``) into ``n`` records
of its template's size that an earlier block of the chunk wrote: the further ports of a stage log 4 node
message, whose first port's block (``rest_filled``: the template's bytes past its own fields are left to
those blocks) wrote the head, the times and the index entries.

Two implementations, tied byte for byte by tests/core/test_log_chunk.py: :func:`fill_numpy`, the
reference, and ``fk_fill_blocks`` of the log's own C library (``native/log/``, bound in
:mod:`fusionkit.log._native`), which :func:`best_fill` gives when the library loads: one ctypes call
per chunk, during which the GIL is released, so the stage writer's worker thread builds the chunk
beside the nodes' thread. Asked for it (``crc_size``), that call also returns the CRC-32 of the
chunk's first ``crc_size`` bytes, by carry-less multiplication (``native/log/src/crc32.c``, several
times zlib's speed), when the CPU has it; otherwise both fillers return None and the writer uses zlib.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SEQUENCE_AT, LOG_TIME_AT, PUBLISH_TIME_AT = 11, 15, 23
PAYLOAD_AT = 35  # after the record head (31 bytes) and the CDR encapsulation (4)


@dataclass(slots=True)
class Block:
    """``n`` records of one layout at ``out_at`` of the chunk (entries at ``index_at`` of the index buffer)."""

    out_at: int
    tmpl: np.ndarray  # uint8, one record's constant bytes (itemsize of them)
    n: int = 1
    vals: np.ndarray | None = None  # float64, 2-D, C-contiguous
    stamps: np.ndarray | None = None  # int64 ns, indexed like vals' rows
    rows: np.ndarray | None = None  # int64 rows of vals and stamps, or None for 0 .. n-1
    cols: np.ndarray | None = None  # int32 columns of vals, in the record's order
    seq0: int = 0
    values_at: int = PAYLOAD_AT
    index_at: int | None = None
    stamp_at: int = 0  # where a builtin_interfaces/Time of the log time goes (0: none)
    raw: bool = False
    make_stamps: bool = False  # stamps = log_times(t[:n] or vals[:n, 0], origin_ns, split), written first
    origin_ns: int = 0
    split: bool = False
    t: np.ndarray | None = None  # float64 (n,), C-contiguous: the times make_stamps reads (None: vals[:, 0])
    t_at: int = 0  # where t[r] goes as a float64 (0: nowhere)
    values_only: bool = False  # only vals[r, cols] at values_at, into records an earlier block wrote
    rest_filled: bool = False  # the template's bytes past this block's fields are filled by values-only blocks

    @property
    def itemsize(self) -> int:
        return len(self.tmpl)

    @property
    def nbytes(self) -> int:
        return self.itemsize * self.n


def needs_split(t_abs_max: float) -> bool:
    """Whether times this large need whole seconds and the fraction apart: t * 1e9 is exact to the ns
    only below 4e6 s (2^52 ns)."""
    return not t_abs_max < 4e6


def log_times(t: np.ndarray, origin_ns: int, split: bool) -> np.ndarray:
    """``origin + t`` in ns (int64), rounded half to even; ``split`` (:func:`needs_split`) for UNIX-sized
    times, so that they keep ns resolution."""
    if not split:
        ns = np.round(t * 1e9).astype(np.int64)
    else:
        whole = np.floor(t)
        ns = whole.astype(np.int64) * 1_000_000_000 + np.round((t - whole) * 1e9).astype(np.int64)
    ns += origin_ns
    return ns


def fill_numpy(buf: np.ndarray, index: np.ndarray, blocks: list[Block], crc_size: int | None = None) -> None:
    """The reference: each field as a column of the block's ``(n, itemsize)`` byte matrix (no CRC: None)."""
    for b in blocks:
        if b.raw:
            buf[b.out_at : b.out_at + b.itemsize] = b.tmpl
            continue
        n = b.n
        if b.values_only:
            rec = buf[b.out_at : b.out_at + b.nbytes].reshape(n, b.itemsize)
            k = len(b.cols)
            r = b.rows if b.rows is not None else slice(0, n)
            rec[:, b.values_at : b.values_at + 8 * k] = (
                np.ascontiguousarray(b.vals[r][:, b.cols].astype("<f8")).view(np.uint8).reshape(n, 8 * k)
            )
            continue
        if b.make_stamps:
            if b.rows is not None:
                raise ValueError("a block that makes its stamps takes every row")
            b.stamps[:n] = log_times(b.vals[:n, 0] if b.t is None else b.t[:n], b.origin_ns, b.split)
        rec = buf[b.out_at : b.out_at + b.nbytes].reshape(n, b.itemsize)
        rec[:] = b.tmpl
        r = b.rows if b.rows is not None else slice(0, n)
        st = b.stamps[r].astype("<u8")

        def put(at, arr, width, rec=rec, n=n):
            rec[:, at : at + width] = np.ascontiguousarray(arr).view(np.uint8).reshape(n, width)

        put(SEQUENCE_AT, ((b.seq0 + np.arange(n, dtype=np.int64)) & 0xFFFFFFFF).astype("<u4"), 4)
        put(LOG_TIME_AT, st, 8)
        put(PUBLISH_TIME_AT, st, 8)
        if b.stamp_at:
            put(b.stamp_at, (st // np.uint64(10**9)).astype("<u4"), 4)
            put(b.stamp_at + 4, (st % np.uint64(10**9)).astype("<u4"), 4)
        if b.t_at:
            put(b.t_at, b.t[r].astype("<f8"), 8)
        k = len(b.cols)
        put(b.values_at, b.vals[r][:, b.cols].astype("<f8"), 8 * k)
        if b.index_at is not None:
            entries = np.empty((n, 2), "<u8")
            entries[:, 0] = st
            entries[:, 1] = b.out_at + b.itemsize * np.arange(n, dtype=np.uint64)
            index[b.index_at : b.index_at + 16 * n] = entries.view(np.uint8).reshape(-1)


def c_available() -> bool:
    """Whether the log's C filler loads (else :func:`fill_numpy` is what :func:`best_fill` gives)."""
    from . import _native

    try:
        _native.library()
    except (_native.LogLibraryUnavailable, AttributeError, OSError):
        return False
    return True


def best_fill():
    """:func:`fill_c` when the log's C library loads, else :func:`fill_numpy` (the same bytes)."""
    return fill_c if c_available() else fill_numpy


def _addr(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


_NO_BLOCK = (0,) * 22


def fill_c(buf: np.ndarray, index: np.ndarray, blocks: list[Block], crc_size: int | None = None) -> int | None:
    """The same bytes as :func:`fill_numpy`, by ``fk_fill_blocks`` in one call (the GIL released); with
    ``crc_size``, and a CPU that multiplies carry-less, the CRC-32 of ``buf[:crc_size]`` from the same call.

    The blocks reach C as one numpy array of ``FkLogBlock`` structs built from a tuple per block (a
    fraction of the Python time that setting each ctypes field takes: the stage writer's worker runs
    this with the GIL held, beside the nodes' thread)."""
    from . import _native

    if crc_size is not None and not 0 <= crc_size <= buf.size:
        raise ValueError("the CRC's span runs past the buffer")
    base, ibase = _addr(buf), _addr(index)
    bsize, isize = buf.size, index.size
    rows = []
    for b in blocks:
        tmpl = b.tmpl
        itemsize = len(tmpl)
        if b.raw:
            if b.out_at + itemsize > bsize:
                raise ValueError("a block runs past its buffer")
            rows.append((base + b.out_at, 0, _addr(tmpl), 0, 0, 0, 0, 1, itemsize, *_NO_BLOCK[:7], 1, 0, 0, 0, 0, 0))
            continue
        n, stamps, t = b.n, b.stamps, b.t
        if b.out_at + itemsize * n > bsize or (b.index_at is not None and b.index_at + 16 * n > isize):
            raise ValueError("a block runs past its buffer")
        if b.values_only:
            vals = b.vals
            rows.append(
                (
                    base + b.out_at,
                    0,
                    _addr(tmpl),
                    _addr(vals),
                    0,
                    _addr(b.rows) if b.rows is not None else 0,
                    _addr(b.cols),
                    n,
                    itemsize,
                    0,
                    b.out_at,
                    vals.shape[1],
                    b.values_at,
                    0,
                    0,
                    len(b.cols),
                    2,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
            )
            continue
        if not (stamps.dtype == np.int64 and stamps.flags.c_contiguous and stamps.flags.writeable):
            raise ValueError("stamps must be a writeable, C-contiguous int64 array")
        if t is not None and not (t.dtype == np.float64 and t.flags.c_contiguous and t.size >= n):
            raise ValueError("t must be a C-contiguous float64 array of at least n times")
        if b.t_at and t is None:
            raise ValueError("a block that writes t at t_at needs its t")
        vals = b.vals
        rows.append(
            (
                base + b.out_at,
                ibase + b.index_at if b.index_at is not None else 0,
                _addr(tmpl),
                _addr(vals),
                _addr(stamps),
                _addr(b.rows) if b.rows is not None else 0,
                _addr(b.cols),
                n,
                itemsize,
                b.seq0,
                b.out_at,
                vals.shape[1],
                b.values_at,
                b.stamp_at,
                b.origin_ns,
                len(b.cols),
                0,
                int(b.make_stamps),
                int(b.split),
                _addr(t) if t is not None else 0,
                b.t_at,
                int(b.rest_filled),
            )
        )
    arr = np.array(rows or [_NO_BLOCK], _native.BLOCK_DTYPE)
    crc = crc_size is not None and _native.crc32_accelerated()
    status, value = _native.fill_blocks(arr, len(rows), base, crc_size or 0, crc)
    if status:
        raise ValueError("a block's values do not fit its records, or a block that makes its stamps has rows")
    return value


def checked(b: Block) -> Block:
    """``b`` with its arrays in the types and layout both fillers read (C-contiguous, int64, int32, float64)."""
    if b.values_only:
        b.vals = np.ascontiguousarray(b.vals, np.float64)
        b.rows = None if b.rows is None else np.ascontiguousarray(b.rows, np.int64)
        b.cols = np.ascontiguousarray(b.cols, np.int32)
        need = (int(b.rows.max()) + 1) if (b.rows is not None and b.n) else b.n
        if len(b.vals) < need or (b.n and int(b.cols.max()) >= b.vals.shape[1]):
            raise ValueError("a block reads past its values")
    elif not b.raw:
        b.vals = np.ascontiguousarray(b.vals, np.float64)
        b.stamps = np.ascontiguousarray(b.stamps, np.int64)
        b.rows = None if b.rows is None else np.ascontiguousarray(b.rows, np.int64)
        b.cols = np.ascontiguousarray(b.cols, np.int32)
        b.t = None if b.t is None else np.ascontiguousarray(b.t, np.float64)
        need = (int(b.rows.max()) + 1) if (b.rows is not None and b.n) else b.n
        short = len(b.vals) < need or len(b.stamps) < need or (b.t is not None and len(b.t) < b.n)
        if short or (b.n and int(b.cols.max()) >= b.vals.shape[1]):
            raise ValueError("a block reads past its values")
    b.tmpl = np.ascontiguousarray(b.tmpl, np.uint8)
    return b
