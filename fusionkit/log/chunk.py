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
``values_at`` ..      float64     ``vals[r, cols[j]]`` for each ``j`` (bit for bit)
====================  ==========  ===============================================================

and, in the index buffer, one 16-byte entry per record (log time, the record's offset in the chunk).
A block with ``make_stamps`` first writes ``stamps`` itself: :func:`log_times` of its ``t`` (column
0 of ``vals``), which later blocks of the chunk (its Foxglove transforms) read by row.
A ``raw`` block is its template copied once (the schema and channel records a chunk starts with).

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
    make_stamps: bool = False  # stamps = log_times(vals[:n, 0], origin_ns, split), written first
    origin_ns: int = 0
    split: bool = False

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
        if b.make_stamps:
            if b.rows is not None:
                raise ValueError("a block that makes its stamps takes every row")
            b.stamps[:n] = log_times(b.vals[:n, 0], b.origin_ns, b.split)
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


def fill_c(buf: np.ndarray, index: np.ndarray, blocks: list[Block], crc_size: int | None = None) -> int | None:
    """The same bytes as :func:`fill_numpy`, by ``fk_fill_blocks`` in one call (the GIL released); with
    ``crc_size``, and a CPU that multiplies carry-less, the CRC-32 of ``buf[:crc_size]`` from the same call."""
    from . import _native

    if crc_size is not None and not 0 <= crc_size <= buf.size:
        raise ValueError("the CRC's span runs past the buffer")
    arr = (_native.FkLogBlock * len(blocks))()
    base, ibase = buf.ctypes.data, index.ctypes.data
    for c, b in zip(arr, blocks):
        c.out = base + b.out_at
        c.tmpl = b.tmpl.ctypes.data
        c.itemsize = b.itemsize
        if b.raw:
            c.raw, c.n = 1, 1
            continue
        if b.out_at + b.nbytes > buf.size or (b.index_at is not None and b.index_at + 16 * b.n > index.size):
            raise ValueError("a block runs past its buffer")
        if not (b.stamps.dtype == np.int64 and b.stamps.flags.c_contiguous and b.stamps.flags.writeable):
            raise ValueError("stamps must be a writeable, C-contiguous int64 array")
        c.n = b.n
        c.vals, c.vals_stride = b.vals.ctypes.data, b.vals.shape[1]
        c.stamps = b.stamps.ctypes.data
        c.rows = b.rows.ctypes.data if b.rows is not None else None
        c.cols, c.ncols = b.cols.ctypes.data, len(b.cols)
        c.seq0, c.values_at, c.stamp_at = b.seq0, b.values_at, b.stamp_at
        c.make_stamps, c.origin_ns, c.split = int(b.make_stamps), b.origin_ns, int(b.split)
        c.chunk_offset = b.out_at
        c.index_out = ibase + b.index_at if b.index_at is not None else None
    crc = crc_size is not None and _native.crc32_accelerated()
    status, value = _native.fill_blocks(arr, base, crc_size or 0, crc)
    if status:
        raise ValueError("a block's values do not fit its records, or a block that makes its stamps has rows")
    return value


def checked(b: Block) -> Block:
    """``b`` with its arrays in the types and layout both fillers read (C-contiguous, int64, int32, float64)."""
    if not b.raw:
        b.vals = np.ascontiguousarray(b.vals, np.float64)
        b.stamps = np.ascontiguousarray(b.stamps, np.int64)
        b.rows = None if b.rows is None else np.ascontiguousarray(b.rows, np.int64)
        b.cols = np.ascontiguousarray(b.cols, np.int32)
        need = (int(b.rows.max()) + 1) if (b.rows is not None and b.n) else b.n
        if len(b.vals) < need or len(b.stamps) < need or (b.n and int(b.cols.max()) >= b.vals.shape[1]):
            raise ValueError("a block reads past its values")
    b.tmpl = np.ascontiguousarray(b.tmpl, np.uint8)
    return b
