"""Machinery shared by the quaternion estimators (``mekf`` and ``bplpo_quaternion``).

Both estimate the attitude ``q`` (body FRD -> NED) and the gyro bias ``b`` (rad/s) on the multiplicative
error-state model of :mod:`fusionkit.models.quaternion`; they differ only in how a correction gain is
obtained (discrete Kalman update, or the dual hybrid-function construction). Everything else lives here:

* the event loop over the ``gyro``, ``accel`` and optional ``mag`` ports in time order
  (:func:`fusionkit.records.merge_order`), one output record per gyro sample, so that results do not
  depend on the window length;
* rest detection (:class:`RestDetector`): gyro and accelerometer within thresholds of their low-pass
  values for ``rest_min_time``; at rest each gyro sample becomes a measurement of the bias
  (``omega_measured = b + n``, noise density ``rest_gyro_noise``), a far stronger bias update than the
  one the filter gets in motion through the accelerometer and magnetometer;
* dynamic acceleration: the tilt is measured on the specific force low-passed (time constant
  ``accel_filter_time``) in a gyro-stabilised frame, as VQF does: the filter state is kept in body axes
  and turned with the gyro at every sample, so gravity stays put and the dynamic accelerations of a body
  that moves back and forth average out; the direction noise density (:func:`accel_noise_density`) grows
  with the magnitude error ``| |f_lp| - g |`` of what is left, because a dynamic acceleration ``a`` tilts
  the direction by up to ``|a| / g``; while ``| |f_lp| - g |`` exceeds ``accel_gate`` (a sustained
  acceleration: a vehicle speeding up, a long swing) the tilt is not updated (flag ``accel_gated``);
* magnetic disturbances (:class:`MagDisturbanceDetector`): field norm and dip compared with their
  learnt values; a disturbed sample is rejected (flag ``mag_rejected``); a new field that stays
  consistent for ``mag_new_field_time`` while the body turns is accepted, and after
  ``mag_max_rejection_time`` of rejection the current field is accepted whatever it is;
* 6D mode: without a magnetometer (port not connected, no sample for ``mag_timeout``, or rejected), the
  heading is propagated by the gyro alone and ``mag_available`` is 0 in the status record.

Status: per gyro sample in the ``status`` output record; events counted with ``ctx.count`` under the
names the Euler estimators and the sources use (``<port>.<event>``): ``gyro.nan``, ``accel.nan``,
``mag.nan`` (non-finite samples, ignored), ``gyro.out_of_order`` (a gyro time before the previous one:
dropped), ``accel.zero`` (a zero specific force: ignored), ``accel.gated`` (tilt not updated),
``mag.degenerate`` (a field along NED down: no heading), ``mag.rejected`` (a disturbed sample).

The magnetometer enters as a heading-only measurement and the accelerometer as a tilt-only one: the
attitude part of each correction is projected (about NED down for the magnetometer, perpendicular to it
for the accelerometer, :func:`project_correction`), so magnetic errors never reach roll and pitch and
dynamic accelerations never reach the heading, even through the filter's correlations.

Backends: ``backend = "numpy"`` runs the event loop below, the readable reference. ``"c"`` runs the same
loop, detectors, updates and gains in the C99 core (:class:`fusionkit.native.quaternion.QuaternionCore`,
``core/src/quaternion.c``, which mirrors this module function by function): one call per window,
equal to the reference within 1e-9 rad in attitude and 1e-12 rad/s in bias with identical flags and
counters (tests/estimators/test_quaternion_c.py), and independent of the window length. ``"auto"``
(default) takes ``"c"`` when the library is available, else ``"numpy"`` with one warning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..math.rotations import quat_to_euler
from ..models import quaternion as qm
from ..native import quaternion as native_quaternion
from ..node import Estimator, NodeContext, Param, Port, default_params  # noqa: F401 (re-exported)
from ..records import ATTITUDE, GYRO_BIAS, Chunk, diagnostics_type, merge_order
from ..units import STANDARD_GRAVITY

STATUS = diagnostics_type(
    "quaternion_status",
    ("rest", "accel_gated", "mag_rejected", "mag_available", "innovation_norm", "mag_innovation",
     "heading_sigma"),
    doc="Quaternion estimator status per gyro sample: rest (1 at rest), accel_gated (1 when the last "
        "accelerometer sample was not used: strong dynamic acceleration), mag_rejected (1 while the "
        "magnetometer is rejected as disturbed), mag_available (0 in 6D mode: heading from the gyro alone, "
        "drifting), innovation_norm (rad, angle between measured and predicted gravity direction at the "
        "last accelerometer sample), mag_innovation (rad, last heading innovation), heading_sigma (rad, "
        "1-sigma heading uncertainty about NED down).",
)

_DEG = math.pi / 180.0
BACKENDS = ("auto", "numpy", "c")

COMMON_PARAMS: tuple[Param, ...] = (
    Param("gravity", "float", STANDARD_GRAVITY, "m/s^2", 9.0, 10.5, doc="local gravity magnitude"),
    Param("gyro_noise", "float", 0.015, "rad/s/sqrt(Hz)", 1e-6, 1.0,
          doc="gyro rate noise density used in motion: white sensor noise plus the unmodelled scale-factor, "
              "misalignment and g-sensitivity errors that dominate at high rates (a 0.3 % scale error at "
              "10 rad/s is 0.03 rad/s); it sets how fast the aiding sensors pull the attitude: with "
              "accel_noise a tilt time constant of (accel_noise/g)/gyro_noise = 3.4 s"),
    Param("gyro_bias_noise", "float", 1e-4, "rad/s/sqrt(Hz)", 0.0, 1.0,
          doc="bias random-walk density, (rad/s)/sqrt(s): a MEMS bias wanders by about 0.1 deg/s in a minute"),
    Param("gyro_bias_sigma0", "float", 0.5 * _DEG, "rad/s", 0.0, 1.0, doc="initial 1-sigma bias uncertainty"),
    Param("accel_noise", "float", 0.5, "m/s^2/sqrt(Hz)", 1e-4, 100.0,
          doc="specific-force noise density seen by the tilt: sensor noise plus the usual small dynamic "
              "accelerations of a handheld or vehicle body (about 1 m/s^2 with a 0.2 s correlation time)"),
    Param("accel_filter_time", "float", 2.0, "s", 0.0, 100.0,
          doc="time constant of the low-pass applied to the specific force in a gyro-stabilised frame "
              "before the tilt update (VQF's idea): the dynamic accelerations of a body that moves back and "
              "forth average out, gravity does not; 0: raw samples"),
    Param("accel_dynamic_time", "float", 0.2, "s", 0.0, 10.0,
          doc="correlation time of dynamic acceleration: a magnitude error e = | |f| - g | adds "
              "(e/g)^2 * accel_dynamic_time to the direction noise density squared"),
    Param("accel_gate", "float", 1.5, "m/s^2", 0.0, 100.0,
          doc="no tilt update while the low-passed specific force's magnitude differs from g by more than this"),
    Param("mag_noise", "float", 0.3, "", 1e-5, 10.0,
          doc="heading noise density of the magnetometer, rad*sqrt(s): sensor noise plus residual soft "
              "iron and the distortion of indoor fields (a few degrees, changing over a metre, so correlated "
              "over seconds while the body moves); with gyro_noise it sets a heading time constant of "
              "mag_noise / gyro_noise = 20 s, which averages such distortions while the gyro, "
              "its bias estimated, holds the heading"),
    Param("declination", "float", 0.0, "rad", -math.pi, math.pi,
          doc="declination of the reference field (heading of horizontal north of the field), rad"),
    Param("mag_norm_threshold", "float", 0.1, "", 0.0, 10.0,
          doc="relative field-norm deviation from the learnt norm that marks a disturbance"),
    Param("mag_dip_threshold", "float", 10.0 * _DEG, "rad", 0.0, math.pi,
          doc="dip-angle deviation from the learnt dip that marks a disturbance"),
    Param("mag_ref_time", "float", 20.0, "s", 0.0, 1e6,
          doc="time constant with which the reference norm and dip follow undisturbed samples (learning rate)"),
    Param("mag_new_field_time", "float", 20.0, "s", 0.0, 1e6,
          doc="a disturbed field consistent for this long while turning (see mag_new_field_min_rate) is "
              "accepted as the new reference"),
    Param("mag_new_field_min_rate", "float", 20.0 * _DEG, "rad/s", 0.0, 100.0,
          doc="only time spent turning faster than this counts towards mag_new_field_time: a field that "
              "stays consistent while the body turns is homogeneous, not a magnet fixed to the body"),
    Param("mag_max_rejection_time", "float", 60.0, "s", 0.0, 1e6,
          doc="after rejecting for this long, the current field is accepted as the reference"),
    Param("mag_timeout", "float", 1.0, "s", 0.0, 1e6,
          doc="no accepted magnetometer sample for this long: 6D mode (mag_available = 0)"),
    Param("rest_gyro_threshold", "float", 2.0 * _DEG, "rad/s", 0.0, 10.0,
          doc="rest: every gyro sample within this of its low-pass value, and the low-pass value below "
              "rest_max_rate"),
    Param("rest_max_rate", "float", 2.0 * _DEG, "rad/s", 0.0, 10.0,
          doc="rest: largest low-pass gyro rate (the bias it may hide)"),
    Param("rest_accel_threshold", "float", 0.5, "m/s^2", 0.0, 100.0,
          doc="rest: every accelerometer sample within this of its low-pass value"),
    Param("rest_filter_time", "float", 0.5, "s", 1e-3, 100.0, doc="time constant of the rest low-pass filters"),
    Param("rest_min_time", "float", 1.5, "s", 0.0, 100.0, doc="conditions held this long: rest"),
    Param("rest_gyro_noise", "float", 0.003, "rad/s/sqrt(Hz)", 1e-6, 1.0,
          doc="gyro noise density at rest (sensor white noise): the bias measurement noise at rest"),
    Param("backend", "str", "auto", choices=BACKENDS,
          doc="'numpy': the Python reference; 'c': the event loop over a window's samples in the C core "
              "(core/src/quaternion.c; same results to 1e-9 rad, far faster); 'auto': 'c' when the "
              "C library is available, else 'numpy' with one warning"),
)


@dataclass(frozen=True)
class QuaternionSettings:
    """The common parameters, canonical units (see :data:`COMMON_PARAMS` for meanings)."""

    gravity: float
    gyro_noise: float
    gyro_bias_noise: float
    gyro_bias_sigma0: float
    accel_noise: float
    accel_filter_time: float
    accel_dynamic_time: float
    accel_gate: float
    mag_noise: float
    declination: float
    mag_norm_threshold: float
    mag_dip_threshold: float
    mag_ref_time: float
    mag_new_field_time: float
    mag_new_field_min_rate: float
    mag_max_rejection_time: float
    mag_timeout: float
    rest_gyro_threshold: float
    rest_max_rate: float
    rest_accel_threshold: float
    rest_filter_time: float
    rest_min_time: float
    rest_gyro_noise: float

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> QuaternionSettings:
        return cls(**{name: float(p[name]) for name in cls.__dataclass_fields__})

    def process_noise(self) -> np.ndarray:
        """Qw (6, 6): spectral density of w = [n_g, n_b], (rad/s)^2/Hz and (rad/s^2)^2/Hz."""
        return np.diag([self.gyro_noise ** 2] * 3 + [self.gyro_bias_noise ** 2] * 3)



# ------------------------------------------------------------------------------------------------
# small pure functions
# ------------------------------------------------------------------------------------------------

def accel_noise_density(f_norm: float, s: QuaternionSettings) -> float:
    """Direction noise density squared (rad^2 s) of a normalised accelerometer sample of norm f_norm (m/s^2)."""
    e = (f_norm - s.gravity) / s.gravity
    return (s.accel_noise / s.gravity) ** 2 + e * e * s.accel_dynamic_time


def project_correction(dtheta_rows: np.ndarray, q: np.ndarray, keep: str) -> np.ndarray:
    """Project the attitude rows (3, ...) of a gain or correction (body axes) with respect to NED down.

    keep="down": only the rotation about NED down is kept (magnetometer: heading only).
    keep="tilt": the rotation about NED down is removed (accelerometer: roll and pitch only).
    """
    w, x, y, z = q.tolist()
    d = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])   # R^T e_3
    along = np.multiply.outer(d, d @ dtheta_rows)
    return along if keep == "down" else dtheta_rows - along


def heading_sigma(P: np.ndarray, q: np.ndarray) -> float:
    """1-sigma uncertainty (rad) of the rotation about NED down, from the attitude covariance P[:3, :3]."""
    d = qm.mag_heading_jacobian(q)[0]
    return math.sqrt(max(float(d @ P @ d), 0.0))


def reset_down_variance(P: np.ndarray, q: np.ndarray, var: float) -> np.ndarray:
    """P with the attitude variance about NED down set to var (rad^2) and that direction's correlations removed."""
    d = qm.mag_heading_jacobian(q)[0, :3]
    T = np.eye(6)
    T[:3, :3] -= np.outer(d, d)
    out = T @ P @ T.T
    out[:3, :3] += var * np.outer(d, d)
    return out


