"""ctypes binding of the C core's quaternion family (``core/src/quaternion.c``): ``mekf`` and ``bplpo``
with ``model: quaternion``. Depends on numpy only (the estimators import this module, never the reverse);
the library is loaded by :mod:`fusionkit.native`.

This is the fast path of the quaternion estimators' ``backend: c``
(:class:`fusionkit.estimators._quaternion_common.QuaternionEstimator`). The C core mirrors the numpy
reference function by function; tests/estimators/test_quaternion_c.py holds the two together (attitude
1e-9 rad, bias 1e-12 rad/s, status flags identical, counters identical).

:class:`QuaternionCore` owns one filter: its params, its state (a ``fkq_state``, which :meth:`get_state`
copies out as bytes and :meth:`set_state` restores) and its workspace. :meth:`QuaternionCore.drive` runs
the estimator's whole event loop (``fkq_drive``, the family's one driver) over a window's gyro,
accelerometer, magnetometer, GPS and heading-aid streams and returns the three output records, one row per gyro sample.
The structs are mirrored here; their sizes are checked against the library's ``fkq_struct_size`` at load.
"""

from __future__ import annotations

import ctypes
from typing import Any, Mapping

import numpy as np

from . import (
    CCoreError,
    CoreUnavailable,
    address_reader,
    available,
    check_mirrors,
    library,
    on_load,
    unavailable_reason,
)

ESTIMATORS = ("mekf", "bplpo_quaternion")
_ESTIMATOR_CODE = {"mekf": 0, "bplpo_quaternion": 1}
_MAX_M, _MAX_N = 8, 64
_ERR_UNSORTED = 4  # fkq_status FKQ_ERR_UNSORTED: fkq_drive refused streams that are not sorted in time

PORTS = ("gyro", "accel", "mag", "gps", "mag_heading")
"""The driver's input ports in the C core's order (fkq_port), which is ``_quaternion_common.PRIORITY``."""
WIDTHS = (3, 3, 3, 6, 3)
"""Values per input row of each port (the record types gyro, accel, mag, gps, heading)."""
COUNT_NAMES = (
    "gyro.nan",
    "accel.nan",
    "mag.nan",
    "gyro.out_of_order",
    "accel.zero",
    "accel.gated",
    "mag.degenerate",
    "gps.course_rejected",
    "gyro.gap",
)  # the order of the C core's counters (quaternion.h)
"""The plugin's counter names of the C core's counters (fkq_count), in order."""
ATTITUDE, BIAS, STATUS = 7, 6, 8
"""Values per output row of the attitude (roll, pitch, heading, q), bias (b, 1-sigma) and status records."""

FLOAT_PARAMS = (
    "gravity",
    "gyro_noise",
    "gyro_scale_noise",
    "gyro_bias_noise",
    "gyro_bias_sigma0",
    "accel_noise",
    "accel_filter_time",
    "accel_dynamic_time",
    "accel_gate",
    "mag_noise",
    "declination",
    "mag_disturbance_time",
    "mag_norm_threshold",
    "mag_dip_threshold",
    "mag_ref_time",
    "mag_current_time",
    "mag_new_field_time",
    "mag_new_field_min_rate",
    "mag_timeout",
    "gps_min_speed",
    "gps_velocity_noise",
    "gps_course_noise",
    "gps_lever_arm",
    "gps_timeout",
    "gps_course_gate",
    "accel_bias_sigma0",
    "accel_bias_noise",
    "rest_gyro_threshold",
    "rest_max_rate",
    "rest_accel_threshold",
    "rest_filter_time",
    "rest_min_time",
    "rest_gyro_noise",
    "gyro_gap_noise",
    "gps_velocity_correlation_time",
)
"""The quaternion family's float params, in the order of fkq_params' double fields (quaternion.h): the one list
the ctypes mirror, make_params and the FMU's Real parameters (fusionkit.fmu.variables) are built from; the
fields of estimators._quaternion_common.QuaternionSettings are the same names (a test holds them equal)."""

_d, _i, _l = ctypes.c_double, ctypes.c_int, ctypes.c_long


