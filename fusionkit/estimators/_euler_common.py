"""Shared machinery of the Euler-angle estimators (``bplpo`` and ``ekf``): inputs, heading-aid selection,
initialisation, outputs, and the small pieces of the per-step algorithm both filters use.

Reference: docs/bplpo-math.md, sections 1 and 5; the model is :mod:`fusionkit.models.ahrs`.

Ports (identical for both estimators)
-------------------------------------
inputs:
  ``gyro`` ("gyro", required): measured body rate, rad/s, FRD. One filter step per sample.
  ``accel`` ("accel", required): specific force, m/s^2, FRD. Each step uses the latest valid sample at or
  before the gyro time, if it is not older than ``aid_timeout``.
  ``gps_heading`` ("heading", optional): GPS course as a heading aid, rad, with its ``valid`` flag.
  ``mag_heading`` ("heading", optional): calibrated magnetometer heading, rad.
  ``gyro_bias`` ("gyro_bias", optional): gyro bias estimate, rad/s (true rate = measured - bias); the
  latest sample at or before the gyro time is used; zero until the first one.
outputs (one row per gyro sample from the end of initialisation on, stamped at the gyro time):
  ``attitude`` ("attitude"): roll, pitch, heading (rad) and the quaternion.
  ``innovation`` ("euler_innovation"): ``nu0..nu3`` the residuals ``y - h(x)`` of the full measurement
  (``angles``: roll, pitch, heading in rad, ``nu3`` always NaN; ``vector``: f_x, f_y, f_z in m/s^2 and
  heading in rad), NaN where a row was absent; ``norm`` the Euclidean norm of the present residuals
  (mixed units in the ``vector`` model; NaN when none); ``aid`` the heading aid used at this step
  (0 none, 1 GPS, 2 magnetometer).
  ``gain`` ("euler_gain"): the continuous-time gain ``L`` (1/s; rows phi, theta, psi; columns the
  measurement rows), row-major ``g00..g23`` NaN-padded to 3 x 4 (absent rows and, for ``angles``,
  the 4th column). For the EKF it is the equivalent ``K / dt``, so that both filters read alike.

Heading-aid selection (paper Eq. 9)
-----------------------------------
At a gyro step at time ``t``: if a valid GPS heading arrived within ``aid_timeout`` (``t - t_gps <=
aid_timeout``), GPS is the selected aid; else, if a valid magnetometer heading did, the magnetometer is;
else there is none. Each aid sample is used once, at the first gyro step at or after its time, and only
if its source is the selected one at that step (a magnetometer sample that arrives while GPS is selected
is not used, as Eq. 9 says). When there is no heading sample at a step, the heading row is dropped and
the gain is computed for the reduced measurement. When no valid accelerometer sample is recent, the
accelerometer rows are dropped likewise.

Initialisation
--------------
``initial = "rest"``: roll and pitch from the mean specific force of the accelerometer samples with
``t <= t_first_accel + init_duration``; heading from the first valid heading aid (either source) seen by
then, else 0 with a warning. Initialisation completes at the first gyro sample with
``t >= t_first_accel + init_duration``. ``initial = "given"``: ``initial_attitude`` at the first gyro
sample. **Until initialisation completes the estimator outputs nothing** (no rows, so nothing can be
stamped before the current window); the completing gyro sample gets a row with the initial attitude, NaN
innovations and NaN gain (no step: there is no previous gyro time to give a dt), and aid samples that
arrived before it are discarded. Gyro samples before it are not integrated (the device is at rest).

Backends
--------
``backend = "numpy"`` runs the driver below in Python around the step functions of ``ekf.py`` and
``bplpo.py``, the readable reference. ``"c"`` runs the same driver, steps and outputs in the C99 core
(:class:`fusionkit.native.euler.CoreDriver`, ``core/src/observer.c``, whose driver ``fk_drive`` is also the
FMUs' step): one call per window, equal to the reference within 1e-9 rad (tests/estimators/test_backends.py)
and independent of the window length (the C state carries over). ``"auto"`` (default) takes ``"c"`` when
the C library is available and the params are within its compile-time limits (sliding ``n_blocks`` <= 8,
``m_orders`` <= 4), else ``"numpy"`` with one one-line warning.

Bad inputs (counted with ``ctx.count``)
---------------------------------------
``gyro.nan``: a non-finite gyro sample: the step is skipped, the row repeats the previous attitude.
``gyro.non_increasing``: a gyro time not after the previous one: dropped, no row.
``gyro.gap``: a step longer than ``max_dt``: the filter uses ``dt = max_dt`` (the one rate sample says
nothing about the gap) and warns.
``accel.nan``, ``gps_heading.nan``, ``mag_heading.nan``, ``gyro_bias.nan``: non-finite samples, ignored.
``gps_heading.invalid``, ``mag_heading.invalid``: samples flagged ``valid = 0``, ignored.
``pitch_guard``: steps where ``|cos theta|`` was clamped (warned once); ``covariance_ceiling``: steps
where a covariance diagonal exceeded ``SIGMA_MAX`` and the matrix was scaled back (see
:func:`covariance_ceiling`). ``gain_refreshes``: steps where the gain was recomputed (every step for the
EKF).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from ..math.rotations import euler_to_quat
from ..models import ahrs
from ..native import euler as native_euler
from .. import native
from ..node import Estimator, NodeContext, Param, Port, default_params
from ..records import ATTITUDE, Chunk, diagnostics_type, merge_order
from ..units import STANDARD_GRAVITY

AID_NONE, AID_GPS, AID_MAG = 0, 1, 2

SIGMA_MAX = 10.0
"""Ceiling of a covariance diagonal entry, rad^2 (a 3.2 rad 1-sigma: nothing is known beyond it). Keeps
the covariance finite where the Euler model is singular or a state is unobservable for long."""

INNOVATION = diagnostics_type(
    "euler_innovation",
    ("nu0", "nu1", "nu2", "nu3", "norm", "aid"),
    doc="Innovations y - h(x) of an Euler-angle estimator, NaN where a row was absent (angles model: roll, "
    "pitch, heading in rad; vector model: specific force x, y, z in m/s^2 and heading in rad); norm of "
    "the present ones; aid: 0 none, 1 GPS, 2 magnetometer.",
)
GAIN = diagnostics_type(
    "euler_gain",
    tuple(f"g{i}{j}" for i in range(3) for j in range(4)),
    doc="Continuous-time observer gain L (1/s; rows roll, pitch, heading; columns the measurement rows), "
    "row-major, NaN-padded to 3 x 4. For a discrete filter: K / dt.",
)

# at equal times the aids and the accelerometer come before the gyro: a step uses the samples "at or
# before" its time
PRIORITY = ("accel", "gps_heading", "mag_heading", "gyro_bias", "gyro")


# ----------------------------------------------------------------------------------------------
# the per-step pieces (pure functions)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FilterConfig:
    """What a filter step needs besides its state and inputs (canonical units).

    model: "angles" or "vector". q: (3,) gyro noise, rad^2/s^2, entering through ``B(x)``.
    r: (e_full,) measurement noise of every row of the full measurement (continuous-time intensity).
    gravity: m/s^2. cos_min: pitch guard. sigma_max: covariance ceiling, rad^2.
    """

    model: str
    q: np.ndarray
    r: np.ndarray
    gravity: float = STANDARD_GRAVITY
    cos_min: float = ahrs.COS_PITCH_MIN
    sigma_max: float = SIGMA_MAX


@dataclass(frozen=True)
class StepInput:
    """One step's inputs.

    dt: s (> 0). omega_measured, bias: (3,) rad/s, body FRD. y: (e_full,) full measurement
    (:func:`fusionkit.models.ahrs.measurement_vector`), NaN in absent rows. rows: the present rows,
    increasing.
    """

    dt: float
    omega_measured: np.ndarray
    bias: np.ndarray
    y: np.ndarray
    rows: tuple[int, ...]


@dataclass(frozen=True)
class StepInfo:
    """What a step reports besides its new state: ``nu`` (e_full,) NaN-padded innovation, the flags."""

    nu: np.ndarray
    pitch_guard: bool
    ceiling: bool
    refreshed: bool = False


def pitch_guard_message(node: str, pitch_after: float, cos_min: float) -> str:
    """The once-per-run warning of the pitch guard.

    The guard acts on the pitch *before* a step (``|cos(pitch)| < cos_min``, i.e. ``|pitch|`` above
    ``acos(cos_min)``); the state the driver can report is the one *after* the step, which the aid's
    correction may already have moved back below that limit. So the message states the limit the
    guard used and calls the reported pitch what it is, instead of claiming that it exceeds the limit.
    """
    limit = math.degrees(math.acos(cos_min))
    return (
        f"{node}: the pitch came within {90.0 - limit:.2f} deg of +-90 deg (|pitch| > {limit:.2f} deg, "
        f"|cos(pitch)| < {cos_min:g}), where the Euler model is singular; |cos(pitch)| was clamped to "
        f"{cos_min:g} in that step (|pitch| after the step: {math.degrees(abs(pitch_after)):.2f} deg; "
        "warned once; counted as pitch_guard)"
    )


def reduced_measurement(cfg: FilterConfig, x: np.ndarray, inp: StepInput):
    """``(nu, H, R, nu_full)`` for the present rows at attitude ``x``.

    nu (e,), H (e, 3), R (e,) the diagonal of R for those rows, nu_full (e_full,) NaN-padded.
    """
    e_full = ahrs.measurement_size(cfg.model)
    nu_full = np.full(e_full, np.nan)
    rows = list(inp.rows)
    if not rows:
        return np.empty(0), np.empty((0, 3)), np.empty(0), nu_full
    hx = ahrs.measurement_model(cfg.model, x, cfg.gravity)
    nu_all = ahrs.innovation(cfg.model, inp.y, hx)
    H = ahrs.measurement_jacobian(cfg.model, x, cfg.gravity)[rows]
    nu = nu_all[rows]
    nu_full[rows] = nu
    return nu, H, cfg.r[rows], nu_full


def pad_gain(L: np.ndarray, rows: tuple[int, ...]) -> np.ndarray:
    """The (3, 4) NaN-padded gain with the columns of ``L`` (3, e) placed at ``rows``."""
    out = np.full((3, 4), np.nan)
    if rows:
        out[:, list(rows)] = L
    return out


def covariance_ceiling(P: np.ndarray, sigma_max: float) -> tuple[np.ndarray, bool]:
    """``(P', engaged)``: ``P' = D P D`` with ``D = diag(min(1, sqrt(sigma_max / P_ii)))``.

    Congruence with a positive diagonal keeps ``P'`` symmetric positive semi-definite and its
    correlations, and caps every variance at ``sigma_max`` (rad^2).
    """
    d = np.diag(P)
    if not np.any(d > sigma_max):
        return P, False
    s = np.minimum(1.0, np.sqrt(sigma_max / np.maximum(d, sigma_max)))
    return P * s[:, None] * s[None, :], True


def symmetrize(P: np.ndarray) -> np.ndarray:
    """``(P + P^T) / 2``: removes round-off asymmetry of a covariance."""
    return 0.5 * (P + P.T)


# ----------------------------------------------------------------------------------------------
# params shared by both estimators
# ----------------------------------------------------------------------------------------------

R_VECTOR_DEFAULT = (86.55, 86.55, 86.55, 0.5)
BACKENDS = ("auto", "numpy", "c")

COMMON_PARAMS: tuple[Param, ...] = (
    Param(
        "model",
        "str",
        "angles",
        choices=ahrs.MODELS,
        doc="measurement model: 'angles' (roll and pitch from the accelerometer, heading; 3 rows, the "
        "paper's R) or 'vector' (specific force and heading; 4 rows)",
    ),
    Param(
        "q",
        "floats",
        [1.1e-3, 1.1e-3, 1.6e-1],
        unit="rad^2/s^2",
        minimum=0.0,
        length=3,
        doc="gyro (process) noise per body axis, entering the kinematics through its input matrix B(x) "
        "(Gw = B, Qw = diag(q)); the paper's Q",
    ),
    Param(
        "r_angles",
        "floats",
        [0.9, 0.9, 0.5],
        unit="rad^2",
        minimum=1e-12,
        length=3,
        doc="measurement noise of the angles model (roll, pitch, heading); the paper's R",
    ),
    Param(
        "r_vector",
        "floats",
        list(R_VECTOR_DEFAULT),
        unit="",
        minimum=1e-12,
        length=4,
        doc="measurement noise of the vector model: specific force x, y, z in (m/s^2)^2, heading in rad^2 "
        "(mixed units, hence no unit). Defaults: a tilt error d changes f_x or f_y by g d, so "
        "g^2 * 0.9 = 86.55 (m/s^2)^2 weighs tilt as the paper's angles R = 0.9 rad^2 does near level "
        "(f_z, second order in tilt, gets the same); heading 0.5 rad^2 as the paper",
    ),
    Param(
        "gravity",
        "float",
        STANDARD_GRAVITY,
        unit="m/s^2",
        minimum=1.0,
        maximum=20.0,
        doc="gravity magnitude of the vector model",
    ),
    Param(
        "initial",
        "str",
        "rest",
        choices=("rest", "given"),
        doc="'rest': roll and pitch from the mean accelerometer over init_duration, heading from the "
        "first heading aid; 'given': initial_attitude",
    ),
    Param(
        "initial_attitude",
        "floats",
        [0.0, 0.0, 0.0],
        unit="rad",
        length=3,
        doc="roll, pitch, heading at the first gyro sample when initial = 'given'",
    ),
    Param(
        "init_duration",
        "float",
        1.0,
        unit="s",
        minimum=0.0,
        maximum=600.0,
        doc="length of the rest window for initial = 'rest'; nothing is output until it has passed",
    ),
    Param(
        "sigma0",
        "floats",
        [1e-2, 1e-2, 2.5e-1],
        unit="rad^2",
        minimum=0.0,
        length=3,
        doc="initial error covariance (diagonal) of roll, pitch, heading; in bplpo sliding mode the fixed "
        "covariance at the start of every horizon",
    ),
    Param(
        "aid_timeout",
        "float",
        1.5,
        unit="s",
        minimum=0.0,
        doc="a heading aid (or accelerometer sample) older than this is no longer 'recent' (paper Eq. 9)",
    ),
    Param(
        "max_dt",
        "float",
        0.5,
        unit="s",
        minimum=1e-6,
        doc="longest step the filter takes; a longer gyro interval is counted as a gap and clipped",
    ),
    Param(
        "backend",
        "str",
        "auto",
        choices=BACKENDS,
        doc="'numpy': the Python reference; 'c': the loop over a window's samples in the C core (same "
        "results to 1e-9 rad, far faster); 'auto': 'c' when the C library is available, else 'numpy' "
        "with one warning",
    ),
)


# ----------------------------------------------------------------------------------------------
# the driver
# ----------------------------------------------------------------------------------------------


@dataclass
class FilterState:
    """State carried between steps.

    x: (3,) roll, pitch, heading, rad. sigma: (3, 3) error covariance, rad^2 (the EKF's P, the recursive
    BPLPO's Sigma_k; in sliding mode the Sigma at the end of the last gain's horizon, for diagnostics).
    gain: (3, e) the gain last used (1/s); gain_rows: its measurement rows (None before the first).
    gain_x: attitude at the last gain refresh; since_refresh_t (s) and since_refresh_steps: time and steps
    since then (BPLPO only).
    """

    x: np.ndarray
    sigma: np.ndarray
    gain: np.ndarray = field(default_factory=lambda: np.zeros((3, 0)))
    gain_rows: tuple[int, ...] | None = None
    gain_x: np.ndarray = field(default_factory=lambda: np.zeros(3))
    since_refresh_t: float = 0.0
    since_refresh_steps: int = 0


@dataclass
class _Inputs:
    """The driver's view of the input streams between steps."""

    t_prev: float | None = None  # last processed gyro time, s
    accel: np.ndarray | None = None  # latest valid specific force, m/s^2
    accel_t: float = -math.inf
    bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    pending: dict[str, float] = field(default_factory=dict)  # port -> unused heading sample, rad
    last_valid_t: dict[str, float] = field(default_factory=dict)  # port -> time of last valid sample, s
    # initialisation
    initialised: bool = False
    first_accel_t: float | None = None
    accel_sum: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_n: int = 0
    first_heading: float | None = None
    guard_warned: bool = False


_NOT_IN_ORDER = native_euler.NOT_IN_ORDER
# the C row flags that _warn_c turns into warnings: the pitch guard's only until it has warned once
_MASK = native_euler.ROW_GAP | native_euler.ROW_INIT_NO_HEADING | native_euler.FLAG_PITCH_GUARD
_MASK_GUARDED = native_euler.ROW_GAP | native_euler.ROW_INIT_NO_HEADING
_of_arrays = Chunk.of_arrays


class EulerEstimator(Estimator):
    """Base of the ``bplpo`` and ``ekf`` plugins: the input handling around a pure step function.

    Subclasses define :meth:`_make_step` returning ``step(state, inp) -> (state, StepInfo)``, and
    :meth:`_gain_of` for the gain output.
    """

    inputs = (
        Port("gyro", ("gyro",), True, "measured body rate, rad/s, FRD; one filter step per sample"),
        Port("accel", ("accel",), True, "specific force, m/s^2, FRD"),
        Port("gps_heading", ("heading",), False, "GPS course as heading aid (valid flag honoured)"),
        Port("mag_heading", ("heading",), False, "calibrated magnetometer heading"),
        Port("gyro_bias", ("gyro_bias",), False, "gyro bias estimate; true rate = measured - bias"),
    )
    outputs = (
        Port("attitude", ("attitude",), True, "roll, pitch, heading and quaternion at each gyro time"),
        Port("innovation", (INNOVATION.name,), True, "residuals y - h(x), their norm, the aid used"),
        Port("gain", (GAIN.name,), True, "the gain matrix, row-major, NaN-padded to 3 x 4"),
    )
    record_types = (INNOVATION, GAIN)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        p = self.p
        for param in self.params:
            if param.name not in p:
                raise KeyError(
                    f"{ctx.name}: parameter {param.name!r} is missing (the runtime fills defaults; "
                    f"when constructing {type(self).__name__} directly, pass every parameter)"
                )
            if param.choices is not None and p[param.name] not in param.choices:
                raise ValueError(
                    f"{ctx.name}: parameter {param.name!r} = {p[param.name]!r} is not one of "
                    f"{', '.join(map(repr, param.choices))}"
                )
        model = p["model"]
        r = p["r_angles"] if model == "angles" else p["r_vector"]
        self.cfg = FilterConfig(
            model=model, q=np.asarray(p["q"], float), r=np.asarray(r, float), gravity=float(p["gravity"])
        )
        self.sigma0 = np.diag(np.asarray(p["sigma0"], float))
        self.e_full = ahrs.measurement_size(model)
        self.accel_rows = (0, 1) if model == "angles" else (0, 1, 2)
        self.heading_row = ahrs.heading_row(model)
        self._in = _Inputs()
        self._core = None
        self._c_state_stale = False
        self.state = None
        self._step: Callable[[FilterState, StepInput], tuple[FilterState, StepInfo]] = self._make_step()
        self.backend, self._core = self._resolve_backend(p.get("backend", "numpy"))

    def _resolve_backend(self, backend: str):
        """``("numpy", None)`` or ``("c", CoreDriver)`` for the ``backend`` param (module docstring)."""
        if backend == "numpy":
            return "numpy", None
        if self.name not in native_euler.ESTIMATORS:
            if backend == "c":
                raise ValueError(f"{self.ctx.name}: backend 'c' exists for {', '.join(native_euler.ESTIMATORS)} only")
            return "numpy", None
        if not native.use_core(backend, self.ctx.name):
            return "numpy", None
        try:
            return "c", native_euler.CoreDriver(
                self.name, self.p, cos_min=self.cfg.cos_min, sigma_max=self.cfg.sigma_max
            )
        except ValueError as exc:  # params beyond the C core's compile-time limits
            if backend == "c":
                raise ValueError(f"{self.ctx.name}: backend 'c': {exc}") from None
            self.ctx.warn(f"{self.ctx.name}: backend 'auto' uses numpy: the C core refuses these params ({exc})")
            return "numpy", None

    @property
    def state(self) -> FilterState | None:
        """The filter state (None before initialisation); with backend c, read from the C core."""
        if self._core is not None and self._c_state_stale:
            self._c_state_stale = False
            self._state = FilterState(**self._core.filter_state()) if self._core.initialised else None
        return self._state

    @state.setter
    def state(self, value: FilterState | None) -> None:
        self._state = value

    # subclass interface ------------------------------------------------------------------------
    def _make_step(self) -> Callable[[FilterState, StepInput], tuple[FilterState, StepInfo]]:
        raise NotImplementedError

    def _initial_state(self, x0: np.ndarray) -> FilterState:
        return FilterState(x=ahrs.normalize_euler(x0), sigma=self.sigma0.copy(), gain_x=np.array(x0, float))

    # input events ------------------------------------------------------------------------------
    def _on_accel(self, t: float, v: np.ndarray) -> None:
        s = self._in
        if not np.all(np.isfinite(v)):
            self.ctx.count("accel.nan")
            return
        s.accel, s.accel_t = v.copy(), t
        if not s.initialised and self.p["initial"] == "rest":
            if s.first_accel_t is None:
                s.first_accel_t = t
            if t <= s.first_accel_t + self.p["init_duration"]:
                s.accel_sum = s.accel_sum + v
                s.accel_n += 1

    def _on_heading(self, port: str, t: float, heading: float, valid: float) -> None:
        s = self._in
        if math.isfinite(valid) and valid < 0.5:
            self.ctx.count(f"{port}.invalid")
            return
        if not (math.isfinite(heading) and math.isfinite(valid)):
            self.ctx.count(f"{port}.nan")
            return
        heading = ahrs.wrap_angle(heading)
        s.pending[port] = heading  # a newer sample before the next step supersedes the older one
        s.last_valid_t[port] = t
        if not s.initialised and s.first_heading is None:
            s.first_heading = heading

    def _on_bias(self, t: float, v: np.ndarray) -> None:
        if not np.all(np.isfinite(v[:3])):
            self.ctx.count("gyro_bias.nan")
            return
        self._in.bias = v[:3].copy()

    def _select_aid(self, t: float) -> tuple[int, float]:
        """Paper Eq. 9: (aid code, heading) for the step at ``t``; pending samples are used or dropped."""
        s = self._in
        timeout = self.p["aid_timeout"]
        gps_t = s.last_valid_t.get("gps_heading")
        mag_t = s.last_valid_t.get("mag_heading")
        gps_sample = s.pending.pop("gps_heading", None)
        mag_sample = s.pending.pop("mag_heading", None)
        if gps_t is not None and t - gps_t <= timeout:
            return (AID_GPS, gps_sample) if gps_sample is not None else (AID_NONE, math.nan)
        if mag_t is not None and t - mag_t <= timeout:
            return (AID_MAG, mag_sample) if mag_sample is not None else (AID_NONE, math.nan)
        return AID_NONE, math.nan

    def _try_initialise(self, t: float) -> bool:
        s = self._in
        if self.p["initial"] == "given":
            x0 = np.asarray(self.p["initial_attitude"], float)
        else:
            if s.first_accel_t is None or s.accel_n == 0 or t < s.first_accel_t + self.p["init_duration"]:
                return False
            roll, pitch = ahrs.accel_roll_pitch(s.accel_sum / s.accel_n)
            if s.first_heading is None:
                self._warn_no_heading(t)
                heading = 0.0
            else:
                heading = s.first_heading
            x0 = np.array([roll, pitch, heading])
        self.state = self._initial_state(x0)
        s.initialised = True
        s.t_prev = t
        s.pending.clear()
        return True

    # the gyro step -----------------------------------------------------------------------------
    def _on_gyro(self, t: float, w: np.ndarray, rows_out: list) -> None:
        s = self._in
        if not s.initialised:
            if not np.all(np.isfinite(w)):
                self.ctx.count("gyro.nan")
                return
            if self._try_initialise(t):
                rows_out.append((t, self.state.x, np.full(4, np.nan), AID_NONE, np.full((3, 4), np.nan)))
            return
        if t <= s.t_prev:
            self.ctx.count("gyro.non_increasing")
            return
        if not np.all(np.isfinite(w)):
            self.ctx.count("gyro.nan")
            rows_out.append((t, self.state.x, np.full(4, np.nan), AID_NONE, self._gain_out()))
            return
        dt = t - s.t_prev
        s.t_prev = t
        if dt > self.p["max_dt"]:
            self.ctx.count("gyro.gap")
            self._warn_gap(t, dt)
            dt = self.p["max_dt"]
        aid, heading = self._select_aid(t)
        accel_ok = s.accel is not None and t - s.accel_t <= self.p["aid_timeout"]
        f = s.accel if accel_ok else np.full(3, np.nan)
        y = ahrs.measurement_vector(self.cfg.model, f, heading)
        rows = (self.accel_rows if accel_ok else ()) + ((self.heading_row,) if aid != AID_NONE else ())
        inp = StepInput(dt=dt, omega_measured=w.copy(), bias=s.bias.copy(), y=y, rows=rows)
        self.state, info = self._step(self.state, inp)
        if info.pitch_guard:
            self.ctx.count("pitch_guard")
            self._warn_pitch_guard(t, float(self.state.x[1]))
        if info.ceiling:
            self.ctx.count("covariance_ceiling")
        if info.refreshed:
            self.ctx.count("gain_refreshes")
        nu = np.full(4, np.nan)
        nu[: self.e_full] = info.nu
        rows_out.append((t, self.state.x, nu, aid, self._gain_out()))

    def _gain_out(self) -> np.ndarray:
        st = self.state
        if st is None or st.gain_rows is None:
            return np.full((3, 4), np.nan)
        return pad_gain(st.gain, st.gain_rows)

    # the runtime interface ---------------------------------------------------------------------
    def process(self, inputs: Mapping[str, Chunk], t_end: float) -> dict[str, Chunk]:
        if self._core is not None:
            return self._process_c(inputs)
        ports, idx = merge_order(inputs, PRIORITY)
        rows_out: list = []
        chunks = [inputs.get(name) for name in PRIORITY]
        for pi, r in zip(ports.tolist(), idx.tolist()):
            ch = chunks[pi]
            t = float(ch.t[r])
            v = ch.values[r]
            name = PRIORITY[pi]
            if name == "gyro":
                self._on_gyro(t, v, rows_out)
            elif name == "accel":
                self._on_accel(t, v)
            elif name == "gyro_bias":
                self._on_bias(t, v)
            else:
                self._on_heading(name, t, float(v[ch.rtype.index("heading")]), float(v[ch.rtype.index("valid")]))
        return self._outputs(rows_out)

    def _process_c(self, inputs: Mapping[str, Chunk]) -> dict[str, Chunk]:
        """``backend = "c"``: the same driver in one C call per window (:class:`native_euler.CoreDriver`)."""
        mask = _MASK_GUARDED if self._in.guard_warned else _MASK
        core = self._core
        out = core.drive_chunks(inputs, mask)
        if out is _NOT_IN_ORDER:  # a stream out of time order: merge_order's order, as numpy's
            out = core.drive_chunks_ordered(inputs, merge_order(inputs, PRIORITY))
        if out is None:
            return {}
        counts = out["counts"]
        if counts:
            counters = self.ctx.counters  # NodeContext.count's sum, without a call per counter
            for name, n in counts.items():
                counters[name] = counters.get(name, 0) + n
        flags = out["flags"]
        if flags is not None and len(flags) and (flags & mask).any():
            self._warn_c(out)
        self._c_state_stale = True  # self.state is rebuilt from the C state when read
        if "error" in out:
            raise FloatingPointError(f"{self.ctx.name}: {out['error']}")
        t = out["t"]
        if not t.shape[0]:
            return {}
        # the C driver steps only at a gyro time after the previous one: its rows are in time order
        return {
            "attitude": _of_arrays(ATTITUDE, t, out["attitude"], True),
            "innovation": _of_arrays(INNOVATION, t, out["innovation"], True),
            "gain": _of_arrays(GAIN, t, out["gain"], True),
        }

    def _warn_c(self, out: Mapping[str, Any]) -> None:
        """The numpy driver's warnings, from the C driver's row flags, in the same order."""
        from ..native.euler import FLAG_PITCH_GUARD, ROW_GAP, ROW_INIT_NO_HEADING

        flags = out["flags"]
        s = self._in
        mask = ROW_GAP | ROW_INIT_NO_HEADING | (0 if s.guard_warned else FLAG_PITCH_GUARD)
        hits = np.flatnonzero(flags & mask) if len(flags) else np.empty(0, dtype=np.intp)
        for k in hits.tolist():
            f, t = int(flags[k]), float(out["t"][k])
            if f & ROW_INIT_NO_HEADING:
                self._warn_no_heading(t)
            if f & ROW_GAP:
                self._warn_gap(t, float(out["dt"][k]))
            if f & FLAG_PITCH_GUARD:
                self._warn_pitch_guard(t, float(out["attitude"][k, 1]))

    # the warnings of both backends (the C driver reports them as row flags) ---------------------
    def _warn_no_heading(self, t: float) -> None:
        self.ctx.warn(
            f"{self.ctx.name}: no heading aid during the {self.p['init_duration']:g} s "
            "initialisation; the heading starts at 0",
            t,
        )

    def _warn_gap(self, t: float, dt: float) -> None:
        self.ctx.warn(
            f"{self.ctx.name}: gyro interval of {dt:.3f} s exceeds max_dt = "
            f"{self.p['max_dt']:g} s; the step uses max_dt",
            t,
        )

    def _warn_pitch_guard(self, t: float, pitch: float) -> None:
        if self._in.guard_warned:
            return
        self._in.guard_warned = True
        self.ctx.warn(pitch_guard_message(self.ctx.name, pitch, self.cfg.cos_min), t)

    def _outputs(self, rows_out: list) -> dict[str, Chunk]:
        if not rows_out:
            return {}
        t = np.array([r[0] for r in rows_out])
        x = np.array([r[1] for r in rows_out])
        nu = np.array([r[2] for r in rows_out])
        aid = np.array([float(r[3]) for r in rows_out])
        gains = np.array([r[4].reshape(-1) for r in rows_out])
        with np.errstate(invalid="ignore"):
            present = np.isfinite(nu)
            norm = np.sqrt(np.sum(np.where(present, nu, 0.0) ** 2, axis=1))
            norm[~present.any(axis=1)] = np.nan
        q = euler_to_quat(x[:, 0], x[:, 1], x[:, 2])
        return {
            "attitude": Chunk(ATTITUDE, t, np.column_stack([x, q])),
            "innovation": Chunk(INNOVATION, t, np.column_stack([nu, norm, aid])),
            "gain": Chunk(GAIN, t, gains),
        }


__all__ = [
    "AID_GPS",
    "AID_MAG",
    "AID_NONE",
    "BACKENDS",
    "COMMON_PARAMS",
    "EulerEstimator",
    "FilterConfig",
    "FilterState",
    "GAIN",
    "INNOVATION",
    "SIGMA_MAX",
    "StepInfo",
    "StepInput",
    "covariance_ceiling",
    "default_params",
    "pad_gain",
    "reduced_measurement",
    "symmetrize",
]
