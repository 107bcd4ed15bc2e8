"""``mekf``: multiplicative extended Kalman filter on the quaternion error-state model.

State: attitude ``q`` (body FRD -> NED) and gyro bias ``b`` (rad/s); error state ``[delta_theta,
delta_b]`` (:mod:`fusionkit.models.quaternion`). Valid through every attitude (no Euler singularity) and at
high rates (the discrete transition is exact for a rate constant over a gyro interval).

Per gyro sample: ``q <- q * exp((omega_m - b) dt)``, ``P <- Phi P Phi^T + Qw dt``; at rest, the gyro
sample measures the bias. Per accelerometer sample: tilt update on the normalised specific force (noise
grown with the dynamic acceleration, gated beyond ``accel_gate``; with GPS, one update per fix interval
instead, the first of which sets the tilt). Per magnetometer sample: heading-only update, its noise grown with the field's disturbance. Per
GPS fix above ``gps_min_speed``: heading-only update of body x from the course. Each measurement of noise density ``Rc`` (rad^2 s) taken every ``dt`` s counts as a
discrete measurement of variance ``Rc / dt``, so the filter does not depend on the sensor rates. The
covariance update is Joseph's form, which stays exact for the projected (heading-only / tilt-only) gains.

Default parameters (:data:`fusionkit.estimators._quaternion_common.COMMON_PARAMS`, each with its
physical argument in its doc), one set for every motion of a hand-held or body-worn MEMS IMU:

* ``gyro_noise`` 0.015 rad/s/sqrt(Hz): far above a MEMS gyro's white noise (1e-4 for BROAD's IMU, measured
  over the trials' initial rest), because in motion the scale-factor, misalignment and g-sensitivity
  errors dominate (0.3 % at 10 rad/s is 0.03 rad/s); the filter's time constants are set by the other
  noises' ratios to it;
* the tilt: ``accel_noise`` 0.25 m/s^2/sqrt(Hz) (0.025 rad sqrt(s) in direction), a tilt time constant of
  0.025 / 0.015 = 1.7 s, after the 2 s low-pass of the specific force in a gyro-stabilised frame
  (``accel_filter_time``) that removes the back-and-forth accelerations of a moving body; no extra
  down-weighting by the low-passed force's magnitude error (``accel_dynamic_time`` 0);
* the gyro's scale-factor and misalignment errors: ``gyro_scale_noise`` 0.002 sqrt(s), a rate noise density
  sqrt(gyro_noise^2 + (0.002 |omega|)^2) (0.2 % held for 1 s), which shortens both time constants while the
  body turns fast (at 7.5 rad/s the noise variance doubles: tilt 1.2 s, heading 24 s);
* the heading: ``mag_noise`` 0.5 (a heading time constant of 33 s at low rates) and ``mag_disturbance_time``
  3 s;
* all six chosen by leave-one-trial-out cross-validation over the BROAD trials in ../shared/data/broad
  and the simulated tumbling body with a magnet (``benchmarks/loo_sweep.py broad``, ``gyro_scale_noise``
  one level out, among the points that pass the simulated disturbance-recovery tests; the grid, its
  physical reasons and the out-of-sample figures beside vqf are in benchmarks/broad_quaternion.md);
* rest: gyro within 2 deg/s of its 0.5 s low-pass (and below 2 deg/s), accelerometer within
  0.5 m/s^2, for 1.5 s (VQF's thresholds); the bias measurement at rest has a noise density of
  ``rest_gyro_noise`` 0.003 rad/s/sqrt(Hz), 30 times BROAD's white gyro noise (1e-4), because a body taken for
  at rest may still turn within the rest thresholds;
* magnetic field reference: mismatch scales of 10 % norm and 10 deg dip (VQF's thresholds), reference
  learnt over 20 s, a new homogeneous field adopted over about 20 to 40 s of consistency while turning.

How these defaults compare on the BROAD trials, and against VQF, is measured in
benchmarks/broad_quaternion.md (with its command, machine and date).
Vehicles (``gps`` input): the vehicle values of ``gyro_noise``, ``accel_noise``, ``accel_dynamic_time`` and the ``gps_*``
parameters in configs/kitti.yaml and the paper configs were chosen by leave-one-drive-out over the
nine KITTI drives (``benchmarks/loo_sweep.py kitti``, benchmarks/accuracy.md section 5); the defaults
here stay the handheld ones and the paper's 2 m/s course threshold. With ``accel_bias_sigma0`` > 0 and a GPS,
the error state grows to ``[delta_theta, delta_b, delta_ba]`` (the accelerometer bias, body axes): the
covariance is ``[[P, Pba], [Pba^T, Pbb]]``, ``Pba <- Phi Pba`` and ``Pbb`` a random walk
(``accel_bias_noise``) in the prediction, every update on the 9 states (:meth:`Mekf._correct_augmented`).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..models import quaternion as qm
from ..node import NodeContext
from ._quaternion_common import COMMON_PARAMS, QuaternionEstimator, gyro_noise_density, project_correction

_I6 = np.eye(6)


class Mekf(QuaternionEstimator):
    """Multiplicative EKF for attitude and gyro bias, with rest, dynamic-acceleration and magnetic-disturbance handling."""

    name = "mekf"
    summary = (
        "quaternion multiplicative EKF: attitude and gyro bias, any motion, graded magnetic-disturbance "
        "handling, optional GPS aiding for vehicles"
    )
    params = COMMON_PARAMS

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.Qc = self.s.process_noise()
        # the accelerometer-bias blocks of the covariance (start_accel_bias; used while st.ba_active)
        self.Pba: np.ndarray = np.zeros((6, 3))
        self.Pbb: np.ndarray = np.zeros((3, 3))

    def predict(self, omega_hat: np.ndarray, dt: float) -> None:
        Phi = qm.transition(omega_hat, dt)
        # G Qw G^T = Qw (G = diag(-I, I)); first order in dt is ample at gyro rates; the rate part of the
        # gyro noise at this sample's rate (gyro_scale_noise)
        P = Phi @ self.P @ Phi.T + self.Qc * dt
        if self.s.gyro_scale_noise > 0.0:
            # at the sample's measured rate (the propagation's omega_hat differs over a gap: gyro_gap_noise)
            P[(0, 1, 2), (0, 1, 2)] += (gyro_noise_density(self.st.omega_hat, self.s) - self.s.gyro_noise**2) * dt
        self.P = P
        if self.st.ba_active:
            # the accelerometer bias does not enter the attitude's dynamics: its block only random-walks
            self.Pba = Phi @ self.Pba
            self.Pbb = self.Pbb + np.eye(3) * (self.s.accel_bias_noise**2 * dt)

    def along_track_variance(self, row: np.ndarray) -> float:
        v = super().along_track_variance(row)
        if self.st.ba_active:
            r6, ra = row[:6], row[6:]
            v += 2.0 * float(r6 @ self.Pba @ ra) + float(ra @ self.Pbb @ ra)
        return v

    def start_accel_bias(self) -> None:
        self.Pba = np.zeros((6, 3))  # cross covariance of [dtheta, db] with the accelerometer-bias error
        self.Pbb = np.eye(3) * self.s.accel_bias_sigma0**2

    def reset_heading_variance(self, var: float) -> None:
        super().reset_heading_variance(var)
        if self.st.ba_active:
            d = qm.mag_heading_jacobian(self.st.q)[0, :3]
            self.Pba[:3] -= np.outer(d, d @ self.Pba[:3])

    def reset_tilt_variance(self, var: float) -> None:
        super().reset_tilt_variance(var)
        if self.st.ba_active:
            # the tilt's cross covariance with the accelerometer bias goes too (only the heading's is kept)
            d = qm.mag_heading_jacobian(self.st.q)[0, :3]
            self.Pba[:3] = np.outer(d, d @ self.Pba[:3])

    def correct(
        self,
        channel: str,
        H: np.ndarray,
        nu: np.ndarray,
        r: float,
        dt_meas: float,
        keep: str | None,
        Ha: np.ndarray | None = None,
        consider: bool = False,
    ) -> np.ndarray:
        if self.st.ba_active:
            return self._correct_augmented(H, nu, r, dt_meas, keep, Ha, consider)
        # The readable block update. The C core (core/src/quaternion.c) computes the same update in cheaper
        # forms: the accelerometer's 3 rows [h x] as the 2 rows normal to h (the row along h, h^T [h x] = 0,
        # is noise alone, and R I3 is isotropic), the bias at rest as 3 sequential scalar updates (R is
        # diagonal), the heading update's Joseph form as P - k u u^T + k z z^T (z = (I - D) u);
        # tests/estimators/test_mekf_c_updates.py checks the algebra and holds the two to round-off.
        R = r / dt_meas  # discrete variance of one sample
        P = self.P
        PHt = P @ H.T  # (6, m)
        S = H @ PHt
        m = S.shape[0]
        S.flat[:: m + 1] += R
        K = PHt @ inv_small(S)
        if keep is not None:
            K[:3] = project_correction(K[:3], self.st.q, keep)
        # Joseph's form (I - K H) P (I - K H)^T + K R K^T, expanded: exact for any gain, projected ones too
        KPH = K @ PHt.T
        P = P - KPH - KPH.T + K @ S @ K.T
        self.P = 0.5 * (P + P.T)
        return K @ nu

    def _correct_augmented(
        self,
        H: np.ndarray,
        nu: np.ndarray,
        r: float,
        dt_meas: float,
        keep: str | None,
        Ha: np.ndarray | None,
        consider: bool = False,
    ) -> np.ndarray:
        """correct over the error state [dtheta, db, dba] (9): the same update on the 9 x 9 covariance
        [[P, Pba], [Pba^T, Pbb]], H extended by Ha (0 for the channels that do not see the accelerometer);
        consider: the bias's gain rows are 0 (Joseph's form keeps the covariance exact for that gain)."""
        P9 = np.block([[self.P, self.Pba], [self.Pba.T, self.Pbb]])
        H9 = np.hstack([H, np.zeros((H.shape[0], 3)) if Ha is None else Ha])
        PHt = P9 @ H9.T
        S = H9 @ PHt
        m = S.shape[0]
        S.flat[:: m + 1] += r / dt_meas
        K = PHt @ inv_small(S)
        if keep is not None:
            K[:3] = project_correction(K[:3], self.st.q, keep)
        if consider:
            K[6:] = 0.0
        KPH = K @ PHt.T
        P9 = P9 - KPH - KPH.T + K @ S @ K.T
        P9 = 0.5 * (P9 + P9.T)
        self.P, self.Pba, self.Pbb = P9[:6, :6].copy(), P9[:6, 6:].copy(), P9[6:, 6:].copy()
        return K @ nu


def inv_small(S: np.ndarray) -> np.ndarray:
    """Inverse of a 1 x 1 or symmetric 3 x 3 matrix, written out (np.linalg costs more than the arithmetic here)."""
    if S.shape[0] == 1:
        return np.array([[1.0 / S[0, 0]]])
    if S.shape[0] != 3:
        return np.linalg.inv(S)
    (a, b, c), (_, d, e), (_, _, f) = S.tolist()
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    return np.array([[A, B, C], [B, D, E], [C, E, F]]) / det