class FkqParams(ctypes.Structure):
    _fields_ = [
        ("estimator", _i),
        *((name, _d) for name in FLOAT_PARAMS),
        ("gain_refresh_steps", _i),
        ("hybrid_order", _i),
        ("hybrid_intervals", _i),
    ]


class FkqRest(ctypes.Structure):
    _fields_ = [
        ("have_gyro_lp", _i),
        ("have_accel_lp", _i),
        ("gyro_lp", _d * 3),
        ("accel_lp", _d * 3),
        ("last_gyro_violation", _d),
        ("last_accel_violation", _d),
    ]


class FkqMagReference(ctypes.Structure):
    _fields_ = [
        ("ref_norm", _d),
        ("ref_dip", _d),
        ("earth_norm", _d),
        ("earth_dip", _d),
        ("cur_norm", _d),
        ("cur_dip", _d),
        ("age", _d),
        ("new_time", _d),
        ("trust", _d),
    ]


class FkqGpsAid(ctypes.Structure):
    _fields_ = [
        ("t_fix", _d),
        ("speed", _d),
        ("velocity", _d * 3),
        ("t_course_used", _d),
        ("course_r", _d),
        ("seen", _i),
    ]


class FkqGain(ctypes.Structure):
    _fields_ = [("L", _d * 18), ("Rc", _d), ("R_ref", _d * 9)]


class FkqState(ctypes.Structure):
    _fields_ = [
        ("have_q", _i),
        ("q", _d * 4),
        ("b", _d * 3),
        ("omega_hat", _d * 3),
        ("heading_initialized", _i),
        ("t_gyro", _d),
        ("t_accel", _d),
        ("t_mag", _d),
        ("t_heading", _d),
        ("t_mag_used", _d),
        ("dt_gyro", _d),
        ("accel_gated", _i),
        ("have_accel_lp", _i),
        ("accel_lp", _d * 3),
        ("f_sum", _d * 3),
        ("f_time", _d),
        ("innovation_norm", _d),
        ("mag_innovation", _d),
        ("mag_r", _d),
        ("rest", FkqRest),
        ("mag", FkqMagReference),
        ("gps", FkqGpsAid),
        ("active", _i),
        ("gains", _i),
        ("P", _d * 36),
        ("gain", FkqGain * 4),
        ("steps", _l),
        ("horizon", _d),
        ("refreshes", _l),
        ("gain_singular", _l),
        ("centripetal_lp", _d * 3),
        ("along_lp", _d),
        ("speed", _d),
        ("speed_sigma", _d),
        ("ba_active", _i),
        ("ba", _d * 3),
        ("Pba", _d * 18),
        ("Pbb", _d * 9),
        ("tilt_leveled", _i),
        ("innovation_cos", _d),
    ]


class FkqStream(ctypes.Structure):
    _fields_ = [("n", _l), ("t", ctypes.c_void_p), ("v", ctypes.c_void_p), ("stride", _l)]


class FkqOut(ctypes.Structure):
    _fields_ = [
        ("t", ctypes.c_void_p),
        ("attitude", ctypes.c_void_p),
        ("bias", ctypes.c_void_p),
        ("status", ctypes.c_void_p),
    ]


def _declare(lib: ctypes.CDLL) -> None:
    """The fkq_* argtypes, and the struct mirrors checked against the library (run at load)."""
    vp = ctypes.c_void_p
    if not hasattr(lib, "fkq_struct_size"):
        return  # a library without the quaternion core: quaternion_available() says so
    lib.fkq_struct_size.argtypes = [ctypes.c_int]
    lib.fkq_struct_size.restype = ctypes.c_size_t
    lib.fkq_check_params.argtypes = [vp, ctypes.c_char_p, ctypes.c_size_t]
    if hasattr(lib, "fkq_mekf_correct"):  # a test entry point (mekf_correct); absent from older builds
        lib.fkq_mekf_correct.argtypes = [vp, vp, ctypes.c_int, vp, _d, _d, vp]
    lib.fkq_init_workspace.argtypes = [vp, vp]
    lib.fkq_init_workspace.restype = None
    lib.fkq_init_state.argtypes = [vp]
    lib.fkq_init_state.restype = None
    lib.fkq_drive.argtypes = [vp, vp, vp, vp, ctypes.c_int, _l, vp, vp, vp, vp, vp]
    lib.fkq_observer_gain.argtypes = [vp, vp, vp, ctypes.c_int, vp, vp, vp, _d, vp, vp]
    lib.fkq_libm.argtypes = [ctypes.c_int, _d, _d]
    lib.fkq_libm.restype = _d
    check_mirrors(
        lib.fkq_struct_size,
        (
            ("fkq_params", 0, FkqParams),
            ("fkq_state", 1, FkqState),
            ("fkq_stream", 3, FkqStream),
            ("fkq_out", 4, FkqOut),
        ),
        "fusionkit/native/quaternion.py",
    )