# ------------------------------------------------------------------------------------------------
# rest detection
# ------------------------------------------------------------------------------------------------

@dataclass
class RestDetector:
    """Rest from gyro and accelerometer statistics over a short window (first-order low-pass filters).

    A sample violates rest when it deviates from its low-pass value by more than the threshold (or, for
    the gyro, when the low-pass rate exceeds rest_max_rate: a larger bias is not plausible); rest holds
    once no sample of either sensor has violated it for rest_min_time. Floats, not arrays: it runs per sample.
    """

    gyro_lp: list[float] | None = None
    accel_lp: list[float] | None = None
    last_gyro_violation: float = -math.inf
    last_accel_violation: float = -math.inf

    @staticmethod
    def _step(lp: list[float], x, a: float) -> float:
        """Low-pass step in place; returns |x - lp|^2 (after the step)."""
        d2 = 0.0
        for i in range(3):
            lp[i] += a * (x[i] - lp[i])
            d = x[i] - lp[i]
            d2 += d * d
        return d2

    def update_gyro(self, t: float, w, dt: float, s: QuaternionSettings) -> None:
        if self.gyro_lp is None:
            self.gyro_lp = [float(c) for c in w]
            self.last_gyro_violation = t
            return
        d2 = self._step(self.gyro_lp, w, min(dt / s.rest_filter_time, 1.0))
        lp = self.gyro_lp
        if d2 > s.rest_gyro_threshold ** 2 or lp[0] ** 2 + lp[1] ** 2 + lp[2] ** 2 > s.rest_max_rate ** 2:
            self.last_gyro_violation = t

    def update_accel(self, t: float, f, dt: float, s: QuaternionSettings) -> None:
        if self.accel_lp is None:
            self.accel_lp = [float(c) for c in f]
            self.last_accel_violation = t
            return
        if self._step(self.accel_lp, f, min(dt / s.rest_filter_time, 1.0)) > s.rest_accel_threshold ** 2:
            self.last_accel_violation = t

    def at_rest(self, t: float, s: QuaternionSettings) -> bool:
        if self.gyro_lp is None or self.accel_lp is None:
            return False
        return t - max(self.last_gyro_violation, self.last_accel_violation) >= s.rest_min_time


