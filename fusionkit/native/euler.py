"""ctypes binding of the C core's Euler family (``core/src/observer.c``): the paper's Euler-angle pair,
``ekf`` and ``bplpo`` with ``model: angles`` or ``vector``. Depends on numpy only (the estimators import
this module, never the reverse); the library is loaded by :mod:`fusionkit.native`.

* :class:`CoreDriver`: the estimators' whole driver (``fk_drive``, the one C driver of the family, also
  the FMUs' step) over the five input streams of :class:`fusionkit.estimators._euler_common.EulerEstimator`
  (paper Eq. 9 with both heading ports, ``initial`` "rest" or "given", NaN skipping and counting, gaps),
  one call per window, the three output record arrays out; this is ``backend: c`` of ``ekf`` and
  ``bplpo``. :meth:`CoreDriver.run_arrays` feeds it whole arrays sampled together.
* :class:`CoreFilter`: the filter step alone (``fk_steps``) over pre-resolved steps (``dt``, measured
  rate, bias, full measurement ``y`` and the present rows), for tests of the step.

The structs are mirrored here; their sizes are checked against the library's ``fk_struct_size`` at load.
The constants the estimators own (``cos_min``, ``sigma_max``) are passed in, so this module needs none of
them.
"""

from __future__ import annotations

import ctypes
import math
from itertools import compress
from typing import Any, Mapping

import numpy as np

from . import CCoreError, address_reader, check_mirrors, on_load, status_text
from . import library as _library

ESTIMATORS = ("ekf", "bplpo")
_MODEL = {"angles": 0, "vector": 1}
_MODE = {"recursive": 0, "sliding": 1}
_REFRESH = {"step": 0, "every_k": 1, "attitude_change": 2}
_AID = {"gps": 1, "mag": 2}
_COPY_MAX = 4096  # drive_chunks copies windows up to this many samples through owned buffers
_NOT_IN_ORDER = 4  # fk_drive_window: a stream out of time order, nothing done
NOT_IN_ORDER = "not in order"
"""What :meth:`CoreDriver.drive_chunks` returns for streams out of time order (the caller orders them)."""


# ----------------------------------------------------------------------------------------------
# the C structs, mirrored (their sizes are checked against the library's fk_struct_size)
# ----------------------------------------------------------------------------------------------

_MAX_N, _MAX_M, _MAX_E = 8, 4, 4


class FkParams(ctypes.Structure):
    _fields_ = [
        ("estimator", ctypes.c_int),
        ("model", ctypes.c_int),
        ("q", ctypes.c_double * 3),
        ("r", ctypes.c_double * _MAX_E),
        ("gravity", ctypes.c_double),
        ("sigma0", ctypes.c_double * 3),
        ("cos_min", ctypes.c_double),
        ("sigma_max", ctypes.c_double),
        ("mode", ctypes.c_int),
        ("n_blocks", ctypes.c_int),
        ("m_orders", ctypes.c_int),
        ("horizon", ctypes.c_double),
        ("gain_refresh", ctypes.c_int),
        ("refresh_k", ctypes.c_int),
        ("refresh_threshold", ctypes.c_double),
    ]


class FkState(ctypes.Structure):
    _fields_ = [
        ("x", ctypes.c_double * 3),
        ("sigma", ctypes.c_double * 9),
        ("gain", ctypes.c_double * (3 * _MAX_E)),
        ("gain_rows", ctypes.c_int),
        ("gain_x", ctypes.c_double * 3),
        ("since_refresh_t", ctypes.c_double),
        ("since_refresh_steps", ctypes.c_long),
    ]