on_load(_declare)


def _lib() -> ctypes.CDLL:
    lib = library()
    if not hasattr(lib, "fkq_struct_size"):
        raise CoreUnavailable("the C core library has no quaternion family (fkq_*); rebuild it")
    return lib


def quaternion_available() -> bool:
    """True when the C core with the quaternion family can be used (warns once, like native, when not)."""
    if not available():
        return False
    try:
        _lib()
        return True
    except CoreUnavailable:
        return False


def quaternion_unavailable_reason() -> str:
    reason = unavailable_reason()
    if reason:
        return reason
    try:
        _lib()
    except CoreUnavailable as exc:
        return str(exc)
    return ""


def make_params(estimator: str, params: Mapping[str, Any]) -> FkqParams:
    """The C ``fkq_params`` of the estimator's full param dict; ValueError (the core's reason) when refused."""
    if estimator not in _ESTIMATOR_CODE:
        raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")
    p = FkqParams()
    p.estimator = _ESTIMATOR_CODE[estimator]
    for name in FLOAT_PARAMS:
        setattr(p, name, float(params[name]))
    if estimator == "bplpo_quaternion":
        p.gain_refresh_steps = int(params["gain_refresh_steps"])
        p.hybrid_order = int(params["hybrid_order"])
        p.hybrid_intervals = int(params["hybrid_intervals"])
    else:
        p.gain_refresh_steps, p.hybrid_order, p.hybrid_intervals = 1, 2, 1
    msg = ctypes.create_string_buffer(256)
    if _lib().fkq_check_params(ctypes.byref(p), msg, 256) != 0:
        raise ValueError(f"{estimator}: {msg.value.decode()}")
    return p


# the data address of a C-contiguous array (a.__array_interface__["data"][0], a tenth of its cost)
_addr = address_reader()