# ------------------------------------------------------------------------------------------------
# magnetic disturbance detection
# ------------------------------------------------------------------------------------------------

@dataclass
class MagDisturbanceDetector:
    """Learnt reference field norm (uT) and dip (rad); decides whether a magnetometer sample is used.

    A sample is consistent with a field when its norm is within mag_norm_threshold (relative) and its
    dip within mag_dip_threshold of that field's. Consistent with the reference: used, and the reference
    follows it with the time constant mag_ref_time. Otherwise rejected, and tracked as a candidate new
    field; the candidate becomes the reference after mag_new_field_time of consistency spent turning
    faster than mag_new_field_min_rate, and the current field becomes the reference after
    mag_max_rejection_time of uninterrupted rejection.
    """

    ref_norm: float = math.nan
    ref_dip: float = math.nan
    cand_norm: float = math.nan
    cand_dip: float = math.nan
    cand_time: float = 0.0
    rejection_time: float = 0.0
    rejected: bool = False
    accepted_new_fields: int = 0

    @staticmethod
    def _consistent(norm: float, dip: float, ref_norm: float, ref_dip: float, s: QuaternionSettings) -> bool:
        return (abs(norm - ref_norm) <= s.mag_norm_threshold * ref_norm
                and abs(dip - ref_dip) <= s.mag_dip_threshold)

    def update(self, norm: float, dip: float, dt: float, rate: float, s: QuaternionSettings) -> bool:
        """Feed one sample (field norm uT, dip rad, time since the last sample s, body rate rad/s).

        Returns True when the sample may be used for the heading.
        """
        if math.isnan(self.ref_norm):
            self.ref_norm, self.ref_dip = norm, dip
            self.rejected = False
            return True
        if self._consistent(norm, dip, self.ref_norm, self.ref_dip, s):
            a = min(dt / s.mag_ref_time, 1.0) if s.mag_ref_time > 0 else 1.0
            self.ref_norm += a * (norm - self.ref_norm)
            self.ref_dip += a * (dip - self.ref_dip)
            self.rejection_time = 0.0
            self.cand_time = 0.0
            self.rejected = False
            return True
        self.rejection_time += dt
        if not math.isnan(self.cand_norm) and self._consistent(norm, dip, self.cand_norm, self.cand_dip, s):
            a = min(dt / max(s.mag_ref_time, dt), 1.0)
            self.cand_norm += a * (norm - self.cand_norm)
            self.cand_dip += a * (dip - self.cand_dip)
            if rate >= s.mag_new_field_min_rate:
                self.cand_time += dt
        else:
            self.cand_norm, self.cand_dip, self.cand_time = norm, dip, 0.0
        if self.cand_time >= s.mag_new_field_time:
            self._accept(self.cand_norm, self.cand_dip)
            return True
        if self.rejection_time >= s.mag_max_rejection_time:
            self._accept(norm, dip)
            return True
        self.rejected = True
        return False

    def _accept(self, norm: float, dip: float) -> None:
        self.ref_norm, self.ref_dip = norm, dip
        self.rejection_time = 0.0
        self.cand_time = 0.0
        self.rejected = False
        self.accepted_new_fields += 1


