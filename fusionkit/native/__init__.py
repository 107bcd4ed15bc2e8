"""The C99 estimator core (top-level ``core/``) as the Python fast path loads it: locating and loading the
shared library, and where the C sources are.

This package depends on numpy and the standard library only; the estimators import it, the FMU exporter
imports it and the estimators, never the reverse. The Euler family's binding is :mod:`fusionkit.native.euler`.

The library is built by the package build (CMakeLists.txt through scikit-build-core) and installed next
to this module; nothing is compiled at import or first use. It is found through
:mod:`importlib.resources`, under the platform's name for a shared library (``libfusionkit_core.so``,
``.dylib``, ``fusionkit_core.dll``), or at ``$FUSIONKIT_CORE_LIB`` (a library built elsewhere, e.g. the
``-O3 -march=native`` one of benchmarks/speed.py). The library records a hash of the core's sources; a
library whose hash differs from the sources beside it (an editable checkout whose C files changed
since ``pip install -e .``) is refused with the command that rebuilds it.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import sys
import threading
import warnings
from importlib import resources
from pathlib import Path

LIBRARY_BASENAME = "fusionkit_core"
REBUILD_HINT = "reinstall fusionkit (pip install -e . in a checkout) to build it"


class CoreUnavailable(RuntimeError):
    """The C core's library is missing, stale or does not load; the message says which and what to do."""


class CCoreError(RuntimeError):
    """The C core refused a call (bad parameter, singular system)."""


def _data_offset() -> int | None:
    """Where an ndarray object keeps its data pointer, checked on a few arrays; None if not found there.

    numpy's ``PyArrayObject_fields`` starts with the object header and then ``char *data``; compiled
    extensions built against older numpy read it there (``PyArray_DATA``), so numpy keeps that layout.
    It is checked here all the same, against ``__array_interface__``, on arrays of several kinds.
    """
    import numpy as np

    offset = object.__basicsize__  # the header: reference count and type (16 bytes on a 64-bit CPython)
    base = np.arange(64.0)
    samples = [base, base[3:40], base.reshape(8, 8)[2:], np.empty(0), np.zeros((5, 3))[1:], np.ones(7, np.intc)]
    for a in samples:
        if ctypes.c_void_p.from_address(id(a) + offset).value != (a.__array_interface__["data"][0] or None):
            return None
    return offset


def address_reader():
    """A function giving the address of an ndarray's data, as ``a.__array_interface__["data"][0]`` does, in a
    fraction of its time (the drivers ask for seven addresses per window, and building that dict of shape,
    strides and type string cost more than the rest of a window's C call).

    It reads the pointer where numpy keeps it in the array object (:func:`_data_offset`, checked once);
    an array of a subclass, or a numpy whose layout the check does not find, goes through
    ``__array_interface__``.
    """
    import numpy as np

    offset = _data_offset()
    ndarray = np.ndarray
    from_address = ctypes.c_void_p.from_address

    def slow(a) -> int:
        return a.__array_interface__["data"][0]

    if offset is None:
        return slow

    def fast(a) -> int:
        if type(a) is ndarray:
            return from_address(id(a) + offset).value or 0
        return a.__array_interface__["data"][0]

    return fast


def library_filename() -> str:
    """The platform's file name of the core's shared library (as CMake names it)."""
    if sys.platform == "win32":
        return f"{LIBRARY_BASENAME}.dll"
    if sys.platform == "darwin":
        return f"lib{LIBRARY_BASENAME}.dylib"
    return f"lib{LIBRARY_BASENAME}.so"


def _resource(name: str) -> Path:
    """``name`` inside this package as a file-system path. In an editable install scikit-build-core's
    redirect makes the package a multiplexed path (checkout + install tree); its joinpath picks the
    location that holds ``name``."""
    return Path(os.fspath(resources.files(__name__).joinpath(name)))  # type: ignore[call-overload]  # a path-like Traversable


def c_sources() -> Path:
    """The folder holding ``core/`` and ``fmu/`` (the C sources export-fmu compiles and zips).

    In a checkout (editable install) the top-level ``core/`` and ``fmu/`` beside the package, so that an
    edited FMU source is exported without a reinstall; in an installed wheel the copy the build put
    into ``fusionkit/native/csrc`` (package data).
    """
    checkout = Path(__file__).resolve().parents[2]
    if (
        (checkout / "CMakeLists.txt").is_file()
        and (checkout / "core" / "include").is_dir()
        and (checkout / "fmu" / "src").is_dir()
    ):
        return checkout
    installed = _resource("csrc")
    if (installed / "core").is_dir() and (installed / "fmu").is_dir():
        return installed
    raise CoreUnavailable(
        f"the C sources (core/, fmu/) are neither installed in {installed} nor in a checkout "
        f"at {checkout}; {REBUILD_HINT}"
    )


def core_files(root: Path | None = None) -> list[Path]:
    """The core's sources in the order the build hashes them (CMakeLists.txt: sorted by file name)."""
    core = (root or c_sources()) / "core"
    return sorted(list((core / "include").glob("*.h")) + list((core / "src").glob("*.c")), key=lambda p: p.name)


