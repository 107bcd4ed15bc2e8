"""ctypes binding of the C core's attitude conversions of recorded references (``core/src/frames.c``):
:func:`fusionkit.frames.convert_attitude` and :func:`fusionkit.frames.attitude_values` on (n, 4) rows, one
pass per row instead of numpy's and scipy's passes over temporaries (the hour's optical reference: 1 M rows
per hour at 286 Hz, converted whenever a run logs it). Depends on numpy only; frames.py imports this module,
never the reverse. The same bits as the numpy path (tests/core/test_frames_c.py).
"""

from __future__ import annotations

import ctypes

import numpy as np

from . import address_reader, library, on_load


def _declare(lib: ctypes.CDLL) -> None:
    vp = ctypes.c_void_p
    lib.fk_convert_attitude.argtypes = [ctypes.c_long, vp, vp, vp, vp]
    lib.fk_convert_attitude.restype = None
    lib.fk_attitude_values.argtypes = [ctypes.c_long, vp, vp]
    lib.fk_attitude_values.restype = None


on_load(_declare)
_addr = address_reader()


def _rows(q: np.ndarray) -> np.ndarray:
    return q if q.flags.c_contiguous and q.dtype == np.float64 else np.ascontiguousarray(q, dtype=np.float64)


def convert_attitude(q: np.ndarray, q_c: np.ndarray, q_m_conj: np.ndarray) -> np.ndarray:
    """``quat_canonical(quat_mul(quat_mul(q_c, q), q_m_conj))`` of rows q (n, 4)."""
    q = _rows(q)
    qc, qm = _rows(q_c), _rows(q_m_conj)
    out = np.empty((q.shape[0], 4))
    library().fk_convert_attitude(q.shape[0], _addr(q), _addr(qc), _addr(qm), _addr(out))
    return out


def attitude_values(q: np.ndarray) -> np.ndarray:
    """The ATTITUDE rows (n, 7) of quaternion rows q (n, 4), as :func:`fusionkit.frames.attitude_values`."""
    q = _rows(q)
    out = np.empty((q.shape[0], 7))
    library().fk_attitude_values(q.shape[0], _addr(q), _addr(out))
    return out