N_PORTS = 5
PORTS = ("accel", "gps_heading", "mag_heading", "gyro_bias", "gyro")
_PORT_INDEX = {name: i for i, name in enumerate(PORTS)}
_GYRO = _PORT_INDEX["gyro"]  # the port whose samples are the steps: its count sizes the outputs
"""The driver's input ports in the C core's order (fk_port), which is ``_euler_common.PRIORITY``."""
COUNT_NAMES = (
    "accel.nan",
    "gps_heading.nan",
    "gps_heading.invalid",
    "mag_heading.nan",
    "mag_heading.invalid",
    "gyro_bias.nan",
    "gyro.nan",
    "gyro.non_increasing",
    "gyro.gap",
    "pitch_guard",
    "covariance_ceiling",
    "gain_refreshes",
)
"""The plugin's counter names of the C core's counters (fk_count), in order."""
FLAG_PITCH_GUARD, FLAG_CEILING, FLAG_REFRESHED = 1, 2, 4
ROW_GAP, ROW_INIT, ROW_INIT_NO_HEADING = 8, 16, 32


class FkStream(ctypes.Structure):
    _fields_ = [
        ("n", ctypes.c_long),
        ("t", ctypes.c_void_p),
        ("v", ctypes.c_void_p),
        ("stride", ctypes.c_long),
        ("col", ctypes.c_int),
        ("col_valid", ctypes.c_int),
    ]


class FkWindowCall(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_void_p)
        for name in ("p", "s", "w", "d", "c", "streams", "o", "n_rows", "counts", "failed_t", "flags_or")
    ]


class FkDriveConfig(ctypes.Structure):
    _fields_ = [
        ("max_dt", ctypes.c_double),
        ("aid_timeout", ctypes.c_double),
        ("init_duration", ctypes.c_double),
        ("initial_rest", ctypes.c_int),
        ("x0", ctypes.c_double * 3),
    ]


class FkDriveState(ctypes.Structure):
    _fields_ = [
        ("initialised", ctypes.c_int),
        ("t_prev", ctypes.c_double),
        ("have_accel", ctypes.c_int),
        ("accel", ctypes.c_double * 3),
        ("accel_t", ctypes.c_double),
        ("bias", ctypes.c_double * 3),
        ("pending", ctypes.c_int * 2),
        ("pending_heading", ctypes.c_double * 2),
        ("last_valid_t", ctypes.c_double * 2),
        ("have_first_accel", ctypes.c_int),
        ("first_accel_t", ctypes.c_double),
        ("accel_sum", ctypes.c_double * 3),
        ("accel_n", ctypes.c_long),
        ("have_first_heading", ctypes.c_int),
        ("first_heading", ctypes.c_double),
        ("have_trig", ctypes.c_int),
        ("trig", ctypes.c_double * 4),
    ]


class FkDriveOut(ctypes.Structure):
    _fields_ = [
        ("t", ctypes.c_void_p),
        ("attitude", ctypes.c_void_p),
        ("innovation", ctypes.c_void_p),
        ("gain", ctypes.c_void_p),
        ("flags", ctypes.c_void_p),
        ("dt", ctypes.c_void_p),
    ]


# ----------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------


def _declare(lib: ctypes.CDLL) -> None:
    P = ctypes.POINTER
    dp = P(ctypes.c_double)
    vp = ctypes.c_void_p
    lib.fk_check_params.argtypes = [vp, ctypes.c_char_p, ctypes.c_size_t]
    lib.fk_init_state.argtypes = [vp, dp, vp]
    lib.fk_init_state.restype = None
    lib.fk_steps.argtypes = [
        vp,
        vp,
        vp,
        ctypes.c_long,
        dp,
        dp,
        dp,
        dp,
        P(ctypes.c_int),
        dp,
        dp,
        dp,
        P(ctypes.c_int),
        P(ctypes.c_long),
    ]
    lib.fk_observer_gain.argtypes = [
        vp,
        dp,
        dp,
        ctypes.c_int,
        dp,
        dp,
        dp,
        ctypes.c_double,
        ctypes.c_int,
        ctypes.c_int,
        dp,
        dp,
    ]
    lib.fk_observer_gain_kkt.argtypes = lib.fk_observer_gain.argtypes
    lib.fk_drive_init.argtypes = [vp]
    lib.fk_drive_init.restype = None
    lib.fk_drive.argtypes = [
        vp,
        vp,
        vp,
        vp,
        vp,
        vp,
        ctypes.c_long,
        vp,
        vp,
        vp,
        P(ctypes.c_long),
        vp,
        P(ctypes.c_double),
    ]
    lib.fk_drive_window_call.argtypes = [ctypes.c_void_p]
    lib.fk_drive_window.argtypes = [
        vp,
        vp,
        vp,
        vp,
        vp,
        vp,
        vp,
        P(ctypes.c_long),
        vp,
        P(ctypes.c_double),
        P(ctypes.c_int),
    ]
    lib.fk_lu_solve.argtypes = [ctypes.c_int, dp, ctypes.c_int, dp, P(ctypes.c_int)]
    lib.fk_integration_matrix.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_double, dp]
    lib.fk_integration_matrix.restype = None
    lib.fk_gram_diagonal.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_double, dp]
    lib.fk_gram_diagonal.restype = None
    check_mirrors(
        lib.fk_struct_size,
        (
            ("fk_params", 0, FkParams),
            ("fk_state", 1, FkState),
            ("fk_drive_state", 5, FkDriveState),
            ("fk_drive_config", 6, FkDriveConfig),
            ("fk_stream", 7, FkStream),
            ("fk_drive_out", 8, FkDriveOut),
        ),
        "fusionkit/native/euler.py",
    )


