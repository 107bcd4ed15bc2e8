"""ctypes binding of the stage log's own C library (``native/log/``: ``fk_fill_blocks``), the chunk
filler that writes many Message records and Message Index entries of fixed layout in one call that runs
without the GIL.

The numpy reference, and the meaning of each field, is :mod:`fusionkit.log.chunk`; this module finds
and loads the library, mirrors the C struct and passes the pointers. It is not the estimator core
(:mod:`fusionkit.native`) and shares no code with it: the two libraries are built and loaded apart.

The library is built by the package build (CMakeLists.txt, target ``fusionkit_log``) and installed
next to this module (``libfusionkit_log.so``, ``.dylib``, ``fusionkit_log.dll``), or is given by
``$FUSIONKIT_LOG_LIB``. It records a hash of its sources; in a checkout whose ``native/log`` sources
changed since the build it is refused (then the numpy filler is used), so stale bytes never pass for
the reference's.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import sys
import threading
from importlib import resources
from pathlib import Path

import numpy as np

LIBRARY_BASENAME = "fusionkit_log"
REBUILD_HINT = "reinstall fusionkit (pip install -e . in a checkout) to build it"


class LogLibraryUnavailable(RuntimeError):
    """The log's C library is missing, stale or does not load; the message says which."""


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
        ("stamp_at", ctypes.c_int64),
        ("origin_ns", ctypes.c_int64),
        ("ncols", ctypes.c_int32),
        ("raw", ctypes.c_int32),
        ("make_stamps", ctypes.c_int32),
        ("split", ctypes.c_int32),
        ("t", ctypes.c_void_p),
        ("t_at", ctypes.c_int64),
        ("rest_filled", ctypes.c_int64),
    ]


# the same structs as a numpy dtype (ctypes' offsets and padding): fill_c builds a chunk's blocks in one array
BLOCK_DTYPE = np.dtype(FkLogBlock)


def library_filename() -> str:
    if sys.platform == "win32":
        return f"{LIBRARY_BASENAME}.dll"
    if sys.platform == "darwin":
        return f"lib{LIBRARY_BASENAME}.dylib"
    return f"lib{LIBRARY_BASENAME}.so"


def library_path() -> Path:
    env = os.environ.get("FUSIONKIT_LOG_LIB")
    if env:
        return Path(env)
    # an editable install's package spans the checkout and the install tree: joinpath finds the file in either
    return Path(os.fspath(resources.files(__package__).joinpath(library_filename())))  # type: ignore[call-overload]


def sources_root() -> Path | None:
    """The checkout's ``native/log`` (an editable install), or None in an installed wheel."""
    root = Path(__file__).resolve().parents[2] / "native" / "log"
    return root if (root / "src").is_dir() else None


def source_hash(root: Path) -> str:
    """What CMakeLists.txt's ``fk_source_hash`` records: the sha256 of the files' sha256 hex digests
    (headers and sources sorted by file name), 16 hex digits."""
    files = sorted([*(root / "include").glob("*.h"), *(root / "src").glob("*.c")], key=lambda p: p.name)
    h = hashlib.sha256()
    for f in files:
        h.update(hashlib.sha256(f.read_bytes()).hexdigest().encode())
    return h.hexdigest()[:16]


_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_error: str | None = None


def _load() -> ctypes.CDLL:
    path = library_path()
    if not path.is_file():
        raise LogLibraryUnavailable(f"the stage log's C library {path} is not built; {REBUILD_HINT}")
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        raise LogLibraryUnavailable(f"the stage log's C library {path} does not load ({exc}); {REBUILD_HINT}") from None
    lib.fk_log_source_hash.restype = ctypes.c_char_p
    built_from = lib.fk_log_source_hash().decode()
    root = sources_root()
    if root is not None and not os.environ.get("FUSIONKIT_LOG_LIB"):
        expected = source_hash(root)
        if built_from != expected:
            raise LogLibraryUnavailable(
                f"the stage log's C library {path} was built from other sources (hash {built_from}, "
                f"{root} has {expected}); {REBUILD_HINT}"
            )
    lib.fk_fill_blocks.restype = ctypes.c_int
    lib.fk_fill_blocks.argtypes = [ctypes.c_void_p, ctypes.c_int32]
    lib.fk_fill_chunk.restype = ctypes.c_int
    lib.fk_fill_chunk.argtypes = [
        ctypes.c_void_p,
        ctypes.c_int32,
        ctypes.c_void_p,
        ctypes.c_int64,
        ctypes.POINTER(ctypes.c_uint32),
    ]
    lib.fk_log_crc32.restype = ctypes.c_uint32
    lib.fk_log_crc32.argtypes = [ctypes.c_uint32, ctypes.c_void_p, ctypes.c_int64]
    lib.fk_log_crc32_accelerated.restype = ctypes.c_int
    return lib


def library() -> ctypes.CDLL:
    """The loaded library; :class:`LogLibraryUnavailable` (saying why) when it cannot be had."""
    global _lib, _error
    with _lock:
        if _lib is not None:
            return _lib
        if _error is not None:
            raise LogLibraryUnavailable(_error)
        try:
            _lib = _load()
        except LogLibraryUnavailable as exc:
            _error = str(exc)
            raise
        return _lib


def fill_blocks(blocks, nblocks: int, data: int = 0, size: int = 0, crc: bool = False) -> tuple[int, int | None]:
    """Run ``fk_fill_blocks`` over the first ``nblocks`` structs of ``blocks`` (a numpy array of
    :data:`BLOCK_DTYPE`, or a ctypes array of :class:`FkLogBlock`); with ``crc``, in the same call the
    CRC-32 of the ``size`` bytes at address ``data`` (the chunk just filled). ``(status, crc or None)``,
    status 0: done, 1: a block does not fit."""
    if isinstance(blocks, np.ndarray):
        if blocks.dtype != BLOCK_DTYPE or not blocks.flags.c_contiguous or not 0 <= nblocks <= blocks.size:
            raise ValueError("blocks: a C-contiguous array of BLOCK_DTYPE with at least nblocks structs")
        ptr = blocks.ctypes.data  # (its __array_interface__ describes the 22 fields first: slower)
    else:
        if not 0 <= nblocks <= len(blocks):
            raise ValueError("blocks: fewer structs than nblocks")
        ptr = ctypes.addressof(blocks)
    if not crc:
        return library().fk_fill_blocks(ptr, nblocks), None
    out = ctypes.c_uint32()
    status = library().fk_fill_chunk(ptr, nblocks, data, size, ctypes.byref(out))
    return status, out.value


def crc32_accelerated() -> bool:
    """Whether :func:`crc32` multiplies carry-less (faster than zlib's crc32; else use zlib's)."""
    return bool(library().fk_log_crc32_accelerated())


def crc32(data, crc: int = 0) -> int:
    """``zlib.crc32(data, crc)`` by the library (``data``: a C-contiguous buffer)."""
    buf = np.frombuffer(data, np.uint8)
    return int(library().fk_log_crc32(crc, buf.ctypes.data, buf.size))