# ------------------------------------------------------------------------------------------------
# the estimator base
# ------------------------------------------------------------------------------------------------

@dataclass
class CommonState:
    """Nominal state and the bookkeeping every quaternion estimator keeps across windows."""

    q: np.ndarray | None = None                 # attitude, body FRD -> NED; None until the first accel sample
    b: np.ndarray = field(default_factory=lambda: np.zeros(3))   # gyro bias, rad/s
    omega_hat: np.ndarray = field(default_factory=lambda: np.zeros(3))
    heading_initialized: bool = False
    t_gyro: float = math.nan                     # time of the last gyro / accel / mag sample, s
    t_accel: float = math.nan
    t_mag: float = math.nan
    t_mag_used: float = -math.inf
    dt_gyro: float = math.nan                    # last gyro interval, s
    accel_gated: bool = False
    accel_lp: np.ndarray | None = None           # low-passed specific force, current body axes, m/s^2
    innovation_norm: float = 0.0
    mag_innovation: float = 0.0
    rest: RestDetector = field(default_factory=RestDetector)
    mag: MagDisturbanceDetector = field(default_factory=MagDisturbanceDetector)


GYRO_PORT = 0
ACCEL_PORT = 1
MAG_PORT = 2
PRIORITY = ("gyro", "accel", "mag")
_H_REST = np.hstack([np.zeros((3, 3)), np.eye(3)])