on_load(_declare)


# the data address of a C-contiguous array (a.__array_interface__["data"][0], a tenth of its cost)
_addr = address_reader()


def _slots(obj: Any, fmt: str) -> memoryview:
    """The bytes of the ctypes object ``obj`` as a flat memoryview of ``fmt`` ("q", "i", "Q") items: an item
    is set in a fraction of the time of a ctypes field or a numpy element."""
    return memoryview(obj).cast("B").cast(fmt)


def _dp(a: np.ndarray | None):
    return None if a is None else a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


# ----------------------------------------------------------------------------------------------
# params
# ----------------------------------------------------------------------------------------------


def _choice(table: Mapping[str, int], name: str, value: Any) -> int:
    try:
        return table[value]
    except KeyError:
        raise ValueError(f"{name} must be one of {', '.join(table)}, got {value!r}") from None


def make_params(estimator: str, params: Mapping[str, Any], cos_min: float, sigma_max: float) -> FkParams:
    """The C ``fk_params`` of the estimator plugin's full params, checked by the core (ValueError naming
    the param). ``cos_min``: the floor of ``|cos pitch|`` (``models.ahrs.COS_PITCH_MIN``); ``sigma_max``:
    the covariance ceiling, rad^2 (``_euler_common.SIGMA_MAX``)."""
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")
    p = FkParams()
    p.estimator = 0 if estimator == "ekf" else 1
    p.model = _choice(_MODEL, "model", params["model"])
    r = params["r_angles"] if params["model"] == "angles" else params["r_vector"]
    p.q[:] = [float(v) for v in params["q"]]
    rr = [float(v) for v in r] + [1.0] * (4 - len(r))
    p.r[:] = rr
    p.gravity = float(params["gravity"])
    p.sigma0[:] = [float(v) for v in params["sigma0"]]
    p.cos_min = float(cos_min)
    p.sigma_max = float(sigma_max)
    if estimator == "bplpo":
        p.mode = _choice(_MODE, "mode", params["mode"])
        p.n_blocks = int(params["n_blocks"])
        p.m_orders = int(params["m_orders"])
        p.horizon = float(params["horizon"])
        p.gain_refresh = _choice(_REFRESH, "gain_refresh", params["gain_refresh"])
        p.refresh_k = int(params["refresh_k"])
        p.refresh_threshold = float(params["refresh_threshold"])
    else:
        p.mode, p.n_blocks, p.m_orders, p.horizon, p.gain_refresh, p.refresh_k = 0, 1, 2, 1.0, 0, 1
    msg = ctypes.create_string_buffer(256)
    if _library().fk_check_params(ctypes.byref(p), msg, 256) != 0:
        raise ValueError(f"{estimator}: {msg.value.decode()}")
    return p


# ----------------------------------------------------------------------------------------------
# the filter
# ----------------------------------------------------------------------------------------------