class QuaternionCore:
    """One C quaternion filter (``mekf`` or ``bplpo_quaternion``): params, state and workspace.

    ``params``: the estimator's full params (defaults filled in). The state carries over between
    :meth:`drive` calls, so a run split into windows equals an unbroken one.
    """

    def __init__(self, estimator: str, params: Mapping[str, Any]) -> None:
        self.estimator = estimator
        self._lib = _lib()
        self._p = make_params(estimator, params)
        self._s = FkqState()
        self._w = ctypes.create_string_buffer(self._lib.fkq_struct_size(2))
        self._lib.fkq_init_workspace(ctypes.byref(self._p), self._w)
        self._lib.fkq_init_state(ctypes.byref(self._s))
        self._streams = (FkqStream * len(PORTS))()
        self._counts = (ctypes.c_long * len(COUNT_NAMES))()
        self._counts_np = np.ctypeslib.as_array(self._counts)
        self._no_counts = bytes(ctypes.sizeof(self._counts))
        self._n_rows = ctypes.c_long(0)
        self._out = FkqOut()
        self._fixed = (ctypes.byref(self._p), self._w, ctypes.byref(self._s), ctypes.byref(self._streams))
        views = [np.ctypeslib.as_array(a) for a in (self._s.q, self._s.b, self._s.P)]
        views[2] = views[2].reshape(6, 6)
        for v in views:
            v.flags.writeable = False
        self._views = tuple(views)
        self._tail = (ctypes.byref(self._out), ctypes.byref(self._n_rows), ctypes.byref(self._counts))

    # state ---------------------------------------------------------------------------------------
    def get_state(self) -> bytes:
        """A copy of the whole filter state (``fkq_state``), for :meth:`set_state`."""
        return ctypes.string_at(ctypes.addressof(self._s), ctypes.sizeof(self._s))

    def set_state(self, state: bytes) -> None:
        """Restore a state taken by :meth:`get_state` of a filter with the same params."""
        if len(state) != ctypes.sizeof(self._s):
            raise ValueError(f"a {self.estimator} C state has {ctypes.sizeof(self._s)} bytes, got {len(state)}")
        ctypes.memmove(ctypes.addressof(self._s), state, len(state))

    @property
    def raw_state(self) -> FkqState:
        """The live C state (read it; write only through :meth:`set_state`)."""
        return self._s

    def live_views(self) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """Read-only numpy views of the live state's q (None before the first accelerometer sample), b and P
        (6, 6): they follow the filter without a copy per window (the :attr:`q`, :attr:`b`, :attr:`P` copies
        do not)."""
        return (self._views[0] if self._s.have_q else None), self._views[1], self._views[2]

    @property
    def q(self) -> np.ndarray | None:
        return np.array(self._s.q[:]) if self._s.have_q else None

    @property
    def b(self) -> np.ndarray:
        return np.array(self._s.b[:])

    @property
    def P(self) -> np.ndarray:
        return np.array(self._s.P[:]).reshape(6, 6)

    # the driver ----------------------------------------------------------------------------------
    def drive(
        self,
        streams: Mapping[str, tuple[np.ndarray, np.ndarray]],
        has_mag: bool,
        order: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[dict[str, np.ndarray], dict[str, int]] | None:
        """Run the event loop over a window.

        streams: port name -> (t (n,), values (n, width)), float64, width per :data:`WIDTHS` (gps 6,
        mag_heading 3: heading, valid, source); absent ports are left out. order: the
        event order (port index into :data:`PORTS`, row) as records.merge_order gives it, or None to let
        the core merge the streams by time (in the same order). Returns the output arrays ``t`` (k,),
        ``attitude`` (k, 7), ``bias`` (k, 6), ``status`` (k, 8) (the plugin's record layouts) and the
        counter increments {name: n}; or None, with the state untouched, when ``order`` is None and a
        stream's times decrease (or are NaN): the caller then passes merge_order's order.
        """
        refs = []
        n_gyro = 0
        sts = self._streams
        for k, name in enumerate(PORTS):
            st = sts[k]
            pair = streams.get(name)
            if pair is None or len(pair[0]) == 0:
                st.n = 0
                continue
            t, v = pair
            t = np.ascontiguousarray(t, dtype=np.float64)
            v = np.ascontiguousarray(v, dtype=np.float64)
            if v.ndim != 2 or v.shape[0] != t.shape[0] or v.shape[1] < WIDTHS[k]:
                raise ValueError(
                    f"port {name}: values must have shape (n, {WIDTHS[k]}) with n = {t.shape[0]}, got {v.shape}"
                )
            refs += [t, v]
            st.n, st.t, st.v, st.stride = t.shape[0], _addr(t), _addr(v), v.shape[1]
            if k == 0:
                n_gyro = t.shape[0]
        m = n_gyro
        # one allocation for the four outputs (contiguous views of it): one address to ask numpy for
        a, b, c = m, m * (1 + ATTITUDE), m * (1 + ATTITUDE + BIAS)
        buf = np.empty(c + m * STATUS)
        o = self._out
        o.t = base = _addr(buf)
        o.attitude, o.bias, o.status = base + 8 * a, base + 8 * b, base + 8 * c
        self._counts_np.fill(0)
        ev: tuple[int, int | None, int | None]
        if order is None:
            ev = (0, None, None)
        else:
            ev_port = np.ascontiguousarray(order[0], dtype=np.intc)
            ev_row = np.ascontiguousarray(order[1], dtype=np.int_)
            refs += [ev_port, ev_row]
            ev = (ev_port.shape[0], _addr(ev_port), _addr(ev_row))
        status = self._lib.fkq_drive(*self._fixed, int(has_mag), *ev, *self._tail)
        ctypes.memset(sts, 0, ctypes.sizeof(sts))  # no stale pointers
        del refs
        if status == _ERR_UNSORTED:
            return None
        k = self._n_rows.value
        out = {
            "t": buf[:k],
            "attitude": buf[a : a + ATTITUDE * k].reshape(k, ATTITUDE),
            "bias": buf[b : b + BIAS * k].reshape(k, BIAS),
            "status": buf[c : c + STATUS * k].reshape(k, STATUS),
        }
        counts = bytes(self._counts)  # the cheapest test for all zero (numpy's any costs more than the rest)
        inc = {} if counts == self._no_counts else {n: int(c) for n, c in zip(COUNT_NAMES, self._counts) if c}
        return out, inc


def observer_gain(
    params: Mapping[str, Any], omega_hat: Any, H: Any, rv: Any, Sigma0: Any, T: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(L, Sigma)`` of the C core's observer gain for the quaternion model (``fkq_observer_gain``), to test
    it against :func:`fusionkit.math.lq.observer_gain`. params: bplpo_quaternion's full params."""
    lib = _lib()
    p = make_params("bplpo_quaternion", params)
    w = ctypes.create_string_buffer(lib.fkq_struct_size(2))
    lib.fkq_init_workspace(ctypes.byref(p), w)
    om = np.ascontiguousarray(omega_hat, dtype=np.float64)
    Hm = np.ascontiguousarray(np.atleast_2d(H), dtype=np.float64)
    e = Hm.shape[0]
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(rv, float), (e,)), dtype=np.float64)
    S0 = np.ascontiguousarray(Sigma0, dtype=np.float64)
    Sigma = np.empty((6, 6))
    L = np.empty((6, e))
    st = lib.fkq_observer_gain(
        ctypes.byref(p), w, _addr(om), e, _addr(Hm), _addr(r), _addr(S0), float(T), _addr(Sigma), _addr(L)
    )
    if st != 0:
        raise CCoreError(f"fkq_observer_gain failed with status {st}")
    return L, Sigma