class QuaternionEstimator(Estimator):
    """Base of the quaternion estimators: the event loop, detectors and outputs (module docstring).

    Subclasses implement the covariance propagation and the gain, :meth:`predict` and :meth:`correct`;
    the error covariance (6, 6) is ``self.P`` (the filter's P, or the observer's Sigma).
    """

    inputs = (
        Port("gyro", ("gyro",), doc="angular rate, body FRD, rad/s"),
        Port("accel", ("accel",), doc="specific force, body FRD, m/s^2"),
        Port("mag", ("mag",), required=False, doc="magnetic field, body FRD, uT (optional: 6D mode without)"),
    )
    outputs = (
        Port("attitude", ("attitude",), doc="attitude, body FRD relative to NED, one record per gyro sample"),
        Port("bias", ("gyro_bias",), doc="gyro bias estimate and 1-sigma, rad/s"),
        Port("status", (STATUS.name,), doc="rest / gating / rejection flags and innovations"),
    )
    record_types = (STATUS,)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.s = QuaternionSettings.from_params(self.p)
        self.st = CommonState()
        self.P = np.zeros((6, 6))
        self.backend, self._core = self._resolve_backend(self.p.get("backend", "numpy"))

    def _resolve_backend(self, backend: str):
        """``("numpy", None)`` or ``("c", QuaternionCore)`` for the ``backend`` param (module docstring)."""
        if backend == "numpy":
            return "numpy", None
        if not native_quaternion.quaternion_available():   # warns once per process, one line
            if backend == "c":
                raise ValueError(f"{self.ctx.name}: backend 'c' requested, but the C core is unavailable "
                                 f"({native_quaternion.quaternion_unavailable_reason()}); use backend 'numpy' or 'auto'")
            return "numpy", None
        try:
            return "c", native_quaternion.QuaternionCore(self.name, self.p)
        except ValueError as exc:
            if backend == "c":
                raise ValueError(f"{self.ctx.name}: backend 'c': {exc}") from None
            self.ctx.warn(f"{self.ctx.name}: backend 'auto' uses numpy: the C core refuses these params ({exc})")
            return "numpy", None

    # ---- hooks for the subclasses --------------------------------------------------------------
    def predict(self, omega_hat: np.ndarray, dt: float) -> None:
        """Propagate the covariance over dt s at the bias-corrected rate (the nominal state is done here)."""
        raise NotImplementedError

    def correct(self, channel: str, H: np.ndarray, nu: np.ndarray, r: float, dt_meas: float,
                keep: str | None) -> np.ndarray:
        """Correction dx (6,) for the innovation nu = H x + v of one channel ("accel", "mag", "rest").

        r: isotropic noise density of v, (unit of nu)^2 s; dt_meas: the sample period, s, so that the
        discrete variance is r / dt_meas. keep: None, "down" or "tilt" (projection of the attitude part
        of the correction, :func:`project_correction`). Updates self.P; the caller updates the nominal state.
        """
        raise NotImplementedError

    def on_availability(self, available: dict[str, bool]) -> None:
        """Told, at each gyro sample, which measurement channels are currently in use."""

    # ---- event loop -----------------------------------------------------------------------------
    def process(self, inputs: Mapping[str, Chunk], t_end: float) -> dict[str, Chunk]:
        if self._core is not None:
            return self._process_c(inputs)
        chunks = {k: inputs[k] for k in PRIORITY if k in inputs}
        ports, rows = merge_order(chunks, PRIORITY)
        vals = {k: c.values for k, c in chunks.items()}
        finite = {k: np.isfinite(c.values).all(axis=1).tolist() for k, c in chunks.items()}
        times = {k: c.t.tolist() for k, c in chunks.items()}
        out: dict[str, list] = {"t": [], "q": [], "bias": [], "status": []}
        pending = False
        has_mag = "mag" in chunks
        handlers = (self._on_gyro, self._on_accel, self._on_mag)
        for port, row in zip(ports.tolist(), rows.tolist()):
            name = PRIORITY[port]
            t = times[name][row]
            if pending and t > self.st.t_gyro:
                self._emit(out, has_mag)
                pending = False
            if not finite[name][row]:
                self.ctx.count(f"{name}.nan")
                continue
            done = handlers[port](t, vals[name][row])
            pending = pending or bool(done)
        if pending:
            self._emit(out, has_mag)
        return self._outputs(out)

    def _process_c(self, inputs: Mapping[str, Chunk]) -> dict[str, Chunk]:
        """``backend = "c"``: the same event loop in one C call per window (:class:`native_quaternion.QuaternionCore`)."""
        chunks = {k: inputs[k] for k in PRIORITY if k in inputs}
        in_order = all(bool(np.all(c.t[1:] >= c.t[:-1])) for c in chunks.values())
        # the C core merges time-sorted streams itself; otherwise it follows merge_order's order
        order = None if in_order else merge_order(chunks, PRIORITY)
        out, counts = self._core.drive({k: (c.t, c.values) for k, c in chunks.items()}, "mag" in chunks, order)
        for name, n in counts.items():
            self.ctx.count(name, n)
        self._sync_from_c()
        t = out["t"]
        return {"attitude": Chunk(ATTITUDE, t, out["attitude"]), "bias": Chunk(GYRO_BIAS, t, out["bias"]),
                "status": Chunk(STATUS, t, out["status"])}

    def _sync_from_c(self) -> None:
        """The numpy-side views of the state (st.q, st.b, P) follow the C state, for introspection."""
        core = self._core
        self.st.q = core.q
        self.st.b = core.b
        self.P = core.P

    def _on_gyro(self, t: float, w: np.ndarray) -> bool:
        st, s = self.st, self.s
        dt = 0.0 if math.isnan(st.t_gyro) else t - st.t_gyro
        if dt < 0:
            self.ctx.count("gyro.out_of_order")
            return False
        st.t_gyro = t
        if dt > 0:
            st.dt_gyro = dt
        st.rest.update_gyro(t, w, dt, s)
        if st.q is None:
            return False
        st.omega_hat = w - st.b
        if dt > 0:
            st.q = qm.propagate(st.q, st.omega_hat, dt)
            if st.accel_lp is not None:
                # the low-passed specific force is fixed in the navigation frame: turn it with the body
                st.accel_lp = qm.rotate_into_new_body(st.accel_lp, st.omega_hat, dt)
            self.predict(st.omega_hat, dt)
        rest = st.rest.at_rest(t, s)
        self.on_availability({"accel": not st.accel_gated, "mag": self._mag_available(t) and not st.mag.rejected,
                              "rest": rest})
        if rest and dt > 0:
            # at rest the gyro measures its bias: omega_m = b + n
            dx = self.correct("rest", _H_REST, w - st.b, s.rest_gyro_noise ** 2, dt, None)
            st.q, st.b = qm.apply_correction(st.q, st.b, dx)
        return True

    def _on_accel(self, t: float, f: np.ndarray) -> None:
        st, s = self.st, self.s
        dt = self._interval(t, st.t_accel)
        st.t_accel = t
        st.rest.update_accel(t, f, dt, s)
        fx, fy, fz = f
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        if fn < 1e-9:
            self.ctx.count("accel.zero")
            return
        if st.q is None:
            self._initialize(f)
            return
        # every sample enters the low-pass: dropping the large ones would bias its mean (a body shaken
        # along a tilted axis loses more samples on one side than on the other)
        if st.accel_lp is None or s.accel_filter_time <= 0:
            st.accel_lp = f
        else:
            st.accel_lp = st.accel_lp + min(dt / s.accel_filter_time, 1.0) * (f - st.accel_lp)
        lx, ly, lz = st.accel_lp.tolist()
        ln = math.sqrt(lx * lx + ly * ly + lz * lz)
        if abs(ln - s.gravity) > s.accel_gate or ln < 1e-9:
            # a sustained acceleration that the low-pass does not remove: no tilt update
            st.accel_gated = True
            self.ctx.count("accel.gated")
            return
        st.accel_gated = False
        y = st.accel_lp / ln
        h = qm.accel_prediction(st.q)
        c = float(h @ y)
        st.innovation_norm = math.acos(max(-1.0, min(1.0, c)))
        dx = self.correct("accel", qm.accel_jacobian(st.q), y - h, accel_noise_density(ln, s), dt, "tilt")
        st.q, st.b = qm.apply_correction(st.q, st.b, dx)

    def _initialize(self, f: np.ndarray) -> None:
        st = self.st
        st.q = qm.tilt_from_accel(f)
        d = qm.mag_heading_jacobian(st.q)[0, :3]   # NED down in body axes
        P = np.zeros((6, 6))
        # tilt known to a few degrees from one sample; heading unknown until the first magnetometer sample
        P[:3, :3] = np.eye(3) * (5 * _DEG) ** 2 + np.outer(d, d) * (math.pi ** 2 - (5 * _DEG) ** 2)
        P[3:, 3:] = np.eye(3) * self.s.gyro_bias_sigma0 ** 2
        self.P = P

    def _on_mag(self, t: float, m: np.ndarray) -> None:
        st, s = self.st, self.s
        dt = self._interval(t, st.t_mag)
        st.t_mag = t
        if st.q is None:
            return
        v = qm.quat_matrix(st.q) @ m
        hor = math.hypot(v[0], v[1])
        norm = math.hypot(hor, v[2])
        if norm < 1e-9 or hor < 1e-3 * norm:
            self.ctx.count("mag.degenerate")
            return
        w = st.omega_hat
        rate = math.sqrt(float(w @ w))
        if not st.mag.update(norm, math.atan2(v[2], hor), dt, rate, s):
            self.ctx.count("mag.rejected")
            return
        nu = math.remainder(s.declination - math.atan2(v[1], v[0]), 2.0 * math.pi)
        st.mag_innovation = nu
        st.t_mag_used = t
        if not st.heading_initialized:
            # the innovation is exactly the rotation about NED down that aligns the field: apply it
            st.q = qm.rotate_about_down(st.q, nu)
            st.heading_initialized = True
            self.reset_heading_variance(s.mag_noise ** 2 / dt)
            return
        dx = self.correct("mag", qm.mag_heading_jacobian(st.q), np.array([nu]), s.mag_noise ** 2, dt, "down")
        st.q, st.b = qm.apply_correction(st.q, st.b, dx)

    def reset_heading_variance(self, var: float) -> None:
        """Set the variance about NED down to var (rad^2), removing its correlations (first heading fix)."""
        self.P = reset_down_variance(self.P, self.st.q, var)

    def _interval(self, t: float, t_prev: float) -> float:
        """Sample period of a measurement (s): the time since its previous sample, or the gyro's."""
        dt = t - t_prev if not math.isnan(t_prev) else math.nan
        if not (dt > 0):
            dt = self.st.dt_gyro if self.st.dt_gyro > 0 else 0.01
        return min(dt, 1.0)

    def _mag_available(self, t: float) -> bool:
        return self.st.heading_initialized and (t - self.st.t_mag_used) <= self.s.mag_timeout

    # ---- outputs --------------------------------------------------------------------------------
    def _emit(self, out: dict[str, list], has_mag: bool) -> None:
        st = self.st
        P = self.P
        out["t"].append(st.t_gyro)
        out["q"].append(st.q)
        out["bias"].append((st.b, P[3, 3], P[4, 4], P[5, 5]))
        out["status"].append((float(st.rest.at_rest(st.t_gyro, self.s)), float(st.accel_gated),
                              float(st.mag.rejected and has_mag), float(has_mag and self._mag_available(st.t_gyro)),
                              st.innovation_norm, st.mag_innovation, heading_sigma(P, st.q)))

    def _outputs(self, out: dict[str, list]) -> dict[str, Chunk]:
        if not out["t"]:
            return self._chunks(np.empty(0), np.empty((0, 4)), np.empty((0, 3)), np.empty((0, 3)), np.empty((0, 7)))
        return self._chunks(np.array(out["t"]), np.array(out["q"]), np.array([x[0] for x in out["bias"]]),
                            np.array([x[1:] for x in out["bias"]]), np.array(out["status"]))

    @staticmethod
    def _chunks(t: np.ndarray, q: np.ndarray, b: np.ndarray, var_b: np.ndarray, status: np.ndarray
                ) -> dict[str, Chunk]:
        """The three output chunks of the rows t (n,), q (n, 4), b (n, 3), bias variances (n, 3), status (n, 7)."""
        if not len(t):
            return {"attitude": Chunk.empty(ATTITUDE), "bias": Chunk.empty(GYRO_BIAS), "status": Chunk.empty(STATUS)}
        q = np.where(q[:, :1] < 0, -q, q)
        eul = quat_to_euler(q)
        sig = np.sqrt(np.maximum(var_b, 0.0))
        return {
            "attitude": Chunk(ATTITUDE, t, np.column_stack([eul, q])),
            "bias": Chunk(GYRO_BIAS, t, np.column_stack([b, sig])),
            "status": Chunk(STATUS, t, np.ascontiguousarray(status)),
        }

    def state_metadata(self) -> dict[str, Any]:
        if self._core is not None:
            m = self._core.raw_state.mag
            return {"gyro_bias_rad_s": [float(x) for x in self._core.b], "mag_ref_norm_uT": m.ref_norm,
                    "mag_ref_dip_rad": m.ref_dip, "mag_new_fields_accepted": int(m.accepted_new_fields)}
        st = self.st
        return {"gyro_bias_rad_s": [float(x) for x in st.b], "mag_ref_norm_uT": st.mag.ref_norm,
                "mag_ref_dip_rad": st.mag.ref_dip, "mag_new_fields_accepted": st.mag.accepted_new_fields}