def _f64(name: str, a: Any, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


class CoreFilter:
    """The filter step of the C core alone (``fk_step`` in a loop), with its state kept between calls.

    ``estimator``: "ekf" or "bplpo"; ``params``: the plugin's full params; ``cos_min``, ``sigma_max``: see
    :func:`make_params`. The filter starts at ``params["initial_attitude"]``.
    """

    def __init__(self, estimator: str, params: Mapping[str, Any], *, cos_min: float, sigma_max: float) -> None:
        self.estimator = estimator
        self.params = dict(params)
        self._lib = _library()
        self._p = make_params(estimator, self.params, cos_min, sigma_max)
        self._s = FkState()
        # the workspace (about 0.8 MB) is allocated once, here; the C core never allocates
        self._w = ctypes.create_string_buffer(self._lib.fk_struct_size(2))
        self.reset_state(self.params["initial_attitude"])

    @property
    def x(self) -> np.ndarray:
        """Current roll, pitch, heading, rad."""
        return np.array(self._s.x[:])

    @property
    def sigma(self) -> np.ndarray:
        """Current error covariance (3, 3), rad^2."""
        return np.array(self._s.sigma[:]).reshape(3, 3)

    def reset_state(self, x: Any, sigma: Any | None = None) -> None:
        """Restart the filter at attitude ``x`` (rad) with covariance ``sigma`` (default diag(sigma0))."""
        x = _f64("x", x, (3,))
        self._lib.fk_init_state(ctypes.byref(self._p), _dp(x), ctypes.byref(self._s))
        if sigma is not None:
            self._s.sigma[:] = [float(v) for v in _f64("sigma", sigma, (3, 3)).ravel()]

    # pre-resolved steps ------------------------------------------------------------------------
    def steps(self, dt: Any, omega_measured: Any, bias: Any, y: Any, rows: Any) -> dict[str, np.ndarray]:
        """Run ``n`` steps whose inputs are already resolved (the loop of ``bplpo_step`` / ``ekf_step``).

        dt (n,) s; omega_measured, bias (n, 3) rad/s; y (n, e_full) the full measurement (NaN where
        absent); rows (n, e_full) booleans, True where a row is present. Returns ``x`` (n, 3),
        ``nu`` (n, 4), ``gain`` (n, 12), ``flags`` (n,) (1 pitch guard, 2 covariance ceiling, 4 refreshed).
        """
        dt = _f64("dt", dt, (np.asarray(dt).size,))
        n = dt.shape[0]
        om = _f64("omega_measured", omega_measured, (n, 3))
        b = _f64("bias", np.broadcast_to(np.asarray(bias, float), (n, 3)), (n, 3))
        yy = np.asarray(y, float)
        rr = np.asarray(rows, bool)
        if yy.ndim != 2 or yy.shape[0] != n or yy.shape[1] not in (3, 4) or rr.shape != yy.shape:
            raise ValueError(f"y and rows must have shape (n, e_full) with n = {n}, got {yy.shape} and {rr.shape}")
        y4 = np.full((n, 4), np.nan)
        y4[:, : yy.shape[1]] = yy
        mask = np.ascontiguousarray((rr * (1 << np.arange(rr.shape[1]))).sum(axis=1), dtype=np.intc)
        x = np.empty((n, 3))
        nu = np.empty((n, 4))
        gain = np.empty((n, 12))
        flags = np.empty(n, dtype=np.intc)
        failed = ctypes.c_long(-1)
        ip = ctypes.POINTER(ctypes.c_int)
        st = self._lib.fk_steps(
            ctypes.byref(self._p),
            ctypes.byref(self._s),
            self._w,
            n,
            _dp(dt),
            _dp(om),
            _dp(b),
            _dp(y4),
            mask.ctypes.data_as(ip),
            _dp(x),
            _dp(nu),
            _dp(gain),
            flags.ctypes.data_as(ip),
            ctypes.byref(failed),
        )
        if st != 0:
            raise CCoreError(f"{self.estimator}: step {failed.value} failed: {status_text(st)}")
        return {"x": x, "nu": nu, "gain": gain, "flags": flags}


class CoreDriver:
    """The estimator plugin's whole driver in C (``fk_drive``): the five input streams in, the three
    output record arrays out, with the state (filter and input handling) kept between calls.

    This is what ``backend: c`` of the ``ekf`` and ``bplpo`` plugins runs: the loop over a window's
    events, the heading-aid selection of paper Eq. 9 with both heading ports, ``initial = "rest"`` or
    ``"given"``, NaN skipping and counting, gaps. ``estimator``: "ekf" or "bplpo"; ``params``: the
    plugin's full params; ``cos_min``, ``sigma_max``: see :func:`make_params`.
    """

    def __init__(self, estimator: str, params: Mapping[str, Any], *, cos_min: float, sigma_max: float) -> None:
        self.estimator = estimator
        self.params = dict(params)
        self._lib = _library()
        self._p = make_params(estimator, self.params, cos_min, sigma_max)
        self._s = FkState()
        self._d = FkDriveState()
        self._c = FkDriveConfig()
        self._c.max_dt = float(params["max_dt"])
        self._c.aid_timeout = float(params["aid_timeout"])
        self._c.init_duration = float(params["init_duration"])
        self._c.initial_rest = 1 if params["initial"] == "rest" else 0
        self._c.x0[:] = [float(v) for v in params["initial_attitude"]]
        self._w = ctypes.create_string_buffer(self._lib.fk_struct_size(2))
        self._lib.fk_drive_init(ctypes.byref(self._d))
        self._lib.fk_init_state(ctypes.byref(self._p), _dp(np.zeros(3)), ctypes.byref(self._s))
        self._streams = (FkStream * N_PORTS)()
        self._counts = (ctypes.c_long * len(COUNT_NAMES))()
        self._counts_np = np.ctypeslib.as_array(self._counts)  # a view: no copy per window
        self._refs: list = []
        self._out = FkDriveOut()
        self._streams_size = ctypes.sizeof(self._streams)
        self._n_rows = ctypes.c_long(0)
        self._failed = ctypes.c_double(math.nan)
        # the call's fixed arguments, converted once: per-window overhead matters at the runtime's
        # 1 s windows (a few hundred samples per call)
        self._fixed = (
            tuple(ctypes.byref(o) for o in (self._p, self._s))
            + (self._w,)
            + tuple(ctypes.byref(o) for o in (self._d, self._c, self._streams))
        )
        self._tail = tuple(ctypes.byref(o) for o in (self._out, self._n_rows, self._counts, self._failed))
        # drive_chunks: its own stream table (the one set_stream fills is cleared after every drive), written
        # through an int64 view of its slots without ctypes attribute access, owned input buffers, and the
        # pointers of its output struct, written through a uint64 view
        self._streams_w = (FkStream * N_PORTS)()
        lp64 = ctypes.sizeof(FkStream) == 40 and ctypes.sizeof(ctypes.c_long) == 8
        self._tab = _slots(self._streams_w, "q") if lp64 else None
        self._cols = _slots(self._streams_w, "i") if lp64 else None
        self._given: tuple[int, ...] = ()  # the ports whose row count the last call set
        self._in_bufs: list = [None] * N_PORTS
        self._out_w = FkDriveOut()
        self._outp = _slots(self._out_w, "Q")  # t, attitude, innovation, gain, flags, dt
        self._flag_cap = 0
        self._big_refs: list = []
        self._flags_or = ctypes.c_int(0)
        self._grow_flags(256)
        self._call = FkWindowCall(
            *(
                ctypes.addressof(o)
                for o in (
                    self._p,
                    self._s,
                    self._w,
                    self._d,
                    self._c,
                    self._streams_w,
                    self._out_w,
                    self._n_rows,
                    self._counts,
                    self._failed,
                    self._flags_or,
                )
            )
        )
        self._call_addr = ctypes.addressof(self._call)

    @property
    def initialised(self) -> bool:
        return bool(self._d.initialised)

    def filter_state(self) -> dict[str, Any]:
        """The C filter state as the Python ``FilterState`` fields (x, sigma, gain, gain_rows, gain_x,
        since_refresh_t, since_refresh_steps); gain_rows None before the first step."""
        s = self._s
        rows = None if s.gain_rows < 0 else tuple(i for i in range(4) if s.gain_rows & (1 << i))
        e = len(rows) if rows else 0
        return {
            "x": np.array(s.x[:]),
            "sigma": np.array(s.sigma[:]).reshape(3, 3),
            "gain": np.array(s.gain[: 3 * e]).reshape(3, e),
            "gain_rows": rows,
            "gain_x": np.array(s.gain_x[:]),
            "since_refresh_t": float(s.since_refresh_t),
            "since_refresh_steps": int(s.since_refresh_steps),
        }

    def set_stream(
        self, port: int, t: np.ndarray | None, values: np.ndarray | None, col: int = 0, col_valid: int = 0
    ) -> None:
        """Give port ``port`` (index into :data:`PORTS`) its samples for the next :meth:`drive`:
        ``t`` (n,) float64 and ``values`` (n, k) float64 C-contiguous (None: no samples)."""
        st = self._streams[port]
        if t is None or len(t) == 0:
            st.n, st.t, st.v, st.stride, st.col, st.col_valid = 0, None, None, 0, 0, 0
            return
        t = np.ascontiguousarray(t, dtype=np.float64)
        values = np.ascontiguousarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[0] != t.shape[0]:
            raise ValueError(f"port {PORTS[port]}: values must have shape (n, k) with n = {t.shape[0]}")
        self._refs += [t, values]
        st.n, st.t, st.v = t.shape[0], _addr(t), _addr(values)
        st.stride, st.col, st.col_valid = values.shape[1], col, col_valid

    def drive_chunks(self, inputs: Mapping[str, Any], flag_mask: int = -1) -> dict[str, Any] | None:
        """The plugin's per-window call: every port of ``inputs`` (``{port name: Chunk}``) driven at once
        (``fk_drive_window``), the same result as :meth:`set_stream` per port and :meth:`drive`.

        The runtime's windows hold a few hundred samples, real-time windows a handful, so the fixed cost
        of a call decides the throughput: the samples are copied into buffers this driver owns (a copy
        is cheaper than asking numpy whether an array is contiguous and where it is), the C side checks
        the time order (a port out of order makes the call follow merge_order's order instead) and
        reports whether any row is flagged, and the outputs are written into one new buffer per call,
        which the returned arrays are views of (nothing copied out). None when no port has samples.
        ``flags`` and ``dt`` are None unless a row has a flag of ``flag_mask`` (the ones the caller acts on).
        """
        tab = self._tab
        if tab is None:  # a platform whose C long is not 64-bit: the portable path
            return self._drive_chunks_portable(inputs)
        for port in self._given:  # the ports of the last call: no samples unless given again
            tab[5 * port] = 0
        given = []
        m = 0
        for name, ch in inputs.items():
            port = _PORT_INDEX.get(name)
            if port is None or ch is None:
                continue
            t = ch.t
            n = t.shape[0]
            if not n:
                continue
            if n > _COPY_MAX:  # a long window: its arrays are passed as they are, not copied
                self._big_input(port, ch)
            else:
                v = ch.values
                buf = self._in_bufs[port]
                if buf is None or buf[0].shape[0] < n or buf[1].shape[1] != v.shape[1]:
                    buf = self._in_buffer(port, n, ch)
                buf[0][:n] = t
                buf[1][:n] = v
                tab[5 * port] = n
            given.append(port)
            if port == _GYRO:
                m = n
        self._given = tuple(given)
        if not given:
            return None
        # the float outputs are blocks of one new buffer (t, attitude, innovation, gain, dt for m rows)
        buf = np.empty(27 * m)
        base = _addr(buf)
        out = self._outp
        out[0], out[1], out[2], out[3], out[5] = base, base + 8 * m, base + 64 * m, base + 112 * m, base + 208 * m
        if m > self._flag_cap:
            self._grow_flags(m)
        st = self._lib.fk_drive_window_call(self._call_addr)
        if self._big_refs:
            self._big_refs = []
        if st == _NOT_IN_ORDER:
            return NOT_IN_ORDER
        k = self._n_rows.value
        res: dict[str, Any] = {
            "t": buf[:k],
            "attitude": buf[m : m + 7 * k].reshape(k, 7),
            "innovation": buf[8 * m : 8 * m + 6 * k].reshape(k, 6),
            "gain": buf[14 * m : 14 * m + 12 * k].reshape(k, 12),
        }
        if self._flags_or.value & flag_mask:
            res["flags"], res["dt"] = self._oflags[:k].copy(), buf[26 * m : 26 * m + k]
        else:
            res["flags"] = res["dt"] = None
        counts = self._counts_np.tolist()
        # the nonzero counters by name, iterated in C (a comprehension over the twelve cost more than the rest)
        res["counts"] = dict(zip(compress(COUNT_NAMES, counts), filter(None, counts)))
        if st != 0:
            res["error"] = f"{self.estimator}: the step at t = {self._failed.value!r} s failed: {status_text(st)}"
        return res

    def _drive_chunks_portable(self, inputs: Mapping[str, Any]) -> dict[str, Any] | None:
        if not any(len(ch) for ch in inputs.values() if ch is not None):
            return None
        in_order = all(ch is None or len(ch) < 2 or bool((ch.t[1:] >= ch.t[:-1]).all()) for ch in inputs.values())
        return self.drive_chunks_ordered(inputs, None) if in_order else NOT_IN_ORDER

    def drive_chunks_ordered(self, inputs: Mapping[str, Any], order) -> dict[str, Any]:
        """:meth:`drive` over ``inputs`` in the event ``order`` (streams out of time order)."""
        for port, name in enumerate(PORTS):
            ch = inputs.get(name)
            if ch is None or not len(ch):
                self.set_stream(port, None, None)
            elif port in (1, 2):
                self.set_stream(port, ch.t, ch.values, ch.rtype.index("heading"), ch.rtype.index("valid"))
            else:
                self.set_stream(port, ch.t, ch.values)
        return self.drive(order)

    def _in_buffer(self, port: int, n: int, ch: Any) -> tuple[np.ndarray, np.ndarray]:
        cap = max(256, 2 * n)
        k = ch.values.shape[1]
        buf = (np.empty(cap), np.empty((cap, k)))
        self._in_bufs[port] = buf
        tab = self._tab
        tab[5 * port + 1], tab[5 * port + 2], tab[5 * port + 3] = buf[0].ctypes.data, buf[1].ctypes.data, k
        if port in (1, 2):  # the heading ports: which columns hold the heading and its valid flag
            self._cols[10 * port + 8], self._cols[10 * port + 9] = ch.rtype.index("heading"), ch.rtype.index("valid")
        return buf

    def _big_input(self, port: int, ch: Any) -> None:
        t = np.ascontiguousarray(ch.t)
        v = np.ascontiguousarray(ch.values)
        self._big_refs += [t, v]
        tab = self._tab
        tab[5 * port], tab[5 * port + 1], tab[5 * port + 2], tab[5 * port + 3] = (
            t.shape[0],
            t.ctypes.data,
            v.ctypes.data,
            v.shape[1],
        )
        self._in_bufs[port] = None  # the table row no longer points at the owned buffer
        if port in (1, 2):
            self._cols[10 * port + 8], self._cols[10 * port + 9] = ch.rtype.index("heading"), ch.rtype.index("valid")

    def _grow_flags(self, m: int) -> None:
        """The flags output: a buffer this driver owns (copied out only when a row is flagged)."""
        cap = max(256, 2 * m) if m <= _COPY_MAX else m
        self._oflags = np.empty(cap, dtype=np.intc)
        self._flag_cap = cap
        self._outp[4] = self._oflags.ctypes.data

    def drive(self, order: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
        """Run the driver over the streams set by :meth:`set_stream` (then cleared).

        ``order``: the event order ``(port, row)`` as :func:`fusionkit.records.merge_order` gives it
        with ports indexed as :data:`PORTS`, or None when every stream is sorted in time (the C core
        merges them, in the same order). Returns ``t``, ``attitude`` (k, 7), ``innovation`` (k, 6),
        ``gain`` (k, 12), ``flags`` (k,), ``dt`` (k,) and ``counts`` {counter name: increment}.
        """
        m = int(self._streams[4].n)
        # the float outputs are contiguous blocks of one buffer: one allocation and one address per call
        buf = np.empty(27 * m)
        flags = np.empty(m, dtype=np.intc)
        o = self._out
        base = buf.ctypes.data
        o.t, o.attitude, o.innovation, o.gain, o.dt = (
            base,
            base + 8 * m,
            base + 64 * m,
            base + 112 * m,
            base + 208 * m,
        )
        o.flags = flags.ctypes.data
        counts = self._counts_np
        counts.fill(0)
        if order is None:
            st = self._lib.fk_drive(*self._fixed, 0, None, None, *self._tail)
        else:
            ev_port = np.ascontiguousarray(order[0], dtype=np.intc)
            ev_row = np.ascontiguousarray(order[1], dtype=np.int_)
            st = self._lib.fk_drive(*self._fixed, ev_port.shape[0], _addr(ev_port), _addr(ev_row), *self._tail)
        self._refs = []
        ctypes.memset(self._streams, 0, self._streams_size)  # no stale pointers
        k = self._n_rows.value
        res: dict[str, Any] = {
            "t": buf[:k],
            "attitude": buf[m : m + 7 * k].reshape(k, 7),
            "innovation": buf[8 * m : 8 * m + 6 * k].reshape(k, 6),
            "gain": buf[14 * m : 14 * m + 12 * k].reshape(k, 12),
            "flags": flags[:k],
            "dt": buf[26 * m : 26 * m + k],
        }
        res["counts"] = {COUNT_NAMES[i]: int(counts[i]) for i in np.flatnonzero(counts)} if counts.any() else {}
        if st != 0:
            res["error"] = f"{self.estimator}: the step at t = {self._failed.value!r} s failed: {status_text(st)}"
        return res

    def run_arrays(
        self,
        t: Any,
        gyro: Any,
        accel: Any,
        heading: Any = None,
        heading_valid: Any = None,
        bias: Any = None,
        aid: str = "gps",
    ) -> dict[str, Any]:
        """Continue the driver over samples taken together at times ``t`` (s, (n,), increasing): gyro (n, 3)
        rad/s, accel (n, 3) m/s^2, heading (n,) rad with heading_valid (n,) (1 valid, 0 not) on the port
        ``aid`` ("gps" or "mag"), or neither; bias (3,) or (n, 3) rad/s, or None. At equal times the
        driver takes accel, heading, bias, then gyro (``PORTS``), as in a pipeline. Returns
        :meth:`drive`'s dict; a failing step raises :class:`CCoreError`."""
        t = np.ascontiguousarray(np.asarray(t, dtype=np.float64).reshape(-1))
        n = t.shape[0]

        def rows(name: str, a: Any, k: int) -> np.ndarray:
            arr = np.asarray(a, dtype=np.float64)
            if arr.shape not in ((n, k), (k,)):
                raise ValueError(f"{name} must have shape ({n}, {k}) (or ({k},) for every sample), got {arr.shape}")
            return np.ascontiguousarray(np.broadcast_to(arr, (n, k)))

        if aid not in ("gps", "mag"):
            raise ValueError(f"aid must be 'gps' or 'mag', got {aid!r}")
        if (heading is None) != (heading_valid is None):
            raise ValueError("give heading and heading_valid together, or neither")
        self.set_stream(0, t, rows("accel", accel, 3))
        if heading is not None:
            hd = np.column_stack(
                [
                    np.broadcast_to(np.asarray(heading, float), (n,)),
                    np.broadcast_to(np.asarray(heading_valid, float), (n,)),
                ]
            )
            self.set_stream(1 if aid == "gps" else 2, t, hd, 0, 1)
        if bias is not None:
            self.set_stream(3, t, rows("bias", bias, 3))
        self.set_stream(4, t, rows("gyro", gyro, 3))
        out = self.drive()
        if "error" in out:
            raise CCoreError(out["error"])
        return out


__all__ = ["COUNT_NAMES", "CCoreError", "CoreDriver", "CoreFilter", "ESTIMATORS", "PORTS", "make_params"]