CHANNELS = ("accel", "mag", "course", "rest")
"""The measurement channels in the C core's order (fkq_channel); bplpo_quaternion's gains are kept per channel."""


def mekf_correct(q: Any, P: Any, channel: str, nu: Any, r: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(P, dx)`` after the C core's mekf update of one channel (``fkq_mekf_correct``: "accel" the tilt
    update, "mag" and "course" the heading update, "rest" the bias at rest) on the attitude q and the
    covariance P (6, 6) with the noise r / dt, to test it against :meth:`fusionkit.estimators.mekf.Mekf.correct`."""
    lib = _lib()
    qa = np.ascontiguousarray(q, dtype=np.float64)
    Pa = np.array(P, dtype=np.float64, order="C")  # a copy: the core updates it in place
    nua = np.ascontiguousarray(np.atleast_1d(nu), dtype=np.float64)
    if qa.shape != (4,) or Pa.shape != (6, 6) or channel not in CHANNELS:
        raise ValueError(f"q (4,), P (6, 6) and a channel of {CHANNELS}, got {qa.shape}, {Pa.shape}, {channel!r}")
    dx = np.empty(6)
    st = lib.fkq_mekf_correct(_addr(qa), _addr(Pa), CHANNELS.index(channel), _addr(nua), float(r), float(dt), _addr(dx))
    if st != 0:
        raise CCoreError(f"fkq_mekf_correct failed with status {st}")
    return Pa, dx


LIBM = ("atan2", "asin", "acos", "cos_dip", "remainder_2pi", "sin_half_step", "cos_half_step", "inv_sqrt")
"""The C core's inline replacements of libm functions (``fkq_libm``'s ``which``), for tests against libm."""


def libm(name: str, a: float, b: float = 0.0) -> float:
    """The C core's inline ``name`` (one of :data:`LIBM`) at ``a`` (``atan2``: ``atan2(a, b)``)."""
    return float(_lib().fkq_libm(LIBM.index(name), float(a), float(b)))


__all__ = [
    "ATTITUDE",
    "BIAS",
    "COUNT_NAMES",
    "ESTIMATORS",
    "FLOAT_PARAMS",
    "PORTS",
    "STATUS",
    "WIDTHS",
    "LIBM",
    "CHANNELS",
    "QuaternionCore",
    "libm",
    "make_params",
    "mekf_correct",
    "observer_gain",
    "quaternion_available",
    "quaternion_unavailable_reason",
]