def source_hash(root: Path | None = None) -> str:
    """The hash the build records in the library (``fk_source_hash``, CMakeLists.txt): the sha256 of the
    files' sha256 hex digests, 16 hex digits."""
    h = hashlib.sha256()
    for f in core_files(root):
        h.update(hashlib.sha256(f.read_bytes()).hexdigest().encode())
    return h.hexdigest()[:16]


def library_path() -> Path:
    """Where the library is: ``$FUSIONKIT_CORE_LIB``, else the one installed in this package."""
    env = os.environ.get("FUSIONKIT_CORE_LIB")
    if env:
        return Path(env)
    return _resource(library_filename())


_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_load_error: str | None = None
_declarers: list = []


def on_load(declare) -> None:
    """Register ``declare(lib)`` (a family binding's argtypes and struct checks), run at load."""
    _declarers.append(declare)
    if _lib is not None:
        declare(_lib)


def _load() -> ctypes.CDLL:
    path = library_path()
    if not path.is_file():
        raise CoreUnavailable(
            f"the C core library {path} is not built; {REBUILD_HINT} (it needs CMake and a C "
            "compiler), or use backend 'numpy'"
        )
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        raise CoreUnavailable(f"the C core library {path} does not load ({exc}); {REBUILD_HINT}") from None
    lib.fk_source_hash.restype = ctypes.c_char_p
    lib.fk_status_text.restype = ctypes.c_char_p
    lib.fk_status_text.argtypes = [ctypes.c_int]
    lib.fk_struct_size.argtypes = [ctypes.c_int]  # every family's binding checks its mirrors with it
    lib.fk_struct_size.restype = ctypes.c_size_t
    built_from = lib.fk_source_hash().decode()
    if not os.environ.get("FUSIONKIT_CORE_LIB"):
        try:
            expected = source_hash()
        except CoreUnavailable:
            expected = built_from  # no sources installed beside it: nothing to compare with
        if built_from != expected:
            raise CoreUnavailable(
                f"the C core library {path} was built from other sources (hash {built_from}, the "
                f"sources here have {expected}); {REBUILD_HINT}"
            )
    for declare in _declarers:
        declare(lib)
    return lib


def check_mirrors(size_of, mirrors, binding: str) -> None:
    """Each ``(name, which, ctypes class)`` of ``mirrors`` has the size the library gives for struct ``which``
    (``size_of``: ``fk_struct_size`` or ``fkq_struct_size``); else :class:`CCoreError` naming the struct and
    ``binding``, the module whose mirror is stale (run at load, before any call can misread a struct)."""
    for name, which, cls in mirrors:
        if size_of(which) != ctypes.sizeof(cls):
            raise CCoreError(
                f"struct {name} of the C core ({size_of(which)} bytes) does not match its ctypes mirror "
                f"({ctypes.sizeof(cls)} bytes): update {binding}"
            )


def library() -> ctypes.CDLL:
    """The loaded core; :class:`CoreUnavailable` (saying why and what to do) when it cannot be had."""
    global _lib, _load_error
    with _lock:
        if _lib is not None:
            return _lib
        if _load_error is not None:
            raise CoreUnavailable(_load_error)
        try:
            _lib = _load()
        except CoreUnavailable as exc:
            _load_error = str(exc)
            raise
        return _lib


def unavailable_reason() -> str:
    """Why the core cannot be loaded ("" when it can)."""
    try:
        library()
        return ""
    except CoreUnavailable as exc:
        return str(exc)


def available() -> bool:
    """True when the C core is loaded or loads; warns once (one line, with the reason) when not."""
    try:
        library()
        return True
    except CoreUnavailable as exc:
        if not getattr(available, "_warned", False):
            available._warned = True  # type: ignore[attr-defined]
            warnings.warn(
                f"fusionkit C core unavailable, using the numpy reference code (estimators, tilt_heading, frames): {exc}",
                RuntimeWarning,
                stacklevel=2,
            )
        return False


def use_core(backend: str, who: str, error: type[Exception] = ValueError) -> bool:
    """Whether a node whose ``backend`` param is "numpy", "c" or "auto" runs on the C core: "c" without the
    core raises ``error`` naming ``who`` and the reason; "auto" without it is False (warned once, see
    :func:`available`)."""
    if backend == "numpy":
        return False
    if backend == "c" and (why := unavailable_reason()):
        raise error(
            f"{who}: backend 'c' requested, but the C core is unavailable ({why}); use backend 'numpy' or 'auto'"
        )
    return available()


def status_text(status: int) -> str:
    """The core's text of a status code (enum fk_status; one table, in core/src/observer.c)."""
    return library().fk_status_text(int(status)).decode()


__all__ = [
    "CCoreError",
    "CoreUnavailable",
    "available",
    "c_sources",
    "core_files",
    "library",
    "library_filename",
    "library_path",
    "on_load",
    "source_hash",
    "status_text",
    "unavailable_reason",
]
