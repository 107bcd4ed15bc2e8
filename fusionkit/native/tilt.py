"""ctypes binding of the C core's tilt-compensated magnetometer heading (``fk_tilt_heading``,
``core/src/observer.c``): the ``tilt_heading`` node's ``backend: c``. Depends on numpy only (the calibrator
imports this module, never the reverse); the library is loaded by :mod:`fusionkit.native`.

One call per window does what :meth:`fusionkit.calibrators.tilt_heading.TiltHeading.process` does with
numpy: the zero-order hold of the tilt stream (accelerometer or attitude) at the magnetometer's times
(``LatestHold.lookup``: the held record of earlier windows, then this window's), roll and pitch, the
levelled field, ``atan2``, the declination, the wrap, the three validity masks and their counters. The
heading itself is the C core's one per-sample function (``level_heading``), which the FMUs' heading aid
``fk_mag_heading`` uses too. tests/calibrators/test_tilt_heading_c.py holds the two backends together
(bit for bit where the C library's and numpy's ``sin``, ``cos``, ``atan2`` and ``hypot`` agree, which they
do on this platform; 1e-12 rad in any case; flags and counters identical).
"""

from __future__ import annotations

import ctypes

import numpy as np

from . import CCoreError, address_reader, check_mirrors, library, on_load

COUNT_NAMES = ("no_tilt", "accel_not_gravity", "invalid")
"""The node's counter names of the C core's counters (FK_TILT_*), in order."""
_ERR_INPUT = 2  # fk_status FK_ERR_INPUT: the tilt stream is not in time order (nothing written)


class FkTiltConfig(ctypes.Structure):
    _fields_ = [
        ("from_attitude", ctypes.c_int),
        ("width", ctypes.c_int),
        ("roll_col", ctypes.c_int),
        ("pitch_col", ctypes.c_int),
        ("declination", ctypes.c_double),
        ("gravity", ctypes.c_double),
        ("accel_tolerance", ctypes.c_double),
        ("max_age", ctypes.c_double),
    ]


class FkTiltCall(ctypes.Structure):
    _fields_ = [
        ("c", ctypes.c_void_p),
        ("n", ctypes.c_long),
        ("t", ctypes.c_void_p),
        ("mag", ctypes.c_void_p),
        ("mag_stride", ctypes.c_long),
        ("n_tilt", ctypes.c_long),
        ("tilt_t", ctypes.c_void_p),
        ("tilt_v", ctypes.c_void_p),
        ("tilt_stride", ctypes.c_long),
        ("hold_t", ctypes.c_void_p),
        ("hold_v", ctypes.c_void_p),
        ("out", ctypes.c_void_p),
        ("counts", ctypes.c_void_p),
    ]


def _declare(lib: ctypes.CDLL) -> None:
    lib.fk_tilt_heading.argtypes = [ctypes.c_void_p]
    lib.fk_tilt_heading.restype = ctypes.c_int
    check_mirrors(
        lib.fk_struct_size,
        (("fk_tilt_config", 9, FkTiltConfig), ("fk_tilt_call", 10, FkTiltCall)),
        "fusionkit/native/tilt.py",
    )


on_load(_declare)

_addr = address_reader()
_F8 = np.dtype(np.float64).itemsize


def _rows(a: np.ndarray) -> tuple[np.ndarray, int]:
    """``a`` (n, w) float64 with unit column stride (a copy if not), and its row stride in elements."""
    if a.strides[-1] != _F8 or (a.ndim == 2 and a.strides[0] % _F8):
        a = np.ascontiguousarray(a)
    return a, (a.strides[0] // _F8 if a.ndim == 2 and a.shape[0] > 1 else a.shape[-1])


def _times(t: np.ndarray) -> np.ndarray:
    return t if t.strides[0] == _F8 or t.shape[0] <= 1 else np.ascontiguousarray(t)


class TiltKernel:
    """One node's ``fk_tilt_heading``: its configuration, the call struct and the counters' buffer."""

    def __init__(
        self,
        *,
        from_attitude: bool,
        width: int,
        roll_col: int,
        pitch_col: int,
        declination: float,
        gravity: float,
        accel_tolerance: float,
        max_age: float,
    ) -> None:
        self._lib = library()
        self._cfg = FkTiltConfig(
            int(from_attitude), width, roll_col, pitch_col, declination, gravity, accel_tolerance, max_age
        )
        self._counts = np.zeros(len(COUNT_NAMES), dtype=np.int64 if ctypes.sizeof(ctypes.c_long) == 8 else np.int32)
        self._hold_t = np.zeros(1)
        self._call = FkTiltCall()
        self._call.c = ctypes.addressof(self._cfg)
        self._call.hold_t = _addr(self._hold_t)
        self._call.counts = _addr(self._counts)
        self._call_addr = ctypes.addressof(self._call)

    def run(
        self,
        t: np.ndarray,
        mag: np.ndarray,
        tilt_t: np.ndarray,
        tilt_v: np.ndarray,
        hold_t: float,
        hold_v: np.ndarray,
    ) -> tuple[np.ndarray, float, tuple[int, ...]] | None:
        """The window's heading rows (n, 3), the hold's new time (``hold_v``, an owned contiguous array, is
        updated in place) and the counters in :data:`COUNT_NAMES` order; None when the tilt stream is not
        in time order (the caller then uses the numpy path, which defines the result)."""
        t = _times(t)
        mag, mag_stride = _rows(mag)
        tilt_t = _times(tilt_t)
        tilt_v, tilt_stride = _rows(tilt_v)
        n = t.shape[0]
        out = np.empty((n, 3))
        a = self._call
        self._hold_t[0] = hold_t
        self._counts[:] = 0
        a.n, a.t, a.mag, a.mag_stride = n, _addr(t), _addr(mag), mag_stride
        a.n_tilt, a.tilt_t, a.tilt_v, a.tilt_stride = tilt_t.shape[0], _addr(tilt_t), _addr(tilt_v), tilt_stride
        a.hold_v, a.out = _addr(hold_v), _addr(out)
        status = self._lib.fk_tilt_heading(self._call_addr)
        if status == _ERR_INPUT:
            return None
        if status != 0:
            raise CCoreError(f"fk_tilt_heading returned status {status}")
        return out, float(self._hold_t[0]), tuple(int(c) for c in self._counts)
