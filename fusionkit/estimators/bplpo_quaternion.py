"""``bplpo_quaternion``: the BPLPO observer on the quaternion error-state model.

The correction gain comes from the dual hybrid-function construction (design note sections 3 to 5,
:func:`fusionkit.math.lq.observer_gain`) applied to the continuous-time linearization ``F, G`` of
:mod:`fusionkit.models.quaternion` and the measurement rows in use (accelerometer tilt: 3 rows; heading:
1 row each for the magnetometer and the GPS course; at rest, the gyro as a bias measurement: 3 rows). Recursive mode: horizon ``T`` = the time since
the last refresh, ``N = 1``, ``M = 2``, ``Sigma0 = Sigma_k``, ``Sigma_{k+1} := result.Sigma``: one
Riccati step by hybrid functions.

The continuous gain ``L`` is applied as the paper's recursion with ``dt`` (design note, paper error 4):
``x <- x + dt_meas L nu`` with ``dt_meas`` the sample period of that measurement, which with a noise
density ``Rc`` equals ``Sigma H^T (Rc/dt)^-1 nu``.

Refresh: the gain is recomputed every ``gain_refresh_steps`` gyro samples, and at once when the set of
measurements in use changes (rest begins or ends, the magnetometer is rejected or comes back, the
accelerometer is gated, GPS course fixes start or stop). Between refreshes the gain is carried along with the body rotation
(``L_now = diag(M, M) L_ref M^T``, ``M = R_now^T R_ref``: the gain is fixed in the navigation frame,
where it varies slowly, not in the body frame, where it turns at the body rate) and the accelerometer
columns are scaled by ``Rc_ref / Rc`` for the dynamic-acceleration noise of each sample.

A refresh whose block system is singular or whose gain is not finite (an extreme input: a gyro sample far
beyond any sensor's range) is refused: the last gains and ``Sigma`` stay, the next gyro sample tries again over
the longer horizon, and a channel without a gain applies no correction; counted as ``gain.singular`` and warned
once (:data:`GAIN_SINGULAR_WARNING`), numpy and C backends alike.

The projections of the attitude corrections (heading only for the magnetometer, tilt only for the
accelerometer) are applied to each correction as in ``mekf``; ``Sigma`` is the covariance of the
unprojected observer (an approximation the outputs' 1-sigma values inherit).

Parameters as ``mekf`` (:data:`fusionkit.estimators._quaternion_common.COMMON_PARAMS`), plus
``gain_refresh_steps``, ``hybrid_order`` (M) and ``hybrid_intervals`` (N).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..models import quaternion as qm
from ..native.quaternion import CHANNELS  # the measurement channels, in the C core's order (fkq_channel)
from ..node import NodeContext, Param
from ._quaternion_common import COMMON_PARAMS, QuaternionEstimator, accel_noise_density, project_correction

_ONE_ROW = ("mag", "course")

GAIN_SINGULAR_WARNING = (
    "{node}: a gain refresh was refused: the observer's block system is singular or its solution is not finite "
    "(an extreme input, such as a gyro sample far beyond any sensor's range); the last gain and Sigma were kept "
    "and the refresh is tried again at the next gyro sample; counted as gain.singular"
)
"""The warning (once per node) when a gain refresh is refused, numpy and C backends alike."""


def held_measurement_factor(a: float) -> float:
    """(1 - exp(-a)) / a: the correction of a continuous observer whose heading gain over one measurement
    interval is a (the fraction of the innovation that one Euler step dt L nu removes), integrated over the
    interval while the innovation decays as exp(-a t / dt); over the Euler step. A 1 Hz course fix with a
    heading sigma far above its noise has a >> 1, which the Euler step overshoots by a factor a; 1 for a -> 0."""
    if a <= 1e-9:
        return 1.0
    return -math.expm1(-a) / a


@dataclass
class ChannelGain:
    """The gain columns of one measurement channel at the last refresh."""

    L: np.ndarray  # (6, e_channel)
    Rc: float  # noise density at the refresh, rad^2 s (isotropic)
    R_ref: np.ndarray  # attitude matrix at the refresh, body -> NED


class QuaternionBplpo(QuaternionEstimator):
    """BPLPO observer (dual hybrid-function gains) for attitude and gyro bias on the quaternion model."""

    name = "bplpo_quaternion"
    summary = "BPLPO observer on the quaternion error-state model: attitude and gyro bias, any motion"
    params = COMMON_PARAMS + (
        Param(
            "gain_refresh_steps",
            "int",
            8,
            "",
            1,
            10000,
            doc="gyro samples between gain refreshes (also refreshed when the measurements in use change)",
        ),
        Param("hybrid_order", "int", 2, "", 1, 8, doc="M: Legendre order of the hybrid functions"),
        Param("hybrid_intervals", "int", 1, "", 1, 64, doc="N: block-pulse intervals over the horizon"),
    )

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        if self.s.accel_bias_sigma0 > 0:
            raise ValueError(
                f"{ctx.name}: accel_bias_sigma0 = {self.s.accel_bias_sigma0:g} m/s^2, but bplpo model quaternion "
                "does not estimate the accelerometer bias (its gains are for the 6 states of attitude and gyro "
                "bias): set accel_bias_sigma0 to 0, or use plugin mekf"
            )
        from ..math.lq import observer_gain

        self._observer_gain = observer_gain
        self.Qc = self.s.process_noise()
        self.gains: dict[str, ChannelGain] = {}
        self.active: tuple[str, ...] = ()
        self.steps = 0
        self.horizon = 0.0
        self.refreshes = 0
        self.gain_singular = 0  # refused refreshes (counted as gain.singular)
        self._gain_singular_warned = False

    def predict(self, omega_hat: np.ndarray, dt: float) -> None:
        # Sigma is propagated by the hybrid-function step at each refresh, over the whole horizon
        self.steps += 1
        self.horizon += dt

    def on_availability(self, available: dict[str, bool]) -> None:
        active = tuple(c for c in CHANNELS if available.get(c))
        if active != self.active or self.steps >= int(self.p["gain_refresh_steps"]):
            self._refresh(active)

    def _channel_rows(self, channel: str) -> tuple[np.ndarray, float]:
        q, s = self.st.q, self.s
        if channel == "accel":
            return qm.accel_jacobian(q), accel_noise_density(s.gravity, s)
        if channel == "mag":
            # the noise density of the last sample: a disturbed field's larger noise enters Sigma too
            r = self.st.mag_r
            return qm.mag_heading_jacobian(q), r if r > 0 else s.mag_noise**2
        if channel == "course":
            r = self.st.gps.course_r
            return qm.mag_heading_jacobian(q), r if r > 0 else s.gps_course_noise**2 + 1e-6
        H = np.zeros((3, 6))
        H[:, 3:] = np.eye(3)
        return H, s.rest_gyro_noise**2

    def _refresh(self, active: tuple[str, ...]) -> None:
        """The gains of the channels ``active`` and Sigma one hybrid-function step on. A refresh whose block
        system is singular or whose result is not finite changes nothing (gains, Sigma, the channels in use,
        the horizon: the next gyro sample tries again over the longer horizon); it is counted as
        ``gain.singular`` and warned once (:data:`GAIN_SINGULAR_WARNING`), as the C core does."""
        st = self.st
        T = self.horizon if self.horizon > 0 else (st.dt_gyro if st.dt_gyro > 0 else 1e-3)
        F, G = qm.error_dynamics(st.omega_hat)
        if not active:
            # no measurement: one Riccati step with a zero-weight dummy row keeps Sigma's propagation exact
            H, Rc = np.zeros((1, 6)), np.array([[1.0]])
        else:
            rows = [self._channel_rows(c) for c in active]
            H = np.vstack([r[0] for r in rows])
            Rc = np.diag(np.concatenate([np.full(r[0].shape[0], r[1]) for r in rows]))
        # the rate part of the gyro noise at the refresh's rate, like F (held over the horizon)
        Qc = self.s.process_noise(st.omega_hat) if self.s.gyro_scale_noise > 0.0 else self.Qc
        try:
            with np.errstate(all="ignore"):  # an overflow is refused below, not warned by numpy
                gain = self._observer_gain(
                    F, H, G, Qc, Rc, self.P, T, int(self.p["hybrid_intervals"]), int(self.p["hybrid_order"])
                )
            refused = not (np.isfinite(gain.Sigma).all() and np.isfinite(gain.L).all())
        except ValueError as exc:  # a zero pivot of the block system, or a non-finite input (Sigma, F, H)
            if "singular" not in str(exc) and "finite" not in str(exc):
                raise
            refused = True
        if refused:
            self._count_gain_singular(1)
            return
        self.active = active
        self.steps = 0
        self.horizon = 0.0
        self.P = 0.5 * (gain.Sigma + gain.Sigma.T)
        self.refreshes += 1
        self.gains = {}
        R_ref = qm.quat_matrix(st.q)
        col = 0
        for c in active:
            e = 1 if c in _ONE_ROW else 3
            self.gains[c] = ChannelGain(gain.L[:, col : col + e].copy(), float(Rc[col, col]), R_ref)
            col += e

    def correct(
        self,
        channel: str,
        H: np.ndarray,
        nu: np.ndarray,
        r: float,
        dt_meas: float,
        keep: str | None,
        Ha: np.ndarray | None = None,  # always None / False: no accelerometer-bias states here (refused in __init__)
        consider: bool = False,
    ) -> np.ndarray:
        if channel not in self.gains:
            self._refresh(tuple(c for c in CHANNELS if c in self.active or c == channel))
            if channel not in self.gains:  # the refresh was refused (counted): no correction
                return np.zeros(6)
        g = self.gains[channel]
        M = qm.quat_matrix(self.st.q).T @ g.R_ref  # reference body axes -> current body axes
        L = np.vstack([M @ g.L[:3], M @ g.L[3:]])
        if channel not in _ONE_ROW:
            L = L @ M.T  # the residual is in body axes too
        dx = (dt_meas * g.Rc / r) * (L @ nu)
        if channel in _ONE_ROW and nu[0] != 0.0:
            # a heading fix held over its interval (a 1 Hz course): the continuous correction, integrated
            # while it removes the innovation it acts on, not one Euler step that can overshoot it
            d = qm.mag_heading_jacobian(self.st.q)[0, :3]
            dx = dx * held_measurement_factor(float(d @ dx[:3]) / float(nu[0]))
        if keep is not None:
            dx[:3] = project_correction(dx[:3], self.st.q, keep)
        return dx

    def _count_gain_singular(self, n: int) -> None:
        self.gain_singular += n
        self.ctx.count("gain.singular", n)
        if not self._gain_singular_warned:
            self._gain_singular_warned = True
            self.ctx.warn(GAIN_SINGULAR_WARNING.format(node=self.ctx.name))

    def _sync_from_c(self) -> None:
        super()._sync_from_c()
        raw = self._core.raw_state
        self.refreshes = int(raw.refreshes)
        refused = int(raw.gain_singular) - self.gain_singular
        if refused > 0:  # the C core's refused refreshes of this window
            self._count_gain_singular(refused)

    def state_metadata(self) -> dict[str, Any]:
        out = super().state_metadata()
        out["gain_refreshes"] = self.refreshes
        return out
