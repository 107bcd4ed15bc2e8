"""ctypes binding of ``fk_fill_blocks`` (``core/src/logchunk.c``): the stage log's Message records and
Message Index entries, many records of fixed layout in one call that runs without the GIL.

The numpy reference, and the meaning of each field, is :mod:`fusionkit.log.chunk`; this module only
mirrors the C struct and passes the pointers. Depends on numpy and :mod:`fusionkit.native` only.
"""

from __future__ import annotations

import ctypes

from . import library as _library, on_load


class FkLogBlock(ctypes.Structure):
    _fields_ = [
        ("out", ctypes.c_void_p),
        ("index_out", ctypes.c_void_p),
        ("tmpl", ctypes.c_void_p),
        ("vals", ctypes.c_void_p),
        ("stamps", ctypes.c_void_p),
        ("rows", ctypes.c_void_p),
        ("cols", ctypes.c_void_p),
        ("n", ctypes.c_int64),
        ("itemsize", ctypes.c_int64),
        ("seq0", ctypes.c_int64),
        ("chunk_offset", ctypes.c_int64),
        ("vals_stride", ctypes.c_int64),
        ("values_at", ctypes.c_int64),
        ("origin_ns", ctypes.c_int64),
        ("ncols", ctypes.c_int32),
        ("raw", ctypes.c_int32),
        ("make_stamps", ctypes.c_int32),
        ("split", ctypes.c_int32),
    ]


def _declare(lib: ctypes.CDLL) -> None:
    lib.fk_fill_blocks.restype = ctypes.c_int
    lib.fk_fill_blocks.argtypes = [ctypes.POINTER(FkLogBlock), ctypes.c_int32]


on_load(_declare)


def fill_blocks(blocks: ctypes.Array) -> int:
    """Run ``fk_fill_blocks`` over a ctypes array of :class:`FkLogBlock` (0: done, 1: a block does not fit)."""
    return _library().fk_fill_blocks(blocks, len(blocks))
